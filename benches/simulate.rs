//! Simulation wall-time figures (a bench binary: `cargo bench --bench simulate`).
//!
//! Prints, for each case, the wall time of `model::simulate::simulate` (median and best
//! of a few runs), the mesh size, the number of integration steps and the real-time
//! factor. Cases:
//! - the paper's benchmark train at 15.4 km/h (15.3 s simulated) over the two-point
//!   layout, on one core (target: under 1 s);
//! - the same train at 40 m/s over the nine-point layout, on one core;
//! - the same train with an unbalanced wagon (both rails integrated), on two threads;
//! - the benchmark train at 20 m/s over the wheel-condition layout (9 points, 10 kHz
//!   behind 1.5 kHz), round and with one 60 mm flat (#16);
//! - with `--freight`: the 204-axle freight train at 25 m/s, two rails on two threads;
//! - with `--flats`: the flat-impact table, peak contact force and dynamic ratio of flats
//!   of 20–100 mm at 10–40 m/s on the two-axle wagon.

use std::path::PathBuf;
use std::time::Instant;

use railwim::layout::Layout;
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::tread::{Flat, FlatShape, WheelDefects};
use railwim::model::vehicle::{LeftShare, TrainSpec};
use railwim::pass::Side;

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

/// `train` with a fresh flat of `length_m` on the left wheel of axle `axle` of vehicle
/// `vehicle`, meeting the rail after a quarter turn.
fn with_flat(train: &TrainSpec, vehicle: usize, axle: usize, length_m: f64) -> TrainSpec {
    let mut t = train.clone();
    t.vehicles[vehicle].defects.push(WheelDefects {
        axle,
        side: Side::Left,
        flats: vec![Flat {
            length_m,
            depth_m: None,
            shape: FlatShape::Fresh,
            rounded_length_m: None,
            angle_deg: 90.0,
        }],
        polygon: Vec::new(),
    });
    t
}

/// The flat-impact table: peak contact force of the flat wheel and its ratio to the
/// static load, flat length × speed, on the two-axle wagon at 10 kHz, automatic step.
fn flat_table() {
    let wagon = TrainSpec::load(&fixture("trains/two-axle-wagon.toml")).expect("wagon");
    let one = Layout::load(&fixture("layouts/two-point.toml")).expect("layout");
    let speeds = [10.0, 20.0, 30.0, 40.0];
    print!("| flat |");
    for v in speeds {
        print!(" {v} m/s |");
    }
    println!("\n|---|{}", "---|".repeat(speeds.len()));
    for mm in [20.0, 40.0, 60.0, 100.0] {
        let train = with_flat(&wagon, 0, 1, mm * 1e-3);
        print!("| {mm} mm |");
        for v in speeds {
            let spec = SimulationSpec {
                speed: v,
                rate: 10_000.0,
                first_axle: Some(58.0),
                wheel_forces: Some(true),
                ..SimulationSpec::default()
            };
            match simulate(&train, &one, &spec, &|_| {}) {
                Ok(sim) => {
                    let r = &sim.runs[0];
                    let peak = r.contact[0].iter().cloned().fold(0.0, f64::max);
                    print!(
                        " {:.0} kN ({:.2}) |",
                        peak / 1e3,
                        peak / r.static_contact[0]
                    );
                }
                Err(e) => print!(" failed: {e} |"),
            }
        }
        println!();
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let freight = args.iter().any(|a| a == "--freight");
    if args.iter().any(|a| a == "--flats") {
        flat_table();
        return;
    }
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
    let site = Layout::load(&fixture("layouts/wheel-condition.toml")).expect("layout");
    let wide_band = SimulationSpec {
        speed: 20.0,
        rate: 10_000.0,
        cutoff: Some(1500.0),
        ..SimulationSpec::default()
    };
    case(
        "benchmark train, 20 m/s, 9 points at 10 kHz, round wheels",
        &benchmark,
        &site,
        &wide_band,
        3,
    );
    case(
        "benchmark train with a 60 mm flat, 20 m/s, 9 points at 10 kHz, 2 rails on 2 threads",
        &with_flat(&benchmark, 2, 2, 0.06),
        &site,
        &wide_band,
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
