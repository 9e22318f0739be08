//! `railwim simulate`: one pass of a train over a layout, written as a pass recording.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Args;

use crate::io::recording::{write_pass, WriteOptions};
use crate::layout::Layout;
use crate::model::measurement::Disturbances;
use crate::model::simulate::{simulate, SimulationSpec};
use crate::model::track::{MeshParams, TrackParams};
use crate::model::vehicle::TrainSpec;

#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Train description (TOML), e.g. fixtures/trains/benchmark.toml.
    #[arg(long)]
    train: PathBuf,
    /// Station layout (TOML), e.g. fixtures/layouts/two-point.toml.
    #[arg(long)]
    layout: PathBuf,
    /// Train speed, m/s (at the start of the run when --accel is given).
    #[arg(long, allow_negative_numbers = true)]
    speed: f64,
    /// Constant acceleration, m/s² (negative: braking).
    #[arg(long, default_value_t = 0.0, allow_negative_numbers = true)]
    accel: f64,
    /// Butterworth cut-off of the measurement chain, Hz (paper Eq. 11). Default: the
    /// layout's `[chain]`, else no filter.
    #[arg(long)]
    cutoff: Option<f64>,
    /// No measurement-chain filter, even where the layout names one.
    #[arg(long, conflicts_with = "cutoff")]
    unfiltered: bool,
    /// Add the Table 6 disturbances: axle-position errors (Eq. 10) and strain noise (Eq. 12).
    #[arg(long)]
    noise: bool,
    /// Seed of the disturbances.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output sample rate, Hz. Default: the layout's `[chain]`, else 1000.
    #[arg(long)]
    rate: Option<f64>,
    /// Largest integration step, s.
    #[arg(long, default_value_t = SimulationSpec::default().dt_max)]
    dt_max: f64,
    /// Largest distance the train travels in one integration step, m.
    #[arg(long, default_value_t = SimulationSpec::default().max_step_travel)]
    max_step_travel: f64,
    /// Position of the first axle at t = 0, m (default: 8.15 m before the first point).
    #[arg(long, allow_negative_numbers = true)]
    first_axle: Option<f64>,
    /// Track parameters (TOML with the fields of Tables 1–2); default: the paper's track.
    #[arg(long)]
    track: Option<PathBuf>,
    /// Element size at the measure points, m.
    #[arg(long, default_value_t = MeshParams::default().fine)]
    mesh_fine: f64,
    /// Element size away from the measure points, m.
    #[arg(long, default_value_t = MeshParams::default().coarse)]
    mesh_coarse: f64,
    /// Station identifier written into the recording.
    #[arg(long, default_value = "sim")]
    station: String,
    /// Pass identifier written into the recording.
    #[arg(long, default_value = "sim-1")]
    pass_id: String,
    /// Integrate the two rails one after the other instead of on two threads.
    #[arg(long)]
    sequential: bool,
    /// Direction of travel: `up` (increasing positions) or `down` (the wheel detector
    /// of the layout must then be on the high side of the points).
    #[arg(long, default_value = "up", value_parser = parse_direction)]
    direction: crate::pass::Direction,
    /// The pass recording to write (MCAP).
    #[arg(long)]
    out: PathBuf,
    /// Also write plain CSV files into this directory.
    #[arg(long)]
    csv: Option<PathBuf>,
}

pub fn run(a: SimulateArgs) -> Result<()> {
    let train = TrainSpec::load(&a.train).map_err(|e| match e {
        e @ crate::model::vehicle::TrainError::Invalid { .. } => {
            anyhow::Error::new(e).context(format!("train file {}", a.train.display()))
        }
        e => e.into(),
    })?;
    let layout = Layout::load(&a.layout)?;
    let track = match &a.track {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("cannot read track file {}", p.display()))?;
            let t: TrackParams =
                toml::from_str(&text).with_context(|| format!("track file {}", p.display()))?;
            t.validate()
                .with_context(|| format!("track file {}", p.display()))?;
            t
        }
        None => TrackParams::default(),
    };
    let chain = layout.chain;
    let rate = a.rate.or(chain.map(|c| c.sample_rate_hz)).unwrap_or(1000.0);
    // The layout's chain is taken whole, or not at all: a rate of one's own has no filter
    // unless one names it too.
    let cutoff = match (a.unfiltered, a.cutoff, a.rate) {
        (true, _, _) => None,
        (false, Some(fc), _) => Some(fc),
        (false, None, Some(_)) => None,
        (false, None, None) => chain.and_then(|c| c.cutoff_hz),
    };
    let spec = SimulationSpec {
        station: a.station,
        pass_id: a.pass_id,
        track,
        mesh: MeshParams {
            fine: a.mesh_fine,
            coarse: a.mesh_coarse,
            ..MeshParams::default()
        },
        speed: a.speed,
        accel: a.accel,
        first_axle: a.first_axle,
        rate,
        dt_max: a.dt_max,
        max_step_travel: a.max_step_travel,
        cutoff,
        noise: a.noise.then(Disturbances::default),
        seed: a.seed,
        parallel: !a.sequential,
        direction: a.direction,
        ..SimulationSpec::default()
    };
    let bar = super::progress_bar(&format!("simulating {} at {} m/s", train.name, a.speed));
    let started = Instant::now();
    let sim = simulate(&train, &layout, &spec, &|f| {
        bar.set_position((f * 1000.0) as u64)
    })
    .context("simulation failed")?;
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    write_pass(&a.out, &sim.recording, &WriteOptions::default())
        .with_context(|| format!("cannot write {}", a.out.display()))?;
    if let Some(dir) = &a.csv {
        std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
        crate::io::csv::write_csv(dir, &sim.recording)
            .with_context(|| format!("cannot write CSV into {}", dir.display()))?;
    }
    let rec = &sim.recording;
    let samples = rec.channels.first().map_or(0, |c| c.samples.len());
    eprintln!(
        "{}: {} axles, {} channels × {} samples at {rate} Hz{} ({:.2} s simulated, {} DOFs, dt {:.2e} s{}) in {:.2} s -> {}",
        train.name,
        rec.train.axle_count(),
        rec.channels.len(),
        samples,
        cutoff.map_or(String::new(), |fc| format!(" behind a {fc} Hz low-pass")),
        (samples.max(1) - 1) as f64 / rate,
        sim.n_dofs,
        sim.runs[0].dt,
        if sim.runs[0].defect_step.is_some() {
            ", set by the tread defects"
        } else {
            ""
        },
        elapsed,
        a.out.display()
    );
    Ok(())
}

fn parse_direction(s: &str) -> Result<crate::pass::Direction, String> {
    match s {
        "up" => Ok(crate::pass::Direction::Up),
        "down" => Ok(crate::pass::Direction::Down),
        _ => Err(format!("{s:?}: expected `up` or `down`")),
    }
}
