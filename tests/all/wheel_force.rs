//! The dynamic wheel force from the strain (`railwim::estimate::wheel_force`, #17): the
//! benchmark train at 20 m/s over the wheel-condition site (nine points, 10 kHz behind a
//! 1.5 kHz low-pass), noise-free, with a 60 mm flat on the bogie wagon, against the true
//! contact force seen through the same chain, and against its round twin. (One test: the
//! two passes at 10 kHz are simulated once.)

use std::sync::OnceLock;

use railwim::estimate::fit::{estimate, estimate_wheel_forces};
use railwim::estimate::flat_map::{FlatMap, FlatMapSpec};
use railwim::estimate::out_of_round::line_at;
use railwim::estimate::wheel_force::{WheelForceEstimate, WheelForceSpec};
use railwim::estimate::EstimatorConfig;
use railwim::model::measurement::{Butterworth2, FilterStart};
use railwim::model::simulate::{simulate, SimulatedPass, SimulationSpec};
use railwim::model::tread::{Flat, FlatShape, WheelDefects};
use railwim::pass::{PassRecording, Side};

use crate::common::*;
use crate::estimate::bank_10_40;

/// The benchmark train at 20 m/s on the wheel-condition site, with (or without) a fresh
/// 60 mm flat on the left wheel of axle 10 (the bogie wagon's second).
fn pass(flat: bool) -> &'static SimulatedPass {
    static PASSES: [OnceLock<SimulatedPass>; 2] = [OnceLock::new(), OnceLock::new()];
    PASSES[flat as usize].get_or_init(|| {
        let mut train = benchmark_train();
        if flat {
            train.vehicles[2].defects = pass_defects();
        }
        clean_pass(&train)
    })
}

/// `train` at 20 m/s over the wheel-condition site, noise-free, with its wheel forces.
fn clean_pass(train: &railwim::model::vehicle::TrainSpec) -> SimulatedPass {
    let spec = SimulationSpec {
        speed: 20.0,
        rate: 10_000.0,
        cutoff: Some(1500.0),
        wheel_forces: Some(true),
        ..SimulationSpec::default()
    };
    simulate(train, &layout("wheel-condition"), &spec, &|_| {}).expect("simulation")
}

/// The fresh 60 mm flat on the bogie wagon's second axle, left, meeting the rail after a
/// quarter turn.
fn pass_defects() -> Vec<WheelDefects> {
    vec![WheelDefects {
        axle: 2,
        side: Side::Left,
        flats: vec![Flat {
            length_m: 0.06,
            depth_m: None,
            shape: FlatShape::Fresh,
            rounded_length_m: None,
            angle_deg: 90.0,
        }],
        polygon: Vec::new(),
    }]
}

/// The pass weighed and every wheel's force fitted, on `bank` with the site's chain.
fn wheel_forces(
    bank: &railwim::estimate::basis::BasisBank,
    rec: &PassRecording,
) -> (railwim::estimate::PassEstimate, Vec<WheelForceEstimate>) {
    estimate_wheel_forces(bank, rec, &config(), &WheelForceSpec::default()).expect("wheel forces")
}

fn config() -> EstimatorConfig {
    EstimatorConfig {
        cutoff_hz: Some(1500.0),
        ..EstimatorConfig::default()
    }
}

/// The true force of the estimate's wheel through the chain at each of its knots, and
/// its largest value at any sample over the knots' span.
fn truth_seen(p: &PassRecording, w: &WheelForceEstimate) -> (Vec<f64>, f64) {
    let truth = p.truth.as_ref().unwrap();
    let f = truth.wheel_forces.as_ref().unwrap();
    let wheel = f
        .wheels
        .iter()
        .find(|x| x.axle == w.axle && x.side == w.side)
        .unwrap();
    let chain = Butterworth2::low_pass(1500.0, f.sample_rate_hz).unwrap();
    let seen = chain.apply(&wheel.samples_n, FilterStart::SteadyState);
    // Truth sample k is at t0 + (first_sample + k)/rate; the estimate's times are after
    // the first axle passed the detector.
    let t_det = (p.train.first_axle_time_ns - truth.t0_ns) as f64 * 1e-9;
    let sample = |k: usize| {
        let t = t_det + w.start_s + k as f64 * w.step_s;
        (t * f.sample_rate_hz).round() as usize - wheel.first_sample
    };
    let at_knots = (0..w.forces_n.len()).map(|k| seen[sample(k)]).collect();
    let span = &seen[sample(0)..=sample(w.forces_n.len() - 1)];
    (
        at_knots,
        span.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
    )
}

