//! The estimator against known loads: the paper's validation case (section 5.1), the
//! methods under the Table 6 disturbances, braking trains, and bad input.

use std::sync::OnceLock;

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::{estimate, EstimatorConfig, Method, PassEstimate};
use railwim::model::measurement::Disturbances;
use railwim::model::simulate::{
    simulate, simulate_clean, CleanPass, SimulatedPass, SimulationSpec,
};
use railwim::pass::{PassRecording, Side};

use crate::common::*;

/// Relative errors of N̂ against the truth, per axle.
fn errors(est: &PassEstimate, pass: &PassRecording) -> Vec<f64> {
    let truth = pass.truth.as_ref().expect("simulated");
    est.axles
        .iter()
        .zip(&truth.axles)
        .map(|(a, t)| (a.wheel_load_n - t.mean_wheel_load_n()) / t.mean_wheel_load_n())
        .collect()
}

fn e_max(est: &PassEstimate, pass: &PassRecording) -> f64 {
    errors(est, pass).iter().fold(0.0, |m, e| m.max(e.abs()))
}

/// Prints the paper's Table 10 layout.
fn table10(title: &str, est: &PassEstimate, pass: &PassRecording) {
    let truth = pass.truth.as_ref().expect("simulated");
    println!("{title}");
    println!("axle  nominal N  estimated N   error");
    for (a, t) in est.axles.iter().zip(&truth.axles) {
        let n = t.mean_wheel_load_n();
        println!(
            "{:>4}  {n:>9.0}  {:>11.1}  {:>+8.4} %",
            a.axle,
            a.wheel_load_n,
            100.0 * (a.wheel_load_n - n) / n
        );
    }
    println!(
        "residual RMS {:.4} µε, relative {:.2e}, condition {:.1}, max |e| {:.4} %",
        est.fit.residual_rms_ue,
        est.fit.relative_residual,
        est.fit.condition_number,
        100.0 * e_max(est, pass)
    );
}

/// A nine-point bank over 10–40 m/s, built once for the whole test binary.
pub fn bank_10_40() -> &'static BasisBank {
    static BANK: OnceLock<BasisBank> = OnceLock::new();
    BANK.get_or_init(|| {
        BasisBank::build(
            &BasisParams {
                speed_min: 10.0,
                speed_max: 40.0,
                speeds: 31,
                ..BasisParams::default()
            },
            &layout("nine-point").positions(),
            &|_| {},
        )
        .expect("bank")
    })
}

pub fn simulate_benchmark(layout_name: &str, spec: SimulationSpec) -> SimulatedPass {
    simulate(&benchmark_train(), &layout(layout_name), &spec, &|_| {}).expect("simulate")
}

/// When the axle that started at `x0` truly passed track position `x`: seconds after the
/// truth's time zero, on the simulation's own kinematics.
fn true_passage_s(truth: &railwim::pass::GroundTruth, x0: f64, x: f64) -> f64 {
    railwim::model::integrator::Kinematics {
        first_axle: x0,
        speed: truth.speed_mps,
        accel: truth.acceleration_mps2,
    }
    .time_to_travel(x - x0)
    .expect("the axle reaches x")
}

#[test]
fn both_methods_weigh_the_benchmark_train_within_0_1_percent() {
    // Benchmark train at 15.4 km/h over the two-point layout, no disturbances.
    let v = 15.4 / 3.6;
    let sim = simulate_benchmark(
        "two-point",
        SimulationSpec {
            speed: v,
            ..SimulationSpec::default()
        },
    );
    let bank = BasisBank::build(
        &BasisParams {
            speed_min: v,
            speed_max: v,
            speeds: 1,
            ..BasisParams::default()
        },
        &[60.3, 65.1],
        &|_| {},
    )
    .unwrap();
    for method in [Method::Paper, Method::Default, Method::Wlso] {
        let est = estimate(
            &bank,
            &sim.recording,
            &EstimatorConfig {
                method,
                ..EstimatorConfig::default()
            },
        )
        .unwrap();
        table10(
            &format!("method {method} (Table 10 layout)"),
            &est,
            &sim.recording,
        );
        assert_eq!(est.axles.len(), 12);
        assert!(est.flags.is_empty(), "{:?}", est.flags);
        let worst = e_max(&est, &sim.recording);
        assert!(worst <= 1e-3, "{method}: max |e| = {} %", 100.0 * worst);
        // A symmetric train: each rail alone gives the same wheel loads.
        eprintln!(
            "{method}: worst |left - right| / left {:.2e}, worst u / N {:.2e}",
            est.axles
                .iter()
                .map(|a| (a.left_n - a.right_n).abs() / a.left_n)
                .fold(0.0, f64::max),
            est.axles
                .iter()
                .map(|a| a.wheel_load_u_n / a.wheel_load_n)
                .fold(0.0, f64::max)
        );
        for a in &est.axles {
            assert!((a.left_n - a.right_n).abs() <= 1e-9 * a.left_n);
            assert!(a.wheel_load_u_n > 0.0 && a.wheel_load_u_n < 0.01 * a.wheel_load_n);
        }
    }
}

/// Mean e_max over `seeds` for each method, with the measurement chain at `cutoff` and
/// disturbances `noise` applied to one clean integration.
fn mean_e_max(
    clean: &CleanPass,
    points: &[f64],
    cutoff: f64,
    noise: Disturbances,
    seeds: std::ops::RangeInclusive<u64>,
    method: Method,
) -> f64 {
    let n = seeds.clone().count() as f64;
    seeds
        .map(|seed| {
            let sim = clean.measure(Some(cutoff), Some(noise), seed).unwrap();
            let pass = sim.recording.at_points(points);
            let est = estimate(
                bank_10_40(),
                &pass,
                &EstimatorConfig {
                    method,
                    cutoff_hz: Some(cutoff),
                    ..EstimatorConfig::default()
                },
            )
            .unwrap();
            e_max(&est, &pass)
        })
        .sum::<f64>()
        / n
}

