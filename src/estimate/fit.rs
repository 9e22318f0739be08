//! Weighing a pass: the methods of [`Method`] on the assembled problem, and the result
//! with its uncertainties, fit quality, grouping and flags.
//!
//! Each method fits three signals against the same columns: the left/right average
//! (the paper's N̂, Eqs. 4 and 21–30) and each rail alone (the wheel loads). The default
//! method solves min ‖W^½(Aα + Eo − b)‖² + λ‖Γα‖² (o: per-channel offsets, E their
//! indicator columns, Γ the differences of closely spaced axles) through the banded
//! normal equations of [`super::normal`]; the paper method solves min ‖Aα − b‖² by dense
//! QR. Standard uncertainties are u(α_i) = σ̂·√[(AᵀWA)⁻¹]_ii with σ̂² the weighted
//! residual sum of squares over the degrees of freedom.

use super::assembly::{
    axle_speeds, block_columns, block_columns_of, block_len, block_signals, columns, overlap_dot,
    point_signals, signal_dot, sloped_block_columns, Columns, PointSignal, Rail, Segment, Slopes,
    SECOND_ORDER_REACH_M,
};
use super::basis::BasisBank;
use super::crosscheck::SETTLED_M;
use super::grouping::{group, GroupingRules};
use super::normal::NormalMatrix;
use super::trajectory::{trajectories, Timing};
use super::wheel_force::{WheelForceEstimate, WheelForceSpec};
use super::zero::{legendre_sums, subtract_zero, zero_gram};
use super::{
    AxleEstimate, Drift, EstimateError, EstimatorConfig, FitQuality, Flag, ImpactMisfit, Method,
    PassEstimate,
};
use crate::model::vehicle::GRAVITY;
use crate::pass::{PassRecording, TrainMessage};

/// Most rounds of the strain's position refinement (see [`estimate`]).
const ROUNDS: usize = 8;

/// Pass length from which [`Drift::Auto`] gives each channel's zero a quadratic term, s:
/// a long freight pass's rail temperature need not change at a steady rate.
const QUADRATIC_FROM_S: f64 = 20.0;

/// The Gram matrix of the columns, per measure point: what AᵀWA is made of for any
/// channel weights, with the zero-drift columns Z (Legendre polynomials over the point's
/// rows, [`super::zero`]).
struct Gram {
    /// (i, j, dot) for j ≥ i, per point.
    pairs: Vec<Vec<(usize, usize, f64)>>,
    /// Σ column · P_k per (point, axle, term k): the coupling to that point's zero.
    zsums: Vec<Vec<Vec<f64>>>,
    /// ZᵀZ per point, terms × terms.
    zz: Vec<Vec<f64>>,
    counts: Vec<usize>,
}

impl Gram {
    /// The points are independent: one task each, results in point order.
    fn new(cols: &Columns, signals: &[PointSignal], terms: usize) -> Gram {
        use rayon::prelude::*;
        let per_point: Vec<PointGram> = cols
            .segments
            .par_iter()
            .zip(signals)
            .map(|(segs, sig)| Gram::point(segs, sig.len(), cols.kd, terms))
            .collect();
        let mut gram = Gram {
            pairs: Vec::with_capacity(signals.len()),
            zsums: Vec::with_capacity(signals.len()),
            zz: Vec::with_capacity(signals.len()),
            counts: signals.iter().map(|s| s.len()).collect(),
        };
        for (p, s, g) in per_point {
            gram.pairs.push(p);
            gram.zsums.push(s);
            gram.zz.push(g);
        }
        gram
    }

    /// One point's pairs, zero couplings and ZᵀZ, for columns `segs` on `len` rows.
    fn point(segs: &[Option<Segment>], len: usize, kd: usize, terms: usize) -> PointGram {
        let mut p = Vec::with_capacity(segs.len() * (kd + 1));
        let mut s = vec![vec![0.0; terms]; segs.len()];
        for (i, a) in segs.iter().enumerate() {
            let Some(a) = a else { continue };
            let z = legendre_sums(&a.values, a.first, len);
            s[i].copy_from_slice(&z[..terms]);
            for (j, b) in segs.iter().enumerate().skip(i).take(kd + 1) {
                let Some(b) = b else { continue };
                let d = overlap_dot(a, b);
                if d != 0.0 {
                    p.push((i, j, d));
                }
            }
        }
        (p, s, zero_gram(len, terms))
    }
}

/// One point's part of [`Gram`]: its pairs, zero couplings and ZᵀZ.
type PointGram = (Vec<(usize, usize, f64)>, Vec<Vec<f64>>, Vec<f64>);

/// Products of the columns and signals with the left and right signals, per point:
/// every right-hand side and residual sum of squares is made of them (the mean rail's
/// by linearity), so each column is read once for both rails.
struct Projections {
    /// [seg·left, seg·right] per (point, axle).
    dots: Vec<Vec<[f64; 2]>>,
    /// [P_k·left, P_k·right] per (point, zero term k).
    zdots: Vec<Vec<[f64; 2]>>,
    /// [left·left, right·right, left·right] per point.
    squares: Vec<[f64; 3]>,
}

impl Projections {
    fn new(cols: &Columns, signals: &[PointSignal], terms: usize) -> Projections {
        use rayon::prelude::*;
        // The points are independent: one task each, results in point order. A point's
        // own sums are made once per pass (the refinement's rounds share them).
        type PointDots = (Vec<[f64; 2]>, Vec<[f64; 2]>, [f64; 3]);
        let per_point: Vec<PointDots> = cols
            .segments
            .par_iter()
            .zip(signals)
            .map(|(segs, s)| {
                let dots = segs
                    .iter()
                    .map(|seg| match seg {
                        Some(seg) => [signal_dot(seg, &s.left), signal_dot(seg, &s.right)],
                        None => [0.0; 2],
                    })
                    .collect();
                let sums = s.row_sums();
                let zdots = (0..terms).map(|k| [sums.left[k], sums.right[k]]).collect();
                (dots, zdots, sums.squares)
            })
            .collect();
        let mut proj = Projections {
            dots: Vec::with_capacity(signals.len()),
            zdots: Vec::with_capacity(signals.len()),
            squares: Vec::with_capacity(signals.len()),
        };
        for (d, z, q) in per_point {
            proj.dots.push(d);
            proj.zdots.push(z);
            proj.squares.push(q);
        }
        proj
    }

