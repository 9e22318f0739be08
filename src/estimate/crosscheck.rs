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

use super::assembly::{block_len, block_means, columns, point_signals, Rail, Segment};
use super::basis::BasisBank;
use super::trajectory::{trajectories, AxleTrajectory};
use super::{EstimateError, EstimatorConfig, PassEstimate};
use crate::pass::{PassRecording, TrainMessage};

/// An axle's model derivative on one point's rows: first row and values.
type Gradient = (usize, Vec<f64>);

/// Step of the numerical derivative along the track, m.
const H: f64 = 1e-4;

/// Each axle's position error in the message (m, along its travel: positive when the axle
/// was further ahead than the message says), from the residual of `est`.
pub fn axle_shifts(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    est: &PassEstimate,
) -> Result<Vec<f64>, EstimateError> {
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
    let mut shifts = vec![0.0; n];
    for _sweep in 0..4 {
        for i in 0..n {
            let (mut num, mut den) = (0.0, 0.0);
            for (p, r) in residual.iter().enumerate() {
                if let Some((first, g)) = &grads[p][i] {
                    for (k, gk) in g.iter().enumerate() {
                        num += gk * r[first + k];
                        den += gk * gk;
                    }
                }
            }
            if den <= 0.0 {
                continue;
            }
            // Gauss–Seidel on the system with the prior δ ~ N(0, σ_x²): the residual
            // without axle i's current shift, over ⟨g, g⟩ + σ_ε²/σ_x².
            let target = (num + den * shifts[i]) / (den + ridge);
            let d = target - shifts[i];
            shifts[i] = target;
            // The residual after moving axle i by d: r − g_i·d.
            for (p, r) in residual.iter_mut().enumerate() {
                if let Some((first, g)) = &grads[p][i] {
                    for (k, gk) in g.iter().enumerate() {
                        r[first + k] -= gk * d;
                    }
                }
            }
        }
    }
    Ok(shifts)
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
