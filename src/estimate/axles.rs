//! Axles from the strain alone: how many, when each reached each measure point, hence
//! each axle's speed, the train's acceleration and the axle spacings, without a wheel
//! detector. What it finds is an axle message ([`TrainMessage`]) the estimator weighs on
//! as on a detector's, refining the positions further from the strain.
//!
//! 1. **Kinematics, coarse** ([`coarse_kinematics`], no basis needed): each point's signal
//!    first and last rises above a quarter of its peak when the train's first and last
//!    heavy axles arrive. Those times against the points' positions give the direction and
//!    the speed at the train's front and back.
//! 2. **Matched filter**: each point's signal (both rails' mean, zeroed on the quiet ends
//!    of the window) is correlated with the point's elementary function through the
//!    measurement chain at the train's speed ([`super::chain`]), on rows of at most 4 cm
//!    of travel, so that an axle arriving at the point at time t gives a peak at t.
//! 3. **Delay and sum**: the points' filter outputs, each delayed by its travel time to
//!    the middle of the station, are summed. Its peaks above the noise (`min_snr`
//!    standard deviations, from the samples' first differences) and above
//!    `min_relative_peak` of the largest are axles, no two closer than
//!    `min_axle_spacing_m` of travel. A heavy axle's passage also leaves small side lobes
//!    about 3 m either side, where the rail lifts: a peak where the strain itself is not
//!    in tension is no axle, and one that slips through is weighed with the rest, carries
//!    no load, and is dropped ([`weigh_on`]).
//! 4. **Arrivals**: each axle's peak at each point, near where the sum puts it, to a
//!    fraction of a row by a parabola; across the points they give its speed (the slope of
//!    position against time) and its arrival at the middle. The speeds over time give the
//!    train's speed and acceleration, least squares, and from them the spacings.
//!
//! A confidence per axle is the share of the points that saw it where the others put it,
//! times min(1, SNR / 4·`min_snr`). Flags say what could not be resolved: axles closer
//! than the resolution of the chain at that speed, a train slowing to a stop on the site,
//! points that disagree on the axle count.

use serde::{Deserialize, Serialize};

use super::assembly::{point_signals, PointSignal};
use super::basis::BasisBank;
use super::chain::{blend_at, Chain};
use super::{
    estimate, estimate_with_fits, AxleSource, ChannelFit, EstimateError, EstimatorConfig, Flag,
    PassEstimate,
};
use crate::pass::{Direction, PassRecording, TrainMessage};

/// How axles are found in the strain (`[estimator.detection]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectionConfig {
    /// Peaks of the summed filter closer than this (m of travel) are one axle.
    pub min_axle_spacing_m: f64,
    /// A peak must stand this many robust standard deviations above the noise.
    pub min_snr: f64,
    /// And be at least this fraction of the train's largest peak.
    pub min_relative_peak: f64,
    /// The precision of the positions found, m: the refinement's prior on them.
    pub position_uncertainty_m: f64,
}

impl Default for DetectionConfig {
    fn default() -> Self {
        DetectionConfig {
            min_axle_spacing_m: 1.0,
            min_snr: 8.0,
            min_relative_peak: 0.06,
            position_uncertainty_m: 0.2,
        }
    }
}

/// The train's motion from the signals' first and last rises.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CoarseKinematics {
    pub direction: Direction,
    /// Speed at the front and the back of the train, m/s, and when the front and back
    /// crossed the middle of the station, s after the recording's time zero.
    pub front_mps: f64,
    pub back_mps: f64,
    pub front_s: f64,
    pub back_s: f64,
}

impl CoarseKinematics {
    /// Speed at time t (s), linear between the front's and the back's, held beyond.
    pub fn speed(&self, t: f64) -> f64 {
        if self.back_s <= self.front_s {
            return self.front_mps;
        }
        let w = ((t - self.front_s) / (self.back_s - self.front_s)).clamp(0.0, 1.0);
        self.front_mps + w * (self.back_mps - self.front_mps)
    }
}

/// One axle as the strain saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DetectedAxle {
    /// Arrival at the middle of the station, s after the recording's time zero.
    pub time_s: f64,
    /// Its speed through the points, m/s (None on one point).
    pub speed_mps: Option<f64>,
    /// The summed filter's peak over its noise.
    pub snr: f64,
    /// The points that saw it where the others put it.
    pub points_seen: usize,
    /// RMS of its arrivals about its straight line through the points, m of travel.
    pub spread_m: f64,
    /// In [0, 1]: `points_seen / points · min(1, snr / (4·min_snr))`.
    pub confidence: f64,
}