    fn pick(pair: [f64; 2], rail: Rail) -> f64 {
        match rail {
            Rail::Left => pair[0],
            Rail::Right => pair[1],
            Rail::Mean => 0.5 * (pair[0] + pair[1]),
        }
    }

    fn dot(&self, p: usize, i: usize, rail: Rail) -> f64 {
        Self::pick(self.dots[p][i], rail)
    }

    fn zdot(&self, p: usize, k: usize, rail: Rail) -> f64 {
        Self::pick(self.zdots[p][k], rail)
    }

    /// bᵀb of point p.
    fn square(&self, p: usize, rail: Rail) -> f64 {
        let [ll, rr, lr] = self.squares[p];
        match rail {
            Rail::Left => ll,
            Rail::Right => rr,
            Rail::Mean => 0.25 * (ll + 2.0 * lr + rr),
        }
    }
}

/// A fit's mean wheel loads and each point's zero ([`super::zero`] coefficients).
#[derive(Debug, Clone)]
pub struct Loads {
    /// Mean wheel loads in units of the fictitious load N_f (the columns' unit).
    pub alpha: Vec<f64>,
    pub zeros: Vec<Vec<f64>>,
    pub residual_rms_ue: f64,
    /// The fit's normal matrix (loads, then `terms` zero coefficients per point): the
    /// load and zero block of the refinement's joint step.
    pub normal: NormalMatrix,
    /// Zero-drift terms per point.
    pub terms: usize,
}

/// Options of one least-squares fit.
struct FitSetup<'a> {
    cols: &'a Columns,
    gram: &'a Gram,
    proj: &'a Projections,
    signals: &'a [PointSignal<'a>],
    /// Zero-drift terms per point (0: none, 1: an offset, 2: and a slope, 3: and a
    /// quadratic).
    terms: usize,
    /// Tikhonov pairs (i, i+1) and the weight relative to the mean diagonal.
    tikhonov: (&'a [usize], f64),
}

/// The solution of one fit.
#[derive(Debug, Clone)]
struct RailFit {
    alpha: Vec<f64>,
    u_alpha: Vec<f64>,
    /// Zero-drift coefficients, `terms` per point.
    zeros: Vec<f64>,
    /// Unweighted residual sum of squares per point.
    rss: Vec<f64>,
    /// Σ b² over all points.
    signal_ss: f64,
    condition: f64,
    /// Residual series per point (the averaged fit only).
    residual: Option<Vec<Vec<f64>>>,
}

