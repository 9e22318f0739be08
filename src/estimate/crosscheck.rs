//! The strain signals' own word on where the axles were: each axle's position error in the
//! axle message, found by matching the fitted model against the signal, used to refine the
//! positions, and a flag when the detector and the strain disagree.
//!
//! With the loads of a first fit, moving axle i by δ_i along its travel changes the model
//! by N̂_i·∂ε_f/∂x·δ_i, so the residual r gives δ_i = ⟨r, g_i⟩ / ⟨g_i, g_i⟩ with
//! g_i = N̂_i·∂col_i/∂x, over the rows of every measure point and both rails' mean: a
//! matched filter, the model-based form of cross-correlating each axle's passage at each
//! point against its elementary function. Consecutive axles' columns overlap, so the
//! shifts are found together, by a banded solve of their normal equations.
//!
//! Held at the first fit's loads, the shifts come out short: while the axles are misplaced
//! the loads are biased, and part of the misfit is in them. So the shifts are solved
//! jointly with the loads and zeros, a Gauss–Newton step on the whole fit: the unknowns
//! (α_i, δ_i) side by side keep the system banded (half-bandwidth 2·max(kb, kd) + 1, kb
//! the loads' own, the zeros as its border), so the step costs a small multiple of the
//! loads' own fit, linear in the axles.
//!
//! The same filter on one measure point's rows alone gives each axle's own shift at that
//! point, hence its arrival time there as the strain saw it ([`PointArrival`]), and from
//! the arrivals across the points a speed through the site that owes nothing to the
//! wheel detector.

use super::assembly::{Columns, PointSignal, Rail, Segment};
use super::fit::Loads;
use super::normal::NormalMatrix;
use super::trajectory::trajectories;
use super::{EstimateError, EstimatorConfig};
use crate::pass::TrainMessage;
use serde::{Deserialize, Serialize};

/// Prior on an axle's shift at one point alone, m: weak, only so that the overlapping
/// passages of close axles (a bogie) stay determined on a single point's rows.
const POINT_PRIOR_M: f64 = 0.05;

/// A refinement whose shifts all stay under this has settled: the columns follow the
/// move and the pass is weighed on it, m.
pub const SETTLED_M: f64 = 5e-4;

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
    /// The shifts were solved jointly with the loads and zeros (a Gauss–Newton step); not
    /// where the shifts with the loads held had settled (all under [`SETTLED_M`]), nor
    /// where the joint system could not be factored (the loads then held).
    pub with_loads: bool,
}

