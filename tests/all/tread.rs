//! Tread defects in the model (`railwim::model::tread`, the integrator's contact gap):
//! a zero defect changes nothing, the kinematic limit, flight and landing, convergence of
//! the impact with the step and the mesh, and the out-of-round wheel's spectral line.
//!
//! The vehicle is one two-axle wagon (`fixtures/trains/two-axle-wagon.toml`: 9 m
//! wheelbase, R = 0.46 m, 1000 kg wheelsets, loaded to 87 kN per wheel), run past a single
//! measure point: the contact force does not
//! depend on the layout, and a short run keeps the fine steps cheap.

use railwim::layout::{Layout, MeasurePoint};
use railwim::model::simulate::{simulate, SimulatedPass, SimulationSpec};
use railwim::model::tread::{sagitta, Tread};
use railwim::model::vehicle::TrainSpec;
use railwim::pass::Side;

/// The wagon (`fixtures/trains/two-axle-wagon.toml`) as TOML.
fn wagon_toml() -> String {
    std::fs::read_to_string(crate::common::fixture("trains/two-axle-wagon.toml")).unwrap()
}

/// The wagon with `defects` (TOML of `[[vehicles.defects]]` entries) on it.
fn wagon(defects: &str) -> TrainSpec {
    TrainSpec::from_toml_str(&format!("{}{defects}", wagon_toml()), "wagon").expect("train")
}

/// One flat of `length_mm` on the front axle's left wheel, meeting the rail after
/// `angle_deg` of rotation.
fn flat(length_mm: f64, angle_deg: f64) -> String {
    format!(
        "[[vehicles.defects]]\naxle = 1\nside = \"left\"\n\
         flats = [{{ length_m = {}, angle_deg = {angle_deg} }}]\n",
        length_mm * 1e-3
    )
}

fn one_point() -> Layout {
    Layout {
        name: "one".into(),
        description: String::new(),
        detector_position: 55.0,
        points: vec![MeasurePoint {
            id: "m1".into(),
            position: 60.3,
        }],
        chain: None,
    }
}

fn spec(speed: f64, rate: f64) -> SimulationSpec {
    SimulationSpec {
        speed,
        rate,
        first_axle: Some(58.0),
        tail: 0.5,
        parallel: false,
        wheel_forces: Some(true),
        ..SimulationSpec::default()
    }
}

fn run(train: &TrainSpec, spec: &SimulationSpec) -> SimulatedPass {
    simulate(train, &one_point(), spec, &|_| {}).expect("simulation")
}

/// Bit patterns of every strain sample of a pass.
fn strain_bits(sim: &SimulatedPass) -> Vec<Vec<u64>> {
    sim.recording
        .channels
        .iter()
        .map(|c| c.samples.iter().map(|x| x.to_bits()).collect())
        .collect()
}

#[test]
fn a_flat_of_length_zero_and_a_polygon_of_amplitude_zero_leave_the_pass_bit_identical() {
    let zero = "[[vehicles.defects]]\naxle = 2\nside = \"right\"\n\
                flats = [{ length_m = 0.0, angle_deg = 0.0 }]\n\
                polygon = [{ order = 5, amplitude_m = 0.0 }]\n";
    let s = SimulationSpec {
        wheel_forces: None,
        noise: Some(Default::default()),
        cutoff: Some(20.0),
        ..spec(20.0, 1000.0)
    };
    let round = run(&wagon(""), &s);
    let zeroed = run(&wagon(zero), &s);
    assert_eq!(strain_bits(&round), strain_bits(&zeroed));
    assert_eq!(round.recording.train, zeroed.recording.train);
    assert_eq!(round.runs[0].dt, zeroed.runs[0].dt);
    // Round wheels: no force histories unless asked for.
    assert!(zeroed.recording.truth.unwrap().wheel_forces.is_none());
}

