//! The `railwim` binary: a successful `simulate`, and clear errors (never panics) for bad
//! train files and bad arguments.

use std::path::Path;
use std::process::{Command, Output};

use railwim::io::recording::read_pass;
use railwim::pass::Side;

use crate::common::fixture;

const BENCHMARK: &str = "fixtures/trains/benchmark.toml";
const TWO_POINT: &str = "fixtures/layouts/two-point.toml";

/// Runs the binary from the crate root with `args`.
pub fn railwim(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_railwim"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(args)
        .output()
        .expect("cannot run the railwim binary")
}

pub fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// Asserts a failed run with a message on stderr that contains every one of `needles`.
pub fn assert_fails_naming(out: &Output, needles: &[&str]) {
    let err = stderr(out);
    assert!(!out.status.success(), "expected failure; stderr:\n{err}");
    assert!(
        !err.contains("panicked"),
        "the binary panicked instead of reporting an error:\n{err}"
    );
    // The message itself, not clap's usage summary (which lists every option).
    let message = err.split("\nUsage:").next().unwrap_or_default();
    for n in needles {
        assert!(message.contains(n), "stderr does not name {n:?}:\n{err}");
    }
}

/// A copy of the benchmark train with `from` replaced by `to` (which must occur once),
/// written to `dir/name`.
fn edited_benchmark(dir: &Path, name: &str, from: &str, to: &str) -> String {
    let text = std::fs::read_to_string(fixture("trains/benchmark.toml")).unwrap();
    assert_eq!(text.matches(from).count(), 1, "{from:?} in benchmark.toml");
    let path = dir.join(name);
    std::fs::write(&path, text.replace(from, to)).unwrap();
    path.to_str().unwrap().to_string()
}

/// `simulate` with the two-point layout at 40 m/s, writing into `dir`.
fn simulate_with_train(train: &str, dir: &Path) -> Output {
    let out = dir.join("p.mcap");
    railwim(&[
        "simulate",
        "--train",
        train,
        "--layout",
        TWO_POINT,
        "--speed",
        "40",
        "--out",
        out.to_str().unwrap(),
    ])
}

#[test]
fn simulate_writes_a_readable_recording_and_csv() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("p.mcap");
    let csv = dir.path().join("csv");
    let out = railwim(&[
        "simulate",
        "--train",
        BENCHMARK,
        "--layout",
        TWO_POINT,
        "--speed",
        "40",
        "--out",
        mcap.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ]);
    let err = stderr(&out);
    assert!(out.status.success(), "simulate failed:\n{err}");
    assert!(!err.contains("panicked"), "{err}");

    let pass = read_pass(&mcap).expect("the written recording reads back");
    assert_eq!(pass.channels.len(), 4);
    assert_eq!(pass.train.axle_count(), 12);
    assert_eq!(pass.train.speed_mps, 40.0);
    assert_eq!(pass.truth.as_ref().expect("truth").axles.len(), 12);
    let m1 = &pass.channel("m1", Side::Left).expect("m1 left").samples;
    assert!(m1.len() > 1000);
    assert!(m1.iter().cloned().fold(f64::NEG_INFINITY, f64::max) > 100.0);
    assert!(
        !dir.path().join("p.mcap.partial").exists(),
        "partial file left behind"
    );

    for f in ["strain.csv", "axles.csv", "train.json"] {
        let p = csv.join(f);
        let meta = std::fs::metadata(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        assert!(meta.len() > 0, "{} is empty", p.display());
    }
    let strain = std::fs::read_to_string(csv.join("strain.csv")).unwrap();
    let header = strain.lines().next().unwrap();
    for col in ["time_s", "m1_left", "m1_right", "m2_left", "m2_right"] {
        assert!(
            header.contains(col),
            "strain.csv header {header:?} lacks {col}"
        );
    }
    assert_eq!(strain.lines().count(), 1 + m1.len());
    let axles = std::fs::read_to_string(csv.join("axles.csv")).unwrap();
    assert_eq!(axles.lines().count(), 1 + 12);
}

