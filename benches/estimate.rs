//! Estimator wall-time figures (a bench binary: `cargo bench --bench estimate`).
//!
//! Synthetic passes are superpositions of the bank's elementary functions (the linear
//! model the estimator fits), so any train length is cheap to make: the benchmark train's
//! 12 axles, and freight trains of 4-axle wagons with 100, 134 and 400 axles, at 20 m/s and
//! 1 kHz, over 9 and 2 measure points. For each, it prints the median wall time of:
//! - `default`: the station's method end to end (`estimate::estimate`: signals, filtered
//!   sparse columns, three banded fits with uncertainties and condition number, flags);
//! - `paper`: the paper's method end to end (dense QR, as shipped);
//! - `paper normal equations`: Eq. 27 as written, dense AᵀA·α = Aᵀb by Cholesky, for
//!   the N̂ fit only (assembly of the dense A included).
//!
//! Then the axles from the strain alone: the detection's cost per pass at 1 and 10 kHz,
//! and weighing on it end to end against weighing on the message; and the dynamic wheel
//! forces' cost at 10 kHz (#17).
//!
//! File reading is excluded throughout.

use std::time::Instant;

use railwim::estimate::assembly::{block_columns, block_signals, columns, point_signals, Rail};
use railwim::estimate::axles::{detect, weigh_from_strain};
use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::trajectory::{trajectories, Timing};
use railwim::estimate::{estimate, paper, EstimatorConfig, Method};
use railwim::model::measurement::{Butterworth2, FilterStart};
use railwim::pass::{Direction, PassRecording, Side, StrainChannel, TrainMessage};

const SPEED: f64 = 20.0;
const RATE: f64 = 1000.0;
const CUTOFF: f64 = 20.0;
const T0: u64 = 1_767_225_600_000_000_000;

/// Axle distances: the benchmark train, or `n` axles of 4-axle wagons.
fn distances(n: usize) -> Vec<f64> {
    if n == 12 {
        return vec![
            0.0, 2.15, 5.25, 7.4, 10.5, 12.65, 18.35, 27.35, 32.55, 34.35, 48.35, 50.15,
        ];
    }
    let wagon = [0.0, 1.8, 10.0, 11.8];
    (0..n)
        .map(|k| (k / 4) as f64 * 14.2 + wagon[k % 4])
        .collect()
}

/// A pass whose strain is the superposition of the bank's functions, filtered at CUTOFF.
fn synthetic(bank: &BasisBank, points: &[f64], n: usize) -> PassRecording {
    synthetic_at(bank, points, n, RATE, CUTOFF)
}

/// [`synthetic`] sampled at `rate`, Hz.
fn synthetic_at(
    bank: &BasisBank,
    points: &[f64],
    n: usize,
    rate: f64,
    cutoff: f64,
) -> PassRecording {
    let d = distances(n);
    let detector = points[0] - 5.3;
    let lead = 8.0;
    let span = d[d.len() - 1];
    let duration = (lead + (points[points.len() - 1] - points[0]) + span + 8.0) / SPEED;
    let samples = (duration * rate) as usize;
    let start_ns = T0;
    // The first axle passes the detector `t_det` after the recording starts.
    let t_det = (lead - (points[0] - detector)) / SPEED;
    let nf = bank.params.fictitious.load;
    let loads: Vec<f64> = (0..n)
        .map(|i| 40_000.0 + 5_000.0 * ((i * 7) % 5) as f64)
        .collect();
    let filter = Butterworth2::low_pass(cutoff, rate).expect("filter");
    let mut channels = Vec::new();
    for (pi, &p) in points.iter().enumerate() {
        let bp = bank
            .points
            .iter()
            .position(|b| (b - p).abs() < 1e-6)
            .expect("point in bank");
        let mut y = vec![0.0; samples];
        for (k, v) in y.iter_mut().enumerate() {
            let t = k as f64 / rate - t_det;
            for (i, di) in d.iter().enumerate() {
                let x = detector + SPEED * t - di;
                *v += loads[i] / nf * bank.eval(bp, SPEED, x - p).expect("in bank");
            }
        }
        let y = filter.apply(&y, FilterStart::SteadyState);
        for side in Side::BOTH {
            channels.push(StrainChannel {
                point: format!("m{}", pi + 1),
                position_m: p,
                side,
                sample_rate_hz: rate,
                start_ns,
                samples: y.clone(),
            });
        }
    }
    let first = start_ns + (t_det * 1e9) as u64;
    PassRecording {
        station: "bench".into(),
        pass_id: format!("synthetic-{n}"),
        channels,
        train: TrainMessage {
            train_id: "bench".into(),
            speed_mps: SPEED,
            direction: Direction::Up,
            reference_position_m: detector,
            first_axle_time_ns: first,
            axle_distances_m: d.clone(),
            axle_times_ns: Some(d.iter().map(|x| first + (x / SPEED * 1e9) as u64).collect()),
            axle_speeds_mps: Some(vec![SPEED; n]),
            vehicles: None,
            detectors: None,
        },
        truth: None,
    }
}

