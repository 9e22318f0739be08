//! The `railwim` binary: a thin shell over the library's subcommands.

fn main() -> std::process::ExitCode {
    railwim::cli::main()
}