/// Each axle's position error in the message the columns `cols` were built on, from the
/// residual of `est`: over all points together, and at each point alone. `slopes` are the
/// columns' derivatives along the travel ([`super::assembly::block_columns`]);
/// `corrected` is how far each axle has already been moved from the detector's word (the
/// prior is on the total).
pub fn axle_shifts(
    signals: &[PointSignal],
    cols: &Columns,
    slopes: &[Vec<Option<Segment>>],
    config: &EstimatorConfig,
    fit: &Loads,
    corrected: &[f64],
) -> AxleShifts {
    use rayon::prelude::*;
    let loads: &[f64] = &fit.alpha;
    let n = loads.len();
    // Per point, the residual of the mean rail with the fitted zero drift, and the
    // products ⟨∂col_i/∂x, ∂col_j/∂x⟩ over the band and ⟨∂col_i/∂x, r⟩: with
    // g_i = N̂_i·∂col_i/∂x, every system below is made of them. The points are
    // independent: one task each, results in point order, here and below.
    let kd = cols.kd;
    let mut products: Vec<SlopeProducts> = signals
        .par_iter()
        .enumerate()
        .map(|(p, s)| {
            let mut r: Vec<f64> = s.rail(Rail::Mean).to_vec();
            for (i, seg) in cols.segments[p].iter().enumerate() {
                if let Some(seg) = seg {
                    add(&mut r, seg, -loads[i]);
                }
            }
            if let Some(zero) = fit.zeros.get(p) {
                super::zero::subtract_zero(&mut r, zero);
            }
            SlopeProducts::new(&slopes[p], &r, kd)
        })
        .collect();
    // The detector's precision as a prior: a weak signal (few points, noise) moves the
    // axles little, a strong one as far as it shows.
    let sigma = fit.residual_rms_ue.max(1e-6);
    let ridge = (sigma / config.position_uncertainty_m).powi(2);
    // With the loads held first: a move that small is the last (the loads' bias from it is
    // of its own order again), and the joint step is not needed.
    let held = solve_shifts(&products, loads, kd, ridge, corrected);
    let step = if held.iter().all(|d| d.abs() < SETTLED_M) {
        None
    } else {
        products.par_iter_mut().enumerate().for_each(|(p, q)| {
            q.couple(&slopes[p], &cols.segments[p], signals[p].len(), fit.terms)
        });
        solve_joint(&products, fit, kd, ridge, corrected)
    };
    let with_loads = step.is_some();
    let step = step.unwrap_or_else(|| JointStep {
        shifts: held,
        loads: vec![0.0; n],
        zeros: vec![0.0; fit.normal.bordered()],
    });
    let joint = step.shifts.clone();
    // Each point alone, on the residual the joint step leaves:
    // ⟨g_i, r − Σ g_j δ_j − Σ c_j Δα_j − Z Δz⟩.
    let ridge_point = (sigma / POINT_PRIOR_M).powi(2);
    let zero = vec![0.0; n];
    let per_point: Vec<Vec<f64>> = products
        .par_iter()
        .enumerate()
        .map(|(p, q)| {
            let t = fit.terms;
            let dz = step.zeros.get(p * t..(p + 1) * t).unwrap_or(&[]);
            let left = q.after(loads, &step.shifts, &step.loads, dz);
            solve_shifts(std::slice::from_ref(&left), loads, kd, ridge_point, &zero)
        })
        .collect();
    let mut at_points = vec![vec![None; signals.len()]; n];
    for (p, d) in per_point.into_iter().enumerate() {
        for (i, di) in d.into_iter().enumerate() {
            if slopes[p][i].is_some() {
                at_points[i][p] = Some(di);
            }
        }
    }
    AxleShifts {
        joint,
        points: signals
            .iter()
            .map(|s| (s.point.clone(), s.position))
            .collect(),
        at_points,
        with_loads,
    }
}

/// One point's products of the columns' slopes s_i = ∂col_i/∂x: with each other over
/// the band, `band[i·(kd+1) + (j − i)]` = ⟨s_i, s_j⟩ for i ≤ j ≤ i + kd, and with the
/// residual, `rhs[i]` = ⟨s_i, r⟩; `seen[i]` when axle i has rows at the point.
#[derive(Debug, Clone)]
struct SlopeProducts {
    /// The band's width, kd + 1.
    w: usize,
    band: Vec<f64>,
    rhs: Vec<f64>,
    seen: Vec<bool>,
    /// With the columns c_j: `cross[i·(2kd+1) + (j + kd − i)]` = ⟨c_j, s_i⟩ for
    /// |i − j| ≤ kd ([`SlopeProducts::couple`]; empty before).
    cross: Vec<f64>,
    /// With the point's zero terms P_k: `zs[i·terms + k]` = ⟨P_k, s_i⟩.
    zs: Vec<f64>,
    terms: usize,
}

impl SlopeProducts {
    fn new(slopes: &[Option<Segment>], residual: &[f64], kd: usize) -> SlopeProducts {
        let n = slopes.len();
        let mut band = vec![0.0; n * (kd + 1)];
        let mut rhs = vec![0.0; n];
        for (i, a) in slopes.iter().enumerate() {
            let Some(a) = a else { continue };
            rhs[i] = super::assembly::signal_dot(a, residual);
            for (k, b) in slopes.iter().skip(i).take(kd + 1).enumerate() {
                if let Some(b) = b {
                    band[i * (kd + 1) + k] = super::assembly::overlap_dot(a, b);
                }
            }
        }
        SlopeProducts {
            w: kd + 1,
            band,
            rhs,
            seen: slopes.iter().map(Option::is_some).collect(),
            cross: Vec::new(),
            zs: Vec::new(),
            terms: 0,
        }
    }