fn median(mut t: Vec<f64>) -> f64 {
    t.sort_by(f64::total_cmp);
    t[t.len() / 2]
}

/// Median and best wall time of `runs` calls, s.
fn times<F: FnMut()>(runs: usize, mut f: F) -> (f64, f64) {
    let t: Vec<f64> = (0..runs)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    let best = t.iter().cloned().fold(f64::INFINITY, f64::min);
    (median(t), best)
}

fn time<F: FnMut()>(runs: usize, f: F) -> f64 {
    times(runs, f).0
}

fn main() {
    let nine: Vec<f64> = (0..9).map(|k| 60.3 + 0.6 * k as f64).collect();
    let two = vec![60.3, 65.1];
    let started = Instant::now();
    let bank = BasisBank::build(
        &BasisParams {
            speed_min: 18.0,
            speed_max: 22.0,
            speeds: 5,
            ..BasisParams::default()
        },
        &nine,
        &|_| {},
    )
    .expect("bank");
    println!(
        "bank: 5 speeds × 9 points built in {:.1} s",
        started.elapsed().as_secs_f64()
    );
    let ours = EstimatorConfig {
        cutoff_hz: Some(CUTOFF),
        ..EstimatorConfig::default()
    };
    let paper_cfg = EstimatorConfig {
        method: Method::Paper,
        ..EstimatorConfig::default()
    };
    if std::env::args().any(|a| a == "--profile") {
        // For `perf record`: the 12-axle (or RAILWIM_PROFILE_AXLES), 9-point case, many times.
        let axles = std::env::var("RAILWIM_PROFILE_AXLES")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(12);
        let pass = synthetic(&bank, &nine, axles);
        let traj = trajectories(&pass.train, Timing::PerAxle).expect("axles");
        let q = 5; // 10 cm at 20 m/s and 1 kHz
        let signals = block_signals(point_signals(&bank, &pass).expect("signals"), q);
        let (cols, _) = block_columns(&bank, &signals, &traj, Some(CUTOFF), true).expect("columns");
        let total: usize = cols
            .segments
            .iter()
            .flatten()
            .flatten()
            .map(|s| s.values.len())
            .sum();
        println!("column rows {total}, kd {}", cols.kd);
        let t = time(200, || {
            block_columns(&bank, &signals, &traj, Some(CUTOFF), true).expect("columns");
        });
        let ts = time(200, || {
            block_signals(point_signals(&bank, &pass).expect("signals"), q);
        });
        let te = time(200, || {
            estimate(&bank, &pass, &ours).expect("estimate");
        });
        let cold = time(50, || {
            bank.chain.clear();
            estimate(&bank, &pass, &ours).expect("estimate");
        });
        println!(
            "columns with slopes {:.3} ms; signals {:.3} ms; whole estimate {:.3} ms, {:.3} ms with the chain functions made anew",
            t * 1e3,
            ts * 1e3,
            te * 1e3,
            cold * 1e3,
        );
        let iterations = std::env::var("RAILWIM_PROFILE_ITERATIONS")
            .ok()
            .and_then(|v| v.parse().ok())
            .unwrap_or(2000);
        for _ in 0..iterations {
            estimate(&bank, &pass, &ours).expect("estimate");
        }
        return;
    }
    println!("axles points   samples   default ms (best)  (max error %)   paper QR ms   paper normal-eq ms");
    for (n, points) in [
        (12, &nine),
        (12, &two),
        (100, &nine),
        (100, &two),
        (134, &nine),
        (134, &two),
        (400, &nine),
        (400, &two),
    ] {
        let pass = synthetic(&bank, points, n);
        let samples: usize = pass
            .channels
            .iter()
            .step_by(2)
            .map(|c| c.samples.len())
            .sum();
        let runs = if n <= 12 {
            50
        } else if n <= 134 {
            10
        } else {
            3
        };
        let mut err = 0.0_f64;
        let (t_default, t_best) = times(runs, || {
            let e = estimate(&bank, &pass, &ours).expect("estimate");
            let expect = |i: usize| 40_000.0 + 5_000.0 * ((i * 7) % 5) as f64;
            err = e
                .axles
                .iter()
                .enumerate()
                .map(|(i, a)| ((a.wheel_load_n - expect(i)) / expect(i)).abs())
                .fold(0.0, f64::max);
        });
        let dense_ok = n <= 134 || points.len() == 2;
        let (t_qr, t_ne) = if dense_ok {
            let qr = time(runs.min(3), || {
                estimate(&bank, &pass, &paper_cfg).expect("paper");
            });
            let ne = time(runs.min(3), || {
                let traj = trajectories(&pass.train, Timing::Constant).expect("axles");
                let signals = point_signals(&bank, &pass).expect("signals");
                let cols = columns(&bank, &signals, &traj).expect("columns");
                paper::solve_normal_dense(&cols, &signals, &[Rail::Mean]).expect("SPD");
            });
            (format!("{:>13.3}", qr * 1e3), format!("{:>20.3}", ne * 1e3))
        } else {
            ("      skipped".into(), "   skipped (2.3 GB A)".into())
        };
        println!(
            "{n:>5} {:>6} {samples:>9} {:>10.3} ({:.3})  ({:.4})  {t_qr} {t_ne}",
            points.len(),
            t_default * 1e3,
            t_best * 1e3,
            100.0 * err
        );
    }
    detection(&bank, &nine, &two, &ours);
    wheel_forces(&bank, &nine, &ours);
}

