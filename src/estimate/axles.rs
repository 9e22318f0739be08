//! Axles from the strain alone: how many, when each reached each measure point, hence
//! each axle's speed, the train's acceleration and the axle spacings, without a wheel
//! detector. What it finds is an axle message ([`TrainMessage`]) the estimator weighs on
//! as on a detector's, refining the positions further from the strain.
//!
//! 1. **Kinematics, coarse** ([`coarse_kinematics`], no basis needed): each point's signal
//!    first and last rises above a quarter of its peak when the train's first and last
//!    heavy axles arrive, each point's times then moved onto the same axles as the point
//!    that saw the front first and the back last, by the lag that best aligns its strain
//!    with that point's (`same_axles`). Those times against the points' positions give
//!    the direction and the speed at the train's front and back.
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
//!    in tension, or far less than an axle with that filter output gives
//!    ([`LOBE_SHARE`]), is no axle, and one that slips through is weighed with the rest,
//!    carries no load, and is dropped ([`weigh_on`]).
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
    /// Σ(t_p − t̄)² of the arrivals that timed it, s²: its speed's variance is its
    /// arrivals' over this.
    pub arrivals_stt_s2: f64,
    /// Its speed's weight in the train's motion, proportional to the information on it:
    /// (signal)² · `arrivals_stt_s2`, the signal being its filter peak over the noise, or
    /// its wheel load once weighed. (Each arrival's timing error goes as the noise over
    /// the axle's signal; an axle's own spread, on a few points, is too noisy a measure
    /// of it.)
    pub speed_weight: f64,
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
/// and last rise of its strain in tension above a quarter of its own peak (and at least
/// [`RISE_SIGMAS`] of its noise, which a narrow chain at speed can bring near a quarter
/// of the peak), moved onto the same axles at every point (`same_axles`), the speeds by
/// the median of the points' pairwise slopes (one point off does not move them).
pub fn coarse_kinematics(pass: &PassRecording) -> Result<CoarseKinematics, EstimateError> {
    use rayon::prelude::*;
    // The points are independent: both cores, the first fault in the points' order.
    let ids: Vec<String> = point_positions(pass)
        .into_iter()
        .map(|(id, _)| id)
        .collect();
    let arrivals: Vec<Result<Option<Trace>, EstimateError>> =
        ids.par_iter().map(|id| point_arrivals(pass, id)).collect();
    let mut traces: Vec<Trace> = Vec::new();
    for a in arrivals {
        traces.extend(a?);
    }
    traces.sort_by(|a, b| a.x.total_cmp(&b.x));
    let mut points: Vec<Arrivals> = traces.iter().map(|p| (p.x, p.first, p.last)).collect();
    let span = points.last().map_or(0.0, |p| p.0) - points.first().map_or(0.0, |p| p.0);
    if points.len() < 2 || not_above(span, 0.1) {
        return Err(EstimateError::AxleDetection {
            why: "the strain alone needs two measure points or more, apart, with a train in the signal".into(),
        });
    }
    let xs: Vec<f64> = points.iter().map(|p| p.0).collect();
    let slope_of = |ts: &[f64]| median_slope(&xs, ts);
    if let Some(s) = slope_of(&points.iter().map(|p| p.1).collect::<Vec<_>>()) {
        same_axles(&traces, &mut points, s);
    }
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
    // The median of the points' times moved to the middle along the slope.
    let at_mid = |ts: Vec<f64>, slope: f64| {
        let mut at: Vec<f64> = xs
            .iter()
            .zip(&ts)
            .map(|(x, t)| t + slope * (mid - x))
            .collect();
        median(&mut at)
    };
    Ok(CoarseKinematics {
        direction,
        front_mps: 1.0 / s_front.abs(),
        back_mps: 1.0 / s_back.abs(),
        front_s: at_mid(points.iter().map(|p| p.1).collect(), s_front),
        back_s: at_mid(points.iter().map(|p| p.2).collect(), s_back),
    })
}

