//! The station's pass assembly: batches in any order, duplicated, with the axle message
//! in the middle of the stream, make the same pass the estimator weighs the same.

use railwim::estimate::{estimate, EstimatorConfig, PassEstimate};
use railwim::io::recording::{strain_batches, StrainBatch};
use railwim::layout::LayoutSection;
use railwim::model::simulate::SimulationSpec;
use railwim::pass::{PassRecording, Side};
use railwim::service::config::StationConfig;
use railwim::station::ingest::BatchReport;
use railwim::station::passes::{
    AssembledPass, AssemblyError, PassAssembler, PassFlag, PassSection, TrainTaken,
};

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
        60.0,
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
        // The station clock: the newest batch so far.
        let now = last.max(b.start_ns);
        if k == third {
            asm.push_train(pass.train.clone(), now).unwrap();
        }
        if skip(&b.point, b.side, k) {
            continue;
        }
        let times = if k % 7 == 0 { 2 } else { 1 };
        for _ in 0..times {
            let r = push(&mut asm, b, now);
            late += matches!(r.verdict, railwim::station::ingest::Verdict::Late { .. }) as usize;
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
        eprintln!(
            "axle {}: reassembled vs direct {:.2e}",
            x.axle,
            (x.wheel_load_n - y.wheel_load_n).abs() / x.wheel_load_n
        );
    }
    // Within 1e-5 with a constant zero; the zero's slope spans the recording, whose
    // window differs (2e-5).
    assert_same_loads(&a, &b, 4e-5);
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
        60.0,
    );
    let mut slow = pass.train.clone();
    slow.speed_mps = 1e-4;
    slow.axle_times_ns = None;
    slow.axle_speeds_mps = None;
    let now = pass.train.first_axle_time_ns;
    let e = asm.push_train(slow, now).unwrap_err();
    assert!(e.to_string().contains("absurd speed"), "{e}");
    let e = asm
        .push_strain("m9", Side::Left, now, 1000.0, &[1.0], now)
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
    let mut asm = PassAssembler::new(
        &config.station.id,
        &config.layout,
        &config.passes,
        120.0,
        60.0,
    );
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
            asm.push_strain(point, side, start, 1000.0, &[level; 100], start)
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

/// Pushes batch `b` at station clock `now`.
fn push(asm: &mut PassAssembler, b: &StrainBatch, now: u64) -> BatchReport {
    asm.push_strain(
        &b.point,
        b.side,
        b.start_ns,
        b.sample_rate_hz,
        &b.samples,
        now,
    )
    .unwrap()
}

fn assembler() -> PassAssembler {
    PassAssembler::new(
        "demo",
        &LayoutSection::default(),
        &PassSection::default(),
        120.0,
        60.0,
    )
}

/// Feeds every batch of `pass` in order, the station clock at each batch's start;
/// returns the passes closed on the way.
fn stream(asm: &mut PassAssembler, pass: &PassRecording) -> Vec<AssembledPass> {
    let mut done = Vec::new();
    for b in strain_batches(pass, 100) {
        push(asm, &b, b.start_ns);
        done.extend(asm.poll(b.start_ns));
    }
    done
}

#[test]
fn a_resent_axle_message_and_a_second_train_in_its_window_make_one_pass() {
    // Failure 1 of #12: the same message twice 50 ms apart plus another train id in the
    // same window gave three weighed passes of one train.
    let pass = long_pass();
    let mut asm = assembler();
    let now = pass.train.first_axle_time_ns;
    let first = asm.push_train(pass.train.clone(), now).unwrap();
    assert!(matches!(first, TrainTaken::Opened(_)), "{first:?}");
    let again = asm
        .push_train(pass.train.clone(), now + 50_000_000)
        .unwrap();
    assert_eq!(again, TrainTaken::Duplicate(first.pass_id().to_string()));
    let mut other = pass.train.clone();
    other.train_id = "another train".into();
    match asm.push_train(other.clone(), now + 60_000_000) {
        Err(AssemblyError::Conflict { pass_id, other, .. }) => {
            assert_eq!(pass_id, first.pass_id());
            assert_eq!(other, pass.train.train_id);
        }
        r => panic!("a second train in the window was taken: {r:?}"),
    }
    let done = stream(&mut asm, &pass);
    assert_eq!(done.len(), 1, "one pass");
    assert_eq!(asm.open_passes(), 0);
    // Once closed, a resend is still known, and another train in its window refused.
    let end = done[0].window_end_ns;
    assert_eq!(
        asm.push_train(pass.train.clone(), end).unwrap(),
        TrainTaken::Duplicate(first.pass_id().to_string())
    );
    assert!(matches!(
        asm.push_train(other, end),
        Err(AssemblyError::Conflict { .. })
    ));
    assert_eq!(asm.open_passes(), 0);
    assert_eq!(asm.take_opened().len(), 1);
}

