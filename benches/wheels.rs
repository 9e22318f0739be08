//! Wheel-condition sweep (`cargo bench --bench wheels`, #17): the demo's flat wagon
//! (`fixtures/trains/flat-wagon.toml`, Sgns wheelsets as the flat map's reference wagon)
//! over the wheel-condition site (nine points, 10 kHz behind 1.5 kHz) with the Table 6
//! noise, a fresh flat of each length on axle 11 left (0 mm: round), at each speed, loaded
//! (60 t payloads) and empty, on the shipped flat map (`[flat_map]`, built on the first
//! run into `target/wheels-bench/`). Per case it prints whether the flat was found on the
//! map, its length and uncertainty, the flat wheel's peak against the truth through the
//! chain, and any flat reported on the 23 round wheels (a false alarm).
//!
//! `RAILWIM_BENCH_FLATS_MM`, `RAILWIM_BENCH_SPEEDS`, `RAILWIM_BENCH_PAYLOADS_T` and
//! `RAILWIM_BENCH_SEEDS` (comma-separated) set the grid; defaults 0,20,30,40,60,80,100 ×
//! 10,20,30 × 60,0 × 1,2.

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::fit::estimate_wheel_forces;
use railwim::estimate::flat_map::{FlatMap, FlatMapSpec};
use railwim::estimate::wheel_force::WheelForceSpec;
use railwim::estimate::EstimatorConfig;
use railwim::layout::Layout;
use railwim::model::measurement::{Butterworth2, FilterStart};
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::Side;

