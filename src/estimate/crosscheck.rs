//! The strain signals' own word on where the axles were: each axle's position error in the
//! axle message, found by matching the fitted model against the signal, used to refine the
//! positions, and a flag when the detector and the strain disagree.
//!
//! With the loads of a first fit, moving axle i by δ_i along its travel changes the model
//! by N̂_i·∂ε_f/∂x·δ_i, so the residual r gives δ_i = ⟨r, g_i⟩ / ⟨g_i, g_i⟩ with
//! g_i = N̂_i·∂col_i/∂x, over the rows of every measure point and both rails' mean: a
//! matched filter, the model-based form of cross-correlating each axle's passage at each
//! point against its elementary function. Consecutive axles' columns overlap, so the
//! shifts are found by a few Gauss–Seidel sweeps over the axles.
//!
//! The same filter on one measure point's rows alone gives each axle's own shift at that
//! point, hence its arrival time there as the strain saw it ([`PointArrival`]), and from
//! the arrivals across the points a speed through the site that owes nothing to the
//! wheel detector.

use super::assembly::{block_len, block_means, columns, point_signals, Rail, Segment};
use super::basis::BasisBank;
use super::trajectory::{trajectories, AxleTrajectory};
use super::{EstimateError, EstimatorConfig, PassEstimate};
use crate::pass::{PassRecording, TrainMessage};
use serde::{Deserialize, Serialize};

/// An axle's model derivative on one point's rows: first row and values.
type Gradient = (usize, Vec<f64>);

/// Step of the numerical derivative along the track, m.
const H: f64 = 1e-4;

/// Prior on an axle's shift at one point alone, m: weak, only so that the overlapping
/// passages of close axles (a bogie) stay determined on a single point's rows.
const POINT_PRIOR_M: f64 = 0.05;

/// What the strain says of the axles' positions.
#[derive(Debug, Clone, PartialEq)]
pub struct AxleShifts {
    /// Each axle's position error in the message, all points together (m, along its
    /// travel: positive when the axle was further ahead than the message says).
    pub joint: Vec<f64>,
    /// The measure points in track order: id and position, m.
    pub points: Vec<(String, f64)>,
    /// `at_points[i][p]`: axle i's further shift at point p, its rows alone, m (None where
    /// the axle has no rows at the point).
    pub at_points: Vec<Vec<Option<f64>>>,
}