fn clean_benchmark(speed: f64) -> CleanPass {
    simulate_clean(
        &benchmark_train(),
        &layout("nine-point"),
        &SimulationSpec {
            speed,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap()
}

#[test]
fn filtered_basis_is_far_better_than_the_paper_at_the_grid_corners() {
    // Table 6 disturbances, both layouts, three seeds per cell.
    let nine = layout("nine-point").positions();
    let two = vec![60.3, 65.1];
    println!("  V m/s  f_n Hz  points   paper e_max   default e_max (mean of 3 seeds)");
    for v in [10.0, 40.0] {
        let clean = clean_benchmark(v);
        for fc in [10.0, 40.0] {
            for points in [&two, &nine] {
                let noise = Disturbances::default();
                let paper = mean_e_max(&clean, points, fc, noise, 1..=3, Method::Paper);
                let ours = mean_e_max(&clean, points, fc, noise, 1..=3, Method::Default);
                println!(
                    "{v:>7} {fc:>7} {:>7} {:>11.3} % {:>13.3} %",
                    points.len(),
                    100.0 * paper,
                    100.0 * ours
                );
                assert!(
                    ours < paper / 3.0,
                    "V {v} f_n {fc}: {ours} vs paper {paper}"
                );
                assert!(
                    ours < 0.05,
                    "V {v} f_n {fc} {} points: {ours}",
                    points.len()
                );
            }
        }
    }
}

#[test]
fn without_strain_noise_the_default_method_stays_within_0_5_percent() {
    // Axle-position errors and the filter stay; the strain noise is off. Speeds off the
    // bank's grid test its interpolation in speed.
    let quiet = Disturbances {
        strain_mean: 0.0,
        strain_amplitude: 0.0,
        ..Disturbances::default()
    };
    let points = layout("nine-point").positions();
    let mut paper_worst: f64 = 0.0;
    for v in [10.0, 20.5, 30.25, 40.0] {
        let clean = clean_benchmark(v);
        for fc in [10.0, 20.0, 30.0, 40.0] {
            for pts in [&points[..], &[60.3, 65.1][..]] {
                let ours = mean_e_max(&clean, pts, fc, quiet, 1..=3, Method::Default);
                println!(
                    "V {v:>5} f_n {fc:>4} {} points: default e_max {:.3} %",
                    pts.len(),
                    100.0 * ours
                );
                assert!(ours <= 0.005, "V {v} f_n {fc}: {} %", 100.0 * ours);
            }
        }
        let paper = mean_e_max(&clean, &points, 10.0, quiet, 1..=3, Method::Paper);
        paper_worst = paper_worst.max(paper);
    }
    println!(
        "paper e_max at f_n = 10 Hz, worst speed: {:.1} %",
        100.0 * paper_worst
    );
    assert!(paper_worst > 0.10);
}

#[test]
fn a_braking_train_is_weighed_within_0_05_percent_with_per_axle_timing() {
    use railwim::estimate::trajectory::Timing;
    // 20 m/s at t = 0, braking at 0.5 m/s² through the station, no disturbances.
    let sim = simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 20.0,
            accel: -0.5,
            ..SimulationSpec::default()
        },
    );
    let mut worst = [0.0; 2];
    for (k, timing) in [Timing::PerAxle, Timing::Constant].into_iter().enumerate() {
        let est = estimate(
            bank_10_40(),
            &sim.recording,
            &EstimatorConfig {
                timing,
                ..EstimatorConfig::default()
            },
        )
        .unwrap();
        table10(
            &format!("braking at 0.5 m/s², timing {timing:?}"),
            &est,
            &sim.recording,
        );
        worst[k] = e_max(&est, &sim.recording);
        // The wrong kinematics does not pass silently: the fit is flagged.
        assert_eq!(
            est.flags.is_empty(),
            timing == Timing::PerAxle,
            "{:?}",
            est.flags
        );
    }
    assert!(worst[0] <= 5e-4, "per-axle timing: {} %", 100.0 * worst[0]);
    assert!(
        worst[1] > 5.0 * worst[0],
        "constant speed {} vs per-axle {}",
        worst[1],
        worst[0]
    );
}

/// The pass with only the axles `keep` in its message (and an `extra` axle at (distance,
/// detector time, speed)), keeping the optional per-axle fields in step.
fn with_axles(
    pass: &PassRecording,
    keep: &[usize],
    extra: Option<(f64, u64, f64)>,
) -> PassRecording {
    let mut p = pass.clone();
    let m = &mut p.train;
    fn pick(v: &[f64], keep: &[usize]) -> Vec<f64> {
        keep.iter().map(|&k| v[k]).collect()
    }
    m.axle_distances_m = pick(&m.axle_distances_m, keep);
    m.axle_speeds_mps = m.axle_speeds_mps.as_ref().map(|v| pick(v, keep));
    m.axle_times_ns = m
        .axle_times_ns
        .as_ref()
        .map(|t| keep.iter().map(|&k| t[k]).collect());
    if let Some((d, t, v)) = extra {
        let at = m
            .axle_distances_m
            .iter()
            .position(|x| *x > d)
            .unwrap_or(keep.len());
        m.axle_distances_m.insert(at, d);
        if let Some(ts) = &mut m.axle_times_ns {
            ts.insert(at, t);
        }
        if let Some(vs) = &mut m.axle_speeds_mps {
            vs.insert(at, v);
        }
    }
    p
}

#[test]
fn bad_input_is_an_error_or_a_flag_never_a_silent_number() {
    use railwim::estimate::{EstimateError, Flag};
    let sim = simulate_benchmark(
        "two-point",
        SimulationSpec {
            speed: 20.0,
            ..SimulationSpec::default()
        },
    );
    let pass = &sim.recording;
    let bank = bank_10_40();
    let config = EstimatorConfig::default();
    let all: Vec<usize> = (0..12).collect();

    // The axle message misses the last axle: the fit cannot explain the signal.
    let short = with_axles(pass, &all[..11], None);
    let est = estimate(bank, &short, &config).unwrap();
    println!("one axle missing: flags {:?}", est.flags);
    let misfit = |e: &PassEstimate| {
        e.flags
            .iter()
            .any(|f| matches!(f, Flag::LocalMisfit { .. }))
    };
    assert!(misfit(&est), "{:?}", est.flags);
    // Under the Table 6 disturbances too, while the complete message is not flagged.
    for seed in 1..=3 {
        let noisy = clean_benchmark(20.0)
            .measure(Some(20.0), Some(Disturbances::default()), seed)
            .unwrap()
            .recording;
        let cfg = EstimatorConfig {
            cutoff_hz: Some(20.0),
            ..config.clone()
        };
        let good = estimate(bank, &noisy, &cfg).unwrap();
        assert!(good.flags.is_empty(), "seed {seed}: {:?}", good.flags);
        let bad = estimate(bank, &with_axles(&noisy, &all[..11], None), &cfg).unwrap();
        println!("noisy, one axle missing: {:?}", bad.flags);
        assert!(misfit(&bad), "seed {seed}: {:?}", bad.flags);
    }

    // A phantom axle between the wagons (28 m behind the first) weighs next to nothing.
    let t = pass.train.first_axle_time_ns + (28.0 / 20.0 * 1e9) as u64;
    let phantom = with_axles(pass, &all, Some((28.0, t, 20.0)));
    let est = estimate(bank, &phantom, &config).unwrap();
    println!("phantom axle: flags {:?}", est.flags);
    assert!(est
        .flags
        .iter()
        .any(|f| matches!(f, Flag::ImplausibleLoad { axle: 9, .. })));

    // Two axles at the same place: A is rank deficient.
    let mut twin = with_axles(pass, &all, None);
    twin.train.axle_distances_m[1] = twin.train.axle_distances_m[0];
    twin.train.axle_times_ns.as_mut().unwrap()[1] = twin.train.first_axle_time_ns;
    let e = estimate(bank, &twin, &config).unwrap_err();
    assert!(matches!(e, EstimateError::RankDeficient { .. }), "{e}");
    assert!(e.to_string().contains("axle 2"), "{e}");

    // A speed outside the bank.
    let mut slow = pass.clone();
    slow.train.speed_mps = 4.0;
    slow.train.axle_speeds_mps = None;
    slow.train.axle_times_ns = None;
    let e = estimate(bank, &slow, &config).unwrap_err();
    assert!(
        matches!(e, EstimateError::SpeedOutsideBank { axle: 1, .. }),
        "{e}"
    );
    assert!(e.to_string().contains("4.000 m/s"), "{e}");

    // A recording that stops before the last axles reach the points.
    let mut cut = pass.clone();
    for c in &mut cut.channels {
        c.samples.truncate(400);
    }
    let e = estimate(bank, &cut, &config).unwrap_err();
    assert!(matches!(e, EstimateError::RankDeficient { .. }), "{e}");
    assert!(e.to_string().contains("does not cover"), "{e}");

    // A handful of samples.
    let mut tiny = pass.clone();
    for c in &mut tiny.channels {
        c.samples.truncate(3);
    }
    assert!(estimate(bank, &tiny, &config).is_err());

    // A NaN sample names its channel and index.
    let mut nan = pass.clone();
    nan.channels[3].samples[1234] = f64::NAN;
    let e = estimate(bank, &nan, &config).unwrap_err();
    assert_eq!(
        e.to_string(),
        "sample 1234 of channel m2/right is not finite"
    );

    // A per-axle field of the wrong length names the field.
    let mut odd = pass.clone();
    odd.train.axle_speeds_mps.as_mut().unwrap().pop();
    let e = estimate(bank, &odd, &config).unwrap_err();
    assert!(e.to_string().contains("axle_speeds_mps"), "{e}");

    // A cut-off above Nyquist is a setting error.
    let e = estimate(
        bank,
        pass,
        &EstimatorConfig {
            cutoff_hz: Some(600.0),
            ..config.clone()
        },
    )
    .unwrap_err();
    assert!(e.to_string().contains("cutoff_hz"), "{e}");
}

