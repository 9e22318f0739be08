//! Whole simulated passes (`railwim::model::simulate`): recording round trip,
//! reproducibility, the measurement chain's statistics, the train message, unbalanced
//! loads, the shape of the strain signals and the rejection of bad settings.
//!
//! Simulations are expensive, so the passes shared by several tests are computed once
//! (`OnceLock`); the whole file runs six: clean, noisy, filtered+noisy (twice) with seed 1,
//! filtered+noisy with seed 2, and an unbalanced bogie wagon.

use std::sync::OnceLock;

use railwim::io::recording::{read_pass, write_pass, WriteOptions};
use railwim::model::measurement::Disturbances;
use railwim::model::simulate::{simulate, SimulatedPass, SimulationSpec, DEFAULT_T0_NS};
use railwim::model::vehicle::{Train, TrainSpec};
use railwim::model::ModelError;
use railwim::pass::{PassRecording, Side};

use crate::common::*;

/// Table 4: axle positions of the benchmark train with the first axle at 52.15 m.
const TABLE4_POSITIONS: [f64; 12] = [
    52.15, 50.0, 46.9, 44.75, 41.65, 39.5, 33.8, 24.8, 19.6, 17.8, 3.8, 2.0,
];
/// Table 4: static wheel loads of the locomotive, the two-axle wagon and the bogie wagon.
const TABLE4_LOADS: [f64; 3] = [86655.0, 39240.0, 38013.75];

fn spec(cutoff: Option<f64>, noise: bool, seed: u64) -> SimulationSpec {
    SimulationSpec {
        speed: 40.0,
        cutoff,
        noise: noise.then(Disturbances::default),
        seed,
        ..SimulationSpec::default()
    }
}

fn run_benchmark(spec: &SimulationSpec) -> SimulatedPass {
    simulate(&benchmark_train(), &layout("two-point"), spec, &|_| {}).expect("simulation")
}

/// Benchmark at 40 m/s, no filter, no noise.
fn clean_pass() -> &'static SimulatedPass {
    static P: OnceLock<SimulatedPass> = OnceLock::new();
    P.get_or_init(|| run_benchmark(&spec(None, false, 1)))
}

/// Benchmark at 40 m/s, no filter, Table 6 noise.
fn noisy_pass() -> &'static SimulatedPass {
    static P: OnceLock<SimulatedPass> = OnceLock::new();
    P.get_or_init(|| run_benchmark(&spec(None, true, 1)))
}

/// Benchmark at 40 m/s, 20 Hz filter, Table 6 noise, seed 1.
fn filtered_pass() -> &'static SimulatedPass {
    static P: OnceLock<SimulatedPass> = OnceLock::new();
    P.get_or_init(|| run_benchmark(&spec(Some(20.0), true, 1)))
}

fn max_of(x: &[f64]) -> f64 {
    x.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
}

fn min_of(x: &[f64]) -> f64 {
    x.iter().cloned().fold(f64::INFINITY, f64::min)
}

fn channel<'a>(rec: &'a PassRecording, point: &str, side: Side) -> &'a [f64] {
    &rec.channel(point, side)
        .unwrap_or_else(|| panic!("no channel {point} {side}"))
        .samples
}

#[test]
fn recording_layout_of_a_simulated_pass() {
    let sim = clean_pass();
    let rec = &sim.recording;
    let order: Vec<(&str, Side)> = rec
        .channels
        .iter()
        .map(|c| (c.point.as_str(), c.side))
        .collect();
    assert_eq!(
        order,
        [
            ("m1", Side::Left),
            ("m1", Side::Right),
            ("m2", Side::Left),
            ("m2", Side::Right)
        ]
    );
    let n = rec.channels[0].samples.len();
    assert!(n > 1000, "{n} samples");
    for c in &rec.channels {
        assert_eq!(c.samples.len(), n);
        assert_eq!(c.sample_rate_hz, 1000.0);
        assert_eq!(c.start_ns, DEFAULT_T0_NS);
        assert!(c.samples.iter().all(|v| v.is_finite()));
    }
    assert_eq!(rec.channel("m1", Side::Left).unwrap().position_m, 60.3);
    assert_eq!(rec.channel("m2", Side::Right).unwrap().position_m, 65.1);
    // No filter, no noise: the recording is the clean signal.
    assert_eq!(sim.clean.len(), 4);
    for (c, clean) in rec.channels.iter().zip(&sim.clean) {
        assert_eq!(&c.samples, clean);
    }
    // The run lasts until the last axle (2.0 m at t = 0) is 2.4 m past the last point.
    let duration = (n - 1) as f64 / 1000.0;
    let want = (65.1 + 2.4 - 2.0) / 40.0;
    assert!(
        (duration - want).abs() <= 1.5e-3,
        "{duration} s simulated, want {want} s"
    );
}

