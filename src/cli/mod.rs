//! The command line: raw arguments become one validated configuration per subcommand.

mod basis;
mod simulate;

use std::process::ExitCode;

use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(name = "railwim", version, about = "Railway weigh-in-motion station")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Simulate an instrumented train pass with the physical model and write it as a pass
    /// recording (MCAP).
    Simulate(simulate::SimulateArgs),
    /// The basis bank of elementary functions (paper section 4.2).
    #[command(subcommand)]
    Basis(basis::BasisCommand),
}

/// Runs the command line; errors are printed with their causes and give exit code 1.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Simulate(args) => simulate::run(args),
        Command::Basis(cmd) => basis::run(cmd),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}