fn root(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

fn list(name: &str, default: &str) -> Vec<f64> {
    std::env::var(name)
        .unwrap_or_else(|_| default.into())
        .split(',')
        .map(|v| v.trim().parse().unwrap_or_else(|_| panic!("{name}: {v}")))
        .collect()
}

/// The bank and map, kept between runs.
fn station(layout: &Layout) -> BasisBank {
    let dir = root("target/wheels-bench");
    std::fs::create_dir_all(&dir).expect("bench directory");
    let params = BasisParams {
        speed_min: 5.0,
        speed_max: 40.0,
        speeds: 36,
        ..BasisParams::default()
    };
    let bank_path = dir.join("basis.bank");
    let bank = match BasisBank::load(&bank_path) {
        Ok(b) if b.check(&params, &layout.positions()).is_ok() => b,
        _ => {
            let b = BasisBank::build(&params, &layout.positions(), &|_| {}).expect("bank");
            b.save(&bank_path).expect("bank saved");
            b
        }
    };
    let spec = FlatMapSpec::default();
    let map_path = dir.join("flat.map");
    let map = FlatMap::load(&map_path, &spec, &params.track, &params.mesh).unwrap_or_else(|_| {
        let t = Instant::now();
        let m = FlatMap::build(&spec, &params.track, &params.mesh).expect("flat map");
        println!("flat map built in {:.1} s", t.elapsed().as_secs_f64());
        m.save(&map_path).expect("map saved");
        m
    });
    bank.flats.set(Arc::new(map));
    bank
}

fn main() {
    let layout = Layout::load(&root("fixtures/layouts/wheel-condition.toml")).expect("layout");
    let bank = station(&layout);
    let base = TrainSpec::load(&root("fixtures/trains/flat-wagon.toml")).expect("train");
    let config = EstimatorConfig {
        cutoff_hz: Some(1500.0),
        ..EstimatorConfig::default()
    };
    println!("| flat | speed | load | seed | found | length | peak against truth | round wheels with a flat | estimate |");
    println!("|---|---|---|---|---|---|---|---|---|");
    for mm in list("RAILWIM_BENCH_FLATS_MM", "0,20,30,40,60,80,100") {
        for v in list("RAILWIM_BENCH_SPEEDS", "10,20,30") {
            for t in list("RAILWIM_BENCH_PAYLOADS_T", "60,0") {
                for seed in list("RAILWIM_BENCH_SEEDS", "1,2") {
                    case(&bank, &layout, &base, &config, (mm, v, t, seed as u64));
                }
            }
        }
    }
}

fn case(
    bank: &BasisBank,
    layout: &Layout,
    base: &TrainSpec,
    config: &EstimatorConfig,
    (mm, v, t, seed): (f64, f64, f64, u64),
) {
    let mut train = base.clone();
    if mm > 0.0 {
        train.vehicles[2].defects[0].flats[0].length_m = mm * 1e-3;
    } else {
        train.vehicles[2].defects.clear();
    }
    for w in &mut train.vehicles[1..] {
        if let Some(p) = w.payload.as_mut() {
            p.mass = t * 1e3;
        }
    }
    let spec = SimulationSpec {
        speed: v,
        rate: 10_000.0,
        cutoff: Some(1500.0),
        noise: Some(Default::default()),
        seed,
        wheel_forces: Some(true),
        ..SimulationSpec::default()
    };
    let sim = simulate(&train, layout, &spec, &|_| {}).expect("simulation");
    let started = Instant::now();
    let (_, wheels) =
        estimate_wheel_forces(bank, &sim.recording, config, &WheelForceSpec::default())
            .expect("wheel forces");
    let ms = started.elapsed().as_secs_f64() * 1e3;
    let is_flat = |a: usize, s: Side| a == 11 && s == Side::Left;
    let false_flats: Vec<String> = wheels
        .iter()
        .filter(|w| !is_flat(w.axle, w.side))
        .filter_map(|w| {
            w.flat
                .map(|f| format!("axle {} {:?}: {:.0} mm", w.axle, w.side, f.length_mm))
        })
        .collect();
    let false_flats = match false_flats.len() {
        0 => "0".to_string(),
        n => format!("{n} ({})", false_flats.join(", ")),
    };
    let Some(w) = wheels.iter().find(|w| is_flat(w.axle, w.side)) else {
        println!("| {mm} mm | {v} m/s | {t} t | {seed} | wheel not assessed | | | {false_flats} | {ms:.0} ms |");
        return;
    };
    let peak = truth_peak(&sim.recording, w);
    let (found, length) = match w.flat {
        Some(f) => (
            "yes",
            format!("{:.1} ± {:.1} mm", f.length_mm, f.length_u_mm),
        ),
        None => ("no", String::new()),
    };
    println!(
        "| {mm} mm | {v} m/s | {t} t | {seed} | {found} | {length} | {:.1} against {:.1} kN ({:+.1} %) | {false_flats} | {ms:.0} ms |",
        w.peak_n / 1e3,
        peak / 1e3,
        100.0 * (w.peak_n / peak - 1.0)
    );
}

/// The wheel's true contact force through the chain, its largest over the estimate's span.
fn truth_peak(
    p: &railwim::pass::PassRecording,
    w: &railwim::estimate::wheel_force::WheelForceEstimate,
) -> f64 {
    let truth = p.truth.as_ref().expect("truth");
    let f = truth.wheel_forces.as_ref().expect("wheel forces");
    let tw = f
        .wheels
        .iter()
        .find(|x| x.axle == w.axle && x.side == w.side)
        .expect("the wheel");
    let chain = Butterworth2::low_pass(1500.0, f.sample_rate_hz).expect("chain");
    let seen = chain.apply(&tw.samples_n, FilterStart::SteadyState);
    let t_det = (p.train.first_axle_time_ns - truth.t0_ns) as f64 * 1e-9;
    let k = |t: f64| ((t_det + t) * f.sample_rate_hz).round() as isize - tw.first_sample as isize;
    let a = k(w.start_s).max(0) as usize;
    let b = (k(w.start_s + w.step_s * (w.forces_n.len() - 1) as f64).max(0) as usize)
        .min(seen.len() - 1);
    seen[a..=b].iter().cloned().fold(f64::MIN, f64::max)
}