#[test]
fn round_trip_through_mcap_is_bit_identical() {
    let sim = filtered_pass();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pass.mcap");
    write_pass(&path, &sim.recording, &WriteOptions::default()).expect("write");
    let back = read_pass(&path).expect("read");
    assert!(back == sim.recording, "read-back recording differs");
    // Bit-identical, not merely equal (== would accept -0.0 for 0.0).
    for (a, b) in back.channels.iter().zip(&sim.recording.channels) {
        let bits = |c: &[f64]| c.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&a.samples), bits(&b.samples), "{} {}", a.point, a.side);
    }
    let bits = |c: &[f64]| c.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
    assert_eq!(
        bits(&back.train.axle_distances_m),
        bits(&sim.recording.train.axle_distances_m)
    );
}

#[test]
fn same_seed_reproduces_and_other_seed_changes_only_the_noise() {
    let a = filtered_pass();
    let again = run_benchmark(&spec(Some(20.0), true, 1));
    assert!(
        again.recording == a.recording,
        "same spec and seed: recordings differ"
    );
    assert_eq!(again.clean, a.clean);

    let other = run_benchmark(&spec(Some(20.0), true, 2));
    assert_eq!(other.clean, a.clean, "clean signals depend on the seed");
    for (c, d) in other.recording.channels.iter().zip(&a.recording.channels) {
        assert_eq!((c.point.as_str(), c.side), (d.point.as_str(), d.side));
        let same = c
            .samples
            .iter()
            .zip(&d.samples)
            .filter(|(x, y)| x == y)
            .count();
        assert!(
            same < c.samples.len() / 100,
            "{} {}: {same} of {} samples unchanged by another seed",
            c.point,
            c.side,
            c.samples.len()
        );
    }
    assert_ne!(
        other.recording.train.axle_distances_m, a.recording.train.axle_distances_m,
        "axle-position errors do not depend on the seed"
    );
    assert_eq!(
        other.recording.truth.as_ref().unwrap().axles,
        a.recording.truth.as_ref().unwrap().axles
    );
}

#[test]
fn strain_noise_statistics() {
    let sim = noisy_pass();
    let d = Disturbances::default();
    let (mean, amp) = (d.strain_mean * 1e6, d.strain_amplitude * 1e6); // µε
    let mut noises = Vec::new();
    for (c, clean) in sim.recording.channels.iter().zip(&sim.clean) {
        let e: Vec<f64> = c.samples.iter().zip(clean).map(|(r, s)| r - s).collect();
        let n = e.len() as f64;
        let m = e.iter().sum::<f64>() / n;
        let se = amp / 12f64.sqrt() / n.sqrt();
        assert!(
            (m - mean).abs() < 4.0 * se,
            "{} {}: noise mean {m} µε, want {mean} ± {:.3} (4 s.e.)",
            c.point,
            c.side,
            4.0 * se
        );
        let (lo, hi) = (min_of(&e), max_of(&e));
        let slack = 1e-9;
        assert!(
            lo >= mean - 0.5 * amp - slack && hi <= mean + 0.5 * amp + slack,
            "{} {}: noise spans [{lo}, {hi}] µε, outside {mean} ± {}",
            c.point,
            c.side,
            0.5 * amp
        );
        // It really is spread over the interval.
        assert!(
            hi - lo > 0.9 * amp,
            "{} {}: span {}",
            c.point,
            c.side,
            hi - lo
        );
        noises.push(e);
    }
    // Channels: m1 left, m1 right, m2 left, m2 right; each has its own stream.
    for (i, a) in noises.iter().enumerate() {
        for (j, b) in noises[..i].iter().enumerate() {
            assert_ne!(a, b, "channels {i} and {j} share their noise");
        }
    }
    // The clean signals of the two rails are the same (symmetric train).
    assert_eq!(sim.clean[0], sim.clean[1]);
}

