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
    block_len, block_means, columns, dot, overlap_dot, point_signals, signal_dot, sum, Columns,
    PointSignal, Rail,
};
use super::basis::BasisBank;
use super::grouping::group;
use super::normal::NormalMatrix;
use super::trajectory::{trajectories, Timing};
use super::{AxleEstimate, EstimateError, EstimatorConfig, FitQuality, Flag, Method, PassEstimate};
use crate::model::vehicle::GRAVITY;
use crate::pass::PassRecording;

/// Most rounds of the strain's position refinement (see [`estimate`]).
const ROUNDS: usize = 8;

/// The Gram matrix of the columns, per measure point: what AᵀWA is made of for any
/// channel weights.
struct Gram {
    /// (i, j, dot) for j ≥ i, per point.
    pairs: Vec<Vec<(usize, usize, f64)>>,
    /// Σ column values per (point, axle): the coupling to that point's offset.
    sums: Vec<Vec<f64>>,
    counts: Vec<usize>,
}

impl Gram {
    fn new(cols: &Columns, signals: &[PointSignal]) -> Gram {
        let mut pairs = Vec::with_capacity(signals.len());
        let mut sums = Vec::with_capacity(signals.len());
        for segs in &cols.segments {
            let mut p = Vec::new();
            let mut s = vec![0.0; cols.n_axles];
            for (i, a) in segs.iter().enumerate() {
                let Some(a) = a else { continue };
                s[i] = sum(&a.values);
                for (j, b) in segs.iter().enumerate().skip(i).take(cols.kd + 1) {
                    let Some(b) = b else { continue };
                    let d = overlap_dot(a, b);
                    if d != 0.0 {
                        p.push((i, j, d));
                    }
                }
            }
            pairs.push(p);
            sums.push(s);
        }
        Gram {
            pairs,
            sums,
            counts: signals.iter().map(|s| s.len()).collect(),
        }
    }
}

/// Products of the columns and signals with the left and right signals, per point:
/// every right-hand side and residual sum of squares is made of them (the mean rail's
/// by linearity), so each column is read once for both rails.
struct Projections {
    /// [seg·left, seg·right] per (point, axle).
    dots: Vec<Vec<[f64; 2]>>,
    /// [Σleft, Σright] per point.
    sums: Vec<[f64; 2]>,
    /// [left·left, right·right, left·right] per point.
    squares: Vec<[f64; 3]>,
}