    /// Adds the products with the point's columns `cols` and its `terms` zero terms over
    /// `len` rows: what couples the shifts to the loads and zeros in the joint step.
    fn couple(
        &mut self,
        slopes: &[Option<Segment>],
        cols: &[Option<Segment>],
        len: usize,
        terms: usize,
    ) {
        let n = slopes.len();
        let kd = self.w - 1;
        let wide = 2 * kd + 1;
        self.cross = vec![0.0; n * wide];
        self.zs = vec![0.0; n * terms];
        self.terms = terms;
        for (i, a) in slopes.iter().enumerate() {
            let Some(a) = a else { continue };
            let lo = i.saturating_sub(kd);
            let near = cols.iter().enumerate().take(i + kd + 1).skip(lo);
            for (j, c) in near {
                if let Some(c) = c {
                    self.cross[i * wide + j + kd - i] = super::assembly::overlap_dot(c, a);
                }
            }
            let z = super::zero::legendre_sums(&a.values, a.first, len);
            self.zs[i * terms..(i + 1) * terms].copy_from_slice(&z[..terms]);
        }
    }

    /// ⟨c_j, s_i⟩, zero beyond the band.
    fn cross_at(&self, i: usize, j: usize) -> f64 {
        let kd = self.w - 1;
        if i.abs_diff(j) > kd || self.cross.is_empty() {
            return 0.0;
        }
        self.cross[i * (2 * kd + 1) + j + kd - i]
    }

    /// ⟨s_i, s_j⟩, zero beyond the band.
    fn at(&self, i: usize, j: usize) -> f64 {
        let (i, j) = (i.min(j), i.max(j));
        if j - i < self.w {
            self.band[i * self.w + (j - i)]
        } else {
            0.0
        }
    }

    /// The same products on the residual less the joint step: Σ_j N̂_j·s_j·δ_j, the
    /// load changes Σ_j c_j·Δα_j and the point's zero change Z·Δz.
    fn after(&self, loads: &[f64], shifts: &[f64], dloads: &[f64], dzero: &[f64]) -> SlopeProducts {
        let n = self.seen.len();
        let rhs = (0..n)
            .map(|i| {
                let lo = i.saturating_sub(self.w - 1);
                let hi = (i + self.w).min(n);
                let zs = self
                    .zs
                    .get(i * self.terms..(i + 1) * self.terms)
                    .unwrap_or(&[]);
                self.rhs[i]
                    - (lo..hi)
                        .map(|j| {
                            self.at(i, j) * loads[j] * shifts[j] + self.cross_at(i, j) * dloads[j]
                        })
                        .sum::<f64>()
                    - zs.iter().zip(dzero).map(|(a, b)| a * b).sum::<f64>()
            })
            .collect();
        SlopeProducts {
            rhs,
            ..self.clone()
        }
    }
}

/// The shifts δ of the axles that best explain the residuals of `points` (summed over
/// them), with the prior that each axle's total shift, `before` plus δ, is N(0, σ_x²):
/// (GᵀG + ρI)·δ = Gᵀr − ρ·before, ρ = σ_ε²/σ_x², g_i = N̂_i·s_i, solved by banded
/// Cholesky. An axle without rows at any of the points stays where it is; so do all when
/// the system cannot be factored.
fn solve_shifts(
    points: &[SlopeProducts],
    loads: &[f64],
    kd: usize,
    ridge: f64,
    before: &[f64],
) -> Vec<f64> {
    let n = before.len();
    let seen: Vec<bool> = (0..n).map(|i| points.iter().any(|q| q.seen[i])).collect();
    let mut mat = NormalMatrix::zeros(n, kd, 0);
    let mut rhs = vec![0.0; n];
    for i in 0..n {
        if !seen[i] {
            mat.add_band(i, i, 1.0);
            continue;
        }
        rhs[i] = loads[i] * points.iter().map(|q| q.rhs[i]).sum::<f64>() - ridge * before[i];
        mat.add_band(i, i, ridge);
        for j in i..(i + kd + 1).min(n) {
            if seen[j] {
                let h: f64 = points.iter().map(|q| q.at(i, j)).sum();
                mat.add_band(i, j, loads[i] * loads[j] * h);
            }
        }
    }
    match mat.factor() {
        Ok(f) => {
            f.solve(&mut rhs);
            rhs
        }
        Err(_) => vec![0.0; n],
    }
}