#[test]
fn axle_position_errors_and_truth_loads() {
    let sim = noisy_pass();
    let rec = &sim.recording;
    let truth = rec.truth.as_ref().expect("truth");
    let train = Train::build(&benchmark_train()).unwrap();
    assert_eq!(truth.axles.len(), 12);
    assert_eq!(rec.train.axle_count(), 12);
    assert_eq!(rec.train.axle_distances_m[0], 0.0);
    let mut max_err: f64 = 0.0;
    for (k, (measured, axle)) in rec
        .train
        .axle_distances_m
        .iter()
        .zip(&train.axles)
        .enumerate()
    {
        let err = measured - axle.behind_first;
        assert!(
            err.abs() <= 0.01 + 1e-12,
            "axle {k}: measured {measured} m behind the first, true {} m",
            axle.behind_first
        );
        max_err = max_err.max(err.abs());
        // The truth carries the true positions, not the disturbed ones.
        let x = truth.axles[k].initial_position_m;
        assert!((x - TABLE4_POSITIONS[k]).abs() < 1e-9, "axle {k} at {x}");
    }
    assert!(max_err > 0.0, "no axle-position errors applied");
    // Per-axle speeds are the constant speed.
    for &v in rec.train.axle_speeds_mps.as_ref().unwrap() {
        assert_eq!(v, 40.0);
    }

    let vehicle_of_axle = [0, 0, 0, 0, 0, 0, 1, 1, 2, 2, 2, 2];
    for (k, a) in truth.axles.iter().enumerate() {
        let v = vehicle_of_axle[k];
        assert_eq!(a.vehicle, v, "axle {k}");
        let want = TABLE4_LOADS[v];
        assert!(
            rel_err(a.left_n, want) < 1e-9,
            "axle {k}: left {}",
            a.left_n
        );
        assert!(
            rel_err(a.right_n, want) < 1e-9,
            "axle {k}: right {}",
            a.right_n
        );
        assert!(rel_err(a.mean_wheel_load_n(), want) < 1e-9);
    }
    assert_eq!(truth.speed_mps, 40.0);
    assert_eq!(truth.acceleration_mps2, 0.0);
    assert_eq!(truth.t0_ns, DEFAULT_T0_NS);
}

#[test]
fn train_message_matches_table_4_without_noise() {
    let rec = &clean_pass().recording;
    let msg = &rec.train;
    assert_eq!(msg.speed_mps, 40.0);
    assert_eq!(msg.reference_position_m, 55.0);
    assert_eq!(msg.axle_count(), 12);
    for (k, (&d, &x)) in msg
        .axle_distances_m
        .iter()
        .zip(&TABLE4_POSITIONS)
        .enumerate()
    {
        let want = 52.15 - x;
        assert!(
            (d - want).abs() < 1e-9,
            "axle {k}: {d} m behind the first, Table 4 gives {want} m"
        );
    }
    let times = msg.axle_times_ns.as_ref().expect("axle times");
    assert_eq!(times.len(), 12);
    assert_eq!(times[0], msg.first_axle_time_ns);
    assert!(
        times.windows(2).all(|w| w[1] > w[0]),
        "axle times do not increase: {times:?}"
    );
    // Coarsely (1 µs): axle k passes the detector at (55 − x_k) / 40 s.
    for (k, (&t, &x)) in times.iter().zip(&TABLE4_POSITIONS).enumerate() {
        let want = DEFAULT_T0_NS as f64 + (55.0 - x) / 40.0 * 1e9;
        assert!((t as f64 - want).abs() < 1e3, "axle {k}: {t}, want {want}");
    }
}

