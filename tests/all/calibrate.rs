//! Commissioning: calibration on a known train over a track that is not the nominal one.

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::calibrate::{
    apply_sensitivities, calibrate, CalibrationError, CalibrationSettings, KnownTrain,
    ReferencePass,
};
use railwim::estimate::{estimate, EstimatorConfig};
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::track::{TrackParams, WeakSleeper};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::PassRecording;

use crate::common::*;

/// The "true" track: sleepers scattered ±20 %, one weak sleeper between the points.
fn real_track() -> TrackParams {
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

fn train(name: &str) -> TrainSpec {
    TrainSpec::load(&fixture(&format!("trains/{name}.toml"))).expect("train")
}

fn pass_on(track: &TrackParams, train: &TrainSpec, speed: f64, accel: f64) -> PassRecording {
    simulate(
        train,
        &layout("two-point"),
        &SimulationSpec {
            track: track.clone(),
            speed,
            accel,
            cutoff: Some(20.0),
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .expect("simulate")
    .recording
}

fn max_error(bank: &BasisBank, pass: &PassRecording, cutoff: Option<f64>) -> f64 {
    let est = estimate(
        bank,
        pass,
        &EstimatorConfig {
            cutoff_hz: cutoff,
            ..EstimatorConfig::default()
        },
    )
    .expect("estimate");
    let truth = pass.truth.as_ref().unwrap();
    est.axles
        .iter()
        .zip(&truth.axles)
        .map(|(a, t)| (a.wheel_load_n - t.mean_wheel_load_n()).abs() / t.mean_wheel_load_n())
        .fold(0.0, f64::max)
}

/// A bank of `basis` at the grid speeds around `v` (the station's interpolation).
fn bank_around(basis: &BasisParams, v: f64) -> BasisBank {
    BasisBank::build(
        &BasisParams {
            speed_min: v.floor() - 1.0,
            speed_max: v.floor() + 2.0,
            speeds: 4,
            ..basis.clone()
        },
        &layout("two-point").positions(),
        &|_| {},
    )
    .expect("bank")
}

fn station_basis() -> BasisParams {
    BasisParams {
        speed_min: 5.0,
        speed_max: 35.0,
        speeds: 31,
        ..BasisParams::default()
    }
}

fn chain() -> EstimatorConfig {
    EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    }
}

fn noisy_pass_on(track: &TrackParams, train: &TrainSpec, speed: f64, seed: u64) -> PassRecording {
    simulate(
        train,
        &layout("two-point"),
        &SimulationSpec {
            track: track.clone(),
            speed,
            cutoff: Some(20.0),
            noise: Some(railwim::model::measurement::Disturbances::default()),
            seed,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .expect("simulate")
    .recording
}

/// Calibrates on one reference pass with the default settings.
fn calibrate_on(
    name: &str,
    reference: &PassRecording,
    known: &KnownTrain,
) -> railwim::estimate::calibrate::Calibration {
    calibrate(
        &[ReferencePass {
            name: name.into(),
            pass: reference,
            known,
        }],
        &station_basis(),
        &chain(),
        &CalibrationSettings::default(),
        &|m| println!("{m}"),
    )
    .expect("calibrates")
}

#[test]
fn one_known_pass_at_one_speed_calibrates_a_perturbed_track_for_other_speeds_and_loads() {
    let track = real_track();
    let reference = pass_on(&track, &benchmark_train(), 12.0, 0.0);
    let known = KnownTrain::from_truth(&reference, 0.001).unwrap();
    let started = std::time::Instant::now();
    let cal = calibrate_on("benchmark at 12 m/s", &reference, &known);
    println!(
        "calibration: {:.1} s, {} iterations, residual {:.3} µε",
        started.elapsed().as_secs_f64(),
        cal.iterations,
        cal.residual_rms_ue
    );
    let r = &cal.passes[0];
    println!(
        "reference: max |e| {:.3} % before, {:.3} % after",
        100.0 * r.max_error_before,
        100.0 * r.max_error_after
    );
    assert!(r.max_error_before > 0.02, "{r:?}");
    assert!(r.max_error_after <= 0.003, "{r:?}");
    let after_config = EstimatorConfig {
        cutoff_hz: cal.cutoff_hz,
        ..chain()
    };
    for (name, v) in [("unbalanced-wagon", 25.0), ("overloaded-wagon", 18.0)] {
        let pass = pass_on(&track, &train(name), v, 0.0);
        let before = max_error(&bank_around(&station_basis(), v), &pass, Some(20.0));
        let corrected = apply_sensitivities(&pass, &cal.gains);
        let after = max_error(
            &bank_around(&cal.basis, v),
            &corrected,
            after_config.cutoff_hz,
        );
        println!(
            "{name} at {v} m/s: max |e| {:.3} % before, {:.3} % after",
            100.0 * before,
            100.0 * after
        );
        let oracle = max_error(
            &bank_around(
                &BasisParams {
                    track: track.clone(),
                    ..station_basis()
                },
                v,
            ),
            &pass,
            Some(20.0),
        );
        println!(
            "  (a basis on the true track itself: {:.3} %)",
            100.0 * oracle
        );
        assert!(before > 0.02, "{name}: {before}");
        assert!(
            after <= 0.005,
            "{name} at {v} m/s: {} % after calibration",
            100.0 * after
        );
    }
}

/// Gain errors per channel, in channel order (m1 left/right, m2 left/right).
const GAIN_ERRORS: [(&str, f64); 4] = [("m1", 0.03), ("m1", -0.03), ("m2", -0.02), ("m2", 0.03)];

/// A pass over a track of the model's family but not the nominal one, its channels
/// reading [`GAIN_ERRORS`] off, and its truth's loads to 0.1 %.
fn pass_with_gain_errors() -> (PassRecording, KnownTrain) {
    let track = TrackParams {
        sleeper_stiffness: 6.0e7,
        sleeper_damping: 2.0e5,
        ..TrackParams::default()
    };
    let mut reference = pass_on(&track, &benchmark_train(), 14.0, 0.0);
    for (c, (point, g)) in reference.channels.iter_mut().zip(GAIN_ERRORS) {
        assert_eq!(c.point, point);
        c.samples.iter_mut().for_each(|v| *v *= 1.0 + g);
    }
    let known = KnownTrain::from_truth(&reference, 0.001).unwrap();
    (reference, known)
}

/// The uniform-track calibration (no local sleepers) of one pass.
fn calibrate_uniform(
    reference: &PassRecording,
    known: &KnownTrain,
    settings: CalibrationSettings,
) -> Result<railwim::estimate::calibrate::Calibration, CalibrationError> {
    calibrate(
        &[ReferencePass {
            name: "gains".into(),
            pass: reference,
            known,
        }],
        &station_basis(),
        &chain(),
        &CalibrationSettings {
            local_sleepers_m: 0.0,
            ..settings
        },
        &|m| {
            println!("{m}");
            // Every iteration says how far it has come and how long it has left.
            if m.contains("iteration ") {
                assert!(
                    m.contains("] ") && m.contains(" %") && m.contains("s left"),
                    "{m}"
                );
            }
        },
    )
}

#[test]
fn channel_gains_of_three_percent_are_recovered() {
    let (reference, known) = pass_with_gain_errors();
    let errors = GAIN_ERRORS;
    let cal =
        calibrate_uniform(&reference, &known, CalibrationSettings::default()).expect("calibrates");
    for (g, (_, e)) in cal.gains.iter().zip(errors) {
        println!(
            "{}.{}: applied {:+.2} %, recovered {:+.3} % ± {:.3} %",
            g.point,
            g.side,
            100.0 * e,
            100.0 * (g.sensitivity - 1.0),
            100.0 * g.u
        );
        assert!(
            (g.sensitivity - (1.0 + e)).abs() <= 8e-4,
            "{}.{}: {} for {}",
            g.point,
            g.side,
            g.sensitivity,
            1.0 + e
        );
    }
    let k = cal
        .parameters
        .iter()
        .find(|p| p.key == "basis.track.sleeper_stiffness")
        .unwrap();
    println!("K_t {:.4e} ± {:.2e} (true 6e7)", k.value, k.u);
    assert!((k.value / 6.0e7 - 1.0).abs() < 0.0015, "{k:?}");
}

/// The refusal of a uniform-track calibration that must be refused.
fn refusal(
    reference: &PassRecording,
    known: &KnownTrain,
    settings: CalibrationSettings,
) -> CalibrationError {
    let e = calibrate_uniform(reference, known, settings)
        .map(|c| c.gains)
        .expect_err("refused");
    println!("{e}");
    e
}

#[test]
fn a_fit_at_a_bound_is_refused_naming_the_parameter() {
    // The m1.left channel reads 3 % high, but its sensitivity may only move 2 %.
    let (reference, known) = pass_with_gain_errors();
    let e = refusal(
        &reference,
        &known,
        CalibrationSettings {
            gain_bound_factor: 1.02,
            ..CalibrationSettings::default()
        },
    );
    // Refused as soon as it has sat at the bound two iterations.
    let at = |v: f64| (v - 1.02).abs() < 1e-9 || (v - 1.0 / 1.02).abs() < 1e-9;
    match &e {
        CalibrationError::RunsAway {
            parameter,
            how,
            value,
            iterations,
            ..
        } => {
            assert!(parameter.contains("gain of m"), "{e}");
            assert_eq!(how, "at its bound");
            assert!(at(*value), "{e}");
            assert!(*iterations <= 4, "{e}");
        }
        other => panic!("not refused at a bound early: {other}"),
    }
    assert!(e.to_string().contains("refused"), "{e}");
}

#[test]
fn an_unfiltered_reference_for_a_filtered_chain_is_refused_early_naming_the_cut_off() {
    // The station's chain is configured at 20 Hz, but the reference was recorded without
    // the filter: f_n runs to its upper bound. Refused within a few iterations, saying so.
    let track = TrackParams {
        sleeper_stiffness: 6.0e7,
        ..TrackParams::default()
    };
    let reference = simulate(
        &benchmark_train(),
        &layout("two-point"),
        &SimulationSpec {
            track,
            speed: 25.0,
            cutoff: None,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .expect("simulate")
    .recording;
    let known = KnownTrain::from_truth(&reference, 0.001).unwrap();
    let started = std::time::Instant::now();
    let e = refusal(&reference, &known, CalibrationSettings::default());
    match &e {
        CalibrationError::NotBandLimited {
            cutoff_hz, ratio, ..
        } => {
            assert_eq!(*cutoff_hz, 20.0);
            assert!(*ratio > 2.0, "{e}");
        }
        other => panic!("not refused early: {other}"),
    }
    assert!(e.to_string().contains("estimator.cutoff_hz"), "{e}");
    println!("refused in {:.1} s", started.elapsed().as_secs_f64());
}

#[test]
fn a_reference_of_uncertain_mass_cannot_set_the_gains() {
    // A locomotive class's nominal mass, not weighed: the whole train known to ±10 %. The
    // strain gives gain × load, so the gains are no better known than the loads.
    let (reference, mut known) = pass_with_gain_errors();
    known.scale_uncertainty = 0.1;
    let e = refusal(&reference, &known, CalibrationSettings::default());
    assert!(
        matches!(&e, CalibrationError::IllConditioned { parameter, .. }
            if parameter.starts_with("the gain of m")),
        "{e}"
    );
    assert!(e.to_string().contains("standard uncertainty"), "{e}");
    // Accepting any gain uncertainty, the gains still cannot be told apart from each
    // other (all move with the common scale).
    let e = refusal(
        &reference,
        &known,
        CalibrationSettings {
            max_gain_uncertainty: 1.0,
            ..CalibrationSettings::default()
        },
    );
    match &e {
        CalibrationError::IllConditioned { parameter, why } => {
            assert!(
                parameter.starts_with("the gain of m") && parameter.contains(" and the gain of m"),
                "{e}"
            );
            assert!(why.contains("correlation"), "{e}");
        }
        other => panic!("not ill-conditioned: {other}"),
    }
}

mod command {
    use railwim::estimate::calibrate::KnownTrain;
    use railwim::io::recording::read_pass;
    use railwim::service::config::StationConfig;

    use crate::cli::{assert_fails_naming, railwim, stderr};
    use crate::common::fixture;

    const PASS: &str = "fixtures/passes/benchmark.mcap";

    /// The loads of a fixture pass's truth, written to `dir` (one axle short if asked).
    fn known_of(dir: &std::path::Path, name: &str, drop_axle: bool) -> String {
        let pass = read_pass(&fixture(&format!("passes/{name}.mcap"))).unwrap();
        let mut k = KnownTrain::from_truth(&pass, 0.002).expect("the fixture has its truth");
        if drop_axle {
            k.axles.pop();
        }
        let path = dir.join(format!(
            "{name}-{}.toml",
            if drop_axle { "short" } else { "known" }
        ));
        std::fs::write(&path, k.to_toml()).unwrap();
        path.to_str().unwrap().to_string()
    }

    /// Gain errors of the scaled copies, per channel (m1 left/right, m2 left/right): of one
    /// sign on each point, so that averaging the rails does not hide them.
    const SCALED: [(&str, f64); 4] = [("m1", 0.04), ("m1", 0.03), ("m2", 0.03), ("m2", 0.04)];

    /// A fixture pass with its channels reading [`SCALED`] off, written to `dir`.
    fn scaled(dir: &std::path::Path, name: &str) -> String {
        let mut pass = read_pass(&fixture(&format!("passes/{name}.mcap"))).unwrap();
        for (c, (point, e)) in pass.channels.iter_mut().zip(SCALED) {
            assert_eq!(c.point, point);
            c.samples.iter_mut().for_each(|v| *v *= 1.0 + e);
        }
        let path = dir.join(format!("{name}-scaled.mcap"));
        railwim::io::recording::write_pass(&path, &pass, &Default::default()).unwrap();
        path.to_str().unwrap().to_string()
    }

    fn known(dir: &std::path::Path, drop_axle: bool) -> String {
        known_of(dir, "benchmark", drop_axle)
    }

    #[test]
    fn calibrate_writes_a_fragment_that_serve_and_estimate_take() {
        let dir = tempfile::tempdir().unwrap();
        // Two reference passes, two trains, two speeds (12 and 15 m/s), fitted jointly;
        // their channels read 3–4 % high, as does the pass weighed afterwards.
        let (a, b) = (
            known_of(dir.path(), "unbalanced-wagon", false),
            known_of(dir.path(), "overloaded-wagon", false),
        );
        let (ra, rb, weighed) = (
            scaled(dir.path(), "unbalanced-wagon"),
            scaled(dir.path(), "overloaded-wagon"),
            scaled(dir.path(), "benchmark"),
        );
        let out = dir.path().join("calibrated.toml");
        let run = railwim(&[
            "calibrate",
            "--pass",
            &ra,
            "--pass",
            &rb,
            "--loads",
            &a,
            "--loads",
            &b,
            "--out",
            out.to_str().unwrap(),
            "--local-sleepers",
            "0",
        ]);
        println!("{}", String::from_utf8_lossy(&run.stdout));
        assert!(run.status.success(), "{}", stderr(&run));
        let stdout = String::from_utf8_lossy(&run.stdout);
        for needle in [
            "basis.track.sleeper_stiffness",
            "estimator.cutoff_hz",
            "m1.left",
            "max|e| before",
            "correlations",
        ] {
            assert!(stdout.contains(needle), "report lacks {needle}:\n{stdout}");
        }
        // serve's loader takes it after the (embedded) station file, and keeps the record.
        let config = StationConfig::load_files(&[&out], std::iter::empty()).expect("loads");
        let record = config.calibration.expect("the record");
        assert_eq!(record.passes.len(), 2);
        assert_eq!(record.reports.len(), 2);
        assert!(
            record.at.starts_with("20") && record.at.ends_with('Z'),
            "{}",
            record.at
        );
        assert_eq!(record.gains.len(), 4);
        // The gains found are the ones applied (uncalibrated, they would be 3–4 % off).
        for (g, (point, e)) in record.gains.iter().zip(SCALED) {
            assert_eq!(g.point, point);
            println!(
                "{}.{}: applied {:+.2} %, found {:+.3} %",
                g.point,
                g.side,
                100.0 * e,
                100.0 * (g.sensitivity - 1.0)
            );
            assert!((g.sensitivity - (1.0 + e)).abs() < 0.008, "{g:?}");
        }
        // estimate weighs with it, far better than without.
        let e_max = |extra: &[&str]| {
            let mut args = vec!["estimate", weighed.as_str(), "--json"];
            args.extend_from_slice(extra);
            let est = railwim(&args);
            assert!(est.status.success(), "{}", stderr(&est));
            let v: serde_json::Value = serde_json::from_slice(&est.stdout).unwrap();
            v["e_max"].as_f64().unwrap()
        };
        let before = e_max(&[]);
        let after = e_max(&["--config", out.to_str().unwrap()]);
        println!(
            "benchmark read 3–4 % high: max |e| {:.3} % uncalibrated, {:.3} % calibrated",
            100.0 * before,
            100.0 * after
        );
        assert!(after < before / 10.0, "{after} vs {before}");
        assert!(after < 0.025, "{after}");
    }

    #[test]
    fn calibrate_refuses_bad_references_naming_the_problem() {
        let dir = tempfile::tempdir().unwrap();
        let out = dir.path().join("c.toml");
        let out = out.to_str().unwrap();
        let short = known(dir.path(), true);
        let run = railwim(&["calibrate", "--pass", PASS, "--loads", &short, "--out", out]);
        assert_fails_naming(&run, &[PASS, "12 axles", "list 11"]);
        let loads = known(dir.path(), false);
        let slow = dir.path().join("slow.toml");
        std::fs::write(
            &slow,
            "[basis]\nspeed_min = 1.0\nspeed_max = 10.0\nspeeds = 10\n",
        )
        .unwrap();
        let run = railwim(&[
            "calibrate",
            "--config",
            slow.to_str().unwrap(),
            "--pass",
            PASS,
            "--loads",
            &loads,
            "--out",
            out,
        ]);
        assert_fails_naming(&run, &[PASS, "outside the basis bank", "basis.speed_max"]);
        let run = railwim(&[
            "calibrate",
            "--pass",
            PASS,
            "--loads",
            &loads,
            "--out",
            out,
            "--max-iterations",
            "1",
            "--local-sleepers",
            "0",
        ]);
        assert_fails_naming(&run, &["did not converge in 1 iterations"]);
        let run = railwim(&[
            "calibrate",
            "--pass",
            PASS,
            "--loads",
            "nowhere.toml",
            "--out",
            out,
        ]);
        assert_fails_naming(&run, &["nowhere.toml"]);
        assert!(!std::path::Path::new(out).exists());
    }
}

#[test]
fn with_table_6_noise_a_calibrated_perturbed_track_weighs_as_well_as_the_nominal_one() {
    let track = real_track();
    let reference = noisy_pass_on(&track, &benchmark_train(), 12.0, 11);
    let mut known = KnownTrain::from_truth(&reference, 0.001).unwrap();
    // The reference's measured geometry: the message's axle positions carry Table 6's
    // errors, the vehicle's own spacings do not.
    let axles = &reference.truth.as_ref().unwrap().axles;
    known.axle_distances_m = Some(
        axles
            .iter()
            .map(|a| axles[0].initial_position_m - a.initial_position_m)
            .collect(),
    );
    let cal = calibrate_on("noisy benchmark at 12 m/s", &reference, &known);
    let v = 25.0;
    let (nominal_bank, calibrated_bank) =
        (bank_around(&station_basis(), v), bank_around(&cal.basis, v));
    let wagon = train("unbalanced-wagon");
    let (mut on_nominal, mut uncalibrated, mut calibrated) = (0.0, 0.0, 0.0);
    let seeds = [1, 2, 3];
    for seed in seeds {
        let nominal = noisy_pass_on(&TrackParams::default(), &wagon, v, seed);
        let real = noisy_pass_on(&track, &wagon, v, seed);
        let e_nominal = max_error(&nominal_bank, &nominal, Some(20.0));
        let e_before = max_error(&nominal_bank, &real, Some(20.0));
        let e_after = max_error(
            &calibrated_bank,
            &apply_sensitivities(&real, &cal.gains),
            cal.cutoff_hz,
        );
        println!(
            "seed {seed}: nominal track {:.3} %, perturbed track {:.3} % before, {:.3} % after calibration",
            100.0 * e_nominal,
            100.0 * e_before,
            100.0 * e_after
        );
        on_nominal += e_nominal / seeds.len() as f64;
        uncalibrated += e_before / seeds.len() as f64;
        calibrated += e_after / seeds.len() as f64;
    }
    println!(
        "mean max |e|: nominal track {:.3} %, perturbed {:.3} % before, {:.3} % after",
        100.0 * on_nominal,
        100.0 * uncalibrated,
        100.0 * calibrated
    );
    assert!(uncalibrated > on_nominal + 0.01);
    // The same noise draws on both tracks: the calibrated station is no worse than the
    // nominal one, within the spread of three draws.
    assert!(
        calibrated <= 1.15 * on_nominal + 0.001,
        "{calibrated} vs {on_nominal}"
    );
}