/// The dynamic-force step's cost (#17): weighing a 12-axle, 9-point pass at 10 kHz with
/// and without every wheel's force history.
fn wheel_forces(bank: &BasisBank, nine: &[f64], config: &EstimatorConfig) {
    use railwim::estimate::fit::estimate_wheel_forces;
    use railwim::estimate::wheel_force::WheelForceSpec;
    // A wheel-condition site: 10 kHz behind a 1.5 kHz chain.
    let config = &EstimatorConfig {
        cutoff_hz: Some(1500.0),
        ..config.clone()
    };
    let pass = synthetic_at(bank, nine, 12, 10_000.0, 1500.0);
    let spec = WheelForceSpec::default();
    estimate_wheel_forces(bank, &pass, config, &spec).expect("wheel forces");
    let (weigh, weigh_best) = times(10, || {
        estimate(bank, &pass, config).expect("estimate");
    });
    let (both, both_best) = times(10, || {
        estimate_wheel_forces(bank, &pass, config, &spec).expect("wheel forces");
    });
    println!(
        "wheel forces, 12 axles × 9 points at 10 kHz behind 1.5 kHz: weighing {:.1} ms (best {:.1}), with every wheel's force history {:.1} ms (best {:.1})",
        weigh * 1e3,
        weigh_best * 1e3,
        both * 1e3,
        both_best * 1e3
    );
}

/// Axles from the strain alone (`estimate::axles`): the detection's own cost per pass, and
/// weighing on it end to end, against weighing on the message.
fn detection(bank: &BasisBank, nine: &[f64], two: &[f64], config: &EstimatorConfig) {
    println!();
    println!("axles points  rate Hz  found  detect ms  weigh from strain ms  weigh on message ms");
    for (n, points, rate) in [
        (12, nine, 1000.0),
        (12, two, 1000.0),
        (12, nine, 10_000.0),
        (134, nine, 1000.0),
        (400, nine, 1000.0),
    ] {
        let pass = synthetic_at(bank, points, n, rate, CUTOFF);
        let runs = if n <= 12 { 20 } else { 3 };
        let mut found = 0;
        let t_detect = time(runs, || {
            found = detect(bank, &pass, config.cutoff_hz, &config.detection)
                .expect("detect")
                .axles
                .len();
        });
        let t_strain = time(runs, || {
            weigh_from_strain(bank, &pass, config).expect("weigh from strain");
        });
        let t_message = time(runs, || {
            estimate(bank, &pass, config).expect("estimate");
        });
        println!(
            "{n:>5} {:>6} {rate:>8} {found:>6} {:>10.3} {:>21.3} {:>20.3}",
            points.len(),
            t_detect * 1e3,
            t_strain * 1e3,
            t_message * 1e3
        );
    }
}