/// A point's position, and the times its strain first and last rises in tension above
/// its level ([`coarse_kinematics`]).
type Arrivals = (f64, f64, f64);

/// A point's arrivals and the smoothed tension they were read from.
struct Trace {
    x: f64,
    first: f64,
    last: f64,
    /// Time of sample 0, s after time zero; the samples' period, s.
    t0: f64,
    dt: f64,
    smooth: Vec<f64>,
}

/// Point `id`'s arrivals; None where it shows no train.
fn point_arrivals(pass: &PassRecording, id: &str) -> Result<Option<Trace>, EstimateError> {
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
        return Ok(None);
    }
    let mean: Vec<f64> = (0..c0.samples.len())
        .map(|k| chans.iter().map(|c| c.samples[k]).sum::<f64>() / chans.len() as f64)
        .collect();
    let w = (0.005 * c0.sample_rate_hz).round().max(1.0);
    let smooth = zeroed(&moving_mean(&mean, w as usize));
    let diffs: Vec<f64> = mean.windows(2).map(|p| p[1] - p[0]).collect();
    let noise = robust_sigma(&diffs) / (2.0 * w).sqrt();
    let peak = smooth.iter().fold(0.0f64, |m, v| m.max(*v));
    if not_above(peak, 0.0) {
        return Ok(None);
    }
    // Tension only: the rail's uplift ahead of a heavy locomotive reaches a quarter of
    // its peak in compression, and a narrow chain at speed rings, its swings below
    // zero as large as those above.
    let level = (0.25 * peak).max(RISE_SIGMAS * noise);
    let above = |k: usize| smooth[k] > level;
    let (Some(a), Some(b)) = (
        (0..smooth.len()).find(|&k| above(k)),
        (0..smooth.len()).rev().find(|&k| above(k)),
    ) else {
        return Ok(None);
    };
    let t0 = (c0.start_ns as i128 - pass.train.first_axle_time_ns as i128) as f64 * 1e-9;
    let dt = 1.0 / c0.sample_rate_hz;
    // Linear interpolation of the crossing between the samples either side.
    let cross = |k0: usize, k1: usize| {
        let (y0, y1) = (smooth[k0] - level, smooth[k1] - level);
        let f = if y1 != y0 { -y0 / (y1 - y0) } else { 0.0 };
        t0 + (k0 as f64 + f * (k1 as f64 - k0 as f64)) * dt
    };
    let first = if a > 0 { cross(a - 1, a) } else { t0 };
    let last = if b + 1 < smooth.len() {
        cross(b, b + 1)
    } else {
        t0 + b as f64 * dt
    };
    Ok(Some(Trace {
        x: c0.position_m,
        first,
        last,
        t0,
        dt,
        smooth,
    }))
}