#[test]
fn each_rail_fitted_alone_gives_the_wheel_loads_of_an_unbalanced_wagon() {
    use railwim::model::vehicle::LeftShare;
    let mut train = benchmark_train();
    train.vehicles[2].left_share = Some(LeftShare::All(0.6));
    let sim = simulate(
        &train,
        &layout("nine-point"),
        &SimulationSpec {
            speed: 20.0,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap();
    let est = estimate(bank_10_40(), &sim.recording, &EstimatorConfig::default()).unwrap();
    let truth = sim.recording.truth.as_ref().unwrap();
    println!("axle   left N (true)    right N (true)");
    eprintln!(
        "worst wheel error {:.2e}, worst |N̂ - mean of rails| / N̂ {:.2e}, worst |left share - 0.6| {:.2e}",
        est.axles
            .iter()
            .zip(&truth.axles)
            .map(|(a, t)| ((a.left_n - t.left_n).abs() / t.left_n)
                .max((a.right_n - t.right_n).abs() / t.right_n))
            .fold(0.0, f64::max),
        est.axles
            .iter()
            .map(|a| (a.wheel_load_n - 0.5 * (a.left_n + a.right_n)).abs() / a.wheel_load_n)
            .fold(0.0, f64::max),
        est.axles[8..]
            .iter()
            .map(|a| (a.left_n / (a.left_n + a.right_n) - 0.6).abs())
            .fold(0.0, f64::max)
    );
    for (a, t) in est.axles.iter().zip(&truth.axles) {
        println!(
            "{:>4} {:>9.0} ({:>6.0}) {:>9.0} ({:>6.0})",
            a.axle, a.left_n, t.left_n, a.right_n, t.right_n
        );
        assert!(
            (a.left_n - t.left_n).abs() <= 8e-4 * t.left_n,
            "axle {} left",
            a.axle
        );
        assert!(
            (a.right_n - t.right_n).abs() <= 8e-4 * t.right_n,
            "axle {} right",
            a.axle
        );
        // N̂ of the averaged signal is the mean of the two rails' fits (the fit is linear).
        assert!((a.wheel_load_n - 0.5 * (a.left_n + a.right_n)).abs() <= 1e-12 * a.wheel_load_n);
    }
    // The bogie wagon's axles carry 60 % on the left.
    for a in &est.axles[8..] {
        assert!((a.left_n / (a.left_n + a.right_n) - 0.6).abs() < 3e-5);
    }
}

#[test]
fn wlso_weighs_down_a_noisy_channel() {
    use railwim::model::measurement::{add_strain_noise, Uniform};
    let clean = clean_benchmark(20.0);
    let (mut ours, mut wlso) = (0.0, 0.0);
    let seeds = 1..=6u64;
    for seed in seeds.clone() {
        let mut pass = clean
            .measure(Some(20.0), Some(Disturbances::default()), seed)
            .unwrap()
            .recording;
        // Measure point m5 on both rails is four times noisier than the others.
        let loud = Disturbances {
            strain_mean: 0.0,
            strain_amplitude: 100.0,
            ..Disturbances::default()
        };
        for (k, c) in pass
            .channels
            .iter_mut()
            .enumerate()
            .filter(|(_, c)| c.point == "m5")
        {
            add_strain_noise(
                &mut c.samples,
                &loud,
                &mut Uniform::new(seed, 5000 + k as u64),
            );
        }
        for (method, acc) in [(Method::Default, &mut ours), (Method::Wlso, &mut wlso)] {
            let est = estimate(
                bank_10_40(),
                &pass,
                &EstimatorConfig {
                    method,
                    cutoff_hz: Some(20.0),
                    ..EstimatorConfig::default()
                },
            )
            .unwrap();
            *acc += e_max(&est, &pass) / 6.0;
        }
    }
    println!(
        "one noisy point: default e_max {:.3} %, WLSO {:.3} %",
        100.0 * ours,
        100.0 * wlso
    );
    assert!(wlso < 0.8 * ours, "WLSO {wlso} vs default {ours}");
}

#[test]
fn reported_uncertainties_match_the_scatter_over_seeds() {
    // Strain noise only: the least-squares model is then exact, and u(N̂) should be the
    // standard deviation of N̂ over independent noise draws.
    let noise = Disturbances {
        position_mean: 0.0,
        position_amplitude: 0.0,
        ..Disturbances::default()
    };
    let clean = clean_benchmark(20.0);
    let runs = 24;
    let mut loads = vec![Vec::new(); 12];
    let mut u = [0.0; 12];
    for seed in 0..runs {
        let pass = clean
            .measure(Some(20.0), Some(noise), 100 + seed)
            .unwrap()
            .recording;
        let est = estimate(
            bank_10_40(),
            &pass,
            &EstimatorConfig {
                cutoff_hz: Some(20.0),
                ..EstimatorConfig::default()
            },
        )
        .unwrap();
        for (k, a) in est.axles.iter().enumerate() {
            loads[k].push(a.wheel_load_n);
            u[k] += a.wheel_load_u_n / runs as f64;
        }
    }
    let mut pooled = 0.0;
    for k in 0..12 {
        let m = loads[k].iter().sum::<f64>() / runs as f64;
        let sd = (loads[k].iter().map(|x| (x - m).powi(2)).sum::<f64>() / (runs - 1) as f64).sqrt();
        println!(
            "axle {:>2}: scatter {:>6.1} N, reported u {:>6.1} N",
            k + 1,
            sd,
            u[k]
        );
        assert!(
            sd / u[k] > 0.5 && sd / u[k] < 2.0,
            "axle {}: {sd} vs {}",
            k + 1,
            u[k]
        );
        pooled += (sd / u[k]).powi(2) / 12.0;
    }
    let pooled = pooled.sqrt();
    println!("pooled scatter / u = {pooled:.3}");
    assert!(pooled > 0.75 && pooled < 1.33, "{pooled}");
}

#[test]
fn tikhonov_pulls_the_axles_of_a_bogie_together() {
    let clean = clean_benchmark(30.0);
    let two = [60.3, 65.1];
    let (mut spread, mut worst) = ([0.0; 2], [0.0; 2]);
    for seed in 1..=6u64 {
        let pass = clean
            .measure(Some(15.0), Some(Disturbances::default()), seed)
            .unwrap()
            .recording
            .at_points(&two);
        for (k, tikhonov) in [0.0, 1.0].into_iter().enumerate() {
            let est = estimate(
                bank_10_40(),
                &pass,
                &EstimatorConfig {
                    cutoff_hz: Some(15.0),
                    tikhonov,
                    ..EstimatorConfig::default()
                },
            )
            .unwrap();
            // Bogie axle pairs of the benchmark train (equal true loads).
            for (i, j) in [(0, 1), (2, 3), (4, 5), (8, 9), (10, 11)] {
                spread[k] += (est.axles[i].wheel_load_n - est.axles[j].wheel_load_n).abs();
            }
            worst[k] += e_max(&est, &pass) / 6.0;
        }
    }
    println!(
        "bogie spread: {:.0} N without, {:.0} N with Tikhonov; e_max {:.3} % vs {:.3} %",
        spread[0],
        spread[1],
        100.0 * worst[0],
        100.0 * worst[1]
    );
    assert!(spread[1] < 0.5 * spread[0]);
    assert!(worst[1] <= worst[0]);
}

#[test]
fn accelerating_and_braking_trains_are_weighed_from_detector_times_alone() {
    use railwim::estimate::trajectory::Timing;
    // Issue 5's cases, noise-free: what a wheel detector at a known position gives is each
    // axle's passage time (and the first axle's speed); the acceleration is fitted. The
    // baselines: one constant speed for the train, and each axle at its own speed at the
    // detector (the message's axle speeds, exact here) held through the site.
    for (v0, accel) in [(10.0, 0.3), (25.0, -0.6)] {
        let sim = simulate_benchmark(
            "nine-point",
            SimulationSpec {
                speed: v0,
                accel,
                ..SimulationSpec::default()
            },
        );
        let with_speeds = sim.recording.clone();
        assert!(with_speeds.train.axle_speeds_mps.is_some());
        let mut pass = sim.recording.clone();
        pass.train.axle_speeds_mps = None;
        assert!(pass.train.axle_times_ns.is_some());
        let worst = [
            (Timing::PerAxle, &pass),
            (Timing::Constant, &pass),
            (Timing::PerAxleSpeed, &with_speeds),
        ]
        .map(|(timing, p)| {
            let est = estimate(
                bank_10_40(),
                p,
                &EstimatorConfig {
                    timing,
                    ..EstimatorConfig::default()
                },
            )
            .unwrap();
            (e_max(&est, p), est.acceleration_mps2)
        });
        let fitted = worst[0].1;
        let worst = worst.map(|(e, _)| e);
        println!(
            "{v0} m/s, {accel:+} m/s²: detector times {:.3} % (acceleration {fitted:+.7} \
             m/s²), constant speed {:.1} %, per-axle speed {:.1} %",
            100.0 * worst[0],
            100.0 * worst[1],
            100.0 * worst[2]
        );
        // The result reports the acceleration the timing fitted (the pass page shows it):
        // off by 0.5·10⁻⁶ and 1.3·10⁻⁶ m/s², the detector times' nanosecond rounding.
        assert!(
            (fitted - accel).abs() < 4e-6,
            "acceleration {fitted} for {accel}"
        );
        assert!(worst[0] <= 0.0015, "detector times: {} %", 100.0 * worst[0]);
        assert!(worst[1] > 10.0 * worst[0], "constant speed {}", worst[1]);
        // Held speeds misplace each axle by ½·a·τ², τ the 0.2–1 s between the detector
        // (55 m) and the points (60.3–65.1 m): a few centimetres, per cent in the loads.
        assert!(worst[2] > 5.0 * worst[0], "per-axle speed {}", worst[2]);
    }
}

#[test]
fn a_second_wheel_detector_gives_the_acceleration_without_per_axle_speeds() {
    use railwim::pass::DetectorPassages;
    // The reference detector (55 m) reports only the first axle; a second one at 58.5 m
    // reports every axle. Speed and acceleration are fitted over both.
    for (v0, accel) in [(10.0, 0.3), (25.0, -0.6)] {
        let sim = simulate_benchmark(
            "nine-point",
            SimulationSpec {
                speed: v0,
                accel,
                ..SimulationSpec::default()
            },
        );
        let truth = sim.recording.truth.clone().unwrap();
        let passage = |x0: f64, at: f64| -> u64 {
            let t = true_passage_s(&truth, x0, at);
            (truth.t0_ns as i128 + (t * 1e9).round() as i128) as u64
        };
        let mut pass = sim.recording.clone();
        pass.train.axle_times_ns = None;
        pass.train.axle_speeds_mps = None;
        let constant = estimate(bank_10_40(), &pass, &EstimatorConfig::default()).unwrap();
        pass.train.detectors = Some(vec![DetectorPassages {
            position_m: 58.5,
            axle_times_ns: truth
                .axles
                .iter()
                .map(|a| passage(a.initial_position_m, 58.5))
                .collect(),
        }]);
        let est = estimate(bank_10_40(), &pass, &EstimatorConfig::default()).unwrap();
        let (e2, e1) = (e_max(&est, &pass), e_max(&constant, &pass));
        println!(
            "{v0} m/s, {accel:+} m/s²: two detectors {:.3} %, one detector's first axle {:.1} %",
            100.0 * e2,
            100.0 * e1
        );
        assert!(e2 <= 0.005, "two detectors: {} %", 100.0 * e2);
        assert!(e1 > 10.0 * e2);
    }
    // A detector with the wrong number of passages is named.
    let mut pass = simulate_benchmark("two-point", SimulationSpec::default()).recording;
    pass.train.detectors = Some(vec![DetectorPassages {
        position_m: 50.0,
        axle_times_ns: vec![pass.train.first_axle_time_ns],
    }]);
    let e = estimate(bank_10_40(), &pass, &EstimatorConfig::default()).unwrap_err();
    assert!(e.to_string().contains("detectors"), "{e}");
}

#[test]
fn a_train_running_down_gets_the_same_loads_on_the_same_wheels() {
    use railwim::pass::Direction;
    // The unbalanced wagon (60 % of its load on its left wheels) at 15 m/s, up and down
    // the two-point station; the down run has its wheel detector on the high side.
    let train = railwim::model::vehicle::TrainSpec::load(&crate::common::fixture(
        "trains/unbalanced-wagon.toml",
    ))
    .unwrap();
    let mut down_layout = layout("two-point");
    down_layout.detector_position = 70.4;
    let run = |direction, layout: &railwim::layout::Layout| {
        simulate(
            &train,
            layout,
            &SimulationSpec {
                speed: 15.0,
                direction,
                ..SimulationSpec::default()
            },
            &|_| {},
        )
        .unwrap()
        .recording
    };
    let up = run(Direction::Up, &layout("two-point"));
    let down = run(Direction::Down, &down_layout);
    assert_eq!(down.train.direction, Direction::Down);
    assert_eq!(down.train.reference_position_m, 70.4);
    let c = down.channel("m1", Side::Left).unwrap();
    assert_eq!(c.position_m, 60.3);
    let config = EstimatorConfig {
        cutoff_hz: None,
        ..EstimatorConfig::default()
    };
    let (eu, ed) = (
        estimate(bank_10_40(), &up, &config).unwrap(),
        estimate(bank_10_40(), &down, &config).unwrap(),
    );
    let truth = &down.truth.as_ref().unwrap().axles;
    let mut worst: f64 = 0.0;
    for ((u, d), t) in eu.axles.iter().zip(&ed.axles).zip(truth) {
        for (est, want) in [
            (d.left_n, t.left_n),
            (d.right_n, t.right_n),
            (u.left_n, t.left_n),
        ] {
            worst = worst.max((est - want).abs() / want);
        }
        eprintln!(
            "axle {}: |up - down| / up {:.2e}",
            u.axle,
            (u.wheel_load_n - d.wheel_load_n).abs() / u.wheel_load_n
        );
        assert!((u.wheel_load_n - d.wheel_load_n).abs() <= 3e-6 * u.wheel_load_n);
    }
    println!(
        "up and down, every wheel: worst {:.3} % of its true load",
        100.0 * worst
    );
    assert!(worst <= 0.001, "{} %", 100.0 * worst);
    // The wagon's heavy side is its left, whichever way it runs.
    assert!(ed.axles[4].left_n > 1.4 * ed.axles[4].right_n);
}

#[test]
fn the_strain_signals_refine_the_detectors_axle_positions_and_flag_a_wrong_detector() {
    // Table 6 disturbances, nine points, 12 m/s: the message's axle positions are off by
    // 1 mm ± 5 mm; the strain puts them right.
    let bank = bank_10_40();
    let (mut refined, mut plain) = (0.0, 0.0);
    for seed in 1..=6u64 {
        let sim = simulate_benchmark(
            "nine-point",
            SimulationSpec {
                speed: 12.0,
                cutoff: Some(20.0),
                noise: Some(Disturbances::default()),
                seed,
                ..SimulationSpec::default()
            },
        );
        let mut c = EstimatorConfig {
            cutoff_hz: Some(20.0),
            ..EstimatorConfig::default()
        };
        let on = estimate(bank, &sim.recording, &c).unwrap();
        c.refine_positions = false;
        let off = estimate(bank, &sim.recording, &c).unwrap();
        assert_eq!(on.position_corrections_m.len(), 12);
        assert!(off.position_corrections_m.is_empty());
        eprintln!(
            "seed {seed}: largest position correction {:.4} m",
            on.position_corrections_m
                .iter()
                .fold(0.0f64, |m, d| m.max(d.abs()))
        );
        assert!(on.position_corrections_m.iter().all(|d| d.abs() < 0.015));
        println!(
            "seed {seed}: max |e| {:.3} % refined, {:.3} % from the message",
            100.0 * e_max(&on, &sim.recording),
            100.0 * e_max(&off, &sim.recording)
        );
        refined += e_max(&on, &sim.recording) / 6.0;
        plain += e_max(&off, &sim.recording) / 6.0;
    }
    println!(
        "mean max |e|: {:.3} % refined, {:.3} % from the message",
        100.0 * refined,
        100.0 * plain
    );
    assert!(refined < 0.85 * plain, "{refined} vs {plain}");
    // A detector 10 cm from where the message says: strain and detector disagree.
    let mut sim = simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 12.0,
            ..SimulationSpec::default()
        },
    );
    sim.recording.train.reference_position_m += 0.1;
    let est = estimate(bank, &sim.recording, &EstimatorConfig::default()).unwrap();
    eprintln!("detector 10 cm off: flags {:?}", est.flags);
    assert!(
        est.flags
            .iter()
            .any(|f| matches!(f, railwim::estimate::Flag::DetectorMismatch { shift_m, .. } if (shift_m + 0.1).abs() < 1.5e-4)),
        "{:?} {:?}",
        est.flags,
        est.position_corrections_m
    );
}