impl FitSetup<'_> {
    fn normal(&self, weights: &[f64]) -> NormalMatrix {
        let (n, np, t) = (self.cols.n_axles, self.signals.len(), self.terms);
        let m = np * t;
        let kd = if self.tikhonov.0.is_empty() {
            self.cols.kd
        } else {
            self.cols.kd.max(1)
        };
        let mut mat = NormalMatrix::zeros(n, kd, m);
        for (p, w) in weights.iter().enumerate() {
            for &(i, j, d) in &self.gram.pairs[p] {
                mat.add_band(j, i, w * d);
            }
            for (i, s) in self.gram.zsums[p].iter().enumerate() {
                for (k, v) in s.iter().enumerate() {
                    if *v != 0.0 {
                        mat.add_border(i, p * t + k, w * v);
                    }
                }
            }
            for k in 0..t {
                for l in k..t {
                    mat.add_corner(p * t + k, p * t + l, w * self.gram.zz[p][k * t + l]);
                }
            }
        }
        let (pairs, lambda) = self.tikhonov;
        if lambda > 0.0 && !pairs.is_empty() {
            let diag = mat.diagonal();
            let mean = diag[..n].iter().sum::<f64>() / n as f64;
            let l = lambda * mean;
            for &i in pairs {
                mat.add_band(i, i, l);
                mat.add_band(i + 1, i + 1, l);
                mat.add_band(i + 1, i, -l);
            }
        }
        mat
    }

    fn rhs(&self, rail: Rail, weights: &[f64]) -> Vec<f64> {
        let (n, np, t) = (self.cols.n_axles, self.signals.len(), self.terms);
        let mut r = vec![0.0; n + np * t];
        for (p, w) in weights.iter().enumerate() {
            for (i, v) in r[..n].iter_mut().enumerate() {
                *v += w * self.proj.dot(p, i, rail);
            }
            for k in 0..t {
                r[n + p * t + k] = w * self.proj.zdot(p, k, rail);
            }
        }
        r
    }

    /// Residual sum of squares of point p for coefficients `x`, from the Gram matrix
    /// and the projections: ‖b − Aα − Zc‖² = bᵀb − 2αᵀAᵀb − 2cᵀZᵀb + αᵀAᵀAα + 2αᵀAᵀZc
    /// + cᵀZᵀZc.
    fn rss(&self, p: usize, rail: Rail, x: &[f64]) -> f64 {
        let (n, t) = (self.cols.n_axles, self.terms);
        let c = &x[n + p * t..n + (p + 1) * t];
        let mut v = self.proj.square(p, rail);
        for k in 0..t {
            v -= 2.0 * c[k] * self.proj.zdot(p, k, rail);
            for l in 0..t {
                v += c[k] * c[l] * self.gram.zz[p][k * t + l];
            }
        }
        for (i, xi) in x[..n].iter().enumerate() {
            let zc: f64 = self.gram.zsums[p][i]
                .iter()
                .zip(c)
                .map(|(a, b)| a * b)
                .sum();
            v += 2.0 * xi * (zc - self.proj.dot(p, i, rail));
        }
        for &(i, j, d) in &self.gram.pairs[p] {
            v += if i == j {
                x[i] * x[i] * d
            } else {
                2.0 * x[i] * x[j] * d
            };
        }
        v.max(0.0)
    }

    /// Residual series per point for coefficients `x` (axles then offsets).
    fn residual_series(&self, rail: Rail, x: &[f64]) -> Vec<Vec<f64>> {
        let (n, t) = (self.cols.n_axles, self.terms);
        self.signals
            .iter()
            .enumerate()
            .map(|(p, s)| {
                let mut fit = vec![0.0; s.len()];
                subtract_zero(&mut fit, &x[n + p * t..n + (p + 1) * t]);
                fit.iter_mut().for_each(|f| *f = -*f);
                for (i, seg) in self.cols.segments[p].iter().enumerate() {
                    if let Some(seg) = seg {
                        for (f, v) in fit[seg.first..seg.end()].iter_mut().zip(&seg.values) {
                            *f += x[i] * v;
                        }
                    }
                }
                fit.iter_mut()
                    .zip(s.rail(rail))
                    .for_each(|(f, y)| *f = y - *f);
                fit
            })
            .collect()
    }

    /// The factorisation of the normal matrix; a singular one names the unknown.
    fn factor(&self, mat: &NormalMatrix) -> Result<super::normal::Factor, EstimateError> {
        let n = self.cols.n_axles;
        mat.factor().map_err(|s| EstimateError::RankDeficient {
            what: if s.index < n {
                format!(
                    "the load of axle {} (an axle at the same place as another, or barely seen)",
                    s.index + 1
                )
            } else {
                format!(
                    "the zero of measure point {}",
                    self.signals[(s.index - n) / self.terms.max(1)].point
                )
            },
        })
    }

    /// The averaged rails' loads and zeros alone, unweighted: what a round of the
    /// position refinement needs (no uncertainties, condition number or flags).
    fn mean_loads(&self) -> Result<Loads, EstimateError> {
        let (n, t) = (self.cols.n_axles, self.terms);
        let ones = vec![1.0; self.signals.len()];
        let normal = self.normal(&ones);
        let factor = self.factor(&normal)?;
        let mut x = self.rhs(Rail::Mean, &ones);
        factor.solve(&mut x);
        let rss: f64 = (0..self.signals.len())
            .map(|p| self.rss(p, Rail::Mean, &x))
            .sum();
        let rows: usize = self.gram.counts.iter().sum();
        Ok(Loads {
            alpha: x[..n].to_vec(),
            zeros: (0..self.signals.len())
                .map(|p| x[n + p * t..n + (p + 1) * t].to_vec())
                .collect(),
            residual_rms_ue: (rss / rows.max(1) as f64).sqrt(),
            normal,
            terms: t,
        })
    }

    /// Fits each of `rails` with the same channel weights: one factorisation serves them
    /// all. `solutions` overrides the banded solve (the paper method's dense QR); the
    /// uncertainties still come from the normal matrix.
    fn fit(
        &self,
        rails: &[Rail],
        weights: &[f64],
        solutions: Option<Vec<Vec<f64>>>,
    ) -> Result<Vec<RailFit>, EstimateError> {
        let n = self.cols.n_axles;
        let mat = self.normal(weights);
        let factor = self.factor(&mat)?;
        let samples: usize = self.gram.counts.iter().sum();
        let dof = samples.saturating_sub(mat.size()).max(1) as f64;
        // Given solutions for the first rails; the others solved here.
        let mut solutions: Vec<Option<Vec<f64>>> = solutions
            .map(|v| v.into_iter().map(Some).collect())
            .unwrap_or_default();
        solutions.resize(rails.len(), None);
        // The uncertainties and the condition number beside the rails' solutions, and the
        // rails beside each other (independent; each result in its place).
        let ((inv, condition), solved) = rayon::join(
            || (factor.inverse_diagonal(), factor.condition_number(&mat)),
            || {
                use rayon::prelude::*;
                rails
                    .par_iter()
                    .zip(solutions)
                    .map(|(&rail, given)| {
                        let x = given.unwrap_or_else(|| {
                            let mut r = self.rhs(rail, weights);
                            factor.solve(&mut r);
                            r
                        });
                        let rss: Vec<f64> = (0..self.signals.len())
                            .map(|p| self.rss(p, rail, &x))
                            .collect();
                        // The series itself only for the averaged fit (its local misfit
                        // test).
                        let residual = (rail == Rail::Mean).then(|| self.residual_series(rail, &x));
                        (rail, x, rss, residual)
                    })
                    .collect::<Vec<_>>()
            },
        );
        solved
            .into_iter()
            .map(|(rail, x, rss, residual)| {
                let weighted: f64 = rss.iter().zip(weights).map(|(r, w)| r * w).sum();
                let sigma2 = weighted / dof;
                Ok(RailFit {
                    alpha: x[..n].to_vec(),
                    u_alpha: inv[..n]
                        .iter()
                        .map(|d| (sigma2 * d.max(0.0)).sqrt())
                        .collect(),
                    zeros: x[n..].to_vec(),
                    rss,
                    signal_ss: (0..self.signals.len())
                        .map(|p| self.proj.square(p, rail))
                        .sum(),
                    condition,
                    residual,
                })
            })
            .collect()
    }

    /// WLSO: an unweighted fit, then weights 1/σ_k² from each point's residual variance.
    fn fit_weighted(&self, rail: Rail) -> Result<RailFit, EstimateError> {
        let ones = vec![1.0; self.signals.len()];
        let first = self.fit(&[rail], &ones, None)?.remove(0);
        let weights: Vec<f64> = first
            .rss
            .iter()
            .zip(&self.gram.counts)
            .map(|(r, &c)| {
                let var = r / c.max(1) as f64;
                if var > 0.0 {
                    1.0 / var
                } else {
                    1.0
                }
            })
            .collect();
        // Normalise so that the weights average 1 (keeps σ̂ in µε for a uniform channel).
        let mean = weights.iter().sum::<f64>() / weights.len() as f64;
        let weights: Vec<f64> = weights.iter().map(|w| w / mean).collect();
        Ok(self.fit(&[rail], &weights, None)?.remove(0))
    }
}

/// Weighs one pass with the basis bank and the estimator configuration. With
/// `refine_positions` (not for the paper's method), the strain signals then correct each
/// axle's position in the message (see [`super::crosscheck`]) and the pass is weighed
/// again; a correction beyond `max_position_mismatch_m` flags the pass.
pub fn estimate(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<PassEstimate, EstimateError> {
    weigh_pass(bank, pass, config, false, None).map(|(e, _, _)| e)
}

/// One channel's rows (block means, or the samples for the paper's method) and the model
/// fitted to them, µε: row k at `start_s + k / rate_hz`, s after the first axle's passage
/// of the detector.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelFit {
    pub point: String,
    pub side: crate::pass::Side,
    pub start_s: f64,
    pub rate_hz: f64,
    pub measured: Vec<f64>,
    pub fitted: Vec<f64>,
}