/// A joint step: the shifts δ, m, and the changes of the loads Δα (units of N_f) and of
/// the zero coefficients Δz (`terms` per point, in point order).
struct JointStep {
    shifts: Vec<f64>,
    loads: Vec<f64>,
    zeros: Vec<f64>,
}

/// The Gauss–Newton step on the loads, zeros and shifts together from the fit `fit`
/// (whose residual the products hold): with C the loads' and zeros' columns and
/// g_i = N̂_i·s_i,
///
///   [CᵀC  CᵀG    ] [Δθ]   [0                ]
///   [GᵀC  GᵀG + ρI] [δ ] = [Gᵀr − ρ·before]
///
/// (CᵀC is the fit's own normal matrix, Tikhonov terms included, so its gradient at the
/// fit is zero). Unknowns α_i and δ_i are interleaved, 2i and 2i + 1, so the system is
/// banded with the zeros as its border, factored as the loads' fit is. None where it
/// cannot be factored (the caller then holds the loads).
fn solve_joint(
    points: &[SlopeProducts],
    fit: &Loads,
    kd: usize,
    ridge: f64,
    before: &[f64],
) -> Option<JointStep> {
    let base = &fit.normal;
    let (n, m, kb) = (before.len(), base.bordered(), base.kd());
    if base.banded() != n || points.iter().any(|q| q.cross.is_empty()) {
        return None;
    }
    let loads = &fit.alpha;
    let t = fit.terms;
    let mut mat = NormalMatrix::zeros(2 * n, 2 * kb.max(kd) + 1, m);
    let mut rhs = vec![0.0; 2 * n + m];
    for i in 0..n {
        for j in i.saturating_sub(kb)..=i {
            mat.add_band(2 * i, 2 * j, base.band_at(i, j));
        }
        for c in 0..m {
            mat.add_border(2 * i, c, base.border_at(i, c));
        }
    }
    for c in 0..m {
        for d in c..m {
            mat.add_corner(c, d, base.corner_at(c, d));
        }
    }
    for i in 0..n {
        let d = 2 * i + 1;
        if !points.iter().any(|q| q.seen[i]) {
            mat.add_band(d, d, 1.0);
            continue;
        }
        rhs[d] = loads[i] * points.iter().map(|q| q.rhs[i]).sum::<f64>() - ridge * before[i];
        mat.add_band(d, d, ridge);
        for j in i..(i + kd + 1).min(n) {
            let h: f64 = points.iter().map(|q| q.at(i, j)).sum();
            mat.add_band(d, 2 * j + 1, loads[i] * loads[j] * h);
        }
        for j in i.saturating_sub(kd)..(i + kd + 1).min(n) {
            let h: f64 = points.iter().map(|q| q.cross_at(i, j)).sum();
            mat.add_band(2 * j, d, loads[i] * h);
        }
        for (p, q) in points.iter().enumerate() {
            for k in 0..t {
                mat.add_border(d, p * t + k, loads[i] * q.zs[i * t + k]);
            }
        }
    }
    let factor = mat.factor().ok()?;
    factor.solve(&mut rhs);
    Some(JointStep {
        shifts: (0..n).map(|i| rhs[2 * i + 1]).collect(),
        loads: (0..n).map(|i| rhs[2 * i]).collect(),
        zeros: rhs[2 * n..].to_vec(),
    })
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
    super::axles::line_fit(t, x).map(|(_, s, _)| s)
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