#[test]
fn input_outside_the_station_clock_or_too_long_is_refused() {
    let pass = long_pass();
    let mut asm = assembler();
    let now = pass.train.first_axle_time_ns;
    // Failure 6 of #12: an axle message timed in 1970, and one far ahead.
    for t in [0, now - 200_000_000_000, now + 61_000_000_000] {
        let mut msg = pass.train.clone();
        msg.first_axle_time_ns = t;
        msg.axle_times_ns = None;
        let e = asm.push_train(msg, now).unwrap_err();
        assert!(matches!(e, AssemblyError::Clock(_)), "{e}");
    }
    // A speed of 1e6 m/s.
    let mut fast = pass.train.clone();
    fast.speed_mps = 1e6;
    fast.axle_times_ns = None;
    fast.axle_speeds_mps = None;
    let e = asm.push_train(fast, now).unwrap_err();
    assert!(matches!(e, AssemblyError::AbsurdSpeed(_)), "{e}");
    // Failure 5: one batch of 1,000,000 samples (1000 s at 1 kHz) is refused...
    let big = vec![0.0; 1_000_000];
    let e = asm
        .push_strain("m1", Side::Left, now, 1000.0, &big, now)
        .unwrap_err();
    assert!(matches!(e, AssemblyError::BatchTooLong { .. }), "{e}");
    // ... as is a batch that ends beyond the lead, or before the history.
    let e = asm
        .push_strain(
            "m1",
            Side::Left,
            now + 59_500_000_000,
            1000.0,
            &[0.0; 1000],
            now,
        )
        .unwrap_err();
    assert!(matches!(e, AssemblyError::Clock(_)), "{e}");
    let e = asm
        .push_strain("m1", Side::Left, 1_000_000, 1000.0, &[0.0; 100], now)
        .unwrap_err();
    assert!(matches!(e, AssemblyError::Clock(_)), "{e}");
    assert_eq!(asm.open_passes(), 0);
    // ... and the channel then takes the pass as if nothing had come.
    asm.push_train(pass.train.clone(), now).unwrap();
    let done = stream(&mut asm, &pass);
    assert_eq!(done.len(), 1);
    assert!(done[0].flags.is_empty(), "{:?}", done[0].flags);
}

#[test]
fn a_batch_ahead_of_the_clock_leaves_a_hole_the_pass_waits_for() {
    // A note of #12: a batch 30 s ahead made the later batches late; a pass must not
    // close on the lead batch's end while its own samples are still coming.
    let pass = long_pass();
    let mut asm = assembler();
    let now = pass.train.first_axle_time_ns;
    let t0 = pass.channels[0].start_ns;
    for c in &pass.channels {
        asm.push_strain(
            &c.point,
            c.side,
            t0 + 30_000_000_000,
            1000.0,
            &[0.0; 100],
            t0,
        )
        .unwrap();
    }
    asm.push_train(pass.train.clone(), now).unwrap();
    // Where the pass closes without the early batch.
    let batches = strain_batches(&pass, 100);
    let closes_at = |asm: &mut PassAssembler| {
        batches.iter().enumerate().find_map(|(k, b)| {
            let r = push(asm, b, b.start_ns);
            assert_eq!(r.taken(b.samples.len()), b.samples.len(), "{:?}", r.verdict);
            asm.poll(b.start_ns).pop().map(|p| (k, p))
        })
    };
    let mut plain = assembler();
    plain.push_train(pass.train.clone(), now).unwrap();
    let (want, _) = closes_at(&mut plain).expect("the pass closes");
    let (got, p) = closes_at(&mut asm).expect("the pass closes");
    assert_eq!(got, want, "the pass closes on its own samples");
    assert!(p.flags.is_empty(), "{:?}", p.flags);
}