/// Each axle's position error in `pass`'s message, from the residual of `est`: over all
/// points together, and at each point alone. `corrected` is how far each axle of `pass`
/// has already been moved from the detector's word (the prior is on the total).
pub fn axle_shifts(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    est: &PassEstimate,
    corrected: &[f64],
) -> Result<AxleShifts, EstimateError> {
    let traj = trajectories(&pass.train, config.timing)?;
    let moved: Vec<AxleTrajectory> = traj
        .iter()
        .map(|t| AxleTrajectory {
            x_ref: t.x_ref + t.dir * H,
            ..*t
        })
        .collect();
    let signals = point_signals(bank, pass)?;
    let cols = columns(bank, &signals, &traj, config.cutoff_hz)?;
    let cols_h = columns(bank, &signals, &moved, config.cutoff_hz)?;
    let v_max = cols.speeds.iter().cloned().fold(0.0, f64::max);
    let rate = signals.iter().map(|s| s.rate).fold(f64::INFINITY, f64::min);
    let q = block_len(config.block_travel_m, rate, v_max);
    let (_, cols_h) = block_means(signals.clone(), cols_h, q);
    let (signals, cols) = block_means(signals, cols, q);
    let nf = bank.params.fictitious.load;
    let loads: Vec<f64> = est.axles.iter().map(|a| a.wheel_load_n / nf).collect();
    let n = loads.len();
    // Residual of the mean rail per point, with the fitted offsets.
    let mut residual: Vec<Vec<f64>> = signals
        .iter()
        .enumerate()
        .map(|(p, s)| {
            let o = est.fit.offsets_ue.get(p).copied().unwrap_or(0.0);
            let mut r: Vec<f64> = s.rail(Rail::Mean).iter().map(|y| y - o).collect();
            for (i, seg) in cols.segments[p].iter().enumerate() {
                if let Some(seg) = seg {
                    add(&mut r, seg, -loads[i]);
                }
            }
            r
        })
        .collect();
    // g_i per point: N̂_i · (col_i(x + H) − col_i(x)) / H, dense over its segments' span.
    let grads: Vec<Vec<Option<Gradient>>> = (0..signals.len())
        .map(|p| {
            (0..n)
                .map(|i| {
                    let (a, b) = (cols.segments[p][i].as_ref(), cols_h.segments[p][i].as_ref());
                    let (a, b) = (a?, b?);
                    let first = a.first.min(b.first);
                    let end = a.end().max(b.end()).min(signals[p].len());
                    let mut g = vec![0.0; end.saturating_sub(first)];
                    let s = loads[i] / H;
                    for (k, v) in b.values.iter().enumerate() {
                        if let Some(x) = g.get_mut(b.first + k - first) {
                            *x += s * v;
                        }
                    }
                    for (k, v) in a.values.iter().enumerate() {
                        if let Some(x) = g.get_mut(a.first + k - first) {
                            *x -= s * v;
                        }
                    }
                    Some((first, g))
                })
                .collect()
        })
        .collect();
    // The detector's precision as a prior: a weak signal (few points, noise) moves the
    // axles little, a strong one as far as it shows.
    let sigma = est.fit.residual_rms_ue.max(1e-6);
    let ridge = (sigma / config.position_uncertainty_m).powi(2);
    let all: Vec<usize> = (0..signals.len()).collect();
    let joint = gauss_seidel(&mut residual, &grads, &all, ridge, corrected);
    // Each point alone, from the residual left by the joint shifts.
    let ridge_point = (sigma / POINT_PRIOR_M).powi(2);
    let mut at_points = vec![vec![None; signals.len()]; n];
    for p in 0..signals.len() {
        let d = gauss_seidel(&mut residual, &grads, &[p], ridge_point, &vec![0.0; n]);
        for (i, di) in d.into_iter().enumerate() {
            if grads[p][i].is_some() {
                at_points[i][p] = Some(di);
            }
        }
    }
    Ok(AxleShifts {
        joint,
        points: signals
            .iter()
            .map(|s| (s.point.clone(), s.position))
            .collect(),
        at_points,
    })
}

/// The shifts of the axles that best explain `residual` on the rows of `points`, by
/// Gauss–Seidel sweeps with the prior that each axle's total shift, `before` plus this
/// one, is N(0, σ_x²) (the ridge σ_ε²/σ_x²); the residual is left with them applied.
fn gauss_seidel(
    residual: &mut [Vec<f64>],
    grads: &[Vec<Option<Gradient>>],
    points: &[usize],
    ridge: f64,
    before: &[f64],
) -> Vec<f64> {
    let n = before.len();
    let mut shifts = vec![0.0; n];
    for _sweep in 0..4 {
        for i in 0..n {
            let (mut num, mut den) = (0.0, 0.0);
            for &p in points {
                if let Some((first, g)) = &grads[p][i] {
                    let r = &residual[p];
                    for (k, gk) in g.iter().enumerate() {
                        num += gk * r[first + k];
                        den += gk * gk;
                    }
                }
            }
            if den <= 0.0 {
                continue;
            }
            // Gauss–Seidel on the system with the prior (b + δ) ~ N(0, σ_x²): the
            // residual without axle i's current shift, less the pull back to the
            // detector's word, over ⟨g, g⟩ + σ_ε²/σ_x².
            let target = (num + den * shifts[i] - ridge * before[i]) / (den + ridge);
            let d = target - shifts[i];
            shifts[i] = target;
            // The residual after moving axle i by d: r − g_i·d.
            for &p in points {
                if let Some((first, g)) = &grads[p][i] {
                    let r = &mut residual[p];
                    for (k, gk) in g.iter().enumerate() {
                        r[first + k] -= gk * d;
                    }
                }
            }
        }
    }
    shifts
}