impl Projections {
    fn new(cols: &Columns, signals: &[PointSignal]) -> Projections {
        let mut dots = Vec::with_capacity(signals.len());
        for (p, s) in signals.iter().enumerate() {
            dots.push(
                cols.segments[p]
                    .iter()
                    .map(|seg| match seg {
                        Some(seg) => [signal_dot(seg, &s.left), signal_dot(seg, &s.right)],
                        None => [0.0; 2],
                    })
                    .collect(),
            );
        }
        Projections {
            dots,
            sums: signals
                .iter()
                .map(|s| [sum(&s.left), sum(&s.right)])
                .collect(),
            squares: signals
                .iter()
                .map(|s| {
                    [
                        dot(&s.left, &s.left),
                        dot(&s.right, &s.right),
                        dot(&s.left, &s.right),
                    ]
                })
                .collect(),
        }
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

    fn sum(&self, p: usize, rail: Rail) -> f64 {
        Self::pick(self.sums[p], rail)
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

/// Options of one least-squares fit.
struct FitSetup<'a> {
    cols: &'a Columns,
    gram: &'a Gram,
    proj: &'a Projections,
    signals: &'a [PointSignal<'a>],
    offsets: bool,
    /// Tikhonov pairs (i, i+1) and the weight relative to the mean diagonal.
    tikhonov: (&'a [usize], f64),
}

/// The solution of one fit.
#[derive(Debug, Clone)]
struct RailFit {
    alpha: Vec<f64>,
    u_alpha: Vec<f64>,
    offsets: Vec<f64>,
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
        let (n, np) = (self.cols.n_axles, self.signals.len());
        let m = if self.offsets { np } else { 0 };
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
            if self.offsets {
                for (i, s) in self.gram.sums[p].iter().enumerate() {
                    if *s != 0.0 {
                        mat.add_border(i, p, w * s);
                    }
                }
                mat.add_corner(p, p, w * self.gram.counts[p] as f64);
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
        let (n, np) = (self.cols.n_axles, self.signals.len());
        let m = if self.offsets { np } else { 0 };
        let mut r = vec![0.0; n + m];
        for (p, w) in weights.iter().enumerate() {
            for (i, v) in r[..n].iter_mut().enumerate() {
                *v += w * self.proj.dot(p, i, rail);
            }
            if self.offsets {
                r[n + p] = w * self.proj.sum(p, rail);
            }
        }
        r
    }

    /// Residual sum of squares of point p for coefficients `x`, from the Gram matrix
    /// and the projections: ‖b − Aα − o‖² = bᵀb − 2αᵀAᵀb − 2oΣb + αᵀAᵀAα + 2oΣAα + N·o².
    fn rss(&self, p: usize, rail: Rail, x: &[f64]) -> f64 {
        let n = self.cols.n_axles;
        let o = if self.offsets { x[n + p] } else { 0.0 };
        let mut v = self.proj.square(p, rail) - 2.0 * o * self.proj.sum(p, rail)
            + self.gram.counts[p] as f64 * o * o;
        for (i, xi) in x[..n].iter().enumerate() {
            v += 2.0 * xi * (o * self.gram.sums[p][i] - self.proj.dot(p, i, rail));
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
        let n = self.cols.n_axles;
        self.signals
            .iter()
            .enumerate()
            .map(|(p, s)| {
                let mut fit = vec![if self.offsets { x[n + p] } else { 0.0 }; s.len()];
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
        let factor = mat.factor().map_err(|s| EstimateError::RankDeficient {
            what: if s.index < n {
                format!(
                    "the load of axle {} (an axle at the same place as another, or barely seen)",
                    s.index + 1
                )
            } else {
                format!(
                    "the offset of measure point {}",
                    self.signals[s.index - n].point
                )
            },
        })?;
        let inv = factor.inverse_diagonal();
        let condition = factor.condition_number(&mat);
        let samples: usize = self.gram.counts.iter().sum();
        let dof = samples.saturating_sub(mat.size()).max(1) as f64;
        let mut solutions = solutions.map(|v| v.into_iter());
        rails
            .iter()
            .map(|&rail| {
                let x = match solutions.as_mut().and_then(|s| s.next()) {
                    Some(x) => x,
                    None => {
                        let mut r = self.rhs(rail, weights);
                        factor.solve(&mut r);
                        r
                    }
                };
                let rss: Vec<f64> = (0..self.signals.len())
                    .map(|p| self.rss(p, rail, &x))
                    .collect();
                // The series itself only for the averaged fit (its local misfit test).
                let residual = (rail == Rail::Mean).then(|| self.residual_series(rail, &x));
                let weighted: f64 = rss.iter().zip(weights).map(|(r, w)| r * w).sum();
                let sigma2 = weighted / dof;
                Ok(RailFit {
                    alpha: x[..n].to_vec(),
                    u_alpha: inv[..n]
                        .iter()
                        .map(|d| (sigma2 * d.max(0.0)).sqrt())
                        .collect(),
                    offsets: x[n..].to_vec(),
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
/// again; a
/// correction beyond `max_position_mismatch_m` flags the pass.
pub fn estimate(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<PassEstimate, EstimateError> {
    let mut est = estimate_once(bank, pass, config)?;
    if config.method == Method::Paper || !config.refine_positions {
        return Ok(est);
    }
    let n = est.axles.len();
    let speeds: Vec<f64> = pass
        .train
        .axle_speeds_mps
        .clone()
        .filter(|v| v.len() == n)
        .unwrap_or_else(|| vec![pass.train.speed_mps; n]);
    // Rounds until the corrections stop moving (0.5 mm; the detector's own errors take one
    // or two), at most `ROUNDS`: each re-linearises about the corrected positions, so a
    // large error (a misplaced detector) is followed as well as the detector's small ones.
    let mut total = vec![0.0; n];
    let mut moved = pass.clone();
    let mut last = None;
    for _ in 0..ROUNDS {
        let Ok(found) = super::crosscheck::axle_shifts(bank, &moved, config, &est, &total) else {
            break;
        };
        let largest = found.joint.iter().fold(0.0f64, |m, d| m.max(d.abs()));
        let next: Vec<f64> = total.iter().zip(&found.joint).map(|(t, d)| t + d).collect();
        // A round whose re-weighing fails is dropped whole: positions and loads stay
        // those of the round before.
        let before = std::mem::replace(
            &mut moved.train,
            super::crosscheck::moved_message(&pass.train, &next, &speeds),
        );
        match estimate_once(bank, &moved, config) {
            Ok(e) => est = e,
            Err(_) => {
                moved.train = before;
                break;
            }
        }
        (total, last) = (next, Some(found));
        if largest < 5e-4 {
            break;
        }
    }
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
    // Each axle's arrival at each point as the strain saw it, on the moved message the
    // last shifts were found against.
    if let Some(found) = last {
        if let Ok(arrivals) = super::crosscheck::arrivals(&moved.train, config.timing, &found) {
            for (a, (list, v)) in est.axles.iter_mut().zip(arrivals) {
                a.arrivals = list;
                a.strain_speed_mps = v;
            }
        }
    }
    Ok(est)
}

fn estimate_once(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<PassEstimate, EstimateError> {
    validate(config)?;
    let method = config.method;
    let paper = method == Method::Paper;
    let timing = if paper {
        Timing::Constant
    } else {
        config.timing
    };
    let cutoff = if paper { None } else { config.cutoff_hz };
    let offsets = !paper && config.offsets;
    let msg = &pass.train;
    let traj = trajectories(msg, timing)?;
    let signals = point_signals(bank, pass)?;
    let cols = columns(bank, &signals, &traj, cutoff)?;
    // Block means over `block_travel_m` of travel at the fastest axle (not for the
    // paper's method, which fits every sample as the paper does).
    let q = if paper {
        1
    } else {
        let v_max = cols.speeds.iter().cloned().fold(0.0, f64::max);
        let rate = signals.iter().map(|s| s.rate).fold(f64::INFINITY, f64::min);
        block_len(config.block_travel_m, rate, v_max)
    };
    let (signals, cols) = block_means(signals, cols, q);
    let n = cols.n_axles;
    // Every axle must be seen, and must pass the middle of a point within the recording.
    for (i, tr) in traj.iter().enumerate() {
        let seen = signals.iter().enumerate().any(|(p, s)| {
            cols.segments[p][i].is_some()
                && tr
                    .time_past(s.position, 0.0)
                    .is_some_and(|t| t >= s.start && t <= s.start + (s.len() as f64 - 1.0) / s.rate)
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
    let unknowns = n + if offsets { signals.len() } else { 0 };
    if samples <= unknowns {
        return Err(EstimateError::TooFewSamples { samples, unknowns });
    }
    let gram = Gram::new(&cols, &signals);
    let proj = Projections::new(&cols, &signals);
    let close: Vec<usize> = if config.tikhonov > 0.0 && !paper {
        msg.axle_distances_m
            .windows(2)
            .enumerate()
            .filter(|(_, w)| w[1] - w[0] < config.tikhonov_gap_m)
            .map(|(i, _)| i)
            .collect()
    } else {
        Vec::new()
    };
    let setup = FitSetup {
        cols: &cols,
        gram: &gram,
        proj: &proj,
        signals: &signals,
        offsets,
        tikhonov: (&close, config.tikhonov),
    };
    let rails = [Rail::Mean, Rail::Left, Rail::Right];
    let ones = vec![1.0; signals.len()];
    let fits: Vec<RailFit> = match method {
        Method::Paper => {
            let dense = super::paper::solve_dense(&cols, &signals, &rails);
            setup.fit(&rails, &ones, Some(dense))?
        }
        Method::Default => setup.fit(&rails, &ones, None)?,
        Method::Wlso => rails
            .iter()
            .map(|&r| setup.fit_weighted(r))
            .collect::<Result<_, _>>()?,
    };
    let nf = bank.params.fictitious.load;
    let groups = group(&msg.axle_distances_m, config.bogie_max_gap_m);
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
                vehicle: groups.vehicle_of.as_ref().map(|v| v[i]),
                arrivals: Vec::new(),
                strain_speed_mps: None,
            }
        })
        .collect();
    let vehicles = groups.vehicles(&axles);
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
    if let Some(m) = local_misfit(&setup, series, msg.speed_mps, config) {
        flags.push(m);
    }
    for a in &axles {
        if a.wheel_load_n < config.min_wheel_load_n {
            flags.push(Flag::ImplausibleLoad {
                axle: a.axle,
                wheel_load_n: a.wheel_load_n,
            });
        }
    }
    Ok(PassEstimate {
        method,
        timing,
        cutoff_hz: cutoff,
        speed_mps: msg.speed_mps,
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
            offsets_ue: mean.offsets.clone(),
        },
        axles,
        flags,
        position_corrections_m: Vec::new(),
    })
}

/// The worst stretch of the averaged fit's residual: RMS over windows of 2 m of travel,
/// against the median window (the noise floor, at least `residual_floor_ue`). A missing
/// axle, a phantom one or a sensor fault leaves a structured residual in a few windows
/// that the global residual hides in a long pass.
fn local_misfit(
    setup: &FitSetup,
    series: &[Vec<f64>],
    speed: f64,
    config: &EstimatorConfig,
) -> Option<Flag> {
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
        return None;
    }
    let mut rms: Vec<f64> = windows.iter().map(|w| w.0).collect();
    let mid = rms.len() / 2;
    let (_, median, _) = rms.select_nth_unstable_by(mid, f64::total_cmp);
    let floor = median.max(config.residual_floor_ue);
    let worst = windows.iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
    let ratio = worst.0 / floor;
    (ratio > config.max_local_residual_ratio).then(|| {
        let s = &setup.signals[worst.1];
        Flag::LocalMisfit {
            point: s.point.clone(),
            time_s: s.start + worst.2 as f64 / s.rate,
            residual_rms_ue: worst.0,
            ratio,
            limit: config.max_local_residual_ratio,
        }
    })
}

fn validate(c: &EstimatorConfig) -> Result<(), EstimateError> {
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
    Ok(())
}