/// Each point's first and last rise on the same axles as the point that saw the train's
/// front first and its back last, in the train's frame (the time less `s`·position). A
/// level crossing is read on the point's own strain, and
/// where an axle's peak lies near the level (an empty wagon's beside loaded ones) one point
/// may cross it on that axle and the next not, a wagon or more later: with two points
/// nothing outvotes that, and the train's back seemed to run the other way. So each
/// point's times are the reference's moved by the lag that best aligns its strain with the
/// reference's over the [`LAG_TRAVEL_M`] about the crossing, searched between half and
/// twice the lag the fronts' slope `s` (s/m) gives (a train does not halve or double its
/// speed over the station). Where the best lag lies at the search's edge, or the search
/// has too few or too many steps (points at one place), the point's own crossing stays.
/// A reference's crossing a little off moves every point's time alike: the speeds, from
/// the times' differences, keep theirs. A point whose crossing agrees with the reference's
/// ([`AGREE_SHARE`]) keeps it unsearched.
fn same_axles(traces: &[Trace], points: &mut [Arrivals], s: f64) {
    use rayon::prelude::*;
    let frame = |t: f64, x: f64| t - s * x;
    let by = |f: &dyn Fn(&Trace) -> f64| {
        (0..traces.len())
            .max_by(|&a, &b| f(&traces[a]).total_cmp(&f(&traces[b])))
            .expect("two points")
    };
    let front = by(&|p| -frame(p.first, p.x));
    let back = by(&|p| frame(p.last, p.x));
    let v = 1.0 / s.abs();
    let (f, b) = (&traces[front], &traces[back]);
    // The points are independent: both cores.
    let lags: Vec<(Option<f64>, Option<f64>)> = (0..traces.len())
        .into_par_iter()
        .map(|k| {
            let p = &traces[k];
            // Only where the point's own crossing is off what the fronts' slope puts
            // there: a train at steady speed read on the same axles costs nothing.
            let at = |r: &Trace, t: f64, own: f64| {
                let lag0 = s * (p.x - r.x);
                let off = (own - t - lag0).abs() > AGREE_SHARE * lag0.abs() + AGREE_S;
                off.then(|| best_lag(r, p, t, lag0, v)).flatten()
            };
            (at(f, f.first, p.first), at(b, b.last, p.last))
        })
        .collect();
    for (point, (lf, lb)) in points.iter_mut().zip(lags) {
        if let Some(lag) = lf {
            point.1 = f.first + lag;
        }
        if let Some(lag) = lb {
            point.2 = b.last + lag;
        }
    }
}

/// The strain is aligned over this much travel about a crossing, m: a long wagon either
/// side.
const LAG_TRAVEL_M: f64 = 40.0;
/// A point's crossing agrees with the reference's where it lies within this share of the
/// lag the fronts' slope gives, and this many seconds (the smoothing's width), of it.
const AGREE_SHARE: f64 = 0.25;
const AGREE_S: f64 = 0.005;
/// The alignment's search takes at most this many lags on this many rows.
const MAX_LAGS: f64 = 500.0;
const MAX_ROWS: f64 = 5_000.0;

/// The lag of `p`'s strain behind `r`'s that best aligns them about time `at` (the
/// correlation's peak, to a fraction of a step), between half and twice `lag0`; None
/// where the peak is at the search's edge. Coarse to fine: steps of 4 ms (or a quarter of
/// the search, if less) on rows half a step apart (the smoothing is 5 ms wide, an axle's
/// strain tens of ms), then eighth steps on rows a quarter step apart about the best; rows
/// no closer than the samples. A slow train's search is coarsened to at most
/// [`MAX_LAGS`] steps on [`MAX_ROWS`] rows (a train at 0.1 m/s over 4.8 m would ask for
/// 10⁹ products).
fn best_lag(r: &Trace, p: &Trace, at: f64, lag0: f64, v: f64) -> Option<f64> {
    let half = 0.5 * LAG_TRAVEL_M / v;
    let corr = |taus: &[f64], every: f64| -> Vec<f64> {
        let every = every.max(r.dt).max(2.0 * half / MAX_ROWS);
        let n = (2.0 * half / every).floor() as usize;
        let rows: Vec<(f64, f64)> = (0..=n)
            .map(|k| at - half + k as f64 * every)
            .map(|t| (t, at_time(&r.smooth, r.t0, 1.0 / r.dt, t)))
            .collect();
        taus.iter()
            .map(|tau| {
                rows.iter()
                    .map(|&(t, y)| y * at_time(&p.smooth, p.t0, 1.0 / p.dt, t + tau))
                    .sum()
            })
            .collect()
    };
    let peak = |c: &[f64]| (0..c.len()).max_by(|&a, &b| c[a].total_cmp(&c[b]));
    let (lo, hi) = if lag0 >= 0.0 {
        (0.5 * lag0, 2.0 * lag0)
    } else {
        (2.0 * lag0, 0.5 * lag0)
    };
    let coarse = 4e-3_f64.min(0.25 * (hi - lo)).max((hi - lo) / MAX_LAGS);
    // At most MAX_LAGS steps; none between points at one place (NaN is 0 here).
    let n = ((hi - lo) / coarse).ceil() as usize;
    if n < 2 {
        return None;
    }
    let taus: Vec<f64> = (0..=n).map(|j| lo + j as f64 * coarse).collect();
    let j = peak(&corr(&taus, 0.5 * coarse))?;
    if j == 0 || j == n {
        return None;
    }
    let fine = 0.125 * coarse;
    let taus: Vec<f64> = (-8..=8).map(|k| taus[j] + k as f64 * fine).collect();
    let c = corr(&taus, 0.25 * coarse);
    let k = peak(&c)?.clamp(1, c.len() - 2);
    Some(taus[k] + vertex(c[k - 1], c[k], c[k + 1]) * fine)
}