/// [`estimate`], with each channel's rows and the fitted model (for plots).
pub fn estimate_with_fits(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<(PassEstimate, Vec<ChannelFit>), EstimateError> {
    estimate_with_fits_and_forces(bank, pass, config, None).map(|(e, f, _)| (e, f))
}

/// [`estimate`], with every wheel's dynamic force while it is over the points
/// ([`super::wheel_force`]).
pub fn estimate_wheel_forces(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    spec: &WheelForceSpec,
) -> Result<(PassEstimate, Vec<WheelForceEstimate>), EstimateError> {
    let (e, _, w) = weigh_pass(bank, pass, config, false, Some(spec))?;
    Ok((e, w.unwrap_or_else(|| Ok(Vec::new()))?))
}

/// Every wheel's force histories, fitted on a weighing: their own result, as a weighing
/// stands where they fail.
pub type WheelForces = Result<Vec<WheelForceEstimate>, EstimateError>;

/// [`estimate_with_fits`], and with `forces`, every wheel's force history on the same
/// weighing ([`estimate_wheel_forces`] without weighing the pass twice).
pub fn estimate_with_fits_and_forces(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    forces: Option<&WheelForceSpec>,
) -> Result<Weighed, EstimateError> {
    weigh_pass(bank, pass, config, true, forces)
}

/// What a weighing gives: the estimate, the channels' fits when asked for, the wheels'
/// force histories when asked for.
pub type Weighed = (PassEstimate, Vec<ChannelFit>, Option<WheelForces>);

/// What a weighing is asked for: the bank, the pass and the settings, each channel's fit
/// (`series`), every wheel's force history (`dynamic`).
#[derive(Clone, Copy)]
struct Ask<'a> {
    bank: &'a BasisBank,
    pass: &'a PassRecording,
    config: &'a EstimatorConfig,
    series: bool,
    dynamic: Option<&'a WheelForceSpec>,
}

/// [`weigh`], then the wheel forces on what it leaves (`ask.dynamic`).
fn weigh_and_hammer(
    ask: Ask,
    signals: &[PointSignal],
    cols: &Columns,
    traj: &[super::trajectory::AxleTrajectory],
    msg: &TrainMessage,
) -> Result<Weighed, EstimateError> {
    let Ask {
        bank,
        pass,
        config,
        series,
        dynamic,
    } = ask;
    let (est, fits) = weigh(bank, signals, cols, traj, msg, config, series)?;
    let Some(spec) = dynamic else {
        return Ok((est, fits, None));
    };
    let nf = bank.params.fictitious.load;
    let up = msg.direction == crate::pass::Direction::Up;
    // Each track rail's wheel loads, in N_f: running up, the left rail carries the
    // train's left wheels.
    let rail = |left: bool| -> Vec<f64> {
        est.axles
            .iter()
            .map(|a| if left == up { a.left_n } else { a.right_n } / nf)
            .collect()
    };
    let (l, r) = (rail(true), rail(false));
    let terms = est.fit.zeros.first().map_or(0, Vec::len);
    let forces = super::wheel_force::wheel_forces(
        bank,
        pass,
        traj,
        [&l, &r],
        up,
        config.cutoff_hz,
        terms,
        spec,
    );
    let mut est = est;
    if let Ok(wheels) = &forces {
        explain_misfits(&mut est, wheels, signals, up);
    }
    Ok((est, fits, Some(forces)))
}

/// The estimate's local misfit where a wheel's flat explains it: every stretch of the
/// weighing's residual over the limit (`est.misfits`) in whose window (2 m of travel, as
/// [`local_misfit`] takes it) one of a measured flat's strikes lands, within the pulse
/// answers' reach of its point. The weighing's static model cannot follow a strike, so
/// the strain there stands out of its fit; the force history follows it, and the loads
/// stand (a wheel with a 40 mm flat at 20 m/s within 1 % of its round twin's). Where every stretch
/// over the limit is a flat's, the flag moves to `est.impact_misfits` with the wheel
/// named; where one is not, the worst of those is the flag (a fault elsewhere in the pass
/// stays flagged, though the flat's stretch was worse). Only a flat's strikes count: a
/// flat is told by the map's shape at every point that sees it, so a channel's fault is
/// not one.
pub fn explain_misfits(
    est: &mut PassEstimate,
    wheels: &[WheelForceEstimate],
    signals: &[PointSignal],
    up: bool,
) {
    let Some(first) = (if up { signals.first() } else { signals.last() }) else {
        return;
    };
    let dir = if up { 1.0 } else { -1.0 };
    let half_s = 1.0 / est.speed_mps.max(f64::MIN_POSITIVE);
    let strike = |point: &str, time_s: f64| {
        let x = signals.iter().find(|s| s.point == point)?.position;
        wheels.iter().filter(|w| w.flat.is_some()).find_map(|w| {
            w.impacts
                .iter()
                .any(|i| {
                    let at = first.position + dir * i.past_first_point_m;
                    (i.time_s - time_s).abs() <= half_s
                        && (at - x).abs() <= super::flat_scan::SCAN_REACH_M
                })
                .then_some((w.axle, w.side))
        })
    };
    let explained = |f: &Flag| match f {
        Flag::LocalMisfit {
            point,
            time_s,
            residual_rms_ue,
            ratio,
            ..
        } => strike(point, *time_s).map(|(axle, side)| ImpactMisfit {
            point: point.clone(),
            time_s: *time_s,
            residual_rms_ue: *residual_rms_ue,
            ratio: *ratio,
            axle,
            side,
        }),
        _ => None,
    };
    let Some(k) = est
        .flags
        .iter()
        .position(|f| matches!(f, Flag::LocalMisfit { .. }))
    else {
        return;
    };
    let Some(worst) = explained(&est.flags[k]) else {
        return;
    };
    est.impact_misfits.push(worst);
    match est.misfits.iter().find(|f| explained(f).is_none()) {
        Some(unexplained) => est.flags[k] = unexplained.clone(),
        None => {
            est.flags.remove(k);
        }
    }
}