#[test]
fn one_joint_step_finds_known_axle_position_errors() {
    // Noise-free, nine points, 12 m/s: the message misplaces the axles by known amounts of
    // up to 6 mm (distances and detector times alike). The joint Gauss–Newton step on
    // loads, zeros and shifts must find them, not fall short as the loads held would.
    let bank = bank_10_40();
    let mut sim = simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 12.0,
            ..SimulationSpec::default()
        },
    );
    let truth = estimate(bank, &sim.recording, &EstimatorConfig::default()).unwrap();
    let errors_m = [
        0.0, -0.006, 0.002, 0.005, -0.003, 0.004, -0.005, 0.006, -0.002, 0.003, -0.004, 0.001,
    ];
    let train = &mut sim.recording.train;
    assert_eq!(train.axle_distances_m.len(), errors_m.len());
    for (d, e) in train.axle_distances_m.iter_mut().zip(errors_m) {
        *d += e;
    }
    let v = train.speed_mps;
    if let Some(times) = &mut train.axle_times_ns {
        for (t, e) in times.iter_mut().zip(errors_m) {
            *t = (*t as i64 + (e / v * 1e9).round() as i64) as u64;
        }
    }
    let on = estimate(bank, &sim.recording, &EstimatorConfig::default()).unwrap();
    let off = estimate(
        bank,
        &sim.recording,
        &EstimatorConfig {
            refine_positions: false,
            ..EstimatorConfig::default()
        },
    )
    .unwrap();
    let c = &on.position_corrections_m;
    // What the clean message itself needed (the simulation's own positions).
    let c0 = &truth.position_corrections_m;
    let miss = (0..c.len())
        .map(|i| ((c[i] - c[0]) - (c0[i] - c0[0]) - errors_m[i]).abs())
        .fold(0.0f64, f64::max);
    println!(
        "joint step: largest position miss {:.4} mm; max |e| {:.4} % refined, {:.4} % with \
         the clean message, {:.3} % from the misplaced message",
        1e3 * miss,
        100.0 * e_max(&on, &sim.recording),
        100.0 * e_max(&truth, &sim.recording),
        100.0 * e_max(&off, &sim.recording)
    );
    // Measured: 0.06 mm; 0.025 % against 0.025 % on the clean message, 0.28 % held.
    assert!(miss < 1.5e-4, "{c:?} for {errors_m:?}");
    // Axle 0's message was right: no common shift of the whole train either.
    assert!((c[0] - c0[0]).abs() < 1.5e-4, "{} vs {}", c[0], c0[0]);
    // In one step, with the loads and zeros: the first step alone finds them.
    let step = railwim::estimate::fit::first_refinement_step(
        bank,
        &sim.recording,
        &EstimatorConfig::default(),
    )
    .unwrap();
    assert!(step.with_loads, "the joint step was not taken");
    for (i, e) in errors_m.iter().enumerate() {
        let d = (step.joint[i] - step.joint[0]) - (c0[i] - c0[0]);
        assert!((d - e).abs() < 1.5e-4, "axle {i}: {d} for {e}");
    }
    assert!(e_max(&on, &sim.recording) < 1.5 * e_max(&truth, &sim.recording));
    assert!(e_max(&off, &sim.recording) > 5.0 * e_max(&on, &sim.recording));
}