#[test]
fn the_wheels_forces_follow_the_truth_and_the_flat_wheel_stands_out() {
    let (flat, round) = (pass(true), pass(false));
    let (est, wheels) = wheel_forces(bank_10_40(), &flat.recording);
    assert_eq!(wheels.len(), 24);
    let mut ratios = Vec::new();
    for w in &wheels {
        let (truth, peak) = truth_seen(&flat.recording, w);
        let rms = (w
            .forces_n
            .iter()
            .zip(&truth)
            .map(|(q, t)| (q - t).powi(2))
            .sum::<f64>()
            / truth.len() as f64)
            .sqrt();
        println!(
            "axle {:2} {:5}: peak {:6.1} kN against {:6.1} kN ({:+.2} %), ratio {:.3}, RMS error {:.2} kN ({:.2} % of static)",
            w.axle,
            format!("{:?}", w.side),
            w.peak_n / 1e3,
            peak / 1e3,
            100.0 * (w.peak_n / peak - 1.0),
            w.dynamic_ratio,
            rms / 1e3,
            100.0 * rms / w.static_n
        );
        let flat_wheel = w.axle == 10 && w.side == Side::Left;
        if flat_wheel {
            // The history follows the hammering (RMS error 8.9 % of the static load,
            // most of it at the landing, where the refit on the track's pulse answers
            // follows the spike: 92.5 kN against 99.4 kN, where the constant-load columns
            // alone gave 68.5 kN).
            assert!(rms < 0.15 * w.static_n, "flat wheel: RMS error {rms} N");
            assert!(
                (w.peak_n / peak - 1.0).abs() < 0.10,
                "flat wheel: peak {} N against {peak} N",
                w.peak_n
            );
        } else {
            // Measured: within 0.33 %, but 4.1 % for axle 9 left, the flat wheel's bogie
            // neighbour on its rail; RMS errors 0.26–0.60 % of the static load.
            assert!(
                (w.peak_n / peak - 1.0).abs() < 0.09,
                "axle {} {:?}",
                w.axle,
                w.side
            );
            assert!(
                rms < 0.012 * w.static_n,
                "axle {} {:?}: RMS {rms} N",
                w.axle,
                w.side
            );
        }
        ratios.push((w.dynamic_ratio, flat_wheel));
        if flat_wheel {
            println!(
                "flat wheel: impacts {:?}, repeat {:?}",
                w.impacts, w.repeat_m
            );
            // It strikes once a turn: 2πR = 2.890 m apart.
            assert!(w.impacts.len() >= 2);
            let repeat = w.repeat_m.expect("the impacts repeat");
            assert!(
                (repeat - std::f64::consts::TAU * 0.46).abs() < 0.05,
                "{repeat}"
            );
        } else {
            assert!(
                w.impacts.is_empty(),
                "axle {} {:?}: {:?}",
                w.axle,
                w.side,
                w.impacts
            );
        }
    }
    // The flat wheel's dynamic ratio stands out of every round wheel's.
    ratios.sort_by(|a, b| b.0.total_cmp(&a.0));
    assert!(
        ratios[0].1 && ratios[0].0 > 1.5 && ratios[1].0 < 1.1,
        "{ratios:?}"
    );
    // A flat does not bias the weighing (#17: within 1 % of the round twin).
    let twin = estimate(bank_10_40(), &round.recording, &config()).unwrap();
    let d = est.axles[9].left_n / twin.axles[9].left_n - 1.0;
    println!(
        "static load of the flat wheel against its round twin: {:+.3} %",
        100.0 * d
    );
    assert!(d.abs() < 0.01);
    // Without a flat, no wheel hammers.
    let (_, quiet) = wheel_forces(bank_10_40(), &round.recording);
    let worst = quiet.iter().map(|w| w.dynamic_ratio).fold(0.0, f64::max);
    println!("round twin: largest dynamic ratio {worst:.3}");
    assert!(worst < 1.01);
}