/// Weighs one pass; with `series`, also each channel's rows and fit.
fn weigh_pass(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    series: bool,
    dynamic: Option<&WheelForceSpec>,
) -> Result<Weighed, EstimateError> {
    validate(config)?;
    let ask = Ask {
        bank,
        pass,
        config,
        series,
        dynamic,
    };
    let raw = point_signals(bank, pass)?;
    if config.method == Method::Paper {
        // The paper's method: one speed, every sample, unfiltered columns.
        let traj = trajectories(&pass.train, Timing::Constant)?;
        let cols = columns(bank, &raw, &traj)?;
        return weigh_and_hammer(ask, &raw, &cols, &traj, &pass.train);
    }
    let refine = config.refine_positions;
    let (signals, traj, cols, slopes) = block_rows(bank, raw, pass, config, refine)?;
    let (Some(slopes), true) = (slopes, refine) else {
        return weigh_and_hammer(ask, &signals, &cols, &traj, &pass.train);
    };
    let n = pass.train.axle_distances_m.len();
    let speeds: Vec<f64> = pass
        .train
        .axle_speeds_mps
        .clone()
        .filter(|v| v.len() == n)
        .unwrap_or_else(|| vec![pass.train.speed_mps; n]);
    // Rounds until the corrections settle: a move under SETTLED_M, or a joint step (loads,
    // zeros and shifts) that keeps every axle within the columns' second-order reach (the
    // detector's own errors take one round). At most `ROUNDS`: each re-linearises about
    // the corrected positions, so a large error (a misplaced detector) is followed as
    // well. A round weighs the averaged rails only; the last weighs the pass in full.
    let mut state = Refined {
        loads: mean_loads(&signals, &cols, &traj, &pass.train, config)?,
        cols,
        slopes,
        traj,
        msg: pass.train.clone(),
        total: vec![0.0; n],
        last: None,
    };
    for _ in 0..ROUNDS {
        let found = super::crosscheck::axle_shifts(
            &signals,
            &state.cols,
            &state.slopes.first,
            config,
            &state.loads,
            &state.total,
        );
        let largest = found.joint.iter().fold(0.0f64, |m, d| m.max(d.abs()));
        let next: Vec<f64> = state
            .total
            .iter()
            .zip(&found.joint)
            .map(|(t, d)| t + d)
            .collect();
        let msg = super::crosscheck::moved_message(&pass.train, &next, &speeds);
        let Ok(traj) = trajectories_from(&msg, pass.train.first_axle_time_ns, config.timing) else {
            break;
        };
        if largest < SETTLED_M {
            // The last, small move: the columns follow it (see SECOND_ORDER_REACH_M).
            state.cols.shift_along(&mut state.slopes, &found.joint);
            (state.traj, state.msg, state.total, state.last) = (traj, msg, next, Some(found));
            break;
        }
        // The columns follow the move to second order, in place; the axles that moved
        // beyond its reach are rebuilt on their new trajectories.
        let far: Vec<usize> = (0..n)
            .filter(|&i| found.joint[i].abs() > SECOND_ORDER_REACH_M)
            .collect();
        state.cols.shift_along(&mut state.slopes, &found.joint);
        if found.with_loads && far.is_empty() {
            // A Gauss–Newton step on loads, zeros and shifts together, every axle moved
            // within the columns' second-order reach: what it leaves of the position
            // errors is of second order in the step, a few hundredths of a millimetre
            // (the test of the refinement measures it), so the pass is weighed on it.
            (state.traj, state.msg, state.total, state.last) = (traj, msg, next, Some(found));
            break;
        }
        let round = |cols: &mut Columns, slopes: &mut Slopes| -> Result<_, EstimateError> {
            if !far.is_empty() {
                let rebuilt = block_columns_of(bank, &signals, &traj, config.cutoff_hz, &far)?;
                cols.splice(slopes, &far, rebuilt);
            }
            mean_loads(&signals, cols, &traj, &msg, config)
        };
        let Ok(l) = round(&mut state.cols, &mut state.slopes) else {
            // A round whose re-weighing fails is dropped whole: positions and loads stay
            // those of the round before, and so do the columns, made again on them.
            (state.cols, state.slopes) =
                sloped_block_columns(bank, &signals, &state.traj, config.cutoff_hz)?;
            break;
        };
        (state.loads, state.traj, state.msg) = (l, traj, msg);
        (state.total, state.last) = (next, Some(found));
    }
    let Refined {
        cols,
        traj,
        msg: moved,
        total,
        last,
        ..
    } = state;
    let (mut est, fits, forces) = weigh_and_hammer(ask, &signals, &cols, &traj, &moved)?;
    if let Some((i, t)) = total
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.abs().total_cmp(&b.1.abs()))
    {
        if t.is_nan() || t.abs() > config.max_position_mismatch_m {
            est.flags.push(Flag::DetectorMismatch {
                axle: i + 1,
                shift_m: *t,
                limit_m: config.max_position_mismatch_m,
            });
        }
    }
    est.position_corrections_m = total;
    // Each axle's arrival at each point as the strain saw it, on the message moved by the
    // joint part of the last shifts.
    if let Some(found) = last {
        if let Ok(arrivals) = super::crosscheck::arrivals(&moved, config.timing, &found) {
            for (a, (list, v)) in est.axles.iter_mut().zip(arrivals) {
                a.arrivals = list;
                a.strain_speed_mps = v;
            }
        }
    }
    Ok((est, fits, forces))
}

/// Makes the chain functions (see [`super::chain`]) that weighing `pass` will use and
/// keeps them in the bank, as a station's bank holds them once trains at those speeds
/// have passed; returns how many there are. Weighing makes any that are missing itself.
pub fn prepare(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<usize, EstimateError> {
    use rayon::prelude::*;
    validate(config)?;
    if config.method == Method::Paper {
        return Ok(0);
    }
    let signals = point_signals(bank, pass)?;
    let traj = trajectories(&pass.train, config.timing)?;
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for s in &signals {
        let end = s.start + s.len() as f64 / s.rate;
        for v in traj.iter().flat_map(|t| [t.speed(s.start), t.speed(end)]) {
            (lo, hi) = (lo.min(v), hi.max(v));
        }
    }
    let made: Vec<usize> = signals
        .par_iter()
        .map(|s| {
            let Some(mut chain) = super::chain::Chain::new(bank, s.sample_rate, config.cutoff_hz)
            else {
                return 0;
            };
            let span = chain.span(lo, hi);
            span.map(|j| chain.entry(s.bank_point, j)).count()
        })
        .collect();
    Ok(made.iter().sum())
}

/// The block means of the pass's signals (over `block_travel_m` of travel at the fastest
/// axle), the message's trajectories, and the columns on them, with their slopes when
/// `sloped`.
type BlockRows<'a> = (
    Vec<PointSignal<'a>>,
    Vec<super::trajectory::AxleTrajectory>,
    Columns,
    Option<Slopes>,
);