/// The front left wheel's lift against the depth of its tread at the contact over
/// the pass: (lift m, −Δ m) per output sample.
fn lift_and_profile(sim: &SimulatedPass, tread: &Tread, speed: f64, rate: f64) -> Vec<(f64, f64)> {
    let r = &sim.runs[0];
    r.wheel_lift[0]
        .iter()
        .enumerate()
        .map(|(i, &y)| (y, -tread.depth(speed * i as f64 / rate).0))
        .collect()
}

#[test]
fn at_a_walking_pace_the_wheel_follows_its_flat() {
    let (v, rate) = (0.1, 1000.0);
    let train = wagon(&flat(60.0, 90.0));
    let layout = Layout {
        points: vec![MeasurePoint {
            id: "m1".into(),
            position: 50.0,
        }],
        ..one_point()
    };
    let sim = simulate(&train, &layout, &spec(v, rate), &|_| {}).expect("simulation");
    let tread = Tread::new(0.46, &[&train.vehicles[0].defects[0]]);
    let d = sagitta(0.06, 0.46);
    let pairs = lift_and_profile(&sim, &tread, v, rate);
    let r = &sim.runs[0];
    let p0 = r.static_contact[0];
    let on_flat: Vec<usize> = (0..pairs.len())
        .filter(|&i| pairs[i].1 < -0.05 * d)
        .collect();
    let worst = on_flat
        .iter()
        .map(|&i| (pairs[i].0 - pairs[i].1).abs())
        .fold(0.0, f64::max);
    let dp = on_flat
        .iter()
        .map(|&i| (r.contact[0][i] - p0).abs())
        .fold(0.0, f64::max);
    let deepest = pairs.iter().map(|p| p.0).fold(0.0, f64::min);
    println!(
        "walking pace: {} samples on the flat; lift {:.4} mm at the deepest against d = {:.4} mm; worst |lift + Δ| {:.2} µm; largest force change {:.0} N",
        on_flat.len(),
        deepest * 1e3,
        d * 1e3,
        worst * 1e6,
        dp
    );
    // Quasi-static: the force hardly changes (0.4 % of the static load here) and the
    // contact never opens.
    assert!(dp < 0.01 * p0, "the force changes by {dp} N over the flat");
    assert!(r.contact[0].iter().all(|&p| p > 0.5 * p0));
    // So the wheel rides −Δ, off it only by the contact's and the rail's compression
    // under that change (345 N over about 3·10⁻⁸ m/N in series, ≈ 10 µm) and the ring
    // of the kinks at the flat's edges, where the profile's slope jumps by 4d/L (a
    // velocity step V·4d/L over the contact's ω ≈ 300 s⁻¹: 2 µm). Measured 8.8 µm, 0.9 %
    // of the depth.
    assert!(
        worst < 25e-6,
        "the wheel leaves the profile by {:.1} µm",
        worst * 1e6
    );
    assert!((deepest + d).abs() < 25e-6);
}

/// A flat's impact: the pass at `speed` and its peak contact force on the front left
/// wheel over the static load, with `dt_max` and the mesh's coarse element size.
fn peak(train: &TrainSpec, speed: f64, dt_max: f64, coarse: f64) -> (f64, f64) {
    let mut s = spec(speed, 10_000.0);
    s.dt_max = dt_max;
    s.mesh.coarse = coarse;
    let sim = run(train, &s);
    let r = &sim.runs[0];
    let p = r.contact[0].iter().cloned().fold(0.0, f64::max);
    (p, p / r.static_contact[0])
}