#[test]
fn back_to_back_trains_keep_the_previous_train_out_of_the_quiet_stretch() {
    // A note of #12: with trains back to back, the pre-trigger window reached into the
    // previous train, and the second pass was not weighed.
    let pass = long_pass();
    let mut asm = assembler();
    asm.push_train(pass.train.clone(), pass.train.first_axle_time_ns)
        .unwrap();
    let first = stream(&mut asm, &pass);
    assert_eq!(first.len(), 1);
    // The same train again, its samples right after the first's, cut so that its first
    // axle comes 0.7 s after its first sample: the 2 s pre-trigger would reach 0.9 s
    // back into the first train's window.
    let cut = 1500;
    let data_end = pass.channels[0].sample_time_ns(pass.channels[0].samples.len());
    let mut second = pass.clone();
    let shift = data_end - second.channels[0].sample_time_ns(cut);
    for c in &mut second.channels {
        c.samples.drain(..cut);
        c.start_ns = data_end;
    }
    second.train.first_axle_time_ns += shift;
    if let Some(ts) = &mut second.train.axle_times_ns {
        ts.iter_mut().for_each(|t| *t += shift);
    }
    assert!(second.train.first_axle_time_ns < first[0].window_end_ns + 2_000_000_000);
    second.train.train_id = "second".into();
    asm.push_train(second.train.clone(), second.train.first_axle_time_ns)
        .unwrap();
    let done = stream(&mut asm, &second);
    assert_eq!(done.len(), 1);
    let p = &done[0];
    assert!(
        p.window_start_ns >= first[0].window_end_ns,
        "the window starts {:.2} s before the previous train's end",
        (first[0].window_end_ns - p.window_start_ns) as f64 * 1e-9
    );
    assert!(p.flags.is_empty(), "{:?}", p.flags);
    let config = EstimatorConfig::default();
    let a = estimate(bank_10_40(), &first[0].recording, &config).unwrap();
    let b = estimate(bank_10_40(), &p.recording, &config).unwrap();
    assert_same_loads(&a, &b, 1e-3);
}

/// The channel verdicts and the zero of the assembled pass.
mod health {
    use railwim::estimate::{estimate, EstimatorConfig};
    use railwim::model::measurement::Uniform;
    use railwim::pass::{PassRecording, Side};
    use railwim::station::alarms::{AlarmConfig, SensorFault};
    use railwim::station::health::{channel_faults, ChannelFault};
    use railwim::station::passes::AssembledPass;

    use super::{assert_same_loads, feed, long_pass};
    use crate::estimate::bank_10_40;

    /// `pass` fed through the assembler (reordered, duplicated) and closed.
    fn assembled(pass: &PassRecording) -> AssembledPass {
        let (mut asm, last) = feed(pass, |_, _, _| false);
        let mut done = asm.poll(last);
        assert_eq!(done.len(), 1);
        done.remove(0)
    }

    fn index(pass: &PassRecording, point: &str, side: Side) -> usize {
        pass.channels
            .iter()
            .position(|c| c.point == point && c.side == side)
            .unwrap()
    }

    fn peak_to_peak(x: &[f64]) -> f64 {
        let hi = x.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        let lo = x.iter().cloned().fold(f64::INFINITY, f64::min);
        hi - lo
    }

    /// The samples of channel `k` of `pass` from `from_ns` to `to_ns`.
    fn stretch(pass: &PassRecording, k: usize, from_ns: u64, to_ns: u64) -> std::ops::Range<usize> {
        let c = &pass.channels[k];
        let at =
            |t: u64| ((t.saturating_sub(c.start_ns)) as f64 * 1e-9 * c.sample_rate_hz) as usize;
        at(from_ns)..at(to_ns).min(c.samples.len())
    }

    #[test]
    fn a_dead_channel_is_named_and_one_just_above_the_limit_is_not() {
        let cfg = AlarmConfig::default();
        let pass = long_pass();
        let k = index(&pass, "m1", Side::Left);
        // The limit is a fraction of the median peak-to-peak of the four channels: with
        // m1/left weak, that is m2's (the symmetric train gives both rails the same).
        let m1 = peak_to_peak(&pass.channels[k].samples);
        let m2 = peak_to_peak(&pass.channels[index(&pass, "m2", Side::Left)].samples);
        let limit_scale = cfg.min_signal_ratio * m2 / m1;
        println!("m1 {m1:.1} µε, m2 {m2:.1} µε peak to peak: dead below {limit_scale:.4} of m1");
        let with_scale = |s: f64| {
            let mut p = pass.clone();
            p.channels[k].samples.iter_mut().for_each(|v| *v *= s);
            channel_faults(&assembled(&p), &cfg)
        };
        // Healthy as simulated.
        assert_eq!(with_scale(1.0), vec![]);
        // An amplifier giving 1 % of the signal: dead, and only that channel.
        let faults = with_scale(0.01);
        println!("{faults:?}");
        match &faults[..] {
            [ChannelFault {
                point,
                side: Side::Left,
                fault:
                    SensorFault::Dead {
                        peak_to_peak_ue,
                        median_ue,
                    },
            }] if point == "m1" => {
                assert!(
                    (peak_to_peak_ue / (0.01 * m1) - 1.0).abs() < 0.01,
                    "{peak_to_peak_ue}"
                );
                assert!((median_ue / m2 - 1.0).abs() < 0.01, "{median_ue}");
            }
            other => panic!("not one dead m1/left: {other:?}"),
        }
        // Just under the limit (5 % more signal than the dead threshold) and just over it.
        assert_eq!(with_scale(1.05 * limit_scale), vec![]);
        assert!(matches!(
            &with_scale(0.95 * limit_scale)[..],
            [ChannelFault { point, side: Side::Left, fault: SensorFault::Dead { .. } }] if point == "m1"
        ));
    }