#[test]
fn the_strain_gives_each_axles_arrival_at_each_point_and_its_speed_through_the_site() {
    // Noise-free, nine points: a braking train weighed from detector times alone, and one
    // whose detector is 10 cm from where the message says. The arrivals come from each
    // point's rows alone and are compared with the true passages.
    for (v0, accel, detector_error, noise) in [
        (25.0, -0.6, 0.0, false),
        (12.0, 0.0, 0.1, false),
        (12.0, 0.0, 0.0, true),
        (25.0, 0.0, 0.0, true),
    ] {
        let sim = simulate_benchmark(
            "nine-point",
            SimulationSpec {
                speed: v0,
                accel,
                cutoff: noise.then_some(20.0),
                noise: noise.then(Disturbances::default),
                seed: 3,
                ..SimulationSpec::default()
            },
        );
        let truth = sim.recording.truth.clone().unwrap();
        let mut pass = sim.recording.clone();
        pass.train.axle_speeds_mps = None;
        pass.train.reference_position_m += detector_error;
        let config = EstimatorConfig {
            cutoff_hz: noise.then_some(20.0),
            ..EstimatorConfig::default()
        };
        let est = estimate(bank_10_40(), &pass, &config).unwrap();
        let (v, a) = (truth.speed_mps, truth.acceleration_mps2);
        let points = layout("nine-point").positions();
        let (mut worst_t, mut worst_v) = (0.0f64, 0.0f64);
        for (axle, t) in est.axles.iter().zip(&truth.axles) {
            assert_eq!(axle.arrivals.len(), 9, "axle {}", axle.axle);
            let mut mean_t = 0.0;
            for (arr, x) in axle.arrivals.iter().zip(&points) {
                let want = true_passage_s(&truth, t.initial_position_m, *x);
                let got = (arr.time_ns as i128 - truth.t0_ns as i128) as f64 * 1e-9;
                worst_t = worst_t.max((got - want).abs());
                mean_t += want / 9.0;
            }
            let v_true = v + a * mean_t;
            let v_strain = axle.strain_speed_mps.expect("nine points give a speed");
            worst_v = worst_v.max((v_strain / v_true - 1.0).abs());
        }
        println!(
            "{v0} m/s, {accel:+} m/s², detector {detector_error} m off, noise {noise}: arrivals within \
             {:.3} ms ({:.1} mm of travel), strain speed within {:.3} %",
            1e3 * worst_t,
            1e3 * worst_t * v0,
            100.0 * worst_v
        );
        // Noise-free within a millimetre of travel; with Table 6 strain noise each point's
        // rows alone carry less (centimetres; the joint correction is the better one).
        let (limit_x, limit_v) = if noise { (0.02, 0.005) } else { (0.0005, 3e-5) };
        assert!(worst_t * v0 < limit_x, "arrivals {} ms", 1e3 * worst_t);
        assert!(worst_v < limit_v, "speed {} %", 100.0 * worst_v);
    }
}