/// [`BlockRows`] of the pass's point signals `raw`.
fn block_rows<'a>(
    bank: &BasisBank,
    raw: Vec<PointSignal<'a>>,
    pass: &PassRecording,
    config: &EstimatorConfig,
    sloped: bool,
) -> Result<BlockRows<'a>, EstimateError> {
    let traj = trajectories(&pass.train, config.timing)?;
    let v_max = axle_speeds(bank, &raw, &traj)?
        .into_iter()
        .fold(0.0, f64::max);
    let rate = raw.iter().map(|s| s.rate).fold(f64::INFINITY, f64::min);
    let q = block_len(config.block_travel_m, rate, v_max);
    let signals = block_signals(raw, q);
    let (cols, slopes) = block_columns(bank, &signals, &traj, config.cutoff_hz, sloped)?;
    Ok((signals, traj, cols, slopes))
}

/// The position refinement's first step on the pass, as [`estimate`] takes it: the shifts
/// of every axle from the first fit's residual (for tests and diagnostics; the estimate
/// itself goes on to weigh the pass on them).
pub fn first_refinement_step(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<super::crosscheck::AxleShifts, EstimateError> {
    validate(config)?;
    let raw = point_signals(bank, pass)?;
    let (signals, traj, cols, slopes) = block_rows(bank, raw, pass, config, true)?;
    let slopes = slopes.ok_or(EstimateError::Setting {
        field: "refine_positions",
        value: 1.0,
        why: "the columns came without their slopes",
    })?;
    let loads = mean_loads(&signals, &cols, &traj, &pass.train, config)?;
    let none = vec![0.0; pass.train.axle_distances_m.len()];
    Ok(super::crosscheck::axle_shifts(
        &signals,
        &cols,
        &slopes.first,
        config,
        &loads,
        &none,
    ))
}

/// Where the position refinement stands: the columns and slopes on the moved message, its
/// averaged loads, each axle's total correction, and the shifts last found.
struct Refined {
    cols: Columns,
    slopes: Slopes,
    loads: Loads,
    traj: Vec<super::trajectory::AxleTrajectory>,
    msg: TrainMessage,
    total: Vec<f64>,
    last: Option<super::crosscheck::AxleShifts>,
}

/// The trajectories of `msg` on the time axis of a message whose first axle passed the
/// detector at `first_ns` (the signals' own), so that a moved message can be weighed on
/// signals prepared once.
fn trajectories_from(
    msg: &TrainMessage,
    first_ns: u64,
    timing: Timing,
) -> Result<Vec<super::trajectory::AxleTrajectory>, EstimateError> {
    let dt = (msg.first_axle_time_ns as i128 - first_ns as i128) as f64 * 1e-9;
    Ok(trajectories(msg, timing)?
        .into_iter()
        .map(|t| super::trajectory::AxleTrajectory {
            t_ref: t.t_ref + dt,
            ..t
        })
        .collect())
}

/// Zero-drift terms per point for a pass of `duration_s` (see [`Drift`]).
fn zero_terms(config: &EstimatorConfig, duration_s: f64) -> usize {
    if !config.offsets {
        return 0;
    }
    match config.drift {
        Drift::None => 1,
        Drift::Linear => 2,
        Drift::Quadratic => 3,
        Drift::Auto if duration_s >= QUADRATIC_FROM_S => 3,
        Drift::Auto => 2,
    }
}

/// What every fit of a pass is made of: the Gram matrix and projections of its rows and
/// columns with the zero-drift terms, and the Tikhonov pairs.
struct Parts {
    terms: usize,
    gram: Gram,
    proj: Projections,
    close: Vec<usize>,
    samples: usize,
    unknowns: usize,
}

impl Parts {
    /// Checks that every axle is seen and that the rows outnumber the unknowns.
    fn new(
        signals: &[PointSignal],
        cols: &Columns,
        traj: &[super::trajectory::AxleTrajectory],
        msg: &TrainMessage,
        config: &EstimatorConfig,
    ) -> Result<Parts, EstimateError> {
        let paper = config.method == Method::Paper;
        let duration = signals
            .iter()
            .map(|s| s.len() as f64 / s.rate)
            .fold(0.0, f64::max);
        let terms = if paper {
            0
        } else {
            zero_terms(config, duration)
        };
        // Every axle must be seen, and must pass the middle of a point within the recording.
        for (i, tr) in traj.iter().enumerate() {
            let seen = signals.iter().enumerate().any(|(p, s)| {
                cols.segments[p][i].is_some()
                    && tr.time_past(s.position, 0.0).is_some_and(|t| {
                        t >= s.start && t <= s.start + (s.len() as f64 - 1.0) / s.rate
                    })
            });
            if !seen {
                return Err(EstimateError::RankDeficient {
                    what: format!(
                        "the load of axle {} (the recording does not cover its passage of any measure point)",
                        i + 1
                    ),
                });
            }
        }
        let samples: usize = signals.iter().map(|s| s.len()).sum();
        let unknowns = cols.n_axles + terms * signals.len();
        if samples <= unknowns {
            return Err(EstimateError::TooFewSamples { samples, unknowns });
        }
        let close = if config.tikhonov > 0.0 && !paper {
            msg.axle_distances_m
                .windows(2)
                .enumerate()
                .filter(|(_, w)| w[1] - w[0] < config.tikhonov_gap_m)
                .map(|(i, _)| i)
                .collect()
        } else {
            Vec::new()
        };
        Ok(Parts {
            terms,
            gram: Gram::new(cols, signals, terms),
            proj: Projections::new(cols, signals, terms),
            close,
            samples,
            unknowns,
        })
    }

    fn setup<'a>(
        &'a self,
        cols: &'a Columns,
        signals: &'a [PointSignal<'a>],
        config: &EstimatorConfig,
    ) -> FitSetup<'a> {
        FitSetup {
            cols,
            gram: &self.gram,
            proj: &self.proj,
            signals,
            terms: self.terms,
            tikhonov: (&self.close, config.tikhonov),
        }
    }
}