#[test]
fn malformed_train_files_name_file_key_type_and_field() {
    // (file name, text to replace, replacement, what the error must name)
    let cases: [(&str, &str, &str, &[&str]); 3] = [
        (
            "typo.toml",
            "body_mass = 84400.0",
            "body_mas = 84400.0",
            &["typo.toml", "body_mas"],
        ),
        (
            "unknown-type.toml",
            "type = \"bogie_wagon\"",
            "type = \"tank_wagon\"",
            &["tank_wagon"],
        ),
        (
            "negative.toml",
            "body_mass = 12400.0",
            "body_mass = -12400.0",
            &["two_axle_wagon", "body_mass"],
        ),
    ];
    for (name, from, to, names) in cases {
        let dir = tempfile::tempdir().unwrap();
        let train = edited_benchmark(dir.path(), name, from, to);
        let out = simulate_with_train(&train, dir.path());
        assert_fails_naming(&out, names);
        assert!(
            !dir.path().join("p.mcap").exists(),
            "{name}: wrote a recording"
        );
    }
}

#[test]
fn missing_train_file_names_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-train.toml");
    let out = simulate_with_train(missing.to_str().unwrap(), dir.path());
    assert_fails_naming(&out, &[missing.to_str().unwrap()]);
}

#[test]
fn io_error_cause_is_printed_once() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("no-such-train.toml");
    let out = simulate_with_train(missing.to_str().unwrap(), dir.path());
    let err = stderr(&out);
    assert!(!out.status.success());
    let cause = std::fs::read(&missing).unwrap_err().to_string();
    assert_eq!(
        err.matches(&cause).count(),
        1,
        "the cause {cause:?} should appear once:\n{err}"
    );
}

/// `simulate` of the benchmark with the speed given as `speed_args`.
fn simulate_with_speed(speed_args: &[&str], out: &Path) -> Output {
    let mut args = vec!["simulate", "--train", BENCHMARK, "--layout", TWO_POINT];
    args.extend_from_slice(speed_args);
    args.extend_from_slice(&["--out", out.to_str().unwrap()]);
    railwim(&args)
}

#[test]
fn bad_speed_is_rejected_with_a_message() {
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("p.mcap");
    for args in [
        &["--speed", "abc"][..],
        &["--speed", "0"],
        &["--speed", "nan"],
        &["--speed", "inf"],
        &["--speed=-3"],
    ] {
        let out = simulate_with_speed(args, &mcap);
        assert_fails_naming(&out, &["speed"]);
        assert!(!mcap.exists(), "{args:?} wrote a recording");
    }
}

#[test]
fn negative_speed_as_separate_argument_names_speed() {
    // `--speed -3`, the way most users type it (and the way `--accel -1` is accepted).
    let dir = tempfile::tempdir().unwrap();
    let mcap = dir.path().join("p.mcap");
    let out = simulate_with_speed(&["--speed", "-3"], &mcap);
    assert_fails_naming(&out, &["speed"]);
    assert!(!mcap.exists());
}

#[test]
fn basis_build_writes_a_bank_that_loads_and_names_a_bad_speed_grid() {
    let dir = tempfile::tempdir().unwrap();
    let out_path = dir.path().join("bank.rwb");
    let out = out_path.to_str().unwrap();
    let ok = railwim(&[
        "basis", "build", "--layout", TWO_POINT, "--speeds", "10:20:2", "--out", out,
    ]);
    assert!(ok.status.success(), "{}", stderr(&ok));
    let bank = railwim::estimate::basis::BasisBank::load(&out_path).unwrap();
    assert_eq!(bank.speeds, vec![10.0, 20.0]);
    assert_eq!(bank.points, vec![60.3, 65.1]);
    let bad = railwim(&[
        "basis", "build", "--layout", TWO_POINT, "--speeds", "10:x:2", "--out", out,
    ]);
    assert_fails_naming(&bad, &["--speeds", "10:x:2"]);
    let bad = railwim(&[
        "basis", "build", "--layout", TWO_POINT, "--speeds", "20:10:3", "--out", out,
    ]);
    assert_fails_naming(&bad, &["--speeds", "20:10:3", "MIN ≤ MAX"]);
}

/// A simulated pass (20 m/s, 9 points, 20 Hz filter, Table 6 noise) and the shared
/// 10–40 m/s bank, written into `dir`.
fn pass_and_bank(dir: &Path) -> (String, String) {
    use railwim::model::measurement::Disturbances;
    use railwim::model::simulate::SimulationSpec;
    let sim = crate::estimate::simulate_benchmark(
        "nine-point",
        SimulationSpec {
            speed: 20.0,
            cutoff: Some(20.0),
            noise: Some(Disturbances::default()),
            seed: 5,
            ..SimulationSpec::default()
        },
    );
    let pass = dir.join("p.mcap");
    railwim::io::recording::write_pass(&pass, &sim.recording, &Default::default()).unwrap();
    let bank = dir.join("bank.rwb");
    crate::estimate::bank_10_40().save(&bank).unwrap();
    (
        pass.to_str().unwrap().to_string(),
        bank.to_str().unwrap().to_string(),
    )
}