/// The axles found in a pass.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectedAxles {
    /// The axle message the strain gives: axles, times and speeds at the middle of the
    /// station (its `reference_position_m`).
    pub message: TrainMessage,
    pub axles: Vec<DetectedAxle>,
    pub acceleration_mps2: f64,
    pub flags: Vec<Flag>,
    pub frame: Frame,
}

/// A point's zeroed mean signal on rows of at most `row_travel` metres at `v_max`.
struct Rows {
    position: f64,
    bank_point: usize,
    /// Time of row 0's centre, s after time zero; rows per second.
    start: f64,
    rate: f64,
    /// The channels' own rate, Hz.
    sample_rate: f64,
    values: Vec<f64>,
}

/// The train's direction and its speed at the front and back, from each point's first
/// and last rise above a quarter of its own peak.
pub fn coarse_kinematics(pass: &PassRecording) -> Result<CoarseKinematics, EstimateError> {
    let mut points: Vec<(f64, f64, f64)> = Vec::new(); // (position, first, last)
    let mut ids: Vec<&str> = pass.channels.iter().map(|c| c.point.as_str()).collect();
    ids.sort_unstable();
    ids.dedup();
    for id in ids {
        let chans: Vec<_> = pass.channels.iter().filter(|c| c.point == id).collect();
        let c0 = chans[0];
        if !(c0.sample_rate_hz.is_finite() && c0.sample_rate_hz > 0.0) {
            return Err(EstimateError::AxleMessage {
                field: "sample_rate_hz",
                why: format!("channel {id} has rate {}", c0.sample_rate_hz),
            });
        }
        for c in &chans {
            if let Some(index) = c.samples.iter().position(|v| !v.is_finite()) {
                return Err(EstimateError::NonFinite {
                    point: c.point.clone(),
                    side: c.side,
                    index,
                });
            }
        }
        if chans.iter().any(|c| c.samples.len() != c0.samples.len()) {
            return Err(EstimateError::MisalignedChannels {
                point: id.to_string(),
            });
        }
        if c0.samples.len() < 8 {
            continue;
        }
        let mean: Vec<f64> = (0..c0.samples.len())
            .map(|k| chans.iter().map(|c| c.samples[k]).sum::<f64>() / chans.len() as f64)
            .collect();
        let smooth = zeroed(&moving_mean(
            &mean,
            (0.005 * c0.sample_rate_hz).round() as usize,
        ));
        let peak = smooth.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        if not_above(peak, 0.0) {
            continue;
        }
        let sign = if smooth.iter().fold(0.0f64, |m, v| m.max(*v)) >= peak {
            1.0
        } else {
            -1.0
        };
        let level = 0.25 * peak;
        let above = |k: usize| sign * smooth[k] > level;
        let (Some(a), Some(b)) = (
            (0..smooth.len()).find(|&k| above(k)),
            (0..smooth.len()).rev().find(|&k| above(k)),
        ) else {
            continue;
        };
        let t0 = (c0.start_ns as i128 - pass.train.first_axle_time_ns as i128) as f64 * 1e-9;
        let dt = 1.0 / c0.sample_rate_hz;
        // Linear interpolation of the crossing between the samples either side.
        let cross = |k0: usize, k1: usize| {
            let (y0, y1) = (sign * smooth[k0] - level, sign * smooth[k1] - level);
            let f = if y1 != y0 { -y0 / (y1 - y0) } else { 0.0 };
            t0 + (k0 as f64 + f * (k1 as f64 - k0 as f64)) * dt
        };
        let first = if a > 0 { cross(a - 1, a) } else { t0 };
        let last = if b + 1 < smooth.len() {
            cross(b, b + 1)
        } else {
            t0 + b as f64 * dt
        };
        points.push((c0.position_m, first, last));
    }
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let span = points.last().map_or(0.0, |p| p.0) - points.first().map_or(0.0, |p| p.0);
    if points.len() < 2 || not_above(span, 0.1) {
        return Err(EstimateError::AxleDetection {
            why: "the strain alone needs two measure points or more, apart, with a train in the signal".into(),
        });
    }
    let xs: Vec<f64> = points.iter().map(|p| p.0).collect();
    let slope_of = |ts: &[f64]| line_fit(&xs, ts).map(|(_, s, _)| s);
    let (Some(s_front), Some(s_back)) = (
        slope_of(&points.iter().map(|p| p.1).collect::<Vec<_>>()),
        slope_of(&points.iter().map(|p| p.2).collect::<Vec<_>>()),
    ) else {
        return Err(EstimateError::AxleDetection {
            why: "the points' arrival times give no speed".into(),
        });
    };
    // dt/dx: positive when the train runs up.
    if not_above(s_front * s_back, 0.0) {
        return Err(EstimateError::AxleDetection {
            why: "the train's front and back run in different directions (a train stopping or reversing on the site)".into(),
        });
    }
    let direction = if s_front > 0.0 {
        Direction::Up
    } else {
        Direction::Down
    };
    let mid = 0.5 * (xs[0] + xs[xs.len() - 1]);
    let at_mid = |ts: Vec<f64>| line_fit(&xs, &ts).map_or(0.0, |(c, s, _)| c + s * mid);
    Ok(CoarseKinematics {
        direction,
        front_mps: 1.0 / s_front.abs(),
        back_mps: 1.0 / s_back.abs(),
        front_s: at_mid(points.iter().map(|p| p.1).collect()),
        back_s: at_mid(points.iter().map(|p| p.2).collect()),
    })
}