/// One axle's arrival at one measure point as the strain saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PointArrival {
    pub point: String,
    /// When the axle passed the point, ns since the Unix epoch.
    pub time_ns: u64,
    /// How far the point's own rows put the axle ahead of the refined trajectory, m.
    pub shift_m: f64,
}

/// One axle's arrivals at the points and its speed through them, m/s.
type AxleArrivals = (Vec<PointArrival>, Option<f64>);

/// Each axle's arrivals at the points and its speed through them (m/s, from the arrival
/// times across two or more points; None with fewer), on the trajectories of `msg` (the
/// message the shifts were found on, moved by their joint part).
pub fn arrivals(
    msg: &TrainMessage,
    timing: super::trajectory::Timing,
    shifts: &AxleShifts,
) -> Result<Vec<AxleArrivals>, EstimateError> {
    let traj = trajectories(msg, timing)?;
    Ok(traj
        .iter()
        .zip(&shifts.at_points)
        .map(|(t, at)| {
            let mut list = Vec::new();
            let (mut xs, mut ts) = (Vec::new(), Vec::new());
            for ((id, x), d) in shifts.points.iter().zip(at) {
                // Ahead by d: it reached x when its trajectory was d short of it.
                let Some(time) = d.and_then(|d| t.time_past(*x, -d)) else {
                    continue;
                };
                let ns = msg.first_axle_time_ns as i128 + (time * 1e9).round() as i128;
                list.push(PointArrival {
                    point: id.clone(),
                    time_ns: ns.clamp(0, u64::MAX as i128) as u64,
                    shift_m: d.unwrap_or(0.0),
                });
                xs.push(t.dir * x);
                ts.push(time);
            }
            (list, speed_through(&ts, &xs))
        })
        .collect())
}

/// Least-squares slope of position against time, None with fewer than two points.
fn speed_through(t: &[f64], x: &[f64]) -> Option<f64> {
    let n = t.len() as f64;
    if t.len() < 2 {
        return None;
    }
    let (mt, mx) = (t.iter().sum::<f64>() / n, x.iter().sum::<f64>() / n);
    let stt: f64 = t.iter().map(|v| (v - mt).powi(2)).sum();
    let stx: f64 = t.iter().zip(x).map(|(a, b)| (a - mt) * (b - mx)).sum();
    (stt > 0.0).then(|| stx / stt)
}

/// Adds `scale · seg` to `r`.
fn add(r: &mut [f64], seg: &Segment, scale: f64) {
    for (k, v) in seg.values.iter().enumerate() {
        if let Some(x) = r.get_mut(seg.first + k) {
            *x += scale * v;
        }
    }
}

/// The message with every axle moved by `shifts` (m, along its travel): its detector
/// passage earlier by δ_i / v_i, its distance behind the first axle less by δ_i − δ_1.
pub fn moved_message(msg: &TrainMessage, shifts: &[f64], speeds: &[f64]) -> TrainMessage {
    let mut m = msg.clone();
    let d0 = shifts.first().copied().unwrap_or(0.0);
    for (d, s) in m.axle_distances_m.iter_mut().zip(shifts) {
        *d -= s - d0;
    }
    if let Some(d) = m.axle_distances_m.first_mut() {
        *d = 0.0;
    }
    let earlier = |t: u64, dx: f64, v: f64| -> u64 {
        let dt = (dx / v.max(1e-3) * 1e9).round() as i128;
        (t as i128 - dt).clamp(0, u64::MAX as i128) as u64
    };
    let v0 = speeds.first().copied().unwrap_or(msg.speed_mps);
    m.first_axle_time_ns = earlier(msg.first_axle_time_ns, d0, v0);
    if let Some(times) = &mut m.axle_times_ns {
        for (i, t) in times.iter_mut().enumerate() {
            let v = speeds.get(i).copied().unwrap_or(v0);
            *t = earlier(*t, shifts.get(i).copied().unwrap_or(0.0), v);
        }
        if let Some(t0) = times.first() {
            m.first_axle_time_ns = *t0;
        }
    }
    m
}