#[test]
fn estimate_prints_the_table_and_json_with_errors_against_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let (pass, bank) = pass_and_bank(dir.path());
    let out = railwim(&["estimate", &pass, "--bank", &bank, "--cutoff", "20"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    println!("{text}");
    assert!(text.contains("method default"));
    assert_eq!(
        text.lines()
            .filter(|l| l.trim_end().ends_with('%') && l.starts_with("  "))
            .count(),
        12
    );
    let out = railwim(&[
        "estimate", &pass, "--bank", &bank, "--cutoff", "20", "--json",
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    let e_max = v["e_max"].as_f64().unwrap();
    assert!(e_max < 0.03, "e_max {e_max}");
    assert_eq!(v["estimate"]["axles"].as_array().unwrap().len(), 12);
    assert_eq!(v["truth_errors"].as_array().unwrap().len(), 12);
    // The paper's method on the same pass, for comparison, is far off at 20 Hz.
    let out = railwim(&[
        "estimate", &pass, "--bank", &bank, "--method", "paper", "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).expect("JSON");
    assert!(v["e_max"].as_f64().unwrap() > 3.0 * e_max);
    // The pass drawn: 12 axles × 2 wheels, none alarmed; 18 channels × (measured, fit,
    // residual).
    let svg = dir.path().join("p.svg");
    let out = railwim(&[
        "estimate",
        &pass,
        "--bank",
        &bank,
        "--cutoff",
        "20",
        "--plot",
        svg.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = std::fs::read_to_string(&svg).unwrap();
    assert!(text.starts_with("<svg"));
    assert_eq!(text.matches("data-alarmed=\"false\"").count(), 24);
    assert_eq!(text.matches("<polyline").count(), 54);
}

#[test]
fn estimate_weighs_on_the_axles_in_the_strain_and_checks_a_message_against_them() {
    let dir = tempfile::tempdir().unwrap();
    let (pass, bank) = pass_and_bank(dir.path());
    let json = |extra: &[&str]| -> serde_json::Value {
        let mut args = vec![
            "estimate", &pass, "--bank", &bank, "--cutoff", "20", "--json",
        ];
        args.extend_from_slice(extra);
        let out = railwim(&args);
        assert!(out.status.success(), "{}", stderr(&out));
        serde_json::from_slice(&out.stdout).expect("JSON")
    };
    let message = json(&[]);
    let strain = json(&["--axles-from-strain"]);
    assert_eq!(strain["estimate"]["axle_source"], "strain");
    assert_eq!(strain["estimate"]["axles"].as_array().unwrap().len(), 12);
    let (em, es) = (
        message["e_max"].as_f64().unwrap(),
        strain["e_max"].as_f64().unwrap(),
    );
    assert!(es <= 1.5 * em, "{es} without the message, {em} with it");
    // The true message agrees with the strain: weighed on it, no fault.
    let checked = json(&["--check-detector"]);
    assert_eq!(checked["estimate"]["axle_source"], "message");
    assert!(checked["estimate"].get("detector_faults").is_none());
    // Without a bank either: one is built over the speeds the strain shows.
    let out = railwim(&["estimate", &pass, "--cutoff", "20", "--axles-from-strain"]);
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("axles: found in the strain alone"), "{text}");
    assert!(
        stderr(&out).contains("built a basis bank"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn estimate_names_bad_files_keys_and_values() {
    let dir = tempfile::tempdir().unwrap();
    let (pass, bank) = pass_and_bank(dir.path());
    assert_fails_naming(
        &railwim(&["estimate", "nope.mcap", "--bank", &bank]),
        &["nope.mcap"],
    );
    let cfg = dir.path().join("bad.toml");
    std::fs::write(&cfg, "[estimator]\ncutof_hz = 20.0\n").unwrap();
    let cfg = cfg.to_str().unwrap();
    assert_fails_naming(
        &railwim(&["estimate", &pass, "--bank", &bank, "--config", cfg]),
        &["bad.toml", "cutof_hz"],
    );
    // A configuration whose basis differs from the bank's names the parameter.
    let cfg2 = dir.path().join("stiff.toml");
    std::fs::write(&cfg2, "[basis]\nspeed_min = 10.0\nspeed_max = 40.0\nspeeds = 31\n[basis.track]\nsleeper_stiffness = 6.0e7\n").unwrap();
    assert_fails_naming(
        &railwim(&[
            "estimate",
            &pass,
            "--bank",
            &bank,
            "--config",
            cfg2.to_str().unwrap(),
        ]),
        &["sleeper_stiffness"],
    );
    assert_fails_naming(
        &railwim(&["estimate", &pass, "--bank", &bank, "--cutoff", "900"]),
        &["cutoff_hz", "900"],
    );
}

#[test]
fn campaign_writes_the_grid_as_csv_svg_and_png() {
    let dir = tempfile::tempdir().unwrap();
    let (_, bank) = pass_and_bank(dir.path());
    let out_dir = dir.path().join("campaign");
    let out = railwim(&[
        "campaign",
        "--layout",
        "fixtures/layouts/nine-point.toml",
        "--layout",
        TWO_POINT,
        "--speeds",
        "15:35:2",
        "--cutoffs",
        "15:30:3",
        "--bank",
        &bank,
        "--out",
        out_dir.to_str().unwrap(),
    ]);
    assert!(out.status.success(), "{}", stderr(&out));
    println!("{}", String::from_utf8_lossy(&out.stdout));
    let csv = std::fs::read_to_string(out_dir.join("emax.csv")).unwrap();
    // Header + 2 speeds × 3 cut-offs × 2 layouts × 2 methods.
    assert_eq!(csv.lines().count(), 1 + 24);
    for layout in ["nine-point", "two-point"] {
        let svg = std::fs::read_to_string(out_dir.join(format!("{layout}.svg"))).unwrap();
        assert!(svg.contains("PAPER") && svg.contains("DEFAULT"));
        let png = std::fs::read(out_dir.join(format!("{layout}.png"))).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("summary.json")).unwrap())
            .unwrap();
    let rows = summary["summary"].as_array().unwrap();
    let mean = |layout: &str, method: &str| {
        rows.iter()
            .find(|r| r["layout"] == layout && r["method"] == method)
            .unwrap()["mean_e_max"]
            .as_f64()
            .unwrap()
    };
    assert!(mean("nine-point", "default") < mean("nine-point", "paper") / 3.0);
    assert!(mean("two-point", "default") < mean("two-point", "paper") / 3.0);
    // A bad grid is named.
    assert_fails_naming(
        &railwim(&[
            "campaign", "--layout", TWO_POINT, "--speeds", "40:10:3", "--out", "x",
        ]),
        &["--speeds", "40:10:3"],
    );
}

#[test]
fn serve_and_replay_name_what_is_wrong() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("station.toml");
    std::fs::write(&bad, "[http]\nbnd = \"127.0.0.1:1\"\n").unwrap();
    let out = railwim(&["serve", "--config", bad.to_str().unwrap()]);
    assert_fails_naming(&out, &["bnd", "station.toml"]);
    let out = Command::new(env!("CARGO_BIN_EXE_railwim"))
        .args(["serve"])
        .env("RAILWIM__PASSES__TRIGGER_UE", "-3")
        .env("RAILWIM__DATA__DIR", dir.path())
        .output()
        .unwrap();
    assert_fails_naming(&out, &["passes.trigger_ue", "-3"]);
    let out = railwim(&["replay", "no/such/pass.mcap"]);
    assert_fails_naming(&out, &["no/such/pass.mcap"]);
    let out = railwim(&[
        "replay",
        "fixtures/passes/benchmark.mcap",
        "--speed",
        "fast",
    ]);
    assert_fails_naming(&out, &["--speed", "fast"]);
}

/// `railwim wheel-campaign` on a small grid (a flat map of the test's speeds and loads
/// from its `--config`): the 60 mm flat found within 5 mm, the round wheels without a
/// flat or an alarm, every file written; a train without a flat to vary is refused by
/// name.
#[test]
fn the_wheel_campaign_finds_the_flat_and_writes_its_tables() {
    let dir = tempfile::tempdir().unwrap();
    let config = dir.path().join("map.toml");
    std::fs::write(
        &config,
        "[flat_map]\nlengths_mm = [20.0, 40.0, 60.0, 80.0, 100.0]\nspeeds = [17.5, 20.0, 22.5]\n\
         static_loads_kn = [70.0, 95.0, 120.0]\n",
    )
    .unwrap();
    let out = dir.path().join("wc");
    let o = railwim(&[
        "wheel-campaign",
        "--out",
        out.to_str().unwrap(),
        "--flats",
        "0,60",
        "--speeds",
        "20",
        "--payloads",
        "60",
        "--seeds",
        "1",
        "--config",
        config.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap();
    println!("{summary:#}");
    assert_eq!(summary["passes"], 2);
    assert_eq!(summary["flats_found"], 1);
    assert_eq!(summary["found_within_5_mm"], 1);
    // 24 round wheels on the round train, 23 beside the flat one.
    assert_eq!(summary["round_wheels"], 47);
    assert_eq!(summary["round_wheels_with_a_flat"], 0);
    assert_eq!(summary["round_wheels_with_a_wheel_alarm"], 0);
    let passes = std::fs::read_to_string(out.join("passes.csv")).unwrap();
    assert_eq!(passes.lines().count(), 3, "{passes}");
    let cells = std::fs::read_to_string(out.join("cells.csv")).unwrap();
    assert!(cells
        .lines()
        .next()
        .unwrap()
        .contains("detection_probability"));
    assert!(out.join("flat.map").exists());
    // One speed is no surface: said, and no plot written.
    assert!(String::from_utf8_lossy(&o.stderr).contains("no detection plot"));
    assert!(!out.join("detection.svg").exists());
    let o = railwim(&[
        "wheel-campaign",
        "--out",
        out.to_str().unwrap(),
        "--vehicle",
        "0",
        "--flats",
        "60",
        "--speeds",
        "20",
        "--config",
        config.to_str().unwrap(),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(
        !o.status.success() && e.contains("vehicle 0 (0-based) of the train has no flat"),
        "{e}"
    );
    // Noise-free: one pass a cell, seed 0, on the map already there; seeds with it are
    // refused by name.
    let free = dir.path().join("free");
    std::fs::create_dir_all(&free).unwrap();
    std::fs::copy(out.join("flat.map"), free.join("flat.map")).unwrap();
    let args = |extra: &[&str]| {
        let mut a = vec![
            "wheel-campaign",
            "--out",
            free.to_str().unwrap(),
            "--flats",
            "60",
            "--speeds",
            "20",
            "--payloads",
            "60",
            "--config",
            config.to_str().unwrap(),
            "--noise-free",
        ];
        a.extend_from_slice(extra);
        railwim(&a)
    };
    let o = args(&[]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let passes = std::fs::read_to_string(free.join("passes.csv")).unwrap();
    let rows: Vec<&str> = passes.lines().collect();
    assert_eq!(rows.len(), 2, "{passes}");
    let col = |name: &str| {
        let k = rows[0].split(',').position(|c| c == name).unwrap();
        rows[1].split(',').nth(k).unwrap().to_string()
    };
    assert_eq!((col("seed").as_str(), col("found").as_str()), ("0", "true"));
    let length: f64 = col("length_mm").parse().unwrap();
    assert!((length - 60.0).abs() < 3.0, "{length}");
    let o = args(&["--seeds", "1,2"]);
    assert_fails_naming(&o, &["--noise-free", "--seeds"]);
    // A value given twice would run and count its cells twice: refused before any pass.
    let (out_dir, cfg) = (free.to_str().unwrap(), config.to_str().unwrap());
    let twice = [
        "wheel-campaign",
        "--out",
        out_dir,
        "--config",
        cfg,
        "--flats",
        "60,60",
    ];
    assert_fails_naming(&railwim(&twice), &["--flats", "60", "twice"]);
    // The map a user names, built for other settings, is kept and refused, not rebuilt
    // over; and the configuration's [wheel_forces] is checked.
    let (pass, bank) = pass_and_bank(dir.path());
    let map = free.join("flat.map");
    let before = std::fs::read(&map).unwrap();
    let estimate = |extra: &[&str]| {
        let mut a = vec![
            "estimate",
            &pass,
            "--bank",
            &bank,
            "--cutoff",
            "20",
            "--wheel-forces",
        ];
        a.extend_from_slice(extra);
        railwim(&a)
    };
    let o = estimate(&["--flat-map", map.to_str().unwrap()]);
    assert_fails_naming(&o, &["flat.map", "another grid", "kept"]);
    assert_eq!(std::fs::read(&map).unwrap(), before);
    let nan = dir.path().join("nan.toml");
    std::fs::write(&nan, "[wheel_forces]\nknot_spacing_s = nan\n").unwrap();
    let o = estimate(&["--config", nan.to_str().unwrap()]);
    assert_fails_naming(&o, &["wheel_forces.knot_spacing_s", "NaN"]);
}