/// Floor on an axle's spread in the speed fit's weights, m.
const MIN_SPREAD_M: f64 = 2e-4;

/// The train's speed at time 0 and its acceleration from speeds `vw` (value, weight) at
/// times `t`: weighted least squares, with the acceleration kept only where it stands out
/// of its own uncertainty by more than three standard errors (else the weighted mean, at
/// constant speed). (0, 0) without speeds.
fn train_speed(t: &[f64], vw: &[(f64, f64)]) -> (f64, f64) {
    let sw: f64 = vw.iter().map(|p| p.1).sum();
    if vw.is_empty() || not_above(sw, 0.0) {
        return (0.0, 0.0);
    }
    let mean = |f: &dyn Fn(usize) -> f64| (0..vw.len()).map(|k| vw[k].1 * f(k)).sum::<f64>() / sw;
    let (mt, mv) = (mean(&|k| t[k]), mean(&|k| vw[k].0));
    let stt = mean(&|k| (t[k] - mt).powi(2));
    if vw.len() < 3 || not_above(stt, 0.0) {
        return (mv, 0.0);
    }
    let a = mean(&|k| (t[k] - mt) * (vw[k].0 - mv)) / stt;
    // Standard error of the slope from the weighted residuals.
    let n = vw.len() as f64;
    let chi = mean(&|k| (vw[k].0 - mv - a * (t[k] - mt)).powi(2)) * n / (n - 2.0);
    let se = (chi / (n * stt)).sqrt();
    if a.abs() > 3.0 * se {
        (mv - a * mt, a)
    } else {
        (mv, 0.0)
    }
}

/// Whether `x` is not above `limit`: true also for NaN.
fn not_above(x: f64, limit: f64) -> bool {
    x.partial_cmp(&limit) != Some(std::cmp::Ordering::Greater)
}

/// Least squares y = c + s·x: (c, s, rms residual); None for fewer than two distinct x.
pub(super) fn line_fit(x: &[f64], y: &[f64]) -> Option<(f64, f64, f64)> {
    let n = x.len() as f64;
    if x.len() < 2 {
        return None;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    if not_above(sxx, 0.0) {
        return None;
    }
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let s = sxy / sxx;
    let c = my - s * mx;
    let rss: f64 = x.iter().zip(y).map(|(a, b)| (b - c - s * a).powi(2)).sum();
    Some((c, s, (rss / n).sqrt()))
}

/// Centred moving mean over `w` samples (w ≤ 1: the signal).
fn moving_mean(x: &[f64], w: usize) -> Vec<f64> {
    if w <= 1 || x.is_empty() {
        return x.to_vec();
    }
    let h = w / 2;
    let mut prefix = Vec::with_capacity(x.len() + 1);
    prefix.push(0.0);
    for v in x {
        prefix.push(prefix.last().copied().unwrap_or(0.0) + v);
    }
    (0..x.len())
        .map(|k| {
            let (a, b) = (k.saturating_sub(h), (k + h + 1).min(x.len()));
            (prefix[b] - prefix[a]) / (b - a) as f64
        })
        .collect()
}

/// The signal less the median of its quiet ends (the first and last 5 %).
fn zeroed(x: &[f64]) -> Vec<f64> {
    let q = (x.len() / 20).max(1);
    let mut ends: Vec<f64> = x[..q.min(x.len())]
        .iter()
        .chain(&x[x.len().saturating_sub(q)..])
        .copied()
        .collect();
    let zero = median(&mut ends);
    x.iter().map(|v| v - zero).collect()
}

/// The median, by selection (the order of `v` is lost).
fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    let n = v.len();
    let (_, &mut upper, _) = v.select_nth_unstable_by(n / 2, f64::total_cmp);
    if n % 2 == 1 {
        return upper;
    }
    let lower = v[..n / 2].iter().copied().fold(f64::NEG_INFINITY, f64::max);
    0.5 * (lower + upper)
}