/// The averaged rails' loads and zeros on prepared rows and columns (a refinement round).
fn mean_loads(
    signals: &[PointSignal],
    cols: &Columns,
    traj: &[super::trajectory::AxleTrajectory],
    msg: &TrainMessage,
    config: &EstimatorConfig,
) -> Result<Loads, EstimateError> {
    let parts = Parts::new(signals, cols, traj, msg, config)?;
    parts.setup(cols, signals, config).mean_loads()
}

/// Weighs the pass on prepared rows and columns: the three fits, loads, grouping, flags.
fn weigh(
    bank: &BasisBank,
    signals: &[PointSignal],
    cols: &Columns,
    traj: &[super::trajectory::AxleTrajectory],
    msg: &TrainMessage,
    config: &EstimatorConfig,
    with_fits: bool,
) -> Result<(PassEstimate, Vec<ChannelFit>), EstimateError> {
    let method = config.method;
    let paper = method == Method::Paper;
    let timing = if paper {
        Timing::Constant
    } else {
        config.timing
    };
    let cutoff = if paper { None } else { config.cutoff_hz };
    let n = cols.n_axles;
    let parts = Parts::new(signals, cols, traj, msg, config)?;
    let (terms, samples, unknowns) = (parts.terms, parts.samples, parts.unknowns);
    let setup = parts.setup(cols, signals, config);
    let rails = [Rail::Mean, Rail::Left, Rail::Right];
    let ones = vec![1.0; signals.len()];
    let fits: Vec<RailFit> = match method {
        Method::Paper => {
            let dense = super::paper::solve_dense(cols, signals, &rails);
            setup.fit(&rails, &ones, Some(dense))?
        }
        Method::Default => setup.fit(&rails, &ones, None)?,
        Method::Wlso => rails
            .iter()
            .map(|&r| setup.fit_weighted(r))
            .collect::<Result<_, _>>()?,
    };
    let nf = bank.params.fictitious.load;
    let rules = GroupingRules {
        bogie_max_gap_m: config.bogie_max_gap_m,
        tolerance_m: config.vehicle_spacing_tolerance_m,
        types: &config.vehicle_types,
    };
    let tags = msg.vehicles.as_deref().unwrap_or_default();
    let groups = group(&msg.axle_distances_m, tags, &rules);
    let vehicle_of = groups.vehicle_of();
    // The wheels are the train's, facing its direction of travel; the rails are the
    // track's, facing increasing positions: running down, the left wheels are on the
    // right rail.
    let (lw, rw) = match msg.direction {
        crate::pass::Direction::Up => (1, 2),
        crate::pass::Direction::Down => (2, 1),
    };
    let axles: Vec<AxleEstimate> = (0..n)
        .map(|i| {
            let w = nf * fits[0].alpha[i];
            AxleEstimate {
                axle: i + 1,
                wheel_load_n: w,
                wheel_load_u_n: nf * fits[0].u_alpha[i],
                axle_load_kn: 2.0 * w / 1000.0,
                axle_mass_t: 2.0 * w / GRAVITY / 1000.0,
                left_n: nf * fits[lw].alpha[i],
                left_u_n: nf * fits[lw].u_alpha[i],
                right_n: nf * fits[rw].alpha[i],
                right_u_n: nf * fits[rw].u_alpha[i],
                speed_mps: cols.speeds[i],
                distance_m: msg.axle_distances_m[i],
                bogie: groups.bogie_of.get(i).copied(),
                vehicle: vehicle_of[i],
                arrivals: Vec::new(),
                strain_speed_mps: None,
                detection_confidence: None,
            }
        })
        .collect();
    let vehicles = groups.vehicle_sums(&axles);
    let train_load_kn: f64 = axles.iter().map(|a| a.axle_load_kn).sum();
    let mean = &fits[0];
    let rss: f64 = mean.rss.iter().sum();
    let relative_residual = if mean.signal_ss > 0.0 {
        (rss / mean.signal_ss).sqrt()
    } else {
        0.0
    };
    let mut flags = Vec::new();
    if relative_residual > config.max_relative_residual {
        flags.push(Flag::PoorFit {
            relative_residual,
            limit: config.max_relative_residual,
        });
    }
    // fits[0] is the averaged fit, which keeps its residual series.
    let series = fits[0].residual.as_deref().unwrap_or(&[]);
    let misfits = local_misfit(&setup, series, msg.speed_mps, config);
    flags.extend(misfits.first().cloned());
    for a in &axles {
        if a.wheel_load_n < config.min_wheel_load_n {
            flags.push(Flag::ImplausibleLoad {
                axle: a.axle,
                wheel_load_n: a.wheel_load_n,
            });
        }
    }
    let channel_fits = if with_fits {
        channel_fits(&setup, &fits[1..])
    } else {
        Vec::new()
    };
    let est = PassEstimate {
        method,
        timing,
        cutoff_hz: cutoff,
        speed_mps: msg.speed_mps,
        acceleration_mps2: traj.first().map_or(0.0, |t| t.a),
        axle_count: n,
        vehicles,
        train_load_kn,
        train_mass_t: train_load_kn / GRAVITY,
        fit: FitQuality {
            residual_rms_ue: (rss / samples as f64).sqrt(),
            relative_residual,
            condition_number: mean.condition,
            samples,
            unknowns,
            offsets_ue: (0..signals.len())
                .filter(|_| terms > 0)
                .map(|p| mean.zeros[p * terms])
                .collect(),
            // P_1 runs from −1 to 1 over the rows, and P_0, P_2 end where they start.
            zero_drift_ue: (0..signals.len())
                .filter(|_| terms > 1)
                .map(|p| 2.0 * mean.zeros[p * terms + 1])
                .collect(),
            zeros: (0..signals.len())
                .map(|p| mean.zeros[p * terms..(p + 1) * terms].to_vec())
                .collect(),
        },
        axles,
        flags,
        position_corrections_m: Vec::new(),
        axle_source: super::AxleSource::Message,
        detector_faults: Vec::new(),
        impact_misfits: Vec::new(),
        misfits,
    };
    Ok((est, channel_fits))
}