#[test]
fn estimate_gives_the_wheel_forces_on_a_wheel_condition_chain_and_refuses_a_weighing_chain() {
    let dir = tempfile::tempdir().unwrap();
    let path = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    bank_10_40()
        .save(std::path::Path::new(&path("bank.bin")))
        .unwrap();
    railwim::io::recording::write_pass(
        std::path::Path::new(&path("flat.mcap")),
        &pass(true).recording,
        &Default::default(),
    )
    .unwrap();
    let out = crate::cli::railwim(&[
        "estimate",
        &path("flat.mcap"),
        "--bank",
        &path("bank.bin"),
        "--cutoff",
        "1500",
        "--wheel-forces",
        "--json",
    ]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let wheels = json["wheel_forces"].as_array().expect("wheel_forces");
    assert_eq!(wheels.len(), 24);
    let hammering: Vec<(u64, &str)> = wheels
        .iter()
        .filter(|w| w["dynamic_ratio"].as_f64().unwrap() > 1.5)
        .map(|w| (w["axle"].as_u64().unwrap(), w["side"].as_str().unwrap()))
        .collect();
    assert_eq!(hammering, [(10, "left")]);
    assert!(json["wheel_condition"].get("flags").is_none(), "{json}");
    // Its message's speed 5 % high: checked against the strain by default, as a station
    // checks it, and the strain's axles weigh; with the check turned off, the wheel
    // condition is not assessed, and the advice is to check the message.
    railwim::io::recording::write_pass(
        std::path::Path::new(&path("fast.mcap")),
        &message_speed_off(&pass(true).recording, 1.05, false),
        &Default::default(),
    )
    .unwrap();
    std::fs::write(
        path("unchecked.toml"),
        "[estimator.detector]\nenabled = false\n\n\
         [basis]\nspeed_min = 10.0\nspeed_max = 40.0\nspeeds = 31\n",
    )
    .unwrap();
    let (fast_mcap, bank_bin) = (path("fast.mcap"), path("bank.bin"));
    let fast = |more: &[&str]| {
        let args = [
            &["estimate", &fast_mcap, "--bank", &bank_bin],
            &["--cutoff", "1500", "--wheel-forces", "--json"][..],
            more,
        ]
        .concat();
        let out = crate::cli::railwim(&args);
        let err = crate::cli::stderr(&out);
        assert!(out.status.success(), "{err}");
        let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        (json, err)
    };
    let (json, err) = fast(&[]);
    assert!(!err.contains("--check-detector"), "{err}");
    assert_eq!(
        json["estimate"]["detector_faults"][0]["fault"],
        "wrong-speed"
    );
    assert!(json["wheel_condition"].get("flags").is_none(), "{json}");
    let hammering: Vec<(u64, &str)> = json["wheel_forces"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|w| w["dynamic_ratio"].as_f64().unwrap() > 1.5)
        .map(|w| (w["axle"].as_u64().unwrap(), w["side"].as_str().unwrap()))
        .collect();
    assert_eq!(hammering, [(10, "left")]);
    let unchecked = path("unchecked.toml");
    let (json, err) = fast(&["--config", &unchecked]);
    let flags = &json["wheel_condition"]["flags"];
    assert_eq!(flags[0]["flag"], "not-assessed", "{flags}");
    assert!(
        err.contains("fast.mcap") && err.contains("--check-detector"),
        "{err}"
    );
    // The paper's weighing chain, 1 kHz behind 20 Hz, cannot show an impact: said so.
    let weighing = simulate(
        &benchmark_train(),
        &layout("two-point"),
        &SimulationSpec {
            speed: 20.0,
            cutoff: Some(20.0),
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap();
    railwim::io::recording::write_pass(
        std::path::Path::new(&path("weighing.mcap")),
        &weighing.recording,
        &Default::default(),
    )
    .unwrap();
    let out = crate::cli::railwim(&[
        "estimate",
        &path("weighing.mcap"),
        "--bank",
        &path("bank.bin"),
        "--cutoff",
        "20",
        "--wheel-forces",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("weighing.mcap")
            && err.contains("cannot be assessed on a 1000 Hz chain behind a 20 Hz low-pass"),
        "{err}"
    );
}

#[test]
fn under_the_table_6_noise_the_smoothing_rises_and_the_flat_wheel_still_stands_out() {
    // The same train and flat with the Table 6 disturbances at 10 kHz, two seeds: the
    // discrepancy principle smooths the histories until their residual is the noise's.
    let mut train = benchmark_train();
    train.vehicles[2].defects = pass_defects();
    for seed in [3, 4] {
        let sim = noisy_pass(&train, seed);
        let (_, wheels) = wheel_forces(bank_10_40(), &sim.recording);
        let is_flat = |w: &&WheelForceEstimate| w.axle == 10 && w.side == Side::Left;
        let flat = wheels.iter().find(is_flat).unwrap();
        let others = wheels
            .iter()
            .filter(|w| !is_flat(w))
            .map(|w| w.dynamic_ratio)
            .fold(0.0, f64::max);
        println!(
            "seed {seed}: the flat wheel's ratio {:.3} (peak {:.1} kN), every other wheel's at most {others:.3}",
            flat.dynamic_ratio,
            flat.peak_n / 1e3
        );
        // Measured: 1.887 and 1.786 against at most 1.039 and 1.059; the smoothing the
        // noise asks for takes the peak down to 71.4 and 67.6 kN (99.4 kN true through
        // the chain): a free history of 0.2 ms knots cannot be both sharp and quiet.
        assert!(
            flat.dynamic_ratio > 1.5,
            "seed {seed}: {}",
            flat.dynamic_ratio
        );
        assert!(others < 1.15, "seed {seed}: a round wheel's ratio {others}");
        // Its impacts are found, and no round wheel's.
        println!("  impacts {:?}, repeat {:?}", flat.impacts, flat.repeat_m);
        assert!(!flat.impacts.is_empty());
        let repeat = flat.repeat_m.expect("the impacts repeat");
        assert!(
            (repeat - std::f64::consts::TAU * 0.46).abs() < 0.05,
            "{repeat}"
        );
        assert!(wheels
            .iter()
            .filter(|w| !is_flat(w))
            .all(|w| w.impacts.is_empty()));
    }
}

#[test]
fn a_train_running_down_has_its_flat_wheel_found_on_the_train_s_own_side() {
    // The same train and flat running down (the wheel detector on the high side): the
    // train's left wheels are on the track's right rail.
    let mut train = benchmark_train();
    train.vehicles[2].defects = pass_defects();
    let mut site = layout("wheel-condition");
    site.detector_position = 70.0;
    let spec = SimulationSpec {
        speed: 20.0,
        rate: 10_000.0,
        cutoff: Some(1500.0),
        direction: railwim::pass::Direction::Down,
        ..SimulationSpec::default()
    };
    let sim = simulate(&train, &site, &spec, &|_| {}).expect("simulation");
    let (_, wheels) = wheel_forces(bank_10_40(), &sim.recording);
    assert_eq!(wheels.len(), 24);
    let hammering: Vec<(usize, Side)> = wheels
        .iter()
        .filter(|w| w.dynamic_ratio > 1.3)
        .map(|w| (w.axle, w.side))
        .collect();
    assert_eq!(hammering, [(10, Side::Left)]);
    let flat = wheels
        .iter()
        .find(|w| w.axle == 10 && w.side == Side::Left)
        .unwrap();
    println!(
        "running down: ratio {:.3}, impacts {:?}, repeat {:?}",
        flat.dynamic_ratio, flat.impacts, flat.repeat_m
    );
    assert!(flat.impacts.iter().all(|i| i.past_first_point_m > -0.5));
    let repeat = flat.repeat_m.expect("the impacts repeat");
    assert!(
        (repeat - std::f64::consts::TAU * 0.46).abs() < 0.05,
        "{repeat}"
    );
}

/// The track's answers to force pulses (by reciprocity, `model::impulse`) and the basis
/// bank's elementary functions (a fictitious vehicle rolling over the track) are two runs
/// of the model: the hats of a constant load N_f, summed along its travel, are the
/// elementary function. What they may differ by is the fictitious wheel's own dynamics
/// on its contact spring and the hats' 1 cm of travel each.
#[test]
fn the_pulse_answers_of_a_rolling_load_sum_to_its_elementary_function() {
    let bank = bank_10_40();
    let (rate, lead) = (10_000.0, 5);
    let table = railwim::estimate::pulse::pulse_table(bank, rate, None, lead).unwrap();
    let v = 20.0;
    let dt = 1.0 / rate;
    // The load passes the first point at t = 0.2 s, a hat every `lead` samples from 4 m
    // before it; compared from 2 m before to 8 m after, the start's transient gone.
    let (mut worst, mut peak) = (0.0f64, 0.0f64);
    for b in 1000..6000 {
        let mut sum = 0.0;
        for k in 1..1200 {
            let s0 = (k - 1) * lead;
            if b >= s0 {
                let xi = v * ((k * lead) as f64 * dt - 0.2);
                sum += table.at(0, xi, b - s0);
            }
        }
        let col = bank.eval(0, v, v * (b as f64 * dt - 0.2)).unwrap();
        worst = worst.max((sum - col).abs());
        peak = peak.max(col.abs());
    }
    println!("largest difference {worst:.3} µε against a peak of {peak:.3} µε");
    // Measured: 1.13 µε against 146.2 µε (0.78 %).
    assert!(worst < 0.02 * peak, "{worst} µε against {peak} µε");
}

/// A flat map over the speeds and loads of the flat-wagon tests (the shipped grid's
/// lengths at 10 mm, its speeds from 12.5 to 22.5 m/s, loaded wheels), on the test
/// bank's track: 75 runs of the model.
pub fn flat_map() -> std::sync::Arc<FlatMap> {
    static MAP: OnceLock<std::sync::Arc<FlatMap>> = OnceLock::new();
    MAP.get_or_init(|| {
        let spec = FlatMapSpec {
            lengths_mm: (1..=10).map(|k| 10.0 * k as f64).collect(),
            speeds: vec![12.5, 15.0, 17.5, 20.0, 22.5],
            static_loads_kn: vec![70.0, 95.0, 120.0],
            ..FlatMapSpec::default()
        };
        let p = &bank_10_40().params;
        std::sync::Arc::new(FlatMap::build(&spec, &p.track, &p.mesh).expect("flat map"))
    })
    .clone()
}

/// The demo's flat wagon (Sgns wheelsets, as the map's reference wagon) at 20 m/s with
/// a 60 mm flat on axle 11 left, a 40 mm one on axle 6 right and a 30 mm one on axle 8
/// right, under the Table 6 noise. (On the left rail, beside the 60 mm flat, the 30 mm one
/// is missed: there the first fit follows part of its strike and the scan finds z 4.8 at
/// its landing; docs/estimator.md.)
fn flat_wagon_pass(seed: u64) -> SimulatedPass {
    let mut train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    let mut forty = train.vehicles[2].defects[0].clone();
    (forty.axle, forty.side) = (2, Side::Right);
    forty.flats[0].length_m = 0.04;
    let mut thirty = forty.clone();
    (thirty.axle, thirty.side) = (4, Side::Right);
    thirty.flats[0].length_m = 0.03;
    thirty.flats[0].angle_deg = 340.0;
    train.vehicles[1].defects = vec![forty, thirty];
    noisy_pass(&train, seed)
}

/// `train` at 20 m/s over the wheel-condition site with the Table 6 noise of `seed`.
fn noisy_pass(train: &railwim::model::vehicle::TrainSpec, seed: u64) -> SimulatedPass {
    noisy_pass_at(train, 20.0, seed)
}

/// `train` at `speed` over the wheel-condition site with the Table 6 noise of `seed`.
fn noisy_pass_at(
    train: &railwim::model::vehicle::TrainSpec,
    speed: f64,
    seed: u64,
) -> SimulatedPass {
    let spec = SimulationSpec {
        speed,
        rate: 10_000.0,
        cutoff: Some(1500.0),
        noise: Some(Default::default()),
        seed,
        ..SimulationSpec::default()
    };
    simulate(train, &layout("wheel-condition"), &spec, &|_| {}).expect("simulation")
}

#[test]
fn a_flat_s_strike_is_no_local_misfit_of_the_weighing_where_the_force_history_explains_it() {
    // The demo's flat wagon as the demo runs it (16 m/s, noise seed 4): the weighing's
    // static model leaves the 60 mm flat's second strike in its residual at m8 (ratio 3.3
    // against the limit 2.5), which flagged every demo pass of the wagon `unreliable`
    // though its loads stand. With the force histories the strike is the flat's.
    let train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    let sim = noisy_pass_at(&train, 16.0, 4);
    let bank = bank_10_40().clone();
    bank.flats.set(flat_map());
    let misfit = |e: &railwim::estimate::PassEstimate| {
        e.flags
            .iter()
            .filter(|f| matches!(f, railwim::estimate::Flag::LocalMisfit { .. }))
            .count()
    };
    let weighed = estimate(&bank, &sim.recording, &config()).expect("weighing");
    assert_eq!(misfit(&weighed), 1, "{:?}", weighed.flags);
    let (est, wheels) = wheel_forces(&bank, &sim.recording);
    assert_eq!(misfit(&est), 0, "{:?}", est.flags);
    let m = est
        .impact_misfits
        .first()
        .expect("the strike's misfit kept apart");
    assert_eq!((m.axle, m.side), (11, Side::Left), "{m:?}");
    println!("explained: {m:?}");
    let flat = wheels.iter().find(|w| (w.axle, w.side) == (11, Side::Left));
    assert!(flat.and_then(|w| w.flat).is_some(), "{flat:?}");
    // A fault elsewhere in the pass, fainter than the strike's stretch but over the limit
    // (both of m1's channels 2.9 µε high for 0.125 s, 2 m of travel, a second in), stays
    // the pass's flag.
    let mut faulty = sim.recording.clone();
    for c in faulty.channels.iter_mut().filter(|c| c.point == "m1") {
        c.samples[10_000..11_250].iter_mut().for_each(|v| *v += 2.9);
    }
    let (est, _) = wheel_forces(&bank, &faulty);
    let points: Vec<&str> = est
        .flags
        .iter()
        .filter_map(|f| match f {
            railwim::estimate::Flag::LocalMisfit { point, ratio, .. } => {
                println!("flag at {point}: ratio {ratio:.2}");
                Some(point.as_str())
            }
            _ => None,
        })
        .collect();
    assert_eq!(points, ["m1"], "{:?}", est.flags);
    assert_eq!(est.impact_misfits.len(), 1, "{:?}", est.impact_misfits);
    // A message without the last axle: the strain's twelve are weighed, their forces
    // fitted on them, and the strike is the flat's there too.
    let mut short = sim.recording.clone();
    short.train.axle_distances_m.pop();
    if let Some(v) = &mut short.train.axle_times_ns {
        v.pop();
    }
    if let Some(v) = &mut short.train.axle_speeds_mps {
        v.pop();
    }
    let spec = WheelForceSpec::default();
    let c = railwim::estimate::detector::weigh_checked_on(&bank, &short, &config(), Some(&spec))
        .expect("weighed on the strain's axles");
    assert_eq!(c.train.axle_distances_m.len(), 12);
    assert!(
        c.estimate.detector_faults.iter().any(|f| matches!(
            f,
            railwim::estimate::detector::DetectorFault::MissingAxle { axle: 12, .. }
        )),
        "{:?}",
        c.estimate.detector_faults
    );
    assert_eq!(misfit(&c.estimate), 0, "{:?}", c.estimate.flags);
    let m = c
        .estimate
        .impact_misfits
        .first()
        .expect("the strike's misfit");
    assert_eq!((m.axle, m.side), (11, Side::Left), "{m:?}");
    let wheels = c.wheels.expect("asked").expect("fitted");
    let flat = wheels.iter().find(|w| (w.axle, w.side) == (11, Side::Left));
    assert!(flat.and_then(|w| w.flat).is_some(), "{flat:?}");
}

#[test]
fn on_the_flat_map_a_flat_has_its_length_and_its_peak_under_noise() {
    // The map's fit at the landings the scan finds. Measured on seeds 1 and 2: 60 mm came
    // out at 61.2 and 60.0 mm, 40 mm at 39.8 and 39.7 mm, 30 mm at 30.0 and 31.9 mm (each
    // ±2.0–2.5 mm with the map's own 2 mm), the peaks within 2.8 % of the truth through
    // the chain (+1.3, −1.3, +0.2, +0.8, −1.8, +2.8 %), where the free refit was 15–30 %
    // low; no round wheel had a flat.
    let map = flat_map();
    let bank = bank_10_40().clone();
    bank.flats.set(map);
    for seed in [1, 2] {
        let sim = flat_wagon_pass(seed);
        let (_, wheels) = wheel_forces(&bank, &sim.recording);
        for w in &wheels {
            let truth = match (w.axle, w.side) {
                (11, Side::Left) => Some(60.0),
                (6, Side::Right) => Some(40.0),
                (8, Side::Right) => Some(30.0),
                _ => None,
            };
            let (_, peak) = truth_seen(&sim.recording, w);
            println!(
                "seed {seed}, axle {:2} {:5}: flat {:?}, peak {:.1} kN against {:.1} kN ({:+.1} %)",
                w.axle,
                format!("{:?}", w.side),
                w.flat.map(|f| (f.length_mm, f.length_u_mm, f.impacts)),
                w.peak_n / 1e3,
                peak / 1e3,
                100.0 * (w.peak_n / peak - 1.0)
            );
            let Some(mm) = truth else {
                assert!(w.flat.is_none(), "a round wheel has no flat: {w:?}");
                continue;
            };
            let f = w.flat.expect("the flat is measured");
            assert!((f.length_mm - mm).abs() < 5.0, "{f:?} against {mm} mm");
            // The uncertainty says how far off it may be.
            assert!((f.length_mm - mm).abs() < 2.5 * f.length_u_mm, "{f:?}");
            assert!(!f.outside_map && f.impacts >= 1, "{f:?}");
            assert!(
                (w.peak_n / peak - 1.0).abs() < 0.07,
                "peak {} N against {peak} N",
                w.peak_n
            );
        }
    }
}

#[test]
fn noise_free_a_flat_is_measured_and_round_wheels_have_none() {
    // Noise-free, the strain models' own misfit is all the noise there is. Before a
    // landing had to explain more strain than that misfit can (`flat::MODELS_AGREE`), a
    // flat of a few mm took part of it and round wheels got flats: here the 60 mm flat's
    // bogie neighbour a 13.3 mm one (on the shipped map at 22 m/s, 4 of this train's 24
    // wheels 5.0 mm, every wheel of freight-32 6.5–10.2 mm). Measured: the 60 mm flat
    // found by its two strikes (48.5 mm: this wagon is not the map's, and its wheel's
    // load lies off this map's grid), no other flat.
    let bank = bank_10_40().clone();
    bank.flats.set(flat_map());
    for with_flat in [false, true] {
        let (_, wheels) = wheel_forces(&bank, &pass(with_flat).recording);
        for w in &wheels {
            let flat_wheel = with_flat && (w.axle, w.side) == (10, Side::Left);
            println!(
                "flat {with_flat}, axle {:2} {:?}: {:?}",
                w.axle, w.side, w.flat
            );
            if !flat_wheel {
                assert!(w.flat.is_none(), "a round wheel has no flat: {w:?}");
                continue;
            }
            let f = w.flat.expect("the flat is found");
            assert!(f.impacts >= 2, "{f:?}");
        }
    }
}

#[test]
fn a_flat_longer_than_the_map_s_longest_is_reported_as_at_least_that_long() {
    // The 60 mm flat on a map that stops at 30 mm: the map cannot tell how much longer it
    // is than its longest, and says so, where it once read "30 ± 2 mm" as any other.
    let spec = FlatMapSpec {
        lengths_mm: vec![10.0, 20.0, 30.0],
        speeds: vec![17.5, 20.0, 22.5],
        static_loads_kn: vec![70.0, 95.0, 120.0],
        ..FlatMapSpec::default()
    };
    let bank = bank_10_40().clone();
    let p = &bank.params;
    bank.flats.set(std::sync::Arc::new(
        FlatMap::build(&spec, &p.track, &p.mesh).expect("flat map"),
    ));
    let (_, wheels) = wheel_forces(&bank, &pass(true).recording);
    let flat = wheels
        .iter()
        .find(|w| (w.axle, w.side) == (10, Side::Left))
        .and_then(|w| w.flat)
        .expect("the flat is found");
    println!("{flat:?}");
    // (This wagon's wheel load lies off the map's grid: `outside_map` as well.)
    assert!(flat.beyond_map, "{flat:?}");
    assert!((flat.length_mm - 30.0).abs() < 0.02, "{flat:?}");
}

#[test]
fn noise_free_a_long_flat_s_bogie_neighbour_has_no_flat_and_its_own_force() {
    // The flat wagon loaded, an 80 mm flat on axle 11 left at 20 m/s, noise-free. Through
    // the rail and the bogie, axle 12 left, 1.8 m behind, shows a strike 10.8 ms after
    // the flat's (this test's map gave it a 25.7 mm flat, the shipped map 26.0 mm at 1/390
    // of the flat's significance: beyond the 10 ms the echoes were once given). A landing's echo
    // reaches as far as its strike acts: L/V before and after its peak, and the ringing
    // the map's cells keep.
    let bank = bank_10_40().clone();
    bank.flats.set(flat_map());
    let mut train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    train.vehicles[2].defects[0].flats[0].length_m = 0.08;
    let sim = clean_pass(&train);
    let (_, wheels) = wheel_forces(&bank, &sim.recording);
    assert_eq!(wheels.len(), 24);
    for w in &wheels {
        let (_, truth) = truth_seen(&sim.recording, w);
        println!(
            "axle {:2} {:5}: {:?}, peak {:.1} kN against {:.1} kN",
            w.axle,
            format!("{:?}", w.side),
            w.flat,
            w.peak_n / 1e3,
            truth / 1e3
        );
        if (w.axle, w.side) != (11, Side::Left) {
            assert!(w.flat.is_none(), "a round wheel has no flat: {w:?}");
        }
    }
    let at = |axle: usize| {
        let w = wheels
            .iter()
            .find(|w| (w.axle, w.side) == (axle, Side::Left));
        w.expect("the wheel's estimate")
    };
    let f = at(11).flat.expect("the 80 mm flat is found");
    assert!(f.impacts >= 2 && !f.outside_map, "{f:?}");
    assert!((f.length_mm - 80.0).abs() < 4.0, "{f:?}");
    // Nor a smear of the strike in its force: where no spike of its own held the flat's
    // first strike, its first history did (118.5 kN against a true 99.7 kN, +18.8 %,
    // dynamic ratio 1.21); it is refitted as a line there too (+1.4 %).
    let (_, truth) = truth_seen(&sim.recording, at(12));
    let off = at(12).peak_n / truth - 1.0;
    println!("axle 12 left: peak {off:+.4} of its truth");
    assert!(off.abs() < 0.04, "{off}");
}

#[test]
fn a_strong_flat_leaves_its_bogie_neighbour_its_own_force() {
    // The flat wagon empty at 5 m/s, an 80 mm flat on axle 11 left: the first fit smears
    // its strikes over axle 12, 1.8 m behind, and a free refit there took what the map's
    // form left of the strike for axle 12's own impact: 55.6 kN, 2.24 × static, a wheel
    // alarm (the campaign's one false alarm on the 5–40 m/s grid, seed 2). Refitted as a
    // line beside the strike: 26.7 against 25.5 kN through the chain (+4.8 %); every
    // round wheel's peak within +9.4 % of its truth (the noise's on the empty wagon).
    let spec = FlatMapSpec {
        lengths_mm: (1..=10).map(|k| 10.0 * k as f64).collect(),
        speeds: vec![5.0, 7.5],
        static_loads_kn: vec![20.0, 45.0],
        ..FlatMapSpec::default()
    };
    let bank = railwim::estimate::basis::BasisBank::build(
        &railwim::estimate::basis::BasisParams {
            speed_min: 4.0,
            speed_max: 6.0,
            speeds: 3,
            ..Default::default()
        },
        &layout("wheel-condition").positions(),
        &|_| {},
    )
    .expect("bank");
    let p = &bank.params;
    let map = FlatMap::build(&spec, &p.track, &p.mesh).expect("flat map");
    bank.flats.set(std::sync::Arc::new(map));
    let mut train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    train.vehicles[2].defects[0].flats[0].length_m = 0.08;
    for v in &mut train.vehicles {
        if let Some(payload) = v.payload.as_mut() {
            payload.mass = 0.0;
        }
    }
    let sim = noisy_pass_at(&train, 5.0, 2);
    let (_, wheels) = wheel_forces(&bank, &sim.recording);
    for w in &wheels {
        let (_, peak) = truth_seen(&sim.recording, w);
        println!(
            "axle {:2} {:5}: flat {:?}, peak {:.1} kN against {:.1} kN ({:+.1} %), ratio {:.2}",
            w.axle,
            format!("{:?}", w.side),
            w.flat.map(|f| (f.length_mm, f.length_u_mm)),
            w.peak_n / 1e3,
            peak / 1e3,
            100.0 * (w.peak_n / peak - 1.0),
            w.dynamic_ratio
        );
        if (w.axle, w.side) == (11, Side::Left) {
            let f = w.flat.expect("the flat is measured");
            assert!((f.length_mm - 80.0).abs() < 10.0, "{f:?}");
            continue;
        }
        assert!(w.flat.is_none(), "a round wheel has no flat: {w:?}");
        assert!(
            (w.peak_n / peak - 1.0).abs() < 0.2,
            "axle {} {:?}: peak {} N against {peak} N",
            w.axle,
            w.side,
            w.peak_n
        );
    }
}

/// The out-of-round fixture's pass at 20 m/s on the wheel-condition site: noise-free, or
/// under the Table 6 noise of `seed`.
fn out_of_round_pass(seed: Option<u64>) -> SimulatedPass {
    let train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/out-of-round.toml")).unwrap();
    match seed {
        Some(seed) => noisy_pass(&train, seed),
        None => {
            let spec = SimulationSpec {
                speed: 20.0,
                rate: 10_000.0,
                cutoff: Some(1500.0),
                ..SimulationSpec::default()
            };
            simulate(&train, &layout("wheel-condition"), &spec, &|_| {}).expect("simulation")
        }
    }
}

#[test]
fn an_out_of_round_wheel_has_its_order_wavelength_and_amplitude_and_round_ones_none() {
    // The polygonal wagon's first wheelset, right: order 8 at 0.1 mm (and order 2 at
    // 0.05 mm, whose force is a few hundred N) on a 0.46 m wheel. Measured: the line at
    // 0.362 and 0.361 m, 11.69 kN noise-free and 11.63 kN under noise, against 11.82 kN in
    // the true force through the chain fitted alike (−1.1 %, −1.6 %); the history alone
    // gave 11.09 and 10.52 kN. No other wheel has a line (the bogie neighbour's echo of
    // the line, about 1 kN, is under the 2 % share).
    for seed in [None, Some(1)] {
        let sim = out_of_round_pass(seed);
        let (_, wheels) = wheel_forces(bank_10_40(), &sim.recording);
        assert_eq!(wheels.len(), 24);
        let truth = sim.recording.truth.as_ref().unwrap();
        for w in &wheels {
            let polygonal = w.axle == 9 && w.side == Side::Right;
            let Some(o) = w.out_of_round else {
                assert!(
                    !polygonal,
                    "seed {seed:?}: the polygonal wheel has no line: {w:?}"
                );
                continue;
            };
            assert!(
                polygonal,
                "seed {seed:?}: a round wheel has a line: {o:?} on {w:?}"
            );
            let radius = truth.axles[w.axle - 1]
                .wheel_radius_m
                .expect("the wheel radius");
            let wavelength = std::f64::consts::TAU * radius / 8.0;
            // The truth's line at the estimate's knots, fitted on the wheel's travel.
            let (seen, _) = truth_seen(&sim.recording, w);
            let xs: Vec<f64> = (0..seen.len())
                .map(|k| 20.0 * k as f64 * w.step_s)
                .collect();
            let true_n = line_at(&xs, &seen, o.wavelength_m).unwrap();
            println!(
                "seed {seed:?}: order {} at {:.4} m ({:.4} m), {:.0} Hz, {:.2} ± {:.2} kN against {:.2} kN ({:+.2} %), Δχ² {:.0}",
                o.order,
                o.wavelength_m,
                wavelength,
                o.frequency_hz,
                o.amplitude_n / 1e3,
                o.amplitude_u_n / 1e3,
                true_n / 1e3,
                100.0 * (o.amplitude_n / true_n - 1.0),
                o.significance
            );
            assert_eq!(o.order, 8, "{o:?}");
            assert!((o.wavelength_m / wavelength - 1.0).abs() < 0.01, "{o:?}");
            assert!((o.frequency_hz - 20.0 / wavelength).abs() < 0.6, "{o:?}");
            assert!(
                (o.amplitude_n / true_n - 1.0).abs() < 0.04,
                "{o:?} against {true_n} N"
            );
        }
        let found = wheels.iter().filter(|w| w.out_of_round.is_some()).count();
        assert_eq!(found, 1, "seed {seed:?}: the polygonal wheel's line");
    }
}

/// The channel of `rec` nearest impact `imp` of a wheel on rail `rail` (the train running
/// up), and the sample nearest it in time.
fn at_impact(
    rec: &PassRecording,
    rail: Side,
    imp: &railwim::estimate::wheel_force::Impact,
) -> (usize, usize) {
    let first = rec
        .channels
        .iter()
        .map(|c| c.position_m)
        .fold(f64::INFINITY, f64::min);
    let at = first + imp.past_first_point_m;
    let (c, ch) = rec
        .channels
        .iter()
        .enumerate()
        .filter(|(_, c)| c.side == rail)
        .min_by(|a, b| {
            (a.1.position_m - at)
                .abs()
                .total_cmp(&(b.1.position_m - at).abs())
        })
        .unwrap();
    let t = rec.train.first_axle_time_ns as f64 + imp.time_s * 1e9 - ch.start_ns as f64;
    (c, (t * 1e-9 * ch.sample_rate_hz).round() as usize)
}

#[test]
fn an_impact_clipped_by_its_amplifier_is_flagged_and_the_same_pass_unclipped_is_not() {
    // The demo's flat wagon (16 m/s, noise seed 4) with a 100 mm flat 20° on, whose
    // second strike lands over m8 (64.53 m): its strain there, 3 ms after the force's
    // peak, some 390–404 µε, passes every other wheel's at m8 (the locomotive's 254 µε).
    // m8 held halfway between, as an amplifier at the end of its range holds it: the
    // station's report names m8, left; the same pass unclipped has no such flag.
    use railwim::station::wheels::{assess, WheelFlag, STRIKE_STRAIN_S};
    let mut train =
        railwim::model::vehicle::TrainSpec::load(&fixture("trains/flat-wagon.toml")).unwrap();
    let flat = &mut train.vehicles[2].defects[0].flats[0];
    (flat.length_m, flat.angle_deg) = (0.1, flat.angle_deg - 20.0);
    let sim = noisy_pass_at(&train, 16.0, 4);
    assert_eq!(sim.recording.train.direction, railwim::pass::Direction::Up);
    let bank = bank_10_40().clone();
    bank.flats.set(flat_map());
    let spec = WheelForceSpec::default();
    let min = config().min_wheel_load_n;
    let saturated = |rec: &PassRecording| {
        let (estimate, wheels) = wheel_forces(&bank, rec);
        let mut c = railwim::estimate::detector::Checked {
            estimate,
            fits: Vec::new(),
            train: rec.train.clone(),
            wheels: Some(Ok(wheels)),
            verified: true,
        };
        let (wheels, r) = assess(rec, &mut c, &spec, min);
        // Each wheel's flags: (axle, side, point, rail) of a clipped impact.
        let flags: Vec<(usize, Side, String, Side)> = r
            .wheels
            .iter()
            .flat_map(|w| {
                w.flags.iter().filter_map(|f| match f {
                    WheelFlag::ImpactSaturated { point, rail } => {
                        Some((w.axle, w.side, point.clone(), *rail))
                    }
                    _ => None,
                })
            })
            .collect();
        (flags, wheels)
    };
    let (none, wheels) = saturated(&sim.recording);
    assert!(none.is_empty(), "{none:?}");
    let flat = wheels
        .iter()
        .find(|w| (w.axle, w.side) == (11, Side::Left))
        .unwrap();
    let strike = flat.impacts.last().expect("the flat's impacts");
    let (c, k) = at_impact(&sim.recording, Side::Left, strike);
    let mut clipped = sim.recording.clone();
    let rate = clipped.channels[c].sample_rate_hz;
    let samples = &mut clipped.channels[c].samples;
    // The strike's extreme where the report looks, against the channel's own elsewhere.
    let near = k - (1e-3 * rate).ceil() as usize..k + (STRIKE_STRAIN_S * rate).ceil() as usize + 1;
    let peak = samples[near.clone()]
        .iter()
        .copied()
        .max_by(|a, b| a.abs().total_cmp(&b.abs()))
        .unwrap();
    // The amplifier's range halfway between the channel's extreme elsewhere (the other
    // wheels' static strain) and the strike's.
    let elsewhere = samples
        .iter()
        .enumerate()
        .filter(|(j, _)| !near.contains(j))
        .map(|(_, &v)| v * peak.signum())
        .fold(f64::NEG_INFINITY, f64::max);
    assert!(
        peak.abs() > elsewhere,
        "the strike ({peak:.1} µε) is the channel's extreme ({elsewhere:.1} elsewhere)"
    );
    let cap = 0.5 * (peak + elsewhere * peak.signum());
    let beyond = |v: f64| if cap > 0.0 { v > cap } else { v < cap };
    let held = samples.iter().filter(|&&v| beyond(v)).count();
    assert!(held >= 3, "{held} samples beyond {cap:.1} µε");
    samples
        .iter_mut()
        .for_each(|v| *v = if cap > 0.0 { v.min(cap) } else { v.max(cap) });
    println!("channel {c} held at {cap:.1} µε for {held} samples");
    let (flags, _) = saturated(&clipped);
    let ch = &clipped.channels[c];
    assert_eq!(ch.point, "m8");
    assert_eq!(
        flags,
        [(11, Side::Left, ch.point.clone(), Side::Left)],
        "{flags:?}"
    );
}

/// `rec` with its message's speed `factor` times the train's, and with `spacing`, its
/// axle distances too (as a detector that measures the axles' times right and the speed
/// wrong gives them); the detector's axle times and speeds dropped.
fn message_speed_off(rec: &PassRecording, factor: f64, spacing: bool) -> PassRecording {
    let mut off = rec.clone();
    off.train.speed_mps *= factor;
    if spacing {
        off.train
            .axle_distances_m
            .iter_mut()
            .for_each(|d| *d *= factor);
    }
    off.train.axle_times_ns = None;
    off.train.axle_speeds_mps = None;
    off.train.detectors = None;
    off
}

/// The wheels whose dynamic ratio is over 1.5 in `report`, and which of them it assesses.
fn hammering(report: &railwim::station::wheels::WheelConditionReport) -> Vec<(usize, Side)> {
    report
        .wheels
        .iter()
        .filter(|w| w.dynamic_ratio > 1.5 && w.assessed())
        .map(|w| (w.axle, w.side))
        .collect()
}

/// `rec` with axle `k` (from 1) left out of its message.
fn without_axle(rec: &PassRecording, k: usize) -> PassRecording {
    let mut short = rec.clone();
    let t = &mut short.train;
    t.axle_distances_m.remove(k - 1);
    if let Some(v) = &mut t.axle_times_ns {
        v.remove(k - 1);
    }
    if let Some(v) = &mut t.axle_speeds_mps {
        v.remove(k - 1);
    }
    if k == 1 {
        let d0 = t.axle_distances_m[0];
        t.axle_distances_m.iter_mut().for_each(|d| *d -= d0);
    }
    t.detectors = None;
    short
}

#[test]
fn a_wrong_axle_message_gives_no_wheel_condition_and_checked_the_strain_s_axles_do() {
    use railwim::estimate::detector::weigh_checked_on;
    use railwim::estimate::PassEstimate;
    use railwim::station::alarms::{Alarm, AlarmConfig};
    use railwim::station::wheels::{assess, WheelConditionReport};
    let bank = bank_10_40();
    let rec = &pass(true).recording;
    let spec = WheelForceSpec::default();
    let assessed = |rec: &PassRecording, check: bool| {
        let mut config = config();
        config.detector.enabled = check;
        let mut c = weigh_checked_on(bank, rec, &config, Some(&spec)).expect("weighed");
        let (_, report) = assess(rec, &mut c, &spec, config.min_wheel_load_n);
        (c.estimate, report)
    };
    // The site's levels, the dynamic ratio's warning at 1.5 (the flat's is about 2).
    let levels = AlarmConfig {
        dynamic_ratio_warning: 1.5,
        ..AlarmConfig::default()
    };
    let wheel_alarms = |report: &WheelConditionReport| -> Vec<usize> {
        levels
            .check_wheels(report)
            .iter()
            .filter_map(|a| match a {
                Alarm::WheelImpact { axle, .. }
                | Alarm::WheelDynamicRatio { axle, .. }
                | Alarm::WheelFlat { axle, .. } => Some(*axle),
                _ => None,
            })
            .collect()
    };
    // Checked, each wrong message leaves the flat wheel alone hammering, assessed, with
    // its alarm.
    let right = |(est, report): (PassEstimate, WheelConditionReport), fault: &str| {
        let faults = format!("{:?}", est.detector_faults);
        assert!(faults.starts_with(&format!("[{fault}")), "{faults}");
        assert!(report.assessed(), "{:?}", report.flags);
        assert_eq!(hammering(&report), [(10, Side::Left)], "{faults}");
        assert_eq!(wheel_alarms(&report), [10], "{faults}");
    };
    // Unchecked, a pass whose weighing bears a wrong message's marks is not assessed, no
    // flat or out-of-round line given, no wheel alarm raised.
    let refused = |(est, report): (PassEstimate, WheelConditionReport)| {
        println!("as it is: {:?}\n  {:?}", est.flags, report.flags);
        assert!(!report.assessed(), "{:?}", est.flags);
        assert!(report
            .wheels
            .iter()
            .all(|w| w.flat.is_none() && w.out_of_round.is_none()));
        assert_eq!(wheel_alarms(&report), Vec::<usize>::new());
        report
    };
    // The message's speed 5 % high, its axle distances kept: weighed on as it is, the fit
    // cannot follow the strain (residual 88 % of the signal: poor-fit), every wheel but
    // one hammering. Checked, 2 of 12 axles match where the message puts them, but all
    // at the strain's speed: a wrong speed (not another train), and the strain's axles
    // weigh.
    let fast = message_speed_off(rec, 1.05, false);
    refused(assessed(&fast, false));
    right(assessed(&fast, true), "WrongSpeed");
    // A detector that times the axles right and gets the speed 1 % high gives the
    // distances 1 % long too: the axles match, and the speed is wrong. Weighed on as it
    // is, axle 6 was put 74 mm from where the strain puts it (detector-mismatch) and six
    // round wheels hammered, under the poor-fit limit. Checked, a wrong speed.
    let off = message_speed_off(rec, 1.01, true);
    refused(assessed(&off, false));
    right(assessed(&off, true), "WrongSpeed");
    // Within the wheel forces' tolerance (0.25 % off), weighed on the message.
    let (est, report) = assessed(&message_speed_off(rec, 1.0025, true), true);
    assert_eq!(est.axle_source, railwim::estimate::AxleSource::Message);
    right((est, report), "");
    // A speed no train has: a wrong speed, and the strain's axles weigh.
    let mut backwards = rec.clone();
    backwards.train.speed_mps = -20.0;
    (
        backwards.train.axle_times_ns,
        backwards.train.axle_speeds_mps,
    ) = (None, None);
    right(assessed(&backwards, true), "WrongSpeed");
    // The flat wheel's axle left out: as it is, its strike and its load are the others';
    // checked, the strain has the axle the message misses.
    let short = without_axle(rec, 10);
    refused(assessed(&short, false));
    right(assessed(&short, true), "MissingAxle");
    // A phantom axle 6 m behind the last: as it is, a loadless axle, and its wheels are
    // not assessed on their own too (their dynamic ratio would be a ratio of noise).
    let mut phantom = rec.clone();
    let last = *phantom.train.axle_distances_m.last().unwrap();
    phantom.train.axle_distances_m.push(last + 6.0);
    let spacing_ns = (6.0 / phantom.train.speed_mps * 1e9) as u64;
    if let Some(t) = &mut phantom.train.axle_times_ns {
        t.push(t.last().unwrap() + spacing_ns);
    }
    if let Some(v) = &mut phantom.train.axle_speeds_mps {
        v.push(*v.last().unwrap());
    }
    phantom.train.detectors = None;
    let report = refused(assessed(&phantom, false));
    let ghosts: Vec<_> = report.wheels.iter().filter(|w| w.axle == 13).collect();
    println!("phantom wheels: {ghosts:?}");
    assert!(!ghosts.is_empty());
    assert!(ghosts.iter().all(|w| !w.assessed()));
    right(assessed(&phantom, true), "PhantomAxle");
}