#[test]
fn a_long_flat_at_speed_lifts_the_wheel_off_and_it_lands_with_a_converged_impact() {
    let (v, rate) = (30.0, 10_000.0);
    let train = wagon(&flat(100.0, 90.0));
    let sim = run(&train, &spec(v, rate));
    let r = &sim.runs[0];
    let (p, y, f) = (&r.contact[0], &r.wheel_lift[0], &r.wheel_spring[0]);
    // In flight (nine samples in a row without contact), m·ÿ is the vehicle's force on
    // the wheelset alone: gravity and the primary suspension. ÿ by central differences
    // of the lift at 10 kHz; m is half the wheelset (one rail's half model).
    let m = 500.0;
    let h = 1.0 / rate;
    let mut flight = 0;
    let mut worst: f64 = 0.0;
    // Four samples either side: BDF2 carries a jump of the force (the take-off) a few
    // steps on, where the central difference does not.
    for i in 4..p.len() - 4 {
        if p[i - 4..=i + 4].iter().all(|&x| x == 0.0) {
            let acc = (y[i + 1] - 2.0 * y[i] + y[i - 1]) / (h * h);
            worst = worst.max((m * acc - f[i]).abs() / f[i].abs());
            flight += 1;
        }
    }
    println!("flight: {flight} samples, worst |m·ÿ − F| / |F| = {worst:.2e}");
    assert!(flight >= 10, "{flight} samples in flight");
    // Measured 0.7 %: the central difference's own error over the flight's 6 ms.
    assert!(
        worst < 0.02,
        "in flight, m·ÿ is off the suspension's force by {worst}"
    );
    // Landing: a finite impact that converges as the step halves (the step set by the
    // defect at 30 m/s is the 10 kHz output's 0.1 ms). The largest period mean at 0.1,
    // 0.05 and 0.025 ms is −0.38, −0.14 and +0.09 % off its value at 12.5 µs.
    let dts = [1e-4, 5e-5, 2.5e-5, 1.25e-5];
    let peaks: Vec<f64> = dts.iter().map(|&dt| peak(&train, v, dt, 0.3).0).collect();
    println!("peaks over dt {dts:?}: {peaks:?}");
    assert!(peaks
        .iter()
        .all(|p| p.is_finite() && *p > 1.5 * r.static_contact[0]));
    let off: Vec<f64> = peaks.iter().map(|p| (p - peaks[3]) / peaks[3]).collect();
    assert!(off[0].abs() < 0.01, "{off:?} at the 0.1 ms step");
    assert!(
        off[1..3].iter().all(|o| o.abs() < 0.003),
        "{off:?} at the finer steps"
    );
}

#[test]
fn the_impact_converges_with_the_step_and_the_mesh_at_10_and_30_mps() {
    // The 60 mm flat on the automatic step (0.1 ms at 10 kHz) and the default mesh
    // (0.3 m elements away from the points), then each halved.
    let train = wagon(&flat(60.0, 90.0));
    println!("| speed | peak | ratio | dt / 2 | coarse / 2 |");
    for v in [10.0, 30.0] {
        let (p, ratio) = peak(&train, v, 5e-4, 0.3);
        let (p_dt, _) = peak(&train, v, 5e-5, 0.3);
        let (p_mesh, _) = peak(&train, v, 5e-4, 0.15);
        let (by_dt, by_mesh) = ((p_dt - p) / p, (p_mesh - p) / p);
        println!(
            "| {v} m/s | {:.1} kN | {ratio:.3} | {:+.3} % | {:+.4} % |",
            p / 1e3,
            by_dt * 100.0,
            by_mesh * 100.0
        );
        // Measured: −0.05 % and −0.016 % at 10 m/s, −0.57 % and +0.026 % at 30 m/s.
        assert!(ratio > 2.0, "a 60 mm flat's ratio {ratio} at {v} m/s");
        assert!(
            by_dt.abs() < 0.015,
            "halving the step moves the peak {by_dt}"
        );
        assert!(
            by_mesh.abs() < 6e-4,
            "halving the elements moves the peak {by_mesh}"
        );
    }
}

/// The front left wheel's contact force over the pass with the 60 mm flat at 30 m/s,
/// recorded at `rate` on steps of at most `dt_max`: one mean a strain sample.
fn landing_record(rate: f64, dt_max: f64) -> Vec<f64> {
    let mut s = spec(30.0, rate);
    s.dt_max = dt_max;
    let sim = run(&wagon(&flat(60.0, 90.0)), &s);
    let r = &sim.runs[0];
    assert_eq!(
        r.contact[0].len(),
        r.strain[0].len(),
        "at {rate} Hz, dt {}",
        r.dt
    );
    r.contact[0].clone()
}