/// Each channel's rows and the model fitted to them: `rails` are the left and the right
/// rail's fits, in that order.
fn channel_fits(setup: &FitSetup, rails: &[RailFit]) -> Vec<ChannelFit> {
    let mut out = Vec::with_capacity(2 * setup.signals.len());
    for (rail, side, fit) in [
        (Rail::Left, crate::pass::Side::Left, &rails[0]),
        (Rail::Right, crate::pass::Side::Right, &rails[1]),
    ] {
        let x: Vec<f64> = fit.alpha.iter().chain(&fit.zeros).copied().collect();
        for (s, r) in setup.signals.iter().zip(setup.residual_series(rail, &x)) {
            let measured = s.rail(rail).to_vec();
            let fitted = measured.iter().zip(&r).map(|(y, e)| y - e).collect();
            out.push(ChannelFit {
                point: s.point.clone(),
                side,
                start_s: s.start,
                rate_hz: s.rate,
                measured,
                fitted,
            });
        }
    }
    out
}

/// The stretches of the averaged fit's residual over the limit, the worst first: RMS over
/// windows of 2 m of travel, against the median window (the noise floor, at least
/// `residual_floor_ue`). A missing axle, a phantom one or a sensor fault leaves a
/// structured residual in a few windows that the global residual hides in a long pass.
/// The worst is the estimate's flag; the others are kept for [`explain_misfits`].
fn local_misfit(
    setup: &FitSetup,
    series: &[Vec<f64>],
    speed: f64,
    config: &EstimatorConfig,
) -> Vec<Flag> {
    let mut windows: Vec<(f64, usize, usize)> = Vec::new(); // (rms, point, centre sample)
    for (p, (r, s)) in series.iter().zip(setup.signals).enumerate() {
        let w = ((2.0 / speed) * s.rate).round().max(8.0) as usize;
        if r.len() < w {
            continue;
        }
        let mut acc: f64 = r[..w].iter().map(|v| v * v).sum();
        let step = (w / 4).max(1);
        let mut k = 0;
        loop {
            windows.push(((acc.max(0.0) / w as f64).sqrt(), p, k + w / 2));
            if k + step + w > r.len() {
                break;
            }
            for j in 0..step {
                acc += r[k + w + j].powi(2) - r[k + j].powi(2);
            }
            k += step;
        }
    }
    if windows.is_empty() {
        return Vec::new();
    }
    let mut rms: Vec<f64> = windows.iter().map(|w| w.0).collect();
    let mid = rms.len() / 2;
    let (_, median, _) = rms.select_nth_unstable_by(mid, f64::total_cmp);
    let floor = median.max(config.residual_floor_ue);
    let limit = config.max_local_residual_ratio;
    let mut over: Vec<(usize, &(f64, usize, usize))> = windows
        .iter()
        .enumerate()
        .filter(|(_, w)| w.0 / floor > limit)
        .collect();
    // The worst first; of equals, the last (as `max_by` took it).
    over.sort_by(|a, b| b.1 .0.total_cmp(&a.1 .0).then(b.0.cmp(&a.0)));
    over.into_iter()
        .map(|(_, &(rms, p, centre))| {
            let s = &setup.signals[p];
            Flag::LocalMisfit {
                point: s.point.clone(),
                time_s: s.start + centre as f64 / s.rate,
                residual_rms_ue: rms,
                ratio: rms / floor,
                limit,
            }
        })
        .collect()
}

/// The estimator settings checked, the first bad one named.
pub(super) fn validate(c: &EstimatorConfig) -> Result<(), EstimateError> {
    let bad = |field, value, why| Err(EstimateError::Setting { field, value, why });
    if let Some(fc) = c.cutoff_hz {
        if !(fc.is_finite() && fc > 0.0) {
            return bad("cutoff_hz", fc, "must be a positive frequency");
        }
    }
    if !(c.tikhonov.is_finite() && c.tikhonov >= 0.0) {
        return bad("tikhonov", c.tikhonov, "must be zero or positive");
    }
    for (field, v) in [
        ("tikhonov_gap_m", c.tikhonov_gap_m),
        ("bogie_max_gap_m", c.bogie_max_gap_m),
        ("max_relative_residual", c.max_relative_residual),
        ("max_local_residual_ratio", c.max_local_residual_ratio),
        ("residual_floor_ue", c.residual_floor_ue),
        ("max_position_mismatch_m", c.max_position_mismatch_m),
        ("position_uncertainty_m", c.position_uncertainty_m),
        ("vehicle_spacing_tolerance_m", c.vehicle_spacing_tolerance_m),
        (
            "detection.min_axle_spacing_m",
            c.detection.min_axle_spacing_m,
        ),
        ("detection.min_snr", c.detection.min_snr),
        ("detection.min_relative_peak", c.detection.min_relative_peak),
        (
            "detection.position_uncertainty_m",
            c.detection.position_uncertainty_m,
        ),
        ("detector.match_tolerance_m", c.detector.match_tolerance_m),
        ("detector.speed_tolerance", c.detector.speed_tolerance),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return bad(field, v, "must be positive");
        }
    }
    if !(c.block_travel_m.is_finite() && c.block_travel_m >= 0.0) {
        return bad(
            "block_travel_m",
            c.block_travel_m,
            "must be zero or positive",
        );
    }
    if !c.min_wheel_load_n.is_finite() {
        return bad("min_wheel_load_n", c.min_wheel_load_n, "must be finite");
    }
    for t in &c.vehicle_types {
        let field = "vehicle_types.axle_spacings_m";
        if t.axle_spacings_m.is_empty() {
            return bad(field, 0.0, "a vehicle type needs two axles or more");
        }
        if let Some(&v) = t
            .axle_spacings_m
            .iter()
            .find(|v| !(v.is_finite() && **v > 0.0))
        {
            return bad(field, v, "must be positive");
        }
    }
    Ok(())
}