/// `pass` with each channel's zero drifting linearly over the recording by
/// `total(point, side)` µε from its first sample to its last (the rail warming or cooling
/// under the gauges); points are counted in track order.
fn with_drift(pass: &PassRecording, total: impl Fn(usize, Side) -> f64) -> PassRecording {
    let mut out = pass.clone();
    let mut points: Vec<(String, f64)> = Vec::new();
    for c in &pass.channels {
        if !points.iter().any(|(id, _)| *id == c.point) {
            points.push((c.point.clone(), c.position_m));
        }
    }
    points.sort_by(|a, b| a.1.total_cmp(&b.1));
    for ch in out.channels.iter_mut() {
        let last = (ch.samples.len() - 1) as f64;
        let p = points.iter().position(|(id, _)| *id == ch.point).unwrap();
        let d = total(p, ch.side);
        for (k, v) in ch.samples.iter_mut().enumerate() {
            *v += d * (k as f64 / last - 0.5);
        }
    }
    out
}

#[test]
fn a_zero_drifting_5_microstrain_over_the_pass_costs_under_0_1_percent_and_a_steady_one_nothing() {
    use railwim::estimate::Drift;
    // Nine points, 20 m/s, a 20 Hz chain; each channel's zero drifts by ±5 µε over the
    // pass: up at one point, down at the next, 5 µε on the left rail and 3 on the right.
    let clean = clean_benchmark(20.0);
    let drift = |p: usize, side: Side| {
        let up = if p.is_multiple_of(2) { 1.0 } else { -1.0 };
        up * if side == Side::Left { 5.0 } else { 3.0 }
    };
    let config = |drift| EstimatorConfig {
        cutoff_hz: Some(20.0),
        drift,
        ..EstimatorConfig::default()
    };
    let (sloped, constant) = (config(Drift::Auto), config(Drift::None));
    let worst_change = |a: &PassEstimate, b: &PassEstimate| {
        a.axles
            .iter()
            .zip(&b.axles)
            .map(|(x, y)| ((x.wheel_load_n - y.wheel_load_n) / x.wheel_load_n).abs())
            .fold(0.0, f64::max)
    };
    let quiet = Disturbances {
        strain_mean: 0.0,
        strain_amplitude: 0.0,
        ..Disturbances::default()
    };
    println!("noise     seed  drift cost: sloped zero / constant   e_max without drift: sloped / constant");
    for (label, noise) in [("none", quiet), ("Table 6", Disturbances::default())] {
        let (mut e_sloped, mut e_constant) = (0.0, 0.0);
        for seed in 1..=3 {
            let pass = clean
                .measure(Some(20.0), Some(noise), seed)
                .unwrap()
                .recording;
            let drifted = with_drift(&pass, drift);
            let run =
                |p: &PassRecording, c: &EstimatorConfig| estimate(bank_10_40(), p, c).unwrap();
            let (steady, moved) = (run(&pass, &sloped), run(&drifted, &sloped));
            let (steady_c, moved_c) = (run(&pass, &constant), run(&drifted, &constant));
            let (cost, cost_c) = (
                worst_change(&steady, &moved),
                worst_change(&steady_c, &moved_c),
            );
            let (a, b) = (e_max(&steady, &pass), e_max(&steady_c, &pass));
            println!(
                "{label:<8} {seed:>5}  {:>12.4} % / {:>8.4} %   {:>14.4} % / {:>8.4} %",
                100.0 * cost,
                100.0 * cost_c,
                100.0 * a,
                100.0 * b
            );
            // The fitted drift is what was put in, per point (both rails' mean).
            let fitted = &moved.fit.zero_drift_ue;
            for (p, d) in fitted.iter().enumerate() {
                let put = 0.5 * (drift(p, Side::Left) + drift(p, Side::Right));
                let base = steady.fit.zero_drift_ue[p];
                assert!(
                    (d - base - put).abs() < 0.05,
                    "point {p}: {d} − {base} vs {put}"
                );
            }
            assert!(cost < 1e-3, "{label} seed {seed}: the drift costs {cost}");
            assert!(
                cost_c > 3.0 * cost,
                "a constant zero must show the drift: {cost_c}"
            );
            e_sloped += a / 3.0;
            e_constant += b / 3.0;
        }
        println!(
            "{label:<8} mean e_max without drift: {:.4} % / {:.4} %",
            100.0 * e_sloped,
            100.0 * e_constant
        );
        assert!(
            e_sloped <= 1.1 * e_constant + 1e-5,
            "{label}: the sloped zero must not weigh worse ({e_sloped} vs {e_constant})"
        );
    }
}

