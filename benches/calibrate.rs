//! Calibration wall-time figures (a bench binary: `cargo bench --bench calibrate`).
//!
//! Passes simulated on the full model (FEM track, multibody train, 20 Hz chain), two
//! measure points, noise-free. For each case it prints the wall time of `calibrate`, its
//! Levenberg–Marquardt iterations, and max |e| of the wheel loads before and after on the
//! reference and on other trains at other speeds (with, on the perturbed track, what a
//! basis built on the true track itself gives: the floor):
//! - `uniform`: a track of the model's family (K_t 6·10⁷, C_t 2·10⁵) with channel gains
//!   3 % off, one benchmark pass at 14 m/s, the Table 9 family, f_n and the gains fitted;
//! - `local sleepers`: every sleeper's K and C scattered ±20 %, a weak sleeper at 61.2 m,
//!   one benchmark pass at 12 m/s, the sleepers within 1.5 m of a point fitted too;
//! - `two passes`: the same track, the benchmark train at 12 m/s and the unbalanced wagon
//!   at 25 m/s fitted jointly.
//!
//! Pass `--quick` to run the first case only.

use std::time::Instant;

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::calibrate::{
    apply_sensitivities, calibrate, CalibrationSettings, KnownTrain, ReferencePass,
};
use railwim::estimate::{estimate, EstimatorConfig};
use railwim::layout::Layout;
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::track::{TrackParams, WeakSleeper};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::PassRecording;

fn layout() -> Layout {
    Layout::load(std::path::Path::new("fixtures/layouts/two-point.toml")).expect("layout")
}

fn train(name: &str) -> TrainSpec {
    TrainSpec::load(std::path::Path::new(&format!(
        "fixtures/trains/{name}.toml"
    )))
    .expect("train")
}

fn pass_on(track: &TrackParams, train: &TrainSpec, speed: f64) -> PassRecording {
    simulate(
        train,
        &layout(),
        &SimulationSpec {
            track: track.clone(),
            speed,
            cutoff: Some(20.0),
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .expect("simulate")
    .recording
}

fn station_basis() -> BasisParams {
    BasisParams {
        speed_min: 5.0,
        speed_max: 35.0,
        speeds: 31,
        ..BasisParams::default()
    }
}

fn max_error(basis: &BasisParams, pass: &PassRecording, cutoff: Option<f64>) -> f64 {
    let v = pass.train.speed_mps;
    let bank = BasisBank::build(
        &BasisParams {
            speed_min: v.floor() - 1.0,
            speed_max: v.floor() + 2.0,
            speeds: 4,
            ..basis.clone()
        },
        &layout().positions(),
        &|_| {},
    )
    .expect("bank");
    let est = estimate(
        &bank,
        pass,
        &EstimatorConfig {
            cutoff_hz: cutoff,
            ..EstimatorConfig::default()
        },
    )
    .expect("estimate");
    let truth = pass.truth.as_ref().expect("truth");
    est.axles
        .iter()
        .zip(&truth.axles)
        .map(|(a, t)| (a.wheel_load_n - t.mean_wheel_load_n()).abs() / t.mean_wheel_load_n())
        .fold(0.0, f64::max)
}

fn perturbed_track() -> TrackParams {
    TrackParams {
        sleeper_scatter: 0.2,
        scatter_seed: 7,
        weak_sleepers: vec![WeakSleeper {
            position: 61.2,
            stiffness_factor: 0.3,
            damping_factor: 0.5,
        }],
        ..TrackParams::default()
    }
}

fn case(
    name: &str,
    true_track: Option<&TrackParams>,
    references: &[PassRecording],
    others: &[PassRecording],
    settings: CalibrationSettings,
) {
    let known: Vec<KnownTrain> = references
        .iter()
        .map(|p| KnownTrain::from_truth(p, 0.001).expect("truth"))
        .collect();
    let refs: Vec<ReferencePass> = references
        .iter()
        .zip(&known)
        .map(|(p, k)| ReferencePass {
            name: format!("{} m/s", p.train.speed_mps),
            pass: p,
            known: k,
        })
        .collect();
    let started = Instant::now();
    let cal = calibrate(
        &refs,
        &station_basis(),
        &EstimatorConfig {
            cutoff_hz: Some(20.0),
            ..EstimatorConfig::default()
        },
        &settings,
        &|_| {},
    )
    .expect("calibrates");
    let wall = started.elapsed().as_secs_f64();
    println!(
        "{name}: {wall:.1} s, {} iterations, {} model parameters, residual {:.3} µε",
        cal.iterations,
        cal.parameters.len(),
        cal.residual_rms_ue
    );
    for r in &cal.passes {
        println!(
            "  reference {}: max |e| {:.3} % before, {:.3} % after",
            r.name,
            100.0 * r.max_error_before,
            100.0 * r.max_error_after
        );
    }
    for p in others {
        let before = max_error(&station_basis(), p, Some(20.0));
        let after = max_error(
            &cal.basis,
            &apply_sensitivities(p, &cal.gains),
            cal.cutoff_hz,
        );
        let floor = true_track.map_or(String::new(), |track| {
            let e = max_error(
                &BasisParams {
                    track: track.clone(),
                    ..station_basis()
                },
                p,
                Some(20.0),
            );
            format!(" (true-track basis {:.3} %)", 100.0 * e)
        });
        println!(
            "  {} axles at {} m/s: max |e| {:.3} % before, {:.3} % after{floor}",
            p.train.axle_count(),
            p.train.speed_mps,
            100.0 * before,
            100.0 * after,
        );
    }
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let family = TrackParams {
        sleeper_stiffness: 6.0e7,
        sleeper_damping: 2.0e5,
        ..TrackParams::default()
    };
    let mut gains = pass_on(&family, &train("benchmark"), 14.0);
    for (c, g) in gains.channels.iter_mut().zip([0.03, -0.03, -0.02, 0.03]) {
        c.samples.iter_mut().for_each(|v| *v *= 1.0 + g);
    }
    let mut other = pass_on(&family, &train("unbalanced-wagon"), 25.0);
    for (c, g) in other.channels.iter_mut().zip([0.03, -0.03, -0.02, 0.03]) {
        c.samples.iter_mut().for_each(|v| *v *= 1.0 + g);
    }
    case(
        "uniform",
        None,
        &[gains],
        &[other],
        CalibrationSettings {
            local_sleepers_m: 0.0,
            ..CalibrationSettings::default()
        },
    );
    if quick {
        return;
    }
    let track = perturbed_track();
    let reference = pass_on(&track, &train("benchmark"), 12.0);
    let others = [
        pass_on(&track, &train("unbalanced-wagon"), 25.0),
        pass_on(&track, &train("overloaded-wagon"), 18.0),
    ];
    case(
        "local sleepers",
        Some(&track),
        std::slice::from_ref(&reference),
        &others,
        CalibrationSettings::default(),
    );
    case(
        "two passes",
        Some(&track),
        &[reference, others[0].clone()],
        &others[1..],
        CalibrationSettings::default(),
    );
}