/// Robust standard deviation: 1.4826 · median |x − median|.
fn robust_sigma(x: &[f64]) -> f64 {
    let mut v = x.to_vec();
    let m = median(&mut v);
    let mut d: Vec<f64> = x.iter().map(|a| (a - m).abs()).collect();
    1.4826 * median(&mut d)
}

/// Longest travel of one row of the matched filter at the fastest axle, m.
const ROW_TRAVEL_M: f64 = 0.04;

/// The part of the elementary function the matched filter keeps: above this fraction of
/// its peak.
const TEMPLATE_FLOOR: f64 = 0.1;

/// Each point's zeroed mean on rows of at most `ROW_TRAVEL_M` of travel at the fastest
/// speed.
fn rows(signals: &[PointSignal], v_max: f64) -> Vec<Rows> {
    signals
        .iter()
        .map(|s| {
            let q = ((ROW_TRAVEL_M * s.sample_rate / v_max).floor() as usize).max(1);
            let values: Vec<f64> = s
                .mean
                .chunks(q)
                .map(|c| c.iter().sum::<f64>() / c.len() as f64)
                .collect();
            Rows {
                position: s.position,
                bank_point: s.bank_point,
                start: s.start + 0.5 * (q as f64 - 1.0) / s.sample_rate,
                rate: s.sample_rate / q as f64,
                sample_rate: s.sample_rate,
                values: zeroed(&values),
            }
        })
        .collect()
}

/// Point `r`'s elementary function through the chain at speed `v` on its rows (row k at
/// k/rate after the axle's arrival, from `lead` rows before), unit norm, and the travel
/// over which it stays above half its peak (the resolution), m.
fn template(
    bank: &BasisBank,
    r: &Rows,
    v: f64,
    cutoff: Option<f64>,
) -> Result<(Vec<f64>, usize, f64), EstimateError> {
    let mut chain = Chain::new(bank, r.sample_rate, cutoff).ok_or(EstimateError::Setting {
        field: "cutoff_hz",
        value: cutoff.unwrap_or(0.0),
        why: "must lie between 0 and half the sample rate",
    })?;
    let (j, k, w) = chain.bracket(v);
    let (lo, hi) = (chain.entry(r.bank_point, j), chain.entry(r.bank_point, k));
    let step = v / r.rate;
    let reach = bank.params.before.min(bank.params.after);
    let n = (reach / step).ceil() as i64;
    let full: Vec<(i64, f64)> = (-n..=n)
        .map(|k| (k, blend_at(&lo, &hi, w, k as f64 * step).value))
        .collect();
    let peak = full.iter().fold(0.0f64, |m, (_, y)| m.max(y.abs()));
    if not_above(peak, 0.0) {
        return Err(EstimateError::AxleDetection {
            why: format!("the basis is zero at point {} and {v:.2} m/s", r.position),
        });
    }
    let half = full.iter().filter(|(_, y)| y.abs() >= 0.5 * peak).count() as f64 * step;
    // The function where it matters.
    let keep: Vec<&(i64, f64)> = full
        .iter()
        .filter(|(_, y)| y.abs() >= TEMPLATE_FLOOR * peak)
        .collect();
    let (k0, k1) = (keep[0].0, keep[keep.len() - 1].0);
    let h: Vec<f64> = full
        .iter()
        .filter(|(k, _)| (k0..=k1).contains(k))
        .map(|(_, y)| *y)
        .collect();
    let norm = h.iter().map(|y| y * y).sum::<f64>().sqrt();
    Ok((h.iter().map(|y| y / norm).collect(), (-k0) as usize, half))
}

/// Correlation of `x` with `h` (h's row `lead` at the arrival): out[n] is the match of an
/// axle arriving at row n.
fn correlate(x: &[f64], h: &[f64], lead: usize) -> Vec<f64> {
    (0..x.len())
        .map(|n| {
            let mut acc = 0.0;
            for (k, hk) in h.iter().enumerate() {
                let i = n as i64 + k as i64 - lead as i64;
                if i >= 0 && (i as usize) < x.len() {
                    acc += x[i as usize] * hk;
                }
            }
            acc
        })
        .collect()
}

/// Linear interpolation of `y` (row k at start + k/rate) at time t; 0 outside.
fn at_time(y: &[f64], start: f64, rate: f64, t: f64) -> f64 {
    let u = (t - start) * rate;
    if y.len() < 2 || u.is_nan() || u < 0.0 || u > (y.len() - 1) as f64 {
        return 0.0;
    }
    let k = (u as usize).min(y.len() - 2);
    let f = u - k as f64;
    y[k] + f * (y[k + 1] - y[k])
}