#[test]
fn a_landing_is_recorded_as_each_period_s_mean_force_whatever_the_sampling() {
    // The flat's landing is a ramp that drops by C_c·V·Δ′ (the damper's share) where its
    // trailing edge passes, within a 10 kHz period: a point sample catches the ramp
    // anywhere from its top to a period below it.
    let (rate, fine, dt) = (10_000.0, 80_000.0, 1.25e-5);
    let coarse = landing_record(rate, dt);
    let sharp = landing_record(fine, dt);
    let k = (fine / rate) as usize;
    let peak = sharp.iter().cloned().fold(0.0, f64::max);
    // On the same steps, the mean over a 10 kHz period centred on its sample is the 80
    // kHz periods' within it (the outer two half in it).
    let mut worst: f64 = 0.0;
    let mut sampled: f64 = 0.0;
    let last = (sharp.len() - k / 2) / k;
    for (j, &mean) in coarse.iter().enumerate().take(last).skip(1) {
        let c = j * k;
        let box_mean = (0.5 * sharp[c - k / 2]
            + sharp[c - k / 2 + 1..c + k / 2].iter().sum::<f64>()
            + 0.5 * sharp[c + k / 2])
            / k as f64;
        worst = worst.max((mean - box_mean).abs());
        sampled = sampled.max((sharp[c] - box_mean).abs());
    }
    println!(
        "peak {:.1} kN at 80 kHz; 10 kHz means off the 80 kHz ones by {:.3} kN at most, an \
         80 kHz sample off them by {:.1} kN",
        peak / 1e3,
        worst / 1e3,
        sampled / 1e3
    );
    // Measured: 34.6 kN of 202 kN, and the means 0.046 kN apart.
    assert!(
        sampled > 0.08 * peak,
        "the landing's ramp and drop: {sampled} N"
    );
    assert!(worst < 6e-4 * peak, "{worst} N between the means");
    // On the automatic step (the 10 kHz period, set by the flat at 30 m/s), the means
    // take the drop where it falls within the step: the landing's largest mean moves
    // with the finer step by less than 1 %.
    // So does it on three steps a period (a period's edge mid-step).
    let top = |x: &[f64]| x.iter().cloned().fold(0.0, f64::max);
    let moved = |dt_max: f64| (top(&landing_record(rate, dt_max)) - top(&coarse)) / top(&coarse);
    let (auto, thirds) = (moved(5e-4), moved(1e-4 / 3.0));
    println!(
        "largest 10 kHz mean: {:.1} kN; on the 0.1 ms step {:+.2} %, on 33 µs {:+.2} %",
        top(&coarse) / 1e3,
        auto * 100.0,
        thirds * 100.0
    );
    assert!(auto.abs() < 0.01 && thirds.abs() < 0.01, "{auto} {thirds}");
}

/// |X(f)|² of `x` (mean removed, Hann window) sampled at `rate`, at frequency `f`.
fn power_at(x: &[f64], rate: f64, f: f64) -> f64 {
    let n = x.len() as f64;
    let mean = x.iter().sum::<f64>() / n;
    let (mut re, mut im) = (0.0, 0.0);
    for (i, &v) in x.iter().enumerate() {
        let w = 0.5 - 0.5 * (std::f64::consts::TAU * i as f64 / (n - 1.0)).cos();
        let arg = std::f64::consts::TAU * f * i as f64 / rate;
        re += w * (v - mean) * arg.cos();
        im -= w * (v - mean) * arg.sin();
    }
    re * re + im * im
}

