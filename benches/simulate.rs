//! Simulation wall-time figures (a bench binary: `cargo bench --bench simulate`).
//!
//! Prints, for each case, the wall time of `model::simulate::simulate` (median and best
//! of a few runs), the mesh size, the number of integration steps and the real-time
//! factor. Cases:
//! - the paper's benchmark train at 15.4 km/h (15.3 s simulated) over the two-point
//!   layout, on one core (target: under 1 s);
//! - the same train at 40 m/s over the nine-point layout, on one core;
//! - the same train with an unbalanced wagon (both rails integrated), on two threads;
//! - with `--freight`: the 204-axle freight train at 25 m/s, two rails on two threads.

use std::path::PathBuf;
use std::time::Instant;

use railwim::layout::Layout;
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::vehicle::{LeftShare, TrainSpec};

fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

fn case(name: &str, train: &TrainSpec, layout: &Layout, spec: &SimulationSpec, runs: usize) {
    let mut times = Vec::new();
    let mut info = String::new();
    for _ in 0..runs {
        let t = Instant::now();
        let sim = match simulate(train, layout, spec, &|_| {}) {
            Ok(s) => s,
            Err(e) => {
                println!("{name}: failed: {e}");
                return;
            }
        };
        times.push(t.elapsed().as_secs_f64());
        let samples = sim.recording.channels[0].samples.len();
        let simulated = (samples - 1) as f64 / spec.rate;
        info = format!(
            "{} axles, {} DOFs, dt {:.3} ms, {} steps per rail, {:.2} s simulated",
            sim.recording.train.axle_count(),
            sim.n_dofs,
            sim.runs[0].dt * 1e3,
            sim.runs[0].steps,
            simulated
        );
        let steps = sim.runs[0].steps as f64;
        info.push_str(&format!(
            ", {:.1} µs per step",
            times[times.len() - 1] / steps * 1e6
        ));
        info.push_str(&format!(
            ", real-time factor {:.1}",
            simulated / times[times.len() - 1]
        ));
    }
    times.sort_by(f64::total_cmp);
    println!(
        "{name}: median {:.3} s, best {:.3} s over {runs} runs ({info})",
        times[times.len() / 2],
        times[0]
    );
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let freight = args.iter().any(|a| a == "--freight");
    let benchmark = TrainSpec::load(&fixture("trains/benchmark.toml")).expect("benchmark train");
    let two = Layout::load(&fixture("layouts/two-point.toml")).expect("layout");
    let nine = Layout::load(&fixture("layouts/nine-point.toml")).expect("layout");
    let one_core = SimulationSpec {
        parallel: false,
        ..SimulationSpec::default()
    };

    case(
        "benchmark train, 15.4 km/h, 2 points, 1 core",
        &benchmark,
        &two,
        &SimulationSpec {
            speed: 15.4 / 3.6,
            ..one_core.clone()
        },
        5,
    );
    case(
        "benchmark train, 40 m/s, 9 points, 1 core",
        &benchmark,
        &nine,
        &SimulationSpec {
            speed: 40.0,
            ..one_core.clone()
        },
        5,
    );
    let mut unbalanced = benchmark.clone();
    unbalanced.vehicles[2].left_share = Some(LeftShare::All(0.6));
    case(
        "benchmark train with a 60/40 wagon, 15.4 km/h, 2 points, 2 rails on 2 threads",
        &unbalanced,
        &two,
        &SimulationSpec {
            speed: 15.4 / 3.6,
            ..SimulationSpec::default()
        },
        3,
    );
    if freight {
        let f = TrainSpec::load(&fixture("trains/freight-50.toml")).expect("freight train");
        case(
            "freight-50 (204 axles), 25 m/s, 2 points, 2 rails on 2 threads",
            &f,
            &two,
            &SimulationSpec {
                speed: 25.0,
                ..SimulationSpec::default()
            },
            1,
        );
    } else {
        println!("(freight-50 case skipped: run `cargo bench --bench simulate -- --freight`, about 2 minutes)");
    }
}
