//! The command line: raw arguments become one validated configuration per subcommand.

mod basis;
mod calibrate;
mod campaign;
mod estimate;
mod replay;
mod schemas;
mod serve;
mod simulate;
mod wheel_campaign;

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
    /// Weigh a recorded pass: every wheel, axle and vehicle load, with the errors against
    /// the ground truth for a simulated pass (paper Table 10).
    Estimate(estimate::EstimateArgs),
    /// The simulation campaign (paper section 5.2): e_max over a grid of speeds and
    /// cut-offs with the Table 6 disturbances, CSV and SVG/PNG heatmaps.
    Campaign(campaign::CampaignArgs),
    /// The wheel-condition campaign (#17): flats of each length × speed × wagon load with
    /// the Table 6 noise at a wheel-condition site, found and measured on the flat map;
    /// false alarms on the defect-free wheels; CSV and a summary.
    WheelCampaign(wheel_campaign::WheelCampaignArgs),
    /// Run the station: strain and axle messages in over Zenoh, loads and alarms out over
    /// Zenoh, recordings, a durable store and HTTP (`--demo` for simulated traffic).
    Serve(serve::ServeArgs),
    /// Commissioning: fit the elementary model, the cut-off and the channel gains on
    /// passes of a train with known wheel loads; write a configuration fragment.
    Calibrate(calibrate::CalibrateArgs),
    /// Publish a pass recording on a station's Zenoh keys as its amplifiers would.
    Replay(replay::ReplayArgs),
    /// Write the JSON Schemas of the station's Zenoh and HTTP payloads and of the pass
    /// recording's messages, and its OpenAPI document.
    Schemas(schemas::SchemasArgs),
}

/// A progress bar on stderr when it is a terminal (hidden otherwise), counting to 1000.
pub(crate) fn progress_bar(message: &str) -> indicatif::ProgressBar {
    use indicatif::{ProgressBar, ProgressStyle};
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return ProgressBar::hidden();
    }
    let b = ProgressBar::new(1000);
    b.set_style(
        ProgressStyle::with_template("{msg} [{bar:40}] {percent}% eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    b.set_message(message.to_string());
    b
}

/// The estimation configuration file, or the embedded default.
pub(crate) fn estimation_config(
    path: Option<&std::path::Path>,
) -> anyhow::Result<crate::estimate::EstimationConfig> {
    estimation_configs(path.as_slice())
}

/// Estimation configuration files laid one over the other, over the embedded default.
pub(crate) fn estimation_configs<P: AsRef<std::path::Path>>(
    paths: &[P],
) -> anyhow::Result<crate::estimate::EstimationConfig> {
    Ok(crate::estimate::EstimationConfig::load_files(paths)?)
}

/// Applies a layout's channel calibration, µε = gain · (raw − zero), to a recording's
/// samples by point id; a channel whose point the layout lacks is an error.
pub(crate) fn calibrate_channels(
    pass: &mut crate::pass::PassRecording,
    layout: &crate::layout::LayoutSection,
    origin: &std::path::Path,
) -> anyhow::Result<()> {
    for c in &mut pass.channels {
        let Some(p) = layout.points.iter().find(|p| p.id == c.point) else {
            anyhow::bail!(
                "{}: channel {}/{} has no measure point `{}` in the configuration's [[layout.points]]",
                origin.display(),
                c.point,
                c.side,
                c.point
            );
        };
        let cal = p.calibration(c.side);
        c.samples
            .iter_mut()
            .for_each(|v| *v = cal.gain * (*v - cal.zero));
    }
    Ok(())
}

/// Parses a grid argument MIN:MAX:COUNT.
pub(crate) fn parse_grid(arg: &str, text: &str) -> anyhow::Result<(f64, f64, usize)> {
    let parts: Vec<&str> = text.split(':').collect();
    let parsed = match parts.as_slice() {
        [lo, hi, n] => lo
            .trim()
            .parse::<f64>()
            .ok()
            .zip(hi.trim().parse::<f64>().ok())
            .zip(n.trim().parse::<usize>().ok()),
        _ => None,
    };
    match parsed {
        Some(((lo, hi), n)) if lo.is_finite() && hi.is_finite() && hi >= lo && n >= 1 => {
            Ok((lo, hi, n))
        }
        _ => anyhow::bail!(
            "{arg} `{text}`: expected MIN:MAX:COUNT with MIN ≤ MAX and COUNT ≥ 1, e.g. 10:40:100"
        ),
    }
}

/// Builds a basis bank with `params` at `points`, its speed grid (at the configured step)
/// covering `lo`–`hi` m/s with two grid steps to spare on either side.
pub(crate) fn bank_covering(
    params: &crate::estimate::basis::BasisParams,
    lo: f64,
    hi: f64,
    points: &[f64],
) -> anyhow::Result<crate::estimate::basis::BasisBank> {
    let mut params = params.clone();
    let step = if params.speeds > 1 {
        (params.speed_max - params.speed_min) / (params.speeds - 1) as f64
    } else {
        1.0
    };
    let lo = (lo - 2.0 * step).max(0.5 * lo);
    let n = ((hi + 2.0 * step - lo) / step).ceil() as usize + 1;
    params.speed_min = lo;
    params.speed_max = lo + (n - 1) as f64 * step;
    params.speeds = n;
    let bar = progress_bar(&format!(
        "basis bank, {n} speeds {lo:.2}–{:.2} m/s",
        params.speed_max
    ));
    let started = std::time::Instant::now();
    let bank = crate::estimate::basis::BasisBank::build(&params, points, &|f| {
        bar.set_position((f * 1000.0) as u64)
    })?;
    bar.finish_and_clear();
    eprintln!(
        "built a basis bank of {n} speeds ({lo:.2}–{:.2} m/s) × {} points in {:.1} s \
         (use `railwim basis build` and --bank to reuse one)",
        params.speed_max,
        points.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(bank)
}

/// Runs the command line; errors are printed with their causes and give exit code 1.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Simulate(args) => simulate::run(args),
        Command::Basis(cmd) => basis::run(cmd),
        Command::Estimate(args) => estimate::run(args),
        Command::Campaign(args) => campaign::run(args),
        Command::WheelCampaign(args) => wheel_campaign::run(args),
        Command::Serve(args) => serve::run(args),
        Command::Calibrate(args) => calibrate::run(args),
        Command::Replay(args) => replay::run(args),
        Command::Schemas(args) => schemas::run(args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", chain_message(&e));
            ExitCode::FAILURE
        }
    }
}

/// An error and its causes on one line, as `{:#}` writes them, but a cause whose text the
/// line already holds left out: many errors name their source in their own message
/// ("{file}: MCAP error: {source}") and mark it as their source too.
fn chain_message(e: &anyhow::Error) -> String {
    let mut line = String::new();
    for cause in e.chain() {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

#[cfg(test)]
mod tests {
    use super::chain_message;

    #[derive(Debug, thiserror::Error)]
    #[error("p.mcap: MCAP error: {source}")]
    struct Named {
        #[source]
        source: std::io::Error,
    }

    #[test]
    fn a_cause_the_message_already_names_is_written_once() {
        let crc = || std::io::Error::other("Chunk CRC failed");
        let e = anyhow::Error::new(Named { source: crc() }).context("cannot weigh p.mcap");
        assert_eq!(
            chain_message(&e),
            "cannot weigh p.mcap: p.mcap: MCAP error: Chunk CRC failed"
        );
        // A cause the message does not name is kept.
        let e = anyhow::Error::new(crc()).context("reading p.mcap");
        assert_eq!(chain_message(&e), "reading p.mcap: Chunk CRC failed");
    }
}