/// The estimate is bit-for-bit the same whatever the threads: the points' columns, Gram
/// products, signals and fits run in parallel, so a reduction that followed the
/// scheduling would show here. Weighed on the global pool, then on one thread and on
/// three, each time with the chain functions made anew.
#[test]
fn the_estimate_is_the_same_bits_on_one_two_or_three_threads() {
    let clean = clean_benchmark(20.5);
    let sim = clean
        .measure(Some(20.0), Some(Disturbances::default()), 7)
        .unwrap();
    let pass = sim.recording;
    let bank = bank_10_40();
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let weigh = || {
        bank.chain.clear();
        let est = estimate(bank, &pass, &config).expect("estimate");
        serde_json::to_string(&est).expect("json")
    };
    let global = weigh();
    for threads in [1, 3] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .expect("pool");
        let other = pool.install(weigh);
        assert!(other == global, "{threads} thread(s) weighed differently");
    }
    // The position refinement ran (the message's axles are millimetres off).
    let est: PassEstimate = serde_json::from_str(&global).expect("json");
    assert!(est.position_corrections_m.iter().any(|c| c.abs() > 1e-4));
}

/// Each point's columns on one shared row range: `segments[point][axle]` as dense rows.
fn dense(cols: &railwim::estimate::assembly::Columns, rows: &[usize]) -> Vec<Vec<Vec<f64>>> {
    cols.segments
        .iter()
        .zip(rows)
        .map(|(per_axle, &n)| {
            per_axle
                .iter()
                .map(|s| {
                    let mut d = vec![0.0; n];
                    if let Some(s) = s {
                        d[s.first..s.end()].copy_from_slice(&s.values);
                    }
                    d
                })
                .collect()
        })
        .collect()
}

/// The benchmark train over nine points at 20 m/s behind a 20 Hz chain, with the Table 6
/// disturbances of `seed`.
fn table6_at_20_mps(seed: u64) -> SimulatedPass {
    simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 20.0,
            cutoff: Some(20.0),
            noise: Some(Disturbances::default()),
            seed,
            ..SimulationSpec::default()
        },
    )
}

#[test]
fn each_channels_fit_follows_its_rows() {
    // A Table 6 pass: every channel's fitted model against its rows, the residual at the
    // noise's level.
    let bank = bank_10_40();
    let sim = table6_at_20_mps(3);
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let (est, fits) = railwim::estimate::estimate_with_fits(bank, &sim.recording, &config).unwrap();
    assert_eq!(est, estimate(bank, &sim.recording, &config).unwrap());
    assert_eq!(fits.len(), 18);
    for f in &fits {
        let n = f.measured.len() as f64;
        assert_eq!(f.fitted.len(), f.measured.len());
        let mean = f.measured.iter().sum::<f64>() / n;
        let ss: f64 = f.measured.iter().map(|v| (v - mean).powi(2)).sum();
        let rss: f64 = f
            .measured
            .iter()
            .zip(&f.fitted)
            .map(|(m, p)| (m - p).powi(2))
            .sum();
        let rms = (rss / n).sqrt();
        println!(
            "{} {}: residual {rms:.3} µε RMS, R² {:.5}",
            f.point,
            f.side,
            1.0 - rss / ss
        );
        assert!(1.0 - rss / ss > 0.985, "{} {}", f.point, f.side);
        // Each rail's noise is independent: a channel's residual is √2 times that of the
        // rails' mean, which the estimate reports.
        let mean_rail = est.fit.residual_rms_ue * 2f64.sqrt();
        assert!(
            (rms / mean_rail - 1.0).abs() < 0.15,
            "{} {}: {rms} against {mean_rail}",
            f.point,
            f.side
        );
    }
}