/// The vertex of the parabola through (−1, a), (0, b), (1, c), in [−½, ½].
fn vertex(a: f64, b: f64, c: f64) -> f64 {
    let den = a - 2.0 * b + c;
    if den < 0.0 {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// The axles in `pass` from its strain alone, on `bank`'s elementary functions through a
/// chain with cut-off `cutoff` (Hz).
pub fn detect(
    bank: &BasisBank,
    pass: &PassRecording,
    cutoff: Option<f64>,
    config: &DetectionConfig,
) -> Result<DetectedAxles, EstimateError> {
    let kin = coarse_kinematics(pass)?;
    let signals = point_signals(bank, pass)?;
    let (v_lo, v_hi) = bank.speed_range();
    let v_mid = (0.5 * (kin.front_mps + kin.back_mps)).clamp(v_lo, v_hi);
    let v_max = kin.front_mps.max(kin.back_mps);
    let pts = rows(&signals, v_max);
    let dir = match kin.direction {
        Direction::Up => 1.0,
        Direction::Down => -1.0,
    };
    let x_ref = 0.5 * (pts[0].position + pts[pts.len() - 1].position);
    let mut filtered = Vec::with_capacity(pts.len());
    let mut resolution = 0.0f64;
    let mut signs = Vec::with_capacity(pts.len());
    for r in &pts {
        let (h, lead, half) = template(bank, r, v_mid, cutoff)?;
        resolution = resolution.max(half);
        filtered.push(correlate(&r.values, &h, lead));
        // Where the chain's output peaks after the arrival (its delay), and its sign there.
        let top = (0..h.len())
            .max_by(|&a, &b| h[a].abs().total_cmp(&h[b].abs()))
            .unwrap_or(lead);
        signs.push((h[top].signum(), (top as f64 - lead as f64) / r.rate));
    }
    // When an axle at the middle at time t reaches point p.
    let lag = |p: &Rows, t: f64| dir * (p.position - x_ref) / kin.speed(t);
    // The sum at the middle, on the first point's row times.
    let (start, rate, len) = (pts[0].start, pts[0].rate, pts[0].values.len());
    let sum: Vec<f64> = (0..len)
        .map(|k| {
            let t = start + k as f64 / rate;
            pts.iter()
                .zip(&filtered)
                .map(|(p, y)| at_time(y, p.start, p.rate, t + lag(p, t)))
                .sum()
        })
        .collect();
    // The noise of the sum: each point's sample noise (from its first differences, robust
    // to the smooth signal) over its rows' samples, through the unit-norm filter.
    let sigma = signals
        .iter()
        .zip(&pts)
        .map(|(s, r)| {
            let d: Vec<f64> = s.mean.windows(2).map(|w| w[1] - w[0]).collect();
            robust_sigma(&d).powi(2) / 2.0 * r.rate / r.sample_rate
        })
        .sum::<f64>()
        .sqrt()
        .max(1e-12);
    let largest = sum.iter().fold(0.0f64, |m, v| m.max(*v));
    let level = (config.min_snr * sigma).max(config.min_relative_peak * largest);
    // Peaks: the largest within ± the minimum spacing, above the level.
    let reach = |t: f64| ((config.min_axle_spacing_m / kin.speed(t)) * rate).ceil() as usize;
    let mut peaks: Vec<(f64, f64)> = Vec::new(); // (time, height)
    for k in 1..len.saturating_sub(1) {
        let y = sum[k];
        if y < level {
            continue;
        }
        let w = reach(start + k as f64 / rate).max(1);
        let (a, b) = (k.saturating_sub(w), (k + w + 1).min(len));
        if sum[a..b]
            .iter()
            .enumerate()
            .any(|(i, &z)| z > y || (z == y && a + i < k))
        {
            continue;
        }
        let d = vertex(sum[k - 1], y, sum[k + 1]);
        peaks.push((start + (k as f64 + d) / rate, y));
    }
    // A wheel puts the rail foot under it in tension: a peak of the filter where the
    // strain itself is not, where the chain delivers the axle's peak (the uplift either
    // side of a heavy axle's passage, where the filter has its side lobes), is no axle.
    peaks.retain(|&(t, _)| {
        let under: f64 = pts
            .iter()
            .zip(&signs)
            .map(|(p, (sg, delay))| sg * at_time(&p.values, p.start, p.rate, t + lag(p, t) + delay))
            .sum();
        under > 0.0
    });
    if peaks.is_empty() {
        return Err(EstimateError::AxleDetection {
            why: "no axle stands above the noise in the strain".into(),
        });
    }
    assemble(
        &pts, &filtered, &peaks, sigma, resolution, dir, x_ref, &kin, pass, config,
    )
}

/// Each peak's arrivals at the points and its speed through them.
#[allow(clippy::too_many_arguments)]
fn assemble(
    pts: &[Rows],
    filtered: &[Vec<f64>],
    peaks: &[(f64, f64)],
    sigma: f64,
    resolution: f64,
    dir: f64,
    x_ref: f64,
    kin: &CoarseKinematics,
    pass: &PassRecording,
    config: &DetectionConfig,
) -> Result<DetectedAxles, EstimateError> {
    let mut axles = Vec::with_capacity(peaks.len());
    for &(t, height) in peaks {
        let v = kin.speed(t);
        let window = 0.25 * config.min_axle_spacing_m / v;
        let (mut xs, mut ts) = (Vec::new(), Vec::new());
        for (p, y) in pts.iter().zip(filtered) {
            let expect = t + dir * (p.position - x_ref) / v;
            let k0 = ((expect - window - p.start) * p.rate).ceil().max(1.0) as usize;
            let k1 = (((expect + window - p.start) * p.rate).floor() as usize)
                .min(y.len().saturating_sub(2));
            let Some(k) = (k0..=k1).max_by(|&a, &b| y[a].total_cmp(&y[b])) else {
                continue;
            };
            // A peak of its own, not the window's edge on a flank.
            if y[k] <= y[k - 1] || y[k] < y[k + 1] || y[k] <= 0.0 {
                continue;
            }
            let d = vertex(y[k - 1], y[k], y[k + 1]);
            xs.push(dir * p.position);
            ts.push(p.start + (k as f64 + d) / p.rate);
        }
        let (time_s, speed_mps, spread_m) =
            through_points(&xs, &ts, dir * x_ref).unwrap_or((t, None, 0.0));
        let snr = height / sigma;
        axles.push(DetectedAxle {
            time_s,
            speed_mps,
            snr,
            points_seen: xs.len(),
            spread_m,
            confidence: xs.len() as f64 / pts.len() as f64
                * (snr / (4.0 * config.min_snr)).min(1.0),
        });
    }
    if axles.iter().all(|a| a.speed_mps.is_none()) {
        return Err(EstimateError::AxleDetection {
            why: "no axle was seen at two measure points or more: no speed".into(),
        });
    }
    let frame = Frame {
        direction: kin.direction,
        x_ref,
        zero_ns: pass.train.first_axle_time_ns,
        train_id: pass.train.train_id.clone(),
        resolution_m: resolution,
        points: pts.len(),
    };
    let found = DetectedAxles::from_axles(axles, frame);
    let slowest = found
        .message
        .axle_speeds_mps
        .iter()
        .flatten()
        .fold(f64::INFINITY, |m, v| m.min(*v));
    if not_above(slowest, 0.0) {
        return Err(EstimateError::AxleDetection {
            why: format!(
                "the train stops or reverses on the site (its speed falls to {slowest:.2} m/s)"
            ),
        });
    }
    Ok(found)
}

/// An axle's arrival at `x_ref` (s) and speed from its arrivals `ts` at positions `xs`
/// (along its travel: position against time, the slope is the speed), with the RMS
/// spread about that line (m); None unless two or more points give a forward speed.
fn through_points(xs: &[f64], ts: &[f64], x_ref: f64) -> Option<(f64, Option<f64>, f64)> {
    match line_fit(ts, xs)? {
        (c, s, rms) if s > 0.0 => Some(((x_ref - c) / s, Some(s), rms)),
        _ => None,
    }
}

/// Where and how a detection was made: what its message is built in.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    pub direction: Direction,
    /// The middle of the station, m: the message's reference position.
    pub x_ref: f64,
    /// The recording's time zero, ns since the Unix epoch.
    pub zero_ns: u64,
    pub train_id: String,
    /// The chain's resolution at the train's speed: the travel over which the elementary
    /// function through the chain stays above half its peak, m.
    pub resolution_m: f64,
    /// Measure points looked at.
    pub points: usize,
}

impl DetectedAxles {
    /// The train's motion (speed and acceleration, least squares over the axles' speeds
    /// through the points), the spacings from it, the message, and the flags.
    pub fn from_axles(axles: Vec<DetectedAxle>, frame: Frame) -> DetectedAxles {
        let t0 = axles.first().map_or(0.0, |a| a.time_s);
        // Each axle's speed weighs by the inverse square of its arrivals' spread (its
        // speed's variance goes with it).
        let (tv, vw): (Vec<f64>, Vec<(f64, f64)>) = axles
            .iter()
            .filter_map(|a| {
                let w = 1.0 / a.spread_m.max(MIN_SPREAD_M).powi(2);
                Some((a.time_s - t0, (a.speed_mps?, w)))
            })
            .unzip();
        let (v0, acc) = train_speed(&tv, &vw);
        let speed = |t: f64| v0 + acc * (t - t0);
        let distances: Vec<f64> = axles
            .iter()
            .map(|a| {
                let dt = a.time_s - t0;
                v0 * dt + 0.5 * acc * dt * dt
            })
            .collect();
        let ns = |t: f64| {
            (frame.zero_ns as i128 + (t * 1e9).round() as i128).clamp(0, u64::MAX as i128) as u64
        };
        let message = TrainMessage {
            train_id: frame.train_id.clone(),
            speed_mps: v0,
            direction: frame.direction,
            reference_position_m: frame.x_ref,
            first_axle_time_ns: ns(t0),
            axle_distances_m: distances,
            axle_times_ns: Some(axles.iter().map(|a| ns(a.time_s)).collect()),
            axle_speeds_mps: Some(axles.iter().map(|a| speed(a.time_s)).collect()),
            vehicles: None,
            detectors: None,
        };
        let mut found = DetectedAxles {
            message,
            axles,
            acceleration_mps2: acc,
            flags: Vec::new(),
            frame,
        };
        found.flags = found.unresolved();
        found
    }

    /// Only axles `keep` (indices, ascending), the train's motion fitted again on them.
    pub fn keep(&self, keep: &[usize]) -> DetectedAxles {
        let axles = keep.iter().map(|&i| self.axles[i].clone()).collect();
        DetectedAxles::from_axles(axles, self.frame.clone())
    }

    /// The axles' arrivals and speeds taken from the estimate's refined arrivals at the
    /// points (`positions`: each point's id and track position), the rest kept.
    pub fn with_arrivals(&self, est: &PassEstimate, positions: &[(String, f64)]) -> DetectedAxles {
        let dir = match self.frame.direction {
            Direction::Up => 1.0,
            Direction::Down => -1.0,
        };
        let axles = self
            .axles
            .iter()
            .zip(&est.axles)
            .map(|(d, a)| {
                let (xs, ts): (Vec<f64>, Vec<f64>) = a
                    .arrivals
                    .iter()
                    .filter_map(|p| {
                        let x = positions.iter().find(|(id, _)| *id == p.point)?.1;
                        let t = (p.time_ns as i128 - self.frame.zero_ns as i128) as f64 * 1e-9;
                        Some((dir * x, t))
                    })
                    .unzip();
                match through_points(&xs, &ts, dir * self.frame.x_ref) {
                    Some((time_s, speed_mps, spread_m)) => DetectedAxle {
                        time_s,
                        speed_mps,
                        spread_m,
                        ..d.clone()
                    },
                    None => d.clone(),
                }
            })
            .collect();
        DetectedAxles::from_axles(axles, self.frame.clone())
    }

    /// What the detection could not resolve: axles closer than the resolution, a train
    /// slowing to a stop, axles that fewer than half the points saw.
    fn unresolved(&self) -> Vec<Flag> {
        let mut flags = Vec::new();
        for (i, a) in self.axles.iter().enumerate() {
            if 2 * a.points_seen < self.frame.points {
                flags.push(Flag::PointsDisagree {
                    axle: i + 1,
                    seen: a.points_seen,
                    points: self.frame.points,
                });
            }
        }
        let speeds = self.message.axle_speeds_mps.as_deref().unwrap_or_default();
        let slowest = speeds.iter().copied().fold(f64::INFINITY, f64::min);
        if not_above(slowest, STOPPING_MPS) {
            flags.push(Flag::Stopping { speed_mps: slowest });
        }
        for (i, w) in self.message.axle_distances_m.windows(2).enumerate() {
            if w[1] - w[0] < self.frame.resolution_m {
                flags.push(Flag::CloseAxles {
                    axle: i + 1,
                    gap_m: w[1] - w[0],
                    resolution_m: self.frame.resolution_m,
                });
            }
        }
        flags
    }
}

/// Each measure point's id and position in `pass`.
fn point_positions(pass: &PassRecording) -> Vec<(String, f64)> {
    let mut out: Vec<(String, f64)> = Vec::new();
    for c in &pass.channels {
        if !out.iter().any(|(id, _)| *id == c.point) {
            out.push((c.point.clone(), c.position_m));
        }
    }
    out
}

/// Re-weighs after dropping the peaks that carried no load, at most this often.
const PRUNE_ROUNDS: usize = 3;

/// A train slower than this on the site is stopping, m/s.
const STOPPING_MPS: f64 = 0.5;

/// Weighs `pass` on the axles its strain shows, whatever its axle message says: the
/// estimate (flagged [`Flag::AxlesFromStrain`], its axles' detection confidence, source
/// `strain`), each channel's fit, and the detection. The estimator refines the positions
/// found with `detection.position_uncertainty_m` as their prior; there is no detector for
/// the strain to disagree with, so no [`Flag::DetectorMismatch`].
pub fn weigh_from_strain(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<(PassEstimate, Vec<ChannelFit>, DetectedAxles), EstimateError> {
    super::fit::validate(config)?;
    let found = detect(bank, pass, config.cutoff_hz, &config.detection)?;
    weigh_on(bank, pass, config, found)
}

/// [`weigh_from_strain`] on axles already `found` in `pass`.
pub fn weigh_on(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    found: DetectedAxles,
) -> Result<(PassEstimate, Vec<ChannelFit>, DetectedAxles), EstimateError> {
    StrainWeighing::pruned(bank, pass, config, found)?.finish(bank, pass)
}

/// A pass weighed on axles from its strain, part way: the axles found, weighed, and those
/// that carried no load dropped.
pub struct StrainWeighing {
    /// The axles that carry load.
    pub found: DetectedAxles,
    rec: PassRecording,
    est: PassEstimate,
    cfg: EstimatorConfig,
}

impl StrainWeighing {
    /// Weighs `pass` on the axles `found`. A peak that carries no load is no axle (a side
    /// lobe of a heavy axle's passage): the axles the fit weighs under `min_wheel_load_n`
    /// are dropped and the rest weighed again.
    pub fn pruned(
        bank: &BasisBank,
        pass: &PassRecording,
        config: &EstimatorConfig,
        mut found: DetectedAxles,
    ) -> Result<StrainWeighing, EstimateError> {
        let cfg = EstimatorConfig {
            position_uncertainty_m: config.detection.position_uncertainty_m,
            refine_positions: true,
            ..config.clone()
        };
        let mut rec = PassRecording {
            train: found.message.clone(),
            ..pass.clone()
        };
        let mut est = estimate(bank, &rec, &cfg)?;
        for _ in 0..PRUNE_ROUNDS {
            let keep: Vec<usize> = (0..est.axles.len())
                .filter(|&i| est.axles[i].wheel_load_n >= config.min_wheel_load_n)
                .collect();
            if keep.len() == est.axles.len() || keep.is_empty() {
                break;
            }
            found = found.keep(&keep);
            rec.train = found.message.clone();
            est = estimate(bank, &rec, &cfg)?;
        }
        Ok(StrainWeighing {
            found,
            rec,
            est,
            cfg,
        })
    }

    /// The refined arrivals at the points time the axles better than the filter's peaks
    /// (neighbouring axles' passages overlap there): the motion is fitted again on them
    /// and the pass weighed on it; the estimate, its fits and the axles.
    pub fn finish(
        self,
        bank: &BasisBank,
        pass: &PassRecording,
    ) -> Result<(PassEstimate, Vec<ChannelFit>, DetectedAxles), EstimateError> {
        let StrainWeighing {
            mut found,
            mut rec,
            est,
            cfg,
        } = self;
        // Once settles them: a second time moves the train's speed by under 10⁻⁵.
        if est.axles.iter().all(|a| !a.arrivals.is_empty()) {
            found = found.with_arrivals(&est, &point_positions(pass));
            rec.train = found.message.clone();
        }
        let (mut est, fits) = estimate_with_fits(bank, &rec, &cfg)?;
        est.axle_source = AxleSource::Strain;
        est.flags
            .retain(|f| !matches!(f, Flag::DetectorMismatch { .. }));
        for (a, d) in est.axles.iter_mut().zip(&found.axles) {
            a.detection_confidence = Some(d.confidence);
        }
        let least = found.axles.iter().map(|a| a.confidence).fold(1.0, f64::min);
        est.flags.push(Flag::AxlesFromStrain {
            least_confidence: least,
        });
        est.flags.extend(found.flags.iter().cloned());
        Ok((est, fits, found))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_is_fitted_and_a_parabolas_vertex_found() {
        let (c, s, rms) = line_fit(&[0.0, 1.0, 2.0], &[1.0, 3.0, 5.0]).unwrap();
        assert!((c - 1.0).abs() < 1e-12 && (s - 2.0).abs() < 1e-12 && rms < 1e-12);
        assert!(line_fit(&[1.0, 1.0], &[0.0, 1.0]).is_none());
        // y = −(x − 0.3)²: vertex at 0.3.
        let y = |x: f64| -(x - 0.3) * (x - 0.3);
        assert!((vertex(y(-1.0), y(0.0), y(1.0)) - 0.3).abs() < 1e-12);
        assert!((median(&mut [3.0, 1.0, 2.0]) - 2.0).abs() < 1e-15);
        assert!((median(&mut [4.0, 1.0, 3.0, 2.0]) - 2.5).abs() < 1e-15);
        assert_eq!(moving_mean(&[0.0, 3.0, 0.0], 3), vec![1.5, 1.0, 1.5]);
    }
}