#[test]
fn an_out_of_round_wheel_hammers_at_its_order_times_the_rotation_rate() {
    // Order 8, 0.1 mm, at 20 m/s on R = 0.46 m: 8·V/(2πR) = 55.4 Hz, away from the
    // sleeper-passing rate V/0.6 m = 33.3 Hz and its 66.7 Hz harmonic.
    let (v, rate, r) = (20.0, 2000.0, 0.46);
    let train = wagon(
        "[[vehicles.defects]]\naxle = 1\nside = \"left\"\n\
         polygon = [{ order = 8, amplitude_m = 1.0e-4, phase_deg = 90.0 }]\n",
    );
    let mut s = spec(v, rate);
    s.first_axle = Some(30.0);
    let sim = run(&train, &s);
    let p = &sim.runs[0].contact[0];
    // Skip the start, where the run settles from the round wheel's equilibrium.
    let x = &p[p.len() / 4..];
    let span = x.len() as f64 / rate;
    let grid: Vec<f64> = (50..=2000).map(|k| 0.1 * k as f64).collect();
    let power: Vec<f64> = grid.iter().map(|&f| power_at(x, rate, f)).collect();
    let (k, _) = power
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let expected = 8.0 * v / (std::f64::consts::TAU * r);
    println!(
        "polygon: spectral peak {:.2} Hz, expected {expected:.2} Hz, resolution {:.2} Hz",
        grid[k],
        1.0 / span
    );
    assert!((grid[k] - expected).abs() < 1.0 / span);
    // The round right wheel, on the other rail, has no such line.
    let round = &sim.runs[1].contact[0][p.len() / 4..];
    assert!(power_at(round, rate, expected) < 1e-3 * power[k]);
}

#[test]
fn bad_defects_are_refused_naming_the_field() {
    let refused = |defects: &str| {
        TrainSpec::from_toml_str(&format!("{}{defects}", wagon_toml()), "wagon")
            .unwrap_err()
            .to_string()
    };
    let e = refused(&flat(950.0, 0.0));
    assert!(
        e.contains("vehicles[0].defects[0].flats[0].length_m") && e.contains("chord limit"),
        "{e}"
    );
    let e =
        refused("[[vehicles.defects]]\naxle = 3\nside = \"left\"\nflats = [{ length_m = 0.05 }]\n");
    assert!(
        e.contains("vehicles[0].defects[0].axle = 3") && e.contains("axles 1 to 2"),
        "{e}"
    );
    let e = refused(
        "[[vehicles.defects]]\naxle = 1\nside = \"right\"\nflats = [{ length_m = 0.05, depth_m = -0.001 }]\n",
    );
    assert!(
        e.contains("flats[0].depth_m") && e.contains("non-negative"),
        "{e}"
    );
    let e = refused("[[vehicles.defects]]\naxle = 1\nside = \"middle\"\n");
    assert!(e.contains("middle"), "{e}");
    let e = refused("[[vehicles.defects]]\naxle = 1\nside = \"left\"\npolygon = [{ order = 0, amplitude_m = 1e-4 }]\n");
    assert!(e.contains("polygon[0].order"), "{e}");
    // The default depth is checked too: a 0.9 m chord is 0.365 m deep.
    let e = refused(&flat(900.0, 0.0));
    assert!(
        e.contains("flats[0].depth_m") && e.contains("implausible"),
        "{e}"
    );
    let e = refused(&flat(1e-6, 0.0));
    assert!(
        e.contains("flats[0].length_m") && e.contains("resolution"),
        "{e}"
    );
    let e = refused("wheel_radii = [0.46]\n");
    assert!(e.contains("wheel_radii has 1 entries"), "{e}");
}