    #[test]
    fn a_noisy_channel_is_named_and_one_just_under_the_limit_is_not() {
        let cfg = AlarmConfig::default();
        let pass = long_pass();
        let k = index(&pass, "m2", Side::Right);
        // The quiet stretch of the assembled pass: 2 s before the first axle's detector
        // passage. Seeded uniform noise, of RMS `rms` exactly over that stretch, on the
        // samples before the passage.
        let first = pass.train.first_axle_time_ns;
        let quiet = stretch(&pass, k, first - 2_000_000_000, first);
        let before = stretch(&pass, k, 0, first);
        let mut rng = Uniform::new(17, 1);
        let mut noise: Vec<f64> = before.clone().map(|_| rng.centred(0.0, 1.0)).collect();
        let q = &noise[quiet.clone()];
        let mean = q.iter().sum::<f64>() / q.len() as f64;
        let rms = (q.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / q.len() as f64).sqrt();
        noise.iter_mut().for_each(|v| *v = (*v - mean) / rms);
        let with_rms = |r: f64| {
            let mut p = pass.clone();
            for (x, n) in p.channels[k].samples[before.clone()].iter_mut().zip(&noise) {
                *x += r * n;
            }
            channel_faults(&assembled(&p), &cfg)
        };
        let over = with_rms(1.2 * cfg.max_noise_ue);
        println!("{over:?}");
        match &over[..] {
            [ChannelFault {
                point,
                side: Side::Right,
                fault: SensorFault::Noisy { rms_ue, limit_ue },
            }] if point == "m2" => {
                assert_eq!(*limit_ue, cfg.max_noise_ue);
                assert!(
                    (rms_ue / (1.2 * cfg.max_noise_ue) - 1.0).abs() < 0.01,
                    "{rms_ue}"
                );
            }
            other => panic!("not one noisy m2/right: {other:?}"),
        }
        // Just under the limit: no fault.
        assert_eq!(with_rms(0.95 * cfg.max_noise_ue), vec![]);
    }

    #[test]
    fn a_thermal_offset_is_zeroed_from_the_quiet_stretch() {
        let pass = long_pass();
        let k = index(&pass, "m1", Side::Right);
        let mut warm = pass.clone();
        warm.channels[k].samples.iter_mut().for_each(|v| *v += 40.0);
        let (cold, hot) = (assembled(&pass), assembled(&warm));
        assert_eq!(channel_faults(&hot, &AlarmConfig::default()), vec![]);
        // The raw window keeps the offset; the pass the estimator sees has it removed.
        let quiet = stretch(&hot.recording, k, 0, hot.quiet_end_ns);
        assert!(quiet.len() > 1900, "{quiet:?}");
        let mean = |x: &[f64]| x.iter().sum::<f64>() / x.len() as f64;
        // (The simulated signal itself is not quite nil there: the train is on its way.)
        let raw = mean(&hot.raw.channels[k].samples[quiet.clone()]);
        let raw_cold = mean(&cold.raw.channels[k].samples[quiet.clone()]);
        let zeroed = mean(&hot.recording.channels[k].samples[quiet.clone()]);
        println!(
            "quiet stretch: raw mean {raw:.6} µε ({raw_cold:.6} µε without the offset), zeroed {zeroed:.2e} µε"
        );
        // The history holds f32: half an ulp is 6e-8 of the value held.
        let ulp = |v: f64| f32::EPSILON as f64 * (v.abs() + 40.0);
        assert!(
            (raw - raw_cold - 40.0).abs() < ulp(raw),
            "{raw} vs {raw_cold}"
        );
        assert!(zeroed.abs() < 1e-9, "{zeroed}");
        for (a, b) in hot.recording.channels[k]
            .samples
            .iter()
            .zip(&cold.recording.channels[k].samples)
        {
            assert!((a - b).abs() < ulp(*a), "{a} vs {b}");
        }
        // Weighed: the same loads as without the offset.
        let config = EstimatorConfig::default();
        let (a, b) = (
            estimate(bank_10_40(), &cold.recording, &config).unwrap(),
            estimate(bank_10_40(), &hot.recording, &config).unwrap(),
        );
        // (8e-9 apart: the f32 rounding of the offset samples, in a zero with a slope.)
        assert_same_loads(&a, &b, 2e-8);
    }
}

/// Every axle's wheel load of `b` within `rel` of `a`'s.
fn assert_same_loads(a: &PassEstimate, b: &PassEstimate, rel: f64) {
    for (x, y) in a.axles.iter().zip(&b.axles) {
        assert!(
            (x.wheel_load_n - y.wheel_load_n).abs() <= rel * x.wheel_load_n,
            "axle {}: {} vs {}",
            x.axle,
            x.wheel_load_n,
            y.wheel_load_n
        );
    }
}