#[test]
fn train_message_times_are_exact_to_the_nanosecond() {
    let msg = &clean_pass().recording.train;
    // The first axle starts at 52.15 m and reaches the detector at 55.0 m after 2.85 / 40 s.
    let want_first = DEFAULT_T0_NS + ((55.0 - 52.15) / 40.0 * 1e9_f64).round() as u64;
    let got = msg.first_axle_time_ns;
    let times = msg.axle_times_ns.as_ref().expect("axle times");
    let mut off = Vec::new();
    for (k, (&t, &x)) in times.iter().zip(&TABLE4_POSITIONS).enumerate() {
        let want = DEFAULT_T0_NS as i128 + ((55.0 - x) / 40.0 * 1e9).round() as i128;
        off.push((k, t as i128 - want));
    }
    assert!(
        got.abs_diff(want_first) <= 1 && off.iter().all(|(_, d)| d.abs() <= 1),
        "first_axle_time_ns = {got}, want {want_first} (off by {} ns); \
         axle_times_ns off by (axle, ns): {off:?}",
        got as i128 - want_first as i128
    );
}

#[test]
fn strain_is_tension_with_a_plausible_peak_and_quiet_start() {
    let rec = &clean_pass().recording;
    for c in &rec.channels {
        // Tension dominates; the compression lobes of a beam on an elastic foundation
        // (about −0.2 of a wheel's peak either side of it, more between bogie wheels)
        // stay well below the peaks.
        let (hi, lo) = (max_of(&c.samples), min_of(&c.samples));
        assert!(
            hi > 0.0 && hi > 1.5 * lo.abs(),
            "{} {}: range [{lo}, {hi}] µε",
            c.point,
            c.side
        );
        // Tension under every wheel as it crosses the point.
        let at = c.position_m;
        for (k, &x) in TABLE4_POSITIONS.iter().enumerate() {
            let i = ((at - x) / 40.0 * 1000.0).round() as usize;
            assert!(
                c.samples[i] > 20.0,
                "{} {}: {} µε with axle {k} over the point (t = {} s)",
                c.point,
                c.side,
                c.samples[i],
                i as f64 / 1000.0
            );
        }
        assert!(
            c.samples[0].abs() < 2.0,
            "{} {}: {} µε at t = 0 with the first axle 8.15 m away",
            c.point,
            c.side,
            c.samples[0]
        );
    }
    let m1 = channel(rec, "m1", Side::Left);
    let peak = max_of(m1);
    assert!(
        (130.0..=190.0).contains(&peak),
        "m1 peak {peak} µε outside 130..190"
    );
    // The locomotive's first wheel reaches m1 at (60.3 − 52.15) / 40 ≈ 0.204 s: the signal
    // rises then, not before.
    let k_arrive = ((60.3 - 52.15) / 40.0 * 1000.0) as usize;
    let before = max_of(&m1[..k_arrive - 60]);
    assert!(
        before < 0.2 * peak,
        "{before} µε well before the first axle"
    );
    assert!(
        m1[k_arrive] > 0.3 * peak,
        "{} µε under the first axle",
        m1[k_arrive]
    );
    // The heavy locomotive (first 6 axles, past m1 by ≈ 0.53 s) strains more than the
    // wagons behind it.
    let split = ((60.3 - 39.5 + 1.0) / 40.0 * 1000.0) as usize;
    assert!(max_of(&m1[split..]) < 0.7 * peak);
}

