//! Channel health on an assembled pass: which strain channels are missing samples,
//! dead, saturated or noisy. A pass with such a channel is flagged (a scale that
//! detects a malfunction must not report a weight) and the channel's measure point is
//! left out of the fit while another point remains.

use super::alarms::{AlarmConfig, SensorFault};
use super::passes::{AssembledPass, PassFlag};
use crate::pass::Side;

/// One faulty channel.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelFault {
    pub point: String,
    pub side: Side,
    pub fault: SensorFault,
}

/// The faults of the channels of `pass`.
pub fn channel_faults(pass: &AssembledPass, cfg: &AlarmConfig) -> Vec<ChannelFault> {
    let mut out: Vec<ChannelFault> = pass
        .flags
        .iter()
        .filter_map(|f| match f {
            PassFlag::MissingSamples {
                point,
                side,
                missing,
            } => Some(ChannelFault {
                point: point.clone(),
                side: *side,
                fault: SensorFault::Missing { missing: *missing },
            }),
            _ => None,
        })
        .collect();
    let rec = &pass.recording;
    // Each channel's statistics, one channel a task on both cores.
    let stats: Vec<ChannelStats> = {
        use rayon::prelude::*;
        rec.channels
            .par_iter()
            .map(|c| ChannelStats::of(c, pass.quiet_end_ns))
            .collect()
    };
    let mut sorted: Vec<f64> = stats.iter().map(|s| s.range).collect();
    sorted.sort_by(f64::total_cmp);
    let median = if sorted.is_empty() {
        0.0
    } else {
        sorted[sorted.len() / 2]
    };
    let already = |out: &[ChannelFault], point: &str, side: Side| {
        out.iter().any(|f| f.point == point && f.side == side)
    };
    for (c, st) in rec.channels.iter().zip(&stats) {
        if already(&out, &c.point, c.side) {
            continue;
        }
        let fault = |fault| ChannelFault {
            point: c.point.clone(),
            side: c.side,
            fault,
        };
        // Dead: no response while the others see a train.
        if pass.has_train && median > 0.0 && st.range < cfg.min_signal_ratio * median {
            out.push(fault(SensorFault::Dead {
                peak_to_peak_ue: st.range,
                median_ue: median,
            }));
            continue;
        }
        // Saturated: the extreme value held over a run of samples.
        if let Some((value, run)) = st.extreme_run {
            if run >= cfg.saturation_samples && cfg.saturation_samples > 0 {
                out.push(fault(SensorFault::Saturated {
                    value_ue: value,
                    samples: run,
                }));
                continue;
            }
        }
        // Noisy: RMS about the mean in the quiet stretch.
        if let Some(rms) = st.quiet_rms {
            if rms > cfg.max_noise_ue {
                out.push(fault(SensorFault::Noisy {
                    rms_ue: rms,
                    limit_ue: cfg.max_noise_ue,
                }));
            }
        }
    }
    out
}

/// What the health tests read of one channel over the pass.
struct ChannelStats {
    /// Peak-to-peak of its finite samples (0 with none), for the dead-channel test.
    range: f64,
    /// The longest run at its maximum or minimum ([`extreme_run`]), where it has a finite
    /// sample.
    extreme_run: Option<(f64, usize)>,
    /// RMS about the mean in the quiet stretch before the train, where it holds at
    /// least 10 finite samples.
    quiet_rms: Option<f64>,
}

impl ChannelStats {
    fn of(c: &crate::pass::StrainChannel, quiet_end_ns: u64) -> ChannelStats {
        let (lo, hi) = finite_range(&c.samples);
        let quiet_n =
            (((quiet_end_ns.saturating_sub(c.start_ns)) as f64) * 1e-9 * c.sample_rate_hz) as usize;
        let quiet: Vec<f64> = c.samples[..quiet_n.min(c.samples.len())]
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .collect();
        let quiet_rms = (quiet.len() >= 10).then(|| {
            let mean = quiet.iter().sum::<f64>() / quiet.len() as f64;
            (quiet.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / quiet.len() as f64).sqrt()
        });
        ChannelStats {
            range: if hi >= lo { hi - lo } else { 0.0 },
            extreme_run: (hi >= lo).then(|| extreme_run(&c.samples, lo, hi)),
            quiet_rms,
        }
    }
}

/// The least and the largest finite sample (∞ and −∞ with none).
fn finite_range(samples: &[f64]) -> (f64, f64) {
    samples
        .iter()
        .copied()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), v| {
            (l.min(v), h.max(v))
        })
}

/// The longest run of consecutive samples equal to `hi` (the maximum) or `lo` (the
/// minimum), the maximum's first.
fn extreme_run(samples: &[f64], lo: f64, hi: f64) -> (f64, usize) {
    let mut best = (hi, 0);
    for target in [hi, lo] {
        let mut run = 0;
        for &v in samples {
            if v == target {
                run += 1;
                if run > best.1 {
                    best = (target, run);
                }
            } else {
                run = 0;
            }
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    fn longest_extreme_run(x: &[f64]) -> (f64, usize) {
        let (lo, hi) = finite_range(x);
        extreme_run(x, lo, hi)
    }

    #[test]
    fn a_clipped_run_is_found() {
        let mut x: Vec<f64> = (0..100).map(|k| (k as f64 * 0.1).sin() * 100.0).collect();
        for v in &mut x[30..60] {
            *v = 80.0;
        }
        // 80 is not the maximum (100·sin reaches ~99.9): the run at the maximum is short.
        assert!(longest_extreme_run(&x).1 < 3);
        for v in &mut x {
            *v = v.min(80.0);
        }
        let (value, run) = longest_extreme_run(&x);
        assert_eq!(value, 80.0);
        assert!(run >= 30, "{run}");
    }
}