#[test]
fn the_second_order_shift_follows_rebuilt_columns() {
    // A Table 6 pass at 20 m/s behind a 20 Hz chain: every axle moved by ±δ along its
    // travel, the columns shifted to first and to second order against the columns made
    // anew on the moved trajectories, relative to the largest column value.
    use railwim::estimate::assembly::{
        block_len, block_signals, point_signals, sloped_block_columns, SECOND_ORDER_REACH_M,
    };
    use railwim::estimate::crosscheck::moved_message;
    use railwim::estimate::trajectory::{trajectories, AxleTrajectory, Timing};
    let bank = bank_10_40();
    let sim = table6_at_20_mps(1);
    let rec = &sim.recording;
    let raw = point_signals(bank, rec).unwrap();
    let q = block_len(0.1, raw[0].rate, rec.train.speed_mps);
    let signals = block_signals(raw, q);
    let rows: Vec<usize> = signals.iter().map(|s| s.len()).collect();
    let traj = trajectories(&rec.train, Timing::PerAxle).unwrap();
    let (cols, slopes) = sloped_block_columns(bank, &signals, &traj, Some(20.0)).unwrap();
    let peak = dense(&cols, &rows)
        .iter()
        .flatten()
        .flatten()
        .fold(0.0f64, |m, v| m.max(v.abs()));
    let n = traj.len();
    let speeds = rec.train.axle_speeds_mps.clone().unwrap();
    let mut errors = Vec::new();
    for delta in [0.5e-3, 2e-3, 3.5e-3, 5e-3, 7.5e-3, 10e-3, 20e-3] {
        let shifts: Vec<f64> = (0..n)
            .map(|i| if i % 2 == 0 { delta } else { -delta })
            .collect();
        let moved = moved_message(&rec.train, &shifts, &speeds);
        // On the signals' time axis (that of the message's first axle).
        let dt =
            (moved.first_axle_time_ns as i128 - rec.train.first_axle_time_ns as i128) as f64 * 1e-9;
        let traj2: Vec<AxleTrajectory> = trajectories(&moved, Timing::PerAxle)
            .unwrap()
            .into_iter()
            .map(|t| AxleTrajectory {
                t_ref: t.t_ref + dt,
                ..t
            })
            .collect();
        let (rebuilt, _) = sloped_block_columns(bank, &signals, &traj2, Some(20.0)).unwrap();
        let mut second = cols.clone();
        second.shift_along(&mut slopes.clone(), &shifts);
        let mut first = cols.clone();
        for (p, per_axle) in first.segments.iter_mut().enumerate() {
            for (i, c) in per_axle.iter_mut().enumerate() {
                if let (Some(c), Some(g)) = (c, &slopes.first[p][i]) {
                    c.values
                        .iter_mut()
                        .zip(&g.values)
                        .for_each(|(v, s)| *v += shifts[i] * s);
                }
            }
        }
        let truth = dense(&rebuilt, &rows);
        let off = |c: &railwim::estimate::assembly::Columns| {
            dense(c, &rows)
                .iter()
                .flatten()
                .flatten()
                .zip(truth.iter().flatten().flatten())
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()))
                / peak
        };
        let (e1, e2) = (off(&first), off(&second));
        println!(
            "δ = {:.1} mm: first order {e1:.2e}, second order {e2:.2e} of the peak",
            delta * 1e3
        );
        errors.push((delta, e1, e2));
    }
    // Within the reach the second order stays at the columns' own accuracy (≤ 7·10⁻⁶ of
    // the peak, against 7·10⁻⁴ to first order at 10 mm); beyond it, it falls away.
    for &(delta, e1, e2) in &errors {
        assert!(e2 < e1, "δ = {delta}: the second order is the better");
        if delta <= SECOND_ORDER_REACH_M {
            assert!(e2 < 2e-5, "δ = {delta}: {e2:e} of the peak");
        }
    }
    let (_, _, beyond) = errors[errors.len() - 1];
    assert!(beyond > 5e-5, "at 20 mm: {beyond:e} of the peak");
}

/// Each vehicle's axles (1-based first axle, count) in running order.
fn vehicle_spans(of: impl IntoIterator<Item = usize>) -> Vec<(usize, usize)> {
    let mut out: Vec<(usize, usize, usize)> = Vec::new(); // (vehicle, first, count)
    for (i, v) in of.into_iter().enumerate() {
        match out.last_mut() {
            Some(last) if last.0 == v => last.2 += 1,
            _ => out.push((v, i + 1, 1)),
        }
    }
    out.into_iter().map(|(_, f, n)| (f, n)).collect()
}

#[test]
fn every_fixture_train_is_grouped_into_its_own_vehicles() {
    use railwim::estimate::grouping::{group, GroupingRules};
    use railwim::model::vehicle::Train;
    let c = EstimatorConfig::default();
    let rules = GroupingRules {
        bogie_max_gap_m: c.bogie_max_gap_m,
        tolerance_m: c.vehicle_spacing_tolerance_m,
        types: &c.vehicle_types,
    };
    let dir = fixture("trains");
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    names.sort();
    assert!(names.len() >= 6, "{names:?}");
    for path in names {
        let train =
            Train::build(&railwim::model::vehicle::TrainSpec::load(&path).unwrap()).unwrap();
        let d: Vec<f64> = train.axles.iter().map(|a| a.behind_first).collect();
        let g = group(&d, &[], &rules);
        let found: Vec<(usize, usize)> =
            g.vehicles.iter().map(|v| (v.first + 1, v.axles)).collect();
        let truth = vehicle_spans(train.axles.iter().map(|a| a.vehicle));
        assert_eq!(found, truth, "{}", path.display());
        println!("{}: {} vehicles", path.display(), found.len());
    }
}

#[test]
fn the_benchmark_trains_vehicles_have_their_gross_weights_and_a_tag_overrides_the_pattern() {
    let sim = simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 20.0,
            ..SimulationSpec::default()
        },
    );
    let truth = sim.recording.truth.as_ref().unwrap();
    let gross = |first: usize, n: usize| -> f64 {
        truth.axles[first - 1..first - 1 + n]
            .iter()
            .map(|a| (a.left_n + a.right_n) / 1000.0)
            .sum()
    };
    let est = estimate(bank_10_40(), &sim.recording, &EstimatorConfig::default()).unwrap();
    let spans: Vec<(usize, usize)> = est
        .vehicles
        .iter()
        .map(|v| (v.first_axle, v.axles))
        .collect();
    // The Bo-Bo-Bo locomotive, the two-axle wagon and the bogie wagon.
    assert_eq!(spans, vec![(1, 6), (7, 2), (9, 4)]);
    assert_eq!(spans, vehicle_spans(truth.axles.iter().map(|a| a.vehicle)));
    let mut worst = 0.0f64;
    for v in &est.vehicles {
        let e = v.load_kn / gross(v.first_axle, v.axles) - 1.0;
        println!(
            "vehicle {}: {:.3} kN, {:+.4} %",
            v.vehicle,
            v.load_kn,
            100.0 * e
        );
        worst = worst.max(e.abs());
        assert_eq!(
            v.source,
            railwim::estimate::grouping::VehicleSource::Pattern
        );
        assert!((v.mass_t - v.load_kn / 9.81).abs() < 1e-9 * v.mass_t);
    }
    assert!(worst < 6e-4, "worst vehicle error {:.4} %", 100.0 * worst);
    // The message's tags: the locomotive and the two-axle wagon as one vehicle (say a
    // coupled pair the interlocking lists as one), then the bogie wagon.
    let mut tagged = sim.recording.clone();
    tagged.train.vehicles = Some(vec![
        railwim::pass::VehicleTag {
            first_axle: 1,
            class: "loco+wagon".into(),
        },
        railwim::pass::VehicleTag {
            first_axle: 9,
            class: "Sgns".into(),
        },
    ]);
    let est = estimate(bank_10_40(), &tagged, &EstimatorConfig::default()).unwrap();
    let spans: Vec<(usize, usize)> = est
        .vehicles
        .iter()
        .map(|v| (v.first_axle, v.axles))
        .collect();
    assert_eq!(spans, vec![(1, 8), (9, 4)]);
    assert_eq!(est.vehicles[0].class.as_deref(), Some("loco+wagon"));
    assert_eq!(
        est.vehicles[1].source,
        railwim::estimate::grouping::VehicleSource::Tag
    );
    assert!((est.vehicles[0].load_kn / gross(1, 8) - 1.0).abs() < 6e-4);
    assert_eq!(est.axles[7].vehicle, Some(1));
    assert_eq!(est.axles[8].vehicle, Some(2));
}
