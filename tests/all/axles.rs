//! Axles, speeds and spacings from the strain alone (no wheel detector), and the loads
//! weighed on them against the loads weighed on the message.

use railwim::estimate::axles::{detect, weigh_from_strain};
use railwim::estimate::detector::{weigh_checked, DetectorFault};
use railwim::estimate::{estimate, AxleSource, EstimatorConfig, Flag, PassEstimate};
use railwim::model::measurement::Disturbances;
use railwim::model::simulate::{simulate, simulate_clean, SimulatedPass, SimulationSpec};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::{PassRecording, TrainMessage};

use crate::common::*;
use crate::estimate::bank_10_40;

/// Largest relative error of N̂ against the truth.
fn e_max(est: &PassEstimate, pass: &PassRecording) -> f64 {
    let t = pass.truth.as_ref().unwrap();
    est.axles
        .iter()
        .zip(&t.axles)
        .map(|(a, t)| (a.wheel_load_n / t.mean_wheel_load_n() - 1.0).abs())
        .fold(0.0, f64::max)
}

fn case(train: &TrainSpec, layout_name: &str, speed: f64, accel: f64, seed: u64) -> SimulatedPass {
    simulate(
        train,
        &layout(layout_name),
        &SimulationSpec {
            speed,
            accel,
            cutoff: Some(20.0),
            noise: Some(Disturbances::default()),
            seed,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .expect("simulate")
}

/// One cell: the detection against the truth, the loads against the message's.
struct Cell {
    name: String,
    axles: usize,
    count_error: i64,
    /// Worst error of a gap between consecutive axles, m: from the strain alone, and
    /// with the message (the detector's gaps as the strain refined them).
    gap_error_m: f64,
    gap_error_message_m: f64,
    speed_error: f64,
    e_message: f64,
    e_strain: f64,
}

fn run_cell(name: String, sim: &SimulatedPass, config: &EstimatorConfig) -> Cell {
    let rec = &sim.recording;
    let t = rec.truth.as_ref().unwrap();
    let with_msg = estimate(bank_10_40(), rec, config).unwrap();
    let (est, _, found) = weigh_from_strain(bank_10_40(), rec, config).unwrap();
    assert_eq!(est.axle_source, AxleSource::Strain);
    assert!(
        matches!(est.flags.last(), Some(Flag::AxlesFromStrain { least_confidence }) if *least_confidence > 0.5),
        "{name}: {:?}",
        est.flags
    );
    let count_error = est.axles.len() as i64 - t.axles.len() as i64;
    // The gaps an estimate puts between consecutive axles, against the truth's.
    let gap_error = |est: &PassEstimate| {
        est.axles
            .windows(2)
            .zip(t.axles.windows(2))
            .map(|(a, b)| {
                let found = a[1].distance_m - a[0].distance_m;
                let truth = (b[0].initial_position_m - b[1].initial_position_m).abs();
                (found - truth).abs()
            })
            .fold(0.0, f64::max)
    };
    let (gap_error_m, e_strain) = if count_error == 0 {
        (gap_error(&est), e_max(&est, rec))
    } else {
        (f64::NAN, f64::NAN)
    };
    // The first axle's true speed when it reached the middle of the station.
    let tm = (found.message.first_axle_time_ns as i128 - t.t0_ns as i128) as f64 * 1e-9;
    let v_true = t.speed_mps + t.acceleration_mps2 * tm;
    Cell {
        name,
        axles: t.axles.len(),
        count_error,
        gap_error_m,
        gap_error_message_m: gap_error(&with_msg),
        speed_error: est.speed_mps / v_true - 1.0,
        e_message: e_max(&with_msg, rec),
        e_strain,
    }
}

/// A freight fixture (`trains/<name>.toml`) cut to at most two wagons of each of its
/// kinds, to keep the simulation short: freight-50 (loaded, unbalanced, part-loaded,
/// empty next to loaded, overloaded) to 12 vehicles, 48 axles.
fn freight_cut(name: &str) -> TrainSpec {
    let mut freight = TrainSpec::load(&fixture(&format!("trains/{name}.toml"))).unwrap();
    for v in &mut freight.vehicles {
        v.count = v.count.min(2);
    }
    freight
}

#[test]
fn the_strain_alone_finds_every_axle_its_speed_and_spacing_and_weighs_the_train() {
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let bench = benchmark_train();
    let mut cells = Vec::new();
    for (layout_name, speeds) in [
        ("nine-point", &[11.0, 20.0, 30.0, 39.0][..]),
        ("two-point", &[20.0, 39.0][..]),
    ] {
        for (k, &speed) in speeds.iter().enumerate() {
            let sim = case(&bench, layout_name, speed, 0.0, 1 + k as u64);
            cells.push(run_cell(
                format!("{layout_name} {speed} m/s"),
                &sim,
                &config,
            ));
        }
        let sim = case(&bench, layout_name, 16.0, -0.6, 7);
        cells.push(run_cell(
            format!("{layout_name} braking 16 m/s −0.6 m/s²"),
            &sim,
            &config,
        ));
    }
    let sim = case(&freight_cut("freight-50"), "nine-point", 20.0, 0.0, 4);
    cells.push(run_cell(
        "nine-point freight-50, cut, 20 m/s".into(),
        &sim,
        &config,
    ));
    println!("| cell | axles | found − true | worst gap error, strain (message) | speed error | e_max message | e_max strain |");
    println!("|---|---|---|---|---|---|---|");
    for c in &cells {
        println!(
            "| {} | {} | {:+} | {:.1} mm ({:.1} mm) | {:+.3} % | {:.3} % | {:.3} % |",
            c.name,
            c.axles,
            c.count_error,
            1e3 * c.gap_error_m,
            1e3 * c.gap_error_message_m,
            100.0 * c.speed_error,
            100.0 * c.e_message,
            100.0 * c.e_strain
        );
    }
    let total: usize = cells.iter().map(|c| c.axles).sum();
    println!("{total} axles in {} cells", cells.len());
    for c in &cells {
        assert_eq!(c.count_error, 0, "{}: axles found − true", c.name);
        assert!(
            c.speed_error.abs() < 2e-3,
            "{}: speed off by {:.3} %",
            c.name,
            100.0 * c.speed_error
        );
        // Within 1 cm on nine points, or within twice what the strain makes of the
        // detector's own gaps (the light wagons' arrivals are as noisy either way).
        if c.name.starts_with("nine-point") {
            assert!(
                c.gap_error_m < 0.01f64.max(2.0 * c.gap_error_message_m),
                "{}: a gap off by {:.1} mm ({:.1} mm with the message)",
                c.name,
                1e3 * c.gap_error_m,
                1e3 * c.gap_error_message_m
            );
        }
        assert!(
            c.e_strain <= 1.5 * c.e_message,
            "{}: {:.3} % without the message, {:.3} % with it",
            c.name,
            100.0 * c.e_strain,
            100.0 * c.e_message
        );
    }
}

#[test]
fn on_two_points_a_mixed_freight_train_s_back_is_read_on_the_same_axles_at_both() {
    // The freight-32 fixture cut to two wagons of each kind (loaded, part-loaded, empty):
    // its empty wagons' axles peak near a quarter of the loaded ones', where each point
    // reads the train's back. Before the points' strain was aligned, the two points read
    // it on different axles, and at 30 m/s behind the 20 Hz chain the strain gave 21 axles
    // of 30, flagged `points-disagree` (`railwim estimate --axles-from-strain`; the whole
    // fixture was refused at 30 and 40 m/s: "front and back run in different
    // directions"). Measured: 30 of 30 axles, the speed within 2.1·10⁻⁴, the worst wheel
    // load 3.5 % off the truth (3.4 % weighed on the message).
    let freight = freight_cut("freight-32");
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let sim = case(&freight, "two-point", 30.0, 0.0, 3);
    let cell = run_cell("two-point freight-32, cut, 30 m/s".into(), &sim, &config);
    println!(
        "{} axles, count error {}, speed error {:+.2e}, e_strain {:.4}, e_message {:.4}",
        cell.axles, cell.count_error, cell.speed_error, cell.e_strain, cell.e_message
    );
    assert_eq!(cell.count_error, 0, "{} axles", cell.axles);
    assert!(cell.speed_error.abs() < 5e-4, "{}", cell.speed_error);
    assert!(
        cell.e_strain < 2.0 * cell.e_message.max(0.01),
        "{}",
        cell.e_strain
    );
}

#[test]
fn a_heavy_axle_s_side_lobes_are_no_axles_to_the_detection() {
    // The filter's side lobes about 3 m either side of a heavy axle, where the rail lifts:
    // ahead of the locomotive's bogies and beside the loaded wagons', some stood above the
    // detection's levels, with the strain under them in tension by 5–7 % of what an axle
    // with that filter output gives. They were weighed, carried no load and were dropped;
    // now the peaks hold the axles alone.
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let bench = benchmark_train();
    let freight = freight_cut("freight-50");
    for (name, train, speed, seed) in [
        ("benchmark", &bench, 15.0, 1),
        ("benchmark", &bench, 30.0, 2),
        ("freight-50, cut", &freight, 20.0, 4),
    ] {
        let sim = case(train, "nine-point", speed, 0.0, seed);
        let t = sim.recording.truth.as_ref().unwrap();
        let found = detect(
            bank_10_40(),
            &sim.recording,
            config.cutoff_hz,
            &config.detection,
        )
        .unwrap();
        assert_eq!(
            found.axles.len(),
            t.axles.len(),
            "{name} at {speed} m/s: peaks found against axles"
        );
        // Each peak is its axle: off by 0.15–0.23 m here, within the check's 0.4 m match.
        let d = &found.message.axle_distances_m;
        let first = t.axles[0].initial_position_m;
        let worst = t
            .axles
            .iter()
            .zip(d)
            .map(|(a, d)| (d - (first - a.initial_position_m).abs()).abs())
            .fold(0.0, f64::max);
        println!("{name} at {speed} m/s: worst distance off by {worst:.3} m");
        assert!(
            worst < config.detector.match_tolerance_m,
            "{name} at {speed} m/s: a distance off by {worst:.3} m"
        );
    }
}

/// The message less axle `k` (0-based).
fn without_axle(msg: &TrainMessage, k: usize) -> TrainMessage {
    let mut m = msg.clone();
    m.axle_distances_m.remove(k);
    if let Some(t) = &mut m.axle_times_ns {
        t.remove(k);
    }
    if let Some(v) = &mut m.axle_speeds_mps {
        v.remove(k);
    }
    m
}

/// The message with an axle `d` metres behind the first that the train does not have.
fn with_phantom(msg: &TrainMessage, d: f64) -> TrainMessage {
    let mut m = msg.clone();
    let k = m.axle_distances_m.iter().position(|&x| x > d).unwrap();
    m.axle_distances_m.insert(k, d);
    if let Some(t) = &mut m.axle_times_ns {
        let at = m.first_axle_time_ns + (d / m.speed_mps * 1e9) as u64;
        t.insert(k, at);
    }
    if let Some(v) = &mut m.axle_speeds_mps {
        v.insert(k, m.speed_mps);
    }
    m
}

#[test]
fn a_message_that_disagrees_with_the_strain_raises_its_detector_fault_and_the_strain_weighs_the_pass(
) {
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    let sim = case(&benchmark_train(), "nine-point", 20.0, 0.0, 5);
    let rec = &sim.recording;
    let clean = estimate(bank_10_40(), rec, &config).unwrap();
    let e_clean = e_max(&clean, rec);
    // The true message agrees: weighed on it, as the plain estimate is.
    let (est, _) = weigh_checked(bank_10_40(), rec, &config).unwrap();
    assert!(est.detector_faults.is_empty(), "{:?}", est.detector_faults);
    assert_eq!(est.axle_source, AxleSource::Message);
    assert_eq!(est, clean);
    // A filter set too coarse to see the light wagons' axles (half the largest peak) does
    // not make phantoms of them: on the message they carry load, so the message stands.
    let blunt = EstimatorConfig {
        detection: railwim::estimate::axles::DetectionConfig {
            min_relative_peak: 0.5,
            ..config.detection.clone()
        },
        ..config.clone()
    };
    let (est, _) = weigh_checked(bank_10_40(), rec, &blunt).unwrap();
    assert!(est.detector_faults.is_empty(), "{:?}", est.detector_faults);
    assert_eq!(est.axle_source, AxleSource::Message);
    assert_eq!(est, estimate(bank_10_40(), rec, &blunt).unwrap());
    // A braking train's true message agrees too: its detector speed is not its speed at
    // the station, and the check compares the two at the station.
    let braking = case(&benchmark_train(), "nine-point", 16.0, -0.6, 8);
    let (est, _) = weigh_checked(bank_10_40(), &braking.recording, &config).unwrap();
    assert!(est.detector_faults.is_empty(), "{:?}", est.detector_faults);
    assert_eq!(est.axle_source, AxleSource::Message);
    let mut faster = rec.train.clone();
    faster.speed_mps *= 1.03;
    faster.axle_speeds_mps = faster
        .axle_speeds_mps
        .map(|v| v.iter().map(|s| s * 1.03).collect());
    let mut freight = TrainSpec::load(&fixture("trains/freight-50.toml")).unwrap();
    freight.vehicles.truncate(3);
    freight.vehicles[1].count = 2;
    let other = case(&freight, "nine-point", 20.0, 0.0, 6).recording.train;
    let cases: Vec<(&str, TrainMessage, DetectorFault)> = vec![
        (
            "axle 7 missing",
            without_axle(&rec.train, 6),
            DetectorFault::MissingAxle {
                axle: 7,
                distance_m: 0.0,
            },
        ),
        (
            "a phantom axle at 30 m",
            with_phantom(&rec.train, 30.0),
            DetectorFault::PhantomAxle { axle: 9 },
        ),
        (
            "speed 3 % high",
            faster,
            DetectorFault::WrongSpeed {
                message_mps: 0.0,
                strain_mps: 0.0,
            },
        ),
        (
            "another train's message",
            other,
            DetectorFault::OtherTrain {
                matched: 0,
                message_axles: 0,
                strain_axles: 0,
            },
        ),
    ];
    for (what, msg, want) in cases {
        let pass = PassRecording {
            train: msg,
            ..rec.clone()
        };
        let (est, _) = weigh_checked(bank_10_40(), &pass, &config).unwrap();
        println!(
            "{what}: {} → e_max {:.3} % (true message {:.3} %)",
            est.detector_faults
                .iter()
                .map(|f| f.to_string())
                .collect::<Vec<_>>()
                .join("; "),
            100.0 * e_max(&est, rec),
            100.0 * e_clean
        );
        assert_eq!(
            est.detector_faults.len(),
            1,
            "{what}: {:?}",
            est.detector_faults
        );
        let got = &est.detector_faults[0];
        assert_eq!(
            std::mem::discriminant(got),
            std::mem::discriminant(&want),
            "{what}: {got:?}"
        );
        match (got, &want) {
            (
                DetectorFault::MissingAxle { axle, distance_m },
                DetectorFault::MissingAxle { axle: a, .. },
            ) => {
                assert_eq!(axle, a);
                assert!((distance_m - 18.35).abs() < 0.3, "{distance_m}");
            }
            (DetectorFault::PhantomAxle { axle }, DetectorFault::PhantomAxle { axle: a }) => {
                assert_eq!(axle, a)
            }
            (
                DetectorFault::WrongSpeed {
                    message_mps,
                    strain_mps,
                },
                _,
            ) => {
                assert!(
                    (message_mps / strain_mps - 1.03).abs() < 2e-3,
                    "{message_mps} {strain_mps}"
                );
            }
            _ => {}
        }
        // Weighed on the strain's axles, as well as on the true message.
        assert_eq!(est.axle_source, AxleSource::Strain);
        assert_eq!(est.axles.len(), 12);
        assert!(e_max(&est, rec) <= 1.5 * e_clean, "{what}");
    }
}

/// The Cramér–Rao bound on the train's speed from the strain, at constant speed: each
/// axle's arrival at a point can be timed no better than σ_ε over the slope of its passage
/// there, ‖∂ε/∂t‖ (white noise, both rails' mean), so its speed through the points no
/// better than the line through those arrivals; the train's speed combines the axles'.
/// The slopes are the noise-free pass's, shared out over the axles by their loads squared
/// (the passages of a bogie's two axles overlap; this counts them as apart).
fn speed_bound(clean: &PassRecording) -> f64 {
    let t = clean.truth.as_ref().unwrap();
    let d = Disturbances::default();
    let var = (d.strain_amplitude * 1e6).powi(2) / 12.0 / 2.0; // µε², the rails' mean
    let loads: Vec<f64> = t.axles.iter().map(|a| a.mean_wheel_load_n()).collect();
    let sum_sq: f64 = loads.iter().map(|n| n * n).sum();
    // Per point: Σ_k (dε/dt)² over the pass, one rail.
    let slopes: Vec<(f64, f64)> = clean
        .channels
        .iter()
        .filter(|c| c.side == railwim::pass::Side::Left)
        .map(|c| {
            let r = c.sample_rate_hz;
            let s: f64 = c
                .samples
                .windows(3)
                .map(|w| ((w[2] - w[0]) * 0.5 * r).powi(2))
                .sum();
            (c.position_m, s)
        })
        .collect();
    let v = t.speed_mps;
    let info: f64 = loads
        .iter()
        .map(|n| {
            // Each point's arrival time (on the travel t = x / v) and its weight, 1 / its
            // variance (s⁻²).
            let w: Vec<(f64, f64)> = slopes
                .iter()
                .map(|(x, s)| (x / v, s * n * n / sum_sq / var))
                .collect();
            let sw: f64 = w.iter().map(|p| p.1).sum();
            let mt = w.iter().map(|p| p.0 * p.1).sum::<f64>() / sw;
            // The line t = x / v: var(1/v) = 1 / Σ w (x − x̄)², so the relative variance
            // of v is v² over that, 1 / Σ w (t − t̄)².
            w.iter().map(|(t, wk)| wk * (t - mt).powi(2)).sum::<f64>()
        })
        .sum();
    1.0 / info.sqrt()
}

#[test]
fn the_strain_times_the_train_as_precisely_as_its_noise_allows() {
    let train = benchmark_train();
    let config = EstimatorConfig {
        cutoff_hz: Some(20.0),
        ..EstimatorConfig::default()
    };
    for speed in [12.0, 30.0] {
        let sim = SimulationSpec {
            speed,
            ..SimulationSpec::default()
        };
        let clean = simulate_clean(&train, &layout("nine-point"), &sim, &|_| {}).unwrap();
        let bound = speed_bound(&clean.measure(Some(20.0), None, 0).unwrap().recording);
        let draws = 24;
        let sq: f64 = (0..draws)
            .map(|seed| {
                let rec = clean
                    .measure(Some(20.0), Some(Disturbances::default()), 100 + seed)
                    .unwrap()
                    .recording;
                let (est, _, _) = weigh_from_strain(bank_10_40(), &rec, &config).unwrap();
                (est.speed_mps / speed - 1.0).powi(2)
            })
            .sum();
        let rms = (sq / draws as f64).sqrt();
        println!(
            "{speed} m/s: speed RMS {:.4} % over {draws} draws, bound {:.4} %, ratio {:.2}",
            100.0 * rms,
            100.0 * bound,
            rms / bound
        );
        // At the bound, within its approximations and the draws' spread (±15 %); the
        // axles' speeds weighed alike would stand 1.4× above it.
        assert!(
            rms / bound > 0.6 && rms / bound < 1.3,
            "{speed} m/s: {rms} against {bound}"
        );
    }
}

#[test]
fn axles_closer_than_the_chain_resolves_are_split_weighed_and_flagged() {
    // The benchmark's bogie wagon on bogies of 1.15 m wheelbase, at 39 m/s through a 10 Hz
    // chain (near the corner of the paper's grid): the chain resolves 1.2 m, so each bogie's
    // two axles make one peak.
    let mut train = benchmark_train();
    let wagon = train.vehicle_types.get_mut("bogie_wagon").unwrap();
    wagon.bogies.as_mut().unwrap().wheelbase = 1.15;
    let config = EstimatorConfig {
        cutoff_hz: Some(10.0),
        ..EstimatorConfig::default()
    };
    for seed in [2, 3] {
        let sim = simulate(
            &train,
            &layout("nine-point"),
            &SimulationSpec {
                speed: 39.0,
                cutoff: Some(10.0),
                noise: Some(Disturbances::default()),
                seed,
                ..SimulationSpec::default()
            },
            &|_| {},
        )
        .unwrap();
        let rec = &sim.recording;
        let (est, _, found) = weigh_from_strain(bank_10_40(), rec, &config).unwrap();
        assert_eq!(est.axles.len(), 12, "seed {seed}: {:?}", est.flags);
        let close: Vec<(usize, f64)> = est
            .flags
            .iter()
            .filter_map(|f| match f {
                Flag::CloseAxles { axle, gap_m, .. } => Some((*axle, *gap_m)),
                _ => None,
            })
            .collect();
        assert_eq!(
            close.iter().map(|c| c.0).collect::<Vec<_>>(),
            vec![9, 11],
            "seed {seed}: {close:?}"
        );
        for (_, gap) in &close {
            assert!((gap - 1.15).abs() < 0.03, "seed {seed}: gap {gap} m");
        }
        assert!(found.frame.resolution_m > 1.15);
        let with_msg = estimate(bank_10_40(), rec, &config).unwrap();
        let (e_strain, e_msg) = (e_max(&est, rec), e_max(&with_msg, rec));
        println!(
            "seed {seed}: e_max {:.3} % from the strain, {:.3} % on the message; gaps {close:?}",
            100.0 * e_strain,
            100.0 * e_msg
        );
        // Two axles the chain cannot tell apart are weighed less well than on the message,
        // but each within a few per cent, not as one axle of half the bogie's load.
        assert!(e_strain < 0.08, "seed {seed}: {:.3} %", 100.0 * e_strain);
    }
}