#[test]
fn the_truth_holds_every_wheels_force_and_its_defects_and_survives_the_recording() {
    // A train with a defect records its wheel forces unless told not to.
    let train = wagon(&flat(40.0, 90.0));
    let s = SimulationSpec {
        wheel_forces: None,
        ..spec(20.0, 10_000.0)
    };
    let sim = run(&train, &s);
    let truth = sim.recording.truth.as_ref().expect("truth");
    let forces = truth.wheel_forces.as_ref().expect("wheel forces");
    assert_eq!(forces.sample_rate_hz, 10_000.0);
    let n = sim.recording.channels[0].samples.len();
    let order: Vec<(usize, Side)> = forces.wheels.iter().map(|w| (w.axle, w.side)).collect();
    assert_eq!(
        order,
        [
            (1, Side::Left),
            (1, Side::Right),
            (2, Side::Left),
            (2, Side::Right)
        ]
    );
    let peak = |w: usize| {
        forces.wheels[w]
            .samples_n
            .iter()
            .cloned()
            .fold(0.0, f64::max)
    };
    for (w, wheel) in forces.wheels.iter().enumerate() {
        // Kept while the wheel is within 4 m of the point at 60.3 m, at 20 m/s and
        // 10 kHz: the front axle starts at 58 m (inside), the rear 9 m behind.
        let x0 = 58.0 - 9.0 * (w / 2) as f64;
        let sample = |x: f64| (x - x0) / 20.0 * 1e4;
        let first = sample(56.3).ceil().max(0.0) as usize;
        let last = (sample(64.3).floor() as usize).min(n - 1);
        assert_eq!(wheel.first_sample, first, "wheel {w}");
        assert_eq!(
            wheel.first_sample + wheel.samples_n.len(),
            last + 1,
            "wheel {w}"
        );
        let full = &sim.runs[w % 2].contact[w / 2];
        assert_eq!(wheel.samples_n[..], full[wheel.first_sample..=last]);
        // Only the flat wheel hammers: the others stay within a few % of static.
        let ratio = peak(w) / wheel.static_n;
        assert_eq!(w == 0, ratio > 1.3, "wheel {w}: peak / static {ratio}");
    }
    assert_eq!(truth.axles[0].defects, train.vehicles[0].defects);
    assert!(truth.axles[1].defects.is_empty());
    assert_eq!(truth.axles[0].wheel_radius_m, Some(0.46));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("flat.mcap");
    railwim::io::recording::write_pass(&path, &sim.recording, &Default::default()).unwrap();
    let back = railwim::io::recording::read_pass(&path).unwrap();
    assert_eq!(back.truth, sim.recording.truth);
}

#[test]
fn the_fixtures_take_their_chain_and_the_demo_runs_a_wagon_with_a_flat() {
    let site = crate::common::layout("wheel-condition");
    let chain = site
        .chain
        .expect("the wheel-condition layout names its chain");
    assert_eq!(
        (chain.sample_rate_hz, chain.cutoff_hz),
        (10_000.0, Some(1500.0))
    );
    for name in ["flats", "out-of-round", "flat-wagon"] {
        let t = TrainSpec::load(&crate::common::fixture(&format!("trains/{name}.toml"))).unwrap();
        assert!(t.vehicles.iter().any(|v| !v.defects.is_empty()), "{name}");
    }
    let config = railwim::service::config::StationConfig::default();
    let passes = railwim::service::demo::demo_passes(&config).expect("demo passes");
    let flat = passes
        .iter()
        .find(|p| p.pass_id == "demo-flat-wagon")
        .expect("the flat wagon's pass");
    let truth = flat.truth.as_ref().unwrap();
    let forces = truth.wheel_forces.as_ref().expect("its wheel forces");
    // Axle 11 (the flat wagon's third), left: the only wheel that hammers.
    let hammering: Vec<(usize, Side)> = forces
        .wheels
        .iter()
        .filter(|w| w.samples_n.iter().any(|&q| q > 1.5 * w.static_n))
        .map(|w| (w.axle, w.side))
        .collect();
    assert_eq!(hammering, [(11, Side::Left)]);
}

#[test]
fn simulate_refuses_a_bad_defect_naming_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        format!(
            "{}[[vehicles.defects]]\naxle = 1\nside = \"left\"\nflats = [{{ length_m = 0.05, depth_m = -0.002 }}]\n",
            wagon_toml()
        ),
    )
    .unwrap();
    let layout = crate::common::fixture("layouts/wheel-condition.toml");
    let out = crate::cli::railwim(&[
        "simulate",
        "--train",
        bad.to_str().unwrap(),
        "--layout",
        layout.to_str().unwrap(),
        "--speed",
        "20",
        "--out",
        dir.path().join("x.mcap").to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("bad.toml")
            && err.contains("vehicles[0].defects[0].flats[0].depth_m")
            && err.contains("-0.002"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
}
