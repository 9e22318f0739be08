//! The station's pass assembly: batches in any order, duplicated, with the axle message
//! in the middle of the stream, make the same pass the estimator weighs the same.

use railwim::estimate::{estimate, EstimatorConfig};
use railwim::io::recording::strain_batches;
use railwim::layout::LayoutSection;
use railwim::model::simulate::SimulationSpec;
use railwim::pass::{PassRecording, Side};
use railwim::service::config::StationConfig;
use railwim::station::passes::{PassAssembler, PassFlag, PassSection};

use crate::estimate::{bank_10_40, simulate_benchmark};

/// A clean pass with 2.2 s of signal before the first axle reaches the detector and
/// 10 m of run-out past the last point.
fn long_pass() -> PassRecording {
    simulate_benchmark(
        "two-point",
        SimulationSpec {
            speed: 20.0,
            first_axle: Some(10.3),
            tail: 10.0,
            ..SimulationSpec::default()
        },
    )
    .recording
}

/// Feeds `pass` in batches of 100, with batches of one channel out of order (every ninth
/// batch swapped with the one four later: the same channel's next batch, since the four
/// channels share their batch times) and every seventh batch sent twice, the axle message
/// a third of the way in; returns the assembler and the time of the last batch.
fn feed(pass: &PassRecording, skip: impl Fn(&str, Side, usize) -> bool) -> (PassAssembler, u64) {
    let mut asm = PassAssembler::new(
        "demo",
        &LayoutSection::default(),
        &PassSection::default(),
        120.0,
    );
    let mut batches = strain_batches(pass, 100);
    for k in (0..batches.len() - 4).step_by(9) {
        assert_eq!(batches[k].point, batches[k + 4].point);
        batches.swap(k, k + 4);
    }
    let third = batches.len() / 3;
    let mut last = 0;
    let mut late = 0;
    for (k, b) in batches.iter().enumerate() {
        if k == third {
            asm.push_train(pass.train.clone()).unwrap();
        }
        if skip(&b.point, b.side, k) {
            continue;
        }
        let times = if k % 7 == 0 { 2 } else { 1 };
        for _ in 0..times {
            let r = asm
                .push_strain(&b.point, b.side, b.start_ns, b.sample_rate_hz, &b.samples)
                .unwrap();
            late += matches!(r.verdict, railwim::station::ingest::Verdict::Late) as usize;
        }
        last = last.max(b.start_ns);
    }
    assert!(late > 10, "{late} late batches");
    (asm, last)
}

#[test]
fn a_reordered_duplicated_stream_assembles_into_the_same_pass() {
    let pass = long_pass();
    let (mut asm, last) = feed(&pass, |_, _, _| false);
    let mut done = asm.poll(last);
    assert_eq!(
        done.len(),
        1,
        "the pass closes once every channel has its samples"
    );
    let got = done.remove(0);
    assert!(got.flags.is_empty(), "{:?}", got.flags);
    assert_eq!(got.recording.channels.len(), 4);
    // The window: 2 s before the first axle's detector passage onwards.
    let c = &got.recording.channels[0];
    assert_eq!(c.start_ns, pass.train.first_axle_time_ns - 2_000_000_000);
    let config = EstimatorConfig::default();
    let a = estimate(bank_10_40(), &pass, &config).unwrap();
    let b = estimate(bank_10_40(), &got.recording, &config).unwrap();
    for (x, y) in a.axles.iter().zip(&b.axles) {
        assert!(
            (x.wheel_load_n - y.wheel_load_n).abs() <= 1e-5 * x.wheel_load_n,
            "axle {}: {} vs {}",
            x.axle,
            x.wheel_load_n,
            y.wheel_load_n
        );
    }
}

#[test]
fn a_channel_that_falls_silent_is_flagged_and_the_pass_kept() {
    let pass = long_pass();
    let n = strain_batches(&pass, 100).len();
    let (mut asm, last) = feed(&pass, |p, s, k| p == "m2" && s == Side::Right && k > n / 2);
    // Not complete: the pass waits for the silent channel...
    assert!(asm.poll(last).is_empty());
    assert_eq!(asm.open_passes(), 1);
    // ... and is kept, flagged, when the wait has run out.
    let done = asm.poll(last + 60_000_000_000);
    assert_eq!(done.len(), 1);
    assert!(matches!(
        &done[0].flags[..],
        [PassFlag::MissingSamples { point, side: Side::Right, missing }] if point == "m2" && *missing > 1000
    ));
}

#[test]
fn unusable_messages_and_channels_are_errors() {
    let pass = long_pass();
    let mut asm = PassAssembler::new(
        "demo",
        &LayoutSection::default(),
        &PassSection::default(),
        120.0,
    );
    let mut slow = pass.train.clone();
    slow.speed_mps = 1e-4;
    slow.axle_times_ns = None;
    slow.axle_speeds_mps = None;
    let e = asm.push_train(slow).unwrap_err();
    assert!(e.to_string().contains("absurd speed"), "{e}");
    let e = asm
        .push_strain("m9", Side::Left, 0, 1000.0, &[1.0])
        .unwrap_err();
    assert!(e.to_string().contains("m9/left"), "{e}");
    assert_eq!(asm.open_passes(), 0);
}

#[test]
fn an_offset_step_opens_one_strain_pass_that_ends() {
    // One channel steps by 100 µε and stays there (a drifting amplifier): a strain pass
    // opens, but the baseline starts again after 30 s out of band, so the pass ends and
    // later steps can open passes of their own.
    let config = StationConfig::default();
    let mut asm = PassAssembler::new(&config.station.id, &config.layout, &config.passes, 120.0);
    let t0: u64 = 1_797_000_000_000_000_000;
    let ms = 1_000_000u64;
    let mut last = t0;
    for b in 0..700u64 {
        let start = t0 + b * 100 * ms;
        for (point, side) in [
            ("m1", Side::Left),
            ("m1", Side::Right),
            ("m2", Side::Left),
            ("m2", Side::Right),
        ] {
            let level = if point == "m1" && side == Side::Left && b >= 20 {
                100.0
            } else {
                0.0
            };
            asm.push_strain(point, side, start, 1000.0, &[level; 100])
                .unwrap();
        }
        last = start + 100 * ms;
    }
    let opened = asm.take_opened();
    assert_eq!(opened.len(), 1, "{opened:?}");
    let done = asm.poll(last);
    assert_eq!(done.len(), 1, "the step's pass has closed");
    assert_eq!(asm.open_passes(), 0);
    let p = &done[0];
    assert!(p.flags.contains(&PassFlag::NoAxleMessage));
    let span_s = (p.window_end_ns - p.window_start_ns) as f64 * 1e-9;
    assert!(span_s < 40.0, "the pass spans {span_s} s");
}