/// The train's speed at time 0 and its acceleration from speeds `vw` (value, weight) at
/// times `t`: weighted least squares, with the acceleration kept only where it stands out
/// of its own standard error by more than Student's t at [`ACCEL_FALSE_ALARM`] (else the
/// weighted mean, at constant speed). (0, 0) without speeds.
///
/// Each axle's speed through a 4.8 m station is known to 0.03–0.2 % with the paper's
/// noise, so a train at constant speed shows a slope now and then. A slope kept wrongly
/// moves the rear of the train by a·t²/2: 0.1 m/s² over 1.2 s is 7 cm. Three standard
/// errors, on the 10 degrees of freedom of a 12-axle train, let 1.3 % of the passes at
/// constant speed through.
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
    if a.abs() > slope_threshold(vw.len() - 2) * se {
        (mv - a * mt, a)
    } else {
        (mv, 0.0)
    }
}

/// How often a train at constant speed may be given an acceleration: the two-sided
/// probability of the slope test.
const ACCEL_FALSE_ALARM: f64 = 1e-3;

/// How many standard errors a slope on `dof` degrees of freedom must stand out by:
/// Student's t at [`ACCEL_FALSE_ALARM`], from the tables below 5 degrees of freedom
/// (where the expansion falls short of them), by [`student_t`] from there on.
fn slope_threshold(dof: usize) -> f64 {
    // A&S Table 26.10, two-sided 0.1 %: 1 to 4 degrees of freedom.
    const TABLE: [f64; 4] = [636.619, 31.599, 12.924, 8.610];
    match dof {
        0 => f64::INFINITY,
        1..=4 => TABLE[dof - 1],
        _ => student_t(ACCEL_FALSE_ALARM, dof as f64),
    }
}

/// Student's t quantile: the |t| exceeded with two-sided probability `p` on `dof`
/// degrees of freedom, by the Cornish–Fisher expansion about the normal quantile to
/// its fourth term (Abramowitz & Stegun 26.7.5; at p = 0.1 %, within 1 % of the tables
/// from 5 degrees of freedom on).
fn student_t(p: f64, dof: f64) -> f64 {
    let z = normal_quantile(1.0 - 0.5 * p);
    let (z2, n) = (z * z, dof.max(1.0));
    let g1 = (z2 + 1.0) * z / 4.0;
    let g2 = ((5.0 * z2 + 16.0) * z2 + 3.0) * z / 96.0;
    let g3 = (((3.0 * z2 + 19.0) * z2 + 17.0) * z2 - 15.0) * z / 384.0;
    let g4 = ((((79.0 * z2 + 776.0) * z2 + 1482.0) * z2 - 1920.0) * z2 - 945.0) * z / 92160.0;
    z + g1 / n + g2 / n.powi(2) + g3 / n.powi(3) + g4 / n.powi(4)
}