#[test]
fn unbalanced_bogie_wagon_loads_the_left_rail_more() {
    let toml = r#"
name = "unbalanced"
description = "benchmark bogie wagon with 60 % of its load on the left rail"

[vehicle_types.bogie_wagon]
body_mass = 18600.0
body_inertia = 480000.0
wheelset_mass = 1800.0
wheel_radius = 0.46
primary = { stiffness = 780000.0, damping = 3000.0 }
front_overhang = 2.6
rear_overhang = 2.0
[vehicle_types.bogie_wagon.bogies]
mass = 2600.0
inertia = 1500.0
wheelbase = 1.8
centres = [7.9, -7.9]
secondary = { stiffness = 235000.0, damping = 18000.0 }

[[vehicles]]
type = "bogie_wagon"
id = "w1"
left_share = 0.6
"#;
    let train = TrainSpec::from_toml_str(toml, "<unbalanced>").expect("train");
    let sim =
        simulate(&train, &layout("two-point"), &spec(None, false, 1), &|_| {}).expect("simulation");
    let rec = &sim.recording;
    let truth = rec.truth.as_ref().unwrap();
    assert_eq!(truth.axles.len(), 4);
    for (k, a) in truth.axles.iter().enumerate() {
        let share = a.left_n / (a.left_n + a.right_n);
        assert!((share - 0.6).abs() < 1e-12, "axle {k}: left share {share}");
        assert!(
            rel_err(a.mean_wheel_load_n(), 38013.75) < 1e-9,
            "axle {k}: mean wheel load {}",
            a.mean_wheel_load_n()
        );
    }
    for point in ["m1", "m2"] {
        let l = max_of(channel(rec, point, Side::Left));
        let r = max_of(channel(rec, point, Side::Right));
        let ratio = l / r;
        assert!(
            (1.4..=1.6).contains(&ratio),
            "{point}: left peak {l} µε, right {r} µε, ratio {ratio}"
        );
        println!("{point}: left peak {l:.3} µε, right {r:.3} µε, ratio {ratio:.4}");
    }
}

fn setting_error(spec: &SimulationSpec) -> &'static str {
    match simulate(&benchmark_train(), &layout("two-point"), spec, &|_| {}) {
        Err(ModelError::Setting { field, .. }) => field,
        Err(ModelError::Track(railwim::model::track::TrackError::Invalid { field, .. })) => field,
        Err(e) => panic!("expected a setting error, got {e}"),
        Ok(_) => panic!("simulation accepted {spec:?}"),
    }
}

#[test]
fn bad_settings_are_errors() {
    let base = spec(None, false, 1);
    let cases: Vec<(&str, SimulationSpec, &str)> = vec![
        (
            "speed 0",
            SimulationSpec {
                speed: 0.0,
                ..base.clone()
            },
            "speed",
        ),
        (
            "NaN speed",
            SimulationSpec {
                speed: f64::NAN,
                ..base.clone()
            },
            "speed",
        ),
        (
            "negative speed",
            SimulationSpec {
                speed: -40.0,
                ..base.clone()
            },
            "speed",
        ),
        (
            "negative rate",
            SimulationSpec {
                rate: -1000.0,
                ..base.clone()
            },
            "rate",
        ),
        (
            "a speed so low the run would never end",
            SimulationSpec {
                speed: 1e-300,
                ..base.clone()
            },
            "duration",
        ),
        (
            "a step so short the run would never end",
            SimulationSpec {
                dt_max: 1e-300,
                ..base.clone()
            },
            "duration",
        ),
        (
            "a start position far off any real track",
            SimulationSpec {
                first_axle: Some(-1e20),
                ..base.clone()
            },
            "sleepers",
        ),
        (
            "a gauge mesh too fine for memory",
            SimulationSpec {
                mesh: railwim::model::track::MeshParams {
                    fine: 1e-12,
                    ..Default::default()
                },
                ..base.clone()
            },
            "mesh.fine",
        ),
        (
            "cutoff at Nyquist",
            SimulationSpec {
                cutoff: Some(500.0),
                ..base.clone()
            },
            "cutoff",
        ),
        (
            "cutoff above Nyquist",
            SimulationSpec {
                cutoff: Some(800.0),
                ..base.clone()
            },
            "cutoff",
        ),
        (
            "zero cutoff",
            SimulationSpec {
                cutoff: Some(0.0),
                ..base.clone()
            },
            "cutoff",
        ),
        (
            "train stops before passing",
            SimulationSpec {
                accel: -50.0,
                ..base.clone()
            },
            "accel",
        ),
        (
            "infinite accel",
            SimulationSpec {
                accel: f64::INFINITY,
                ..base.clone()
            },
            "accel",
        ),
    ];
    for (label, s, field) in cases {
        assert_eq!(setting_error(&s), field, "{label}");
    }
    // The message names the setting.
    let e = simulate(
        &benchmark_train(),
        &layout("two-point"),
        &SimulationSpec { speed: 0.0, ..base },
        &|_| {},
    )
    .unwrap_err();
    assert!(e.to_string().contains("speed"), "{e}");
}