/// The standard normal quantile at `q` in its upper tail (q > 0.97575), by Acklam's
/// rational approximation (relative error under 1.2·10⁻⁹).
fn normal_quantile(q: f64) -> f64 {
    const C: [f64; 6] = [
        -7.784_894_002_430_293e-3,
        -3.223_964_580_411_365e-1,
        -2.400_758_277_161_838,
        -2.549_732_539_343_734,
        4.374_664_141_464_968,
        2.938_163_982_698_783,
    ];
    const D: [f64; 4] = [
        7.784_695_709_041_462e-3,
        3.224_671_290_700_398e-1,
        2.445_134_137_142_996,
        3.754_408_661_907_416,
    ];
    let r = (-2.0 * (1.0 - q).ln()).sqrt();
    let num = ((((C[0] * r + C[1]) * r + C[2]) * r + C[3]) * r + C[4]) * r + C[5];
    let den = (((D[0] * r + D[1]) * r + D[2]) * r + D[3]) * r + 1.0;
    -num / den
}

/// A point's first and last rise must stand this many noise standard deviations out.
const RISE_SIGMAS: f64 = 5.0;

/// The median of the slopes of `y` against `x` over all pairs of distinct x (Theil–Sen);
/// None without such a pair.
fn median_slope(x: &[f64], y: &[f64]) -> Option<f64> {
    let mut s = Vec::new();
    for i in 0..x.len() {
        for j in i + 1..x.len() {
            if (x[j] - x[i]).abs() > 1e-9 {
                s.push((y[j] - y[i]) / (x[j] - x[i]));
            }
        }
    }
    (!s.is_empty()).then(|| median(&mut s))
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

/// A peak of the filter is an axle only where the strain under it is at least this share
/// of what an axle alone with that filter output puts there. Over the fixtures' trains at
/// 5–40 m/s on the three layouts (noise seed 1), the axles had 0.76–1.07 of it (0.70 in
/// a long freight train on two points at 15 m/s, a pass flagged as a poor fit) and the
/// side lobes either side of heavy axles up to 0.63; those over the share are weighed,
/// carry no load and are dropped, as before this check.
const LOBE_SHARE: f64 = 0.4;

/// Where a point's strain shows an axle its filter peaks for: the sign of the filter's
/// largest tap and its delay after the arrival (the chain's), and that tap of the
/// unit-norm filter, the strain there per unit of the filter's output for an axle alone.
struct Under {
    sign: f64,
    delay_s: f64,
    share: f64,
}

/// The axles in `pass` from its strain alone, on `bank`'s elementary functions through a
/// chain with cut-off `cutoff` (Hz).
pub fn detect(
    bank: &BasisBank,
    pass: &PassRecording,
    cutoff: Option<f64>,
    config: &DetectionConfig,
) -> Result<DetectedAxles, EstimateError> {
    use rayon::prelude::*;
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
    // Each point's matched filter, on both cores, in the points' order.
    let matched: Vec<Result<_, EstimateError>> = pts
        .par_iter()
        .map(|r| {
            let (h, lead, half) = template(bank, r, v_mid, cutoff)?;
            // Where the chain's output peaks after the arrival (its delay), its sign there.
            let top = (0..h.len())
                .max_by(|&a, &b| h[a].abs().total_cmp(&h[b].abs()))
                .unwrap_or(lead);
            let tap = Under {
                sign: h[top].signum(),
                delay_s: (top as f64 - lead as f64) / r.rate,
                share: h[top].abs(),
            };
            Ok((correlate(&r.values, &h, lead), tap, half))
        })
        .collect();
    let mut filtered = Vec::with_capacity(pts.len());
    let mut resolution = 0.0f64;
    let mut taps = Vec::with_capacity(pts.len());
    for m in matched {
        let (y, tap, half) = m?;
        resolution = resolution.max(half);
        filtered.push(y);
        taps.push(tap);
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
        .par_iter()
        .zip(&pts)
        .map(|(s, r)| {
            let d: Vec<f64> = s.mean.windows(2).map(|w| w[1] - w[0]).collect();
            robust_sigma(&d).powi(2) / 2.0 * r.rate / r.sample_rate
        })
        .collect::<Vec<f64>>()
        .iter()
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
    // Nor is one where the strain is in tension but far short of what an axle with that
    // filter output gives: a lobe ahead of a heavy axle, where the influence line has
    // crossed zero again. (Where the points' outputs there sum to nothing or less, only
    // the tension counts.)
    peaks.retain(|&(t, _)| {
        let (under, expected) =
            pts.iter()
                .zip(&taps)
                .zip(&filtered)
                .fold((0.0, 0.0), |(u, e), ((p, s), y)| {
                    let at = t + lag(p, t);
                    (
                        u + s.sign * at_time(&p.values, p.start, p.rate, at + s.delay_s),
                        e + s.share * at_time(y, p.start, p.rate, at),
                    )
                });
        under > 0.0 && under >= LOBE_SHARE * expected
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
        let line = through_points(&xs, &ts, dir * x_ref);
        let snr = height / sigma;
        axles.push(DetectedAxle {
            time_s: line.map_or(t, |l| l.time_s),
            speed_mps: line.map(|l| l.speed_mps),
            snr,
            points_seen: xs.len(),
            spread_m: line.map_or(0.0, |l| l.spread_m),
            arrivals_stt_s2: line.map_or(0.0, |l| l.stt),
            speed_weight: line.map_or(0.0, |l| snr * snr * l.stt),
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

/// An axle's straight line through the points: position against time along its travel.
#[derive(Debug, Clone, Copy)]
struct PointsLine {
    /// Arrival at the reference position, s.
    time_s: f64,
    speed_mps: f64,
    /// RMS of the arrivals about the line, m.
    spread_m: f64,
    /// Σ(t_p − t̄)² of the arrivals, s²: the speed's variance is the arrivals' over it.
    stt: f64,
}

/// The line through an axle's arrivals `ts` at positions `xs` (along its travel), timed
/// at `x_ref`; None unless two or more points give a forward speed.
fn through_points(xs: &[f64], ts: &[f64], x_ref: f64) -> Option<PointsLine> {
    match line_fit(ts, xs)? {
        (c, s, rms) if s > 0.0 => {
            let mt = ts.iter().sum::<f64>() / ts.len() as f64;
            Some(PointsLine {
                time_s: (x_ref - c) / s,
                speed_mps: s,
                spread_m: rms,
                stt: ts.iter().map(|t| (t - mt).powi(2)).sum(),
            })
        }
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
        let (tv, vw): (Vec<f64>, Vec<(f64, f64)>) = axles
            .iter()
            .filter(|a| a.speed_weight > 0.0)
            .filter_map(|a| Some((a.time_s - t0, (a.speed_mps?, a.speed_weight))))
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

    /// Axle `i` as two, `gap` m apart about where it was (half its signal each, the
    /// confidence halved), the train's motion fitted again; None where the two would not
    /// stay between its neighbours.
    pub fn split(&self, i: usize, gap: f64) -> Option<DetectedAxles> {
        let mut axles = self.axles.clone();
        let a = axles.get(i)?.clone();
        let v = a.speed_mps.unwrap_or(self.message.speed_mps).max(1e-3);
        let before = i
            .checked_sub(1)
            .map_or(f64::NEG_INFINITY, |j| axles[j].time_s);
        let after = axles.get(i + 1).map_or(f64::INFINITY, |b| b.time_s);
        let dt = 0.5 * gap / v;
        if !(a.time_s - dt > before && a.time_s + dt < after) {
            return None;
        }
        let half = |dt: f64| DetectedAxle {
            time_s: a.time_s + dt,
            snr: 0.5 * a.snr,
            speed_weight: 0.25 * a.speed_weight,
            confidence: 0.5 * a.confidence,
            ..a.clone()
        };
        axles.splice(i..=i, [half(-dt), half(dt)]);
        Some(DetectedAxles::from_axles(axles, self.frame.clone()))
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
                // Its signal is now its load: both rails' mean, as the filter saw it.
                let load = a.wheel_load_n;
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
                    Some(l) => DetectedAxle {
                        time_s: l.time_s,
                        speed_mps: Some(l.speed_mps),
                        spread_m: l.spread_m,
                        arrivals_stt_s2: l.stt,
                        speed_weight: load * load * l.stt,
                        ..d.clone()
                    },
                    // Its detection's line, on the same scale as the others.
                    None => DetectedAxle {
                        speed_weight: load * load * d.arrivals_stt_s2,
                        ..d.clone()
                    },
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

/// Gaps an axle that may be two is split at, times the chain's resolution.
const SPLIT_GAPS: [f64; 3] = [0.6, 0.9, 1.2];

/// A split is kept when the residual's sum of squares falls by more than this many times
/// the residual's variance per row (a chance gain from two more unknowns is a few).
const SPLIT_GAIN: f64 = 25.0;

/// Axles split in one pass at most.
const MAX_SPLITS: usize = 8;

/// The axle of `est` nearest its worst local misfit, at the misfit's point; None without
/// a misfit, or without arrivals at its point. `zero_ns`: the time the estimate's times count from (its message's first axle).
fn misfit_axle(est: &PassEstimate, zero_ns: u64) -> Option<usize> {
    let (point, at) = est.flags.iter().find_map(|f| match f {
        Flag::LocalMisfit { point, time_s, .. } => Some((point, *time_s)),
        _ => None,
    })?;
    let at_ns = zero_ns as i128 + (at * 1e9).round() as i128;
    est.axles
        .iter()
        .enumerate()
        .filter_map(|(i, a)| {
            let p = a.arrivals.iter().find(|p| p.point == *point)?;
            Some((i, (p.time_ns as i128 - at_ns).abs()))
        })
        .min_by_key(|&(_, d)| d)
        .map(|(i, _)| i)
}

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
        let mut weighing = StrainWeighing {
            found,
            rec,
            est,
            cfg,
        };
        weighing.split_merged(bank, config.min_wheel_load_n)?;
        Ok(weighing)
    }

    /// Two axles closer than the chain resolves give one peak, and the fit weighs them as
    /// one axle that cannot follow their passage: a local misfit where it passes. Such an
    /// axle is tried as two, [`SPLIT_GAPS`] times the resolution apart about where it was
    /// (the refinement then places them), and kept as two where that explains the
    /// misfit: the residual falls by more than [`SPLIT_GAIN`] times its variance, both
    /// carry load, and the worst misfit left is at neither. Anything else (an impact, a
    /// faulty gauge) leaves the axle as it was. At most [`MAX_SPLITS`] per pass.
    fn split_merged(&mut self, bank: &BasisBank, min_load_n: f64) -> Result<(), EstimateError> {
        for _ in 0..MAX_SPLITS {
            let Some(i) = misfit_axle(&self.est, self.rec.train.first_axle_time_ns) else {
                return Ok(());
            };
            let rss = |e: &PassEstimate| e.fit.residual_rms_ue.powi(2) * e.fit.samples as f64;
            let before = rss(&self.est);
            let res = self.found.frame.resolution_m;
            let mut best: Option<(DetectedAxles, PassEstimate)> = None;
            for k in SPLIT_GAPS {
                let Some(trial) = self.found.split(i, k * res) else {
                    continue;
                };
                // The trial's message in the pass's place for its weighing (not a copy of
                // the pass's samples per trial).
                let kept = std::mem::replace(&mut self.rec.train, trial.message.clone());
                let weighed = estimate(bank, &self.rec, &self.cfg);
                self.rec.train = kept;
                // A trial that cannot be weighed is no better than the axle as it was.
                let Ok(est) = weighed else {
                    continue;
                };
                let loaded = est
                    .axles
                    .get(i..=i + 1)
                    .is_some_and(|pair| pair.iter().all(|a| a.wheel_load_n >= min_load_n));
                if loaded && best.as_ref().is_none_or(|(_, b)| rss(&est) < rss(b)) {
                    best = Some((trial, est));
                }
            }
            let Some((trial, est)) = best else {
                return Ok(());
            };
            let variance = rss(&est) / est.fit.samples.max(1) as f64;
            let left = misfit_axle(&est, trial.message.first_axle_time_ns);
            let explained = before - rss(&est) > SPLIT_GAIN * variance
                && !matches!(left, Some(j) if j == i || j == i + 1);
            if !explained {
                return Ok(());
            }
            self.rec.train = trial.message.clone();
            self.found = trial;
            self.est = est;
        }
        Ok(())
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

    fn frame(resolution_m: f64) -> Frame {
        Frame {
            direction: Direction::Up,
            x_ref: 62.7,
            zero_ns: 1_000_000_000,
            train_id: "t".into(),
            resolution_m,
            points: 9,
        }
    }

    /// An axle at `time_s` through the middle at `speed`, seen by every point.
    fn axle(time_s: f64, speed: f64) -> DetectedAxle {
        DetectedAxle {
            time_s,
            speed_mps: Some(speed),
            snr: 100.0,
            points_seen: 9,
            spread_m: 1e-3,
            arrivals_stt_s2: 1.0,
            speed_weight: 1.0,
            confidence: 1.0,
        }
    }

    #[test]
    fn a_train_slowing_to_a_stop_and_axles_closer_than_the_resolution_are_flagged() {
        // Braking at 1 m/s² from 3 m/s: axles 1.8 m, then 2.6 m apart, at the speeds they had.
        let (a, v0) = (-1.0, 3.0);
        let at = |d: f64| (v0 - (v0 * v0 + 2.0 * a * d).sqrt()) / -a;
        let axles: Vec<DetectedAxle> = [0.0, 1.8, 4.4]
            .iter()
            .map(|&d| axle(at(d), v0 + a * at(d)))
            .collect();
        let found = DetectedAxles::from_axles(axles.clone(), frame(1.0));
        assert!((found.acceleration_mps2 - a).abs() < 1e-9);
        let slowest = v0 + a * at(4.4);
        assert!(slowest < STOPPING_MPS);
        assert!(
            found.flags.contains(&Flag::Stopping { speed_mps: slowest }),
            "{:?}",
            found.flags
        );
        assert!(!found
            .flags
            .iter()
            .any(|f| matches!(f, Flag::CloseAxles { .. })));
        // The same axles, the chain resolving only 2 m: the first two are too close.
        let found = DetectedAxles::from_axles(axles, frame(2.0));
        let close: Vec<&Flag> = found
            .flags
            .iter()
            .filter(|f| matches!(f, Flag::CloseAxles { .. }))
            .collect();
        assert!(
            matches!(close[..], [Flag::CloseAxles { axle: 1, gap_m, resolution_m }] if (gap_m - 1.8).abs() < 1e-6 && *resolution_m == 2.0),
            "{close:?}"
        );
        // At a steady 20 m/s neither.
        let steady: Vec<DetectedAxle> = [0.0, 1.8, 4.2]
            .iter()
            .map(|d| axle(d / 20.0, 20.0))
            .collect();
        assert!(DetectedAxles::from_axles(steady, frame(1.0))
            .flags
            .is_empty());
    }

    #[test]
    fn the_slope_test_uses_students_t_from_the_tables() {
        // Normal quantiles (A&S Table 26.1) and two-sided 0.1 % points of t (Table 26.10).
        for (q, z) in [
            (0.98, 2.053_749),
            (0.9995, 3.290_527),
            (0.999_95, 3.890_592),
        ] {
            assert!((normal_quantile(q) - z).abs() < 1e-5, "{q}");
        }
        for (dof, t) in [(5, 6.869), (10, 4.587), (20, 3.850), (60, 3.460)] {
            let got = slope_threshold(dof);
            assert!((got / t - 1.0).abs() < 0.01, "{dof}: {got}");
        }
        assert!((slope_threshold(3) - 12.924).abs() < 1e-9);
        assert!((student_t(1e-3, 1e9) - 3.290_527).abs() < 1e-5);
    }
}
