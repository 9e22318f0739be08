//! A wheel's impacts refitted on the track's answers to force pulses (#17).
//!
//! The history of [`super::wheel_force`] explains the strain by each load times its
//! constant-load column, with the lag of the rail's Rayleigh damping undone. That holds
//! while the force changes slowly against the rail's own dynamics; a landing's spike
//! lasts a millisecond, where the rail's inertia takes part of the force and the
//! constant-load columns see less than what struck. Around each peak that stands out,
//! the wheel's knots are fitted again on [`super::pulse`]'s answers: the strain at each
//! point is Σ_j γ_j·h_p(ξ_j, t − t_j), the superposition of the track's answers to the
//! hats of force at the wheel's positions ξ_j, exact for the linear track. Every other
//! load keeps the first fit, whose strain is taken off the rows first. The smoothing is
//! again the most that leaves the noise's residual (Morozov's discrepancy principle).

use nalgebra::{DMatrix, DVector};

use super::assembly::{Columns, PointSignal};
use super::flat_map::FlatMap;
use super::pulse::PulseTable;
use super::trajectory::AxleTrajectory;
use super::wheel_force::{most_smoothing, WheelForceSpec};
use super::EstimateError;
use crate::model::measurement::{Butterworth2, FilterStart};

/// A spike is refitted from this long before the first fit's peak...
pub const SPIKE_BEFORE_S: f64 = 0.006;
/// ... to this long after it (the flight before a landing, the ringing after).
pub const SPIKE_AFTER_S: f64 = 0.010;
/// Peaks of Q − static above this share of the static load are refitted...
pub const SPIKE_SHARE: f64 = 0.1;
/// With a flat map, peaks above this share of the static load are tried...
pub const FLAT_SHARE: f64 = 0.03;
/// ... that stand this many robust standard deviations (1.4826 × MAD) out of the history.
pub const FLAT_SIGMAS: f64 = 4.0;
/// ... the highest first, at most this many per wheel.
pub const MAX_SPIKES: usize = 4;

/// One impact refitted: the wheel's force over the window, as the chain passes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Spike {
    /// The window's first sample.
    pub first_sample: usize,
    /// Q / N_f at each sample of the window, through the chain.
    pub seen: Vec<f64>,
    /// The flat the window's impact fits, where the flat map explains it.
    pub flat: Option<super::flat::FlatFit>,
}

impl Spike {
    /// The largest of `seen`.
    pub fn peak(&self) -> f64 {
        self.seen.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
    }

    /// The largest of `seen` within `reach` samples of sample `b`.
    pub fn peak_near(&self, b: usize, reach: usize) -> f64 {
        let lo = b.saturating_sub(reach).saturating_sub(self.first_sample);
        let hi = (b + reach + 1).saturating_sub(self.first_sample);
        self.seen[lo.min(self.seen.len())..hi.min(self.seen.len())]
            .iter()
            .cloned()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// Whether sample `b` is in the window.
    pub fn covers(&self, b: usize) -> bool {
        (self.first_sample..self.first_sample + self.seen.len()).contains(&b)
    }
}

/// The normal equations of one wheel's force on the fine knots of a window: N·γ = rhs
/// over `rows` rows of Σy² = `yy`, knot `qa` first (knot q at row q·fine), the force
/// replaced over rows `span`.
pub(super) struct Window {
    pub n: DMatrix<f64>,
    pub rhs: DVector<f64>,
    pub yy: f64,
    pub rows: usize,
    pub qa: usize,
    pub span: std::ops::RangeInclusive<usize>,
}

/// One rail's first fit: what the refit of a spike needs.
pub(super) struct RailFit<'a> {
    pub signals: &'a [PointSignal<'a>],
    pub cols: &'a Columns,
    /// Each point's rows less the static fit.
    pub residual: &'a [Vec<f64>],
    /// Each axle's first knot and knot values (in N_f), None where no point sees it.
    pub beta: &'a [Option<(usize, Vec<f64>)>],
    /// Rows per knot of the first fit.
    pub m: usize,
    /// The noise's variance per row.
    pub noise_var: f64,
    /// The answers to hats of `fine` rows' half-width.
    pub table: &'a PulseTable,
    /// Rows per knot of a refit.
    pub fine: usize,
    /// The site's chain (None: unfiltered).
    pub chain: Option<&'a Butterworth2>,
    /// +1 for a train running up the track, −1 down.
    pub dir: f64,
    /// The fictitious load N_f, N.
    pub nf: f64,
    /// The flat map, where the site has one.
    pub map: Option<&'a FlatMap>,
}

impl RailFit<'_> {
    /// The spikes of axle `i` (static load `alpha`, in N_f) in its first history `forces`
    /// (N, knot `first` at index 0) while it is between the first and the last point
    /// (indices `inside`: a peak beyond them is seen by one point's flank only), each
    /// refitted.
    #[allow(clippy::too_many_arguments)]
    pub fn spikes(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        first: usize,
        forces: &[f64],
        inside: std::ops::Range<usize>,
        alpha: f64,
        spec: &WheelForceSpec,
    ) -> Result<Vec<Spike>, EstimateError> {
        let static_n = self.nf * alpha;
        let (before, after) = self.reach();
        let (lo, hi) = (
            inside.start.max(1),
            inside.end.min(forces.len().saturating_sub(1)),
        );
        if lo >= hi {
            return Ok(Vec::new());
        }
        // With a flat map, fainter peaks are tried too: a flat's strike is told from the
        // noise by the map's fit, not by its height in the smoothed history.
        let level = match self.map {
            Some(_) => {
                (FLAT_SHARE * static_n).max(FLAT_SIGMAS * robust_sigma(&forces[lo..hi], static_n))
            }
            None => SPIKE_SHARE * static_n,
        };
        let mut peaks: Vec<usize> = (lo..hi)
            .filter(|&k| {
                forces[k] - static_n > level
                    && forces[k] >= forces[k - 1]
                    && forces[k] >= forces[k + 1]
            })
            .collect();
        peaks.sort_by(|&a, &b| forces[b].total_cmp(&forces[a]));
        let mut taken: Vec<usize> = Vec::new();
        let mut out = Vec::new();
        for k in peaks {
            if taken.len() == MAX_SPIKES {
                break;
            }
            if taken
                .iter()
                .any(|&t| k.abs_diff(t) <= (before + after) / self.m)
            {
                continue;
            }
            taken.push(k);
            // A refit the pulse answers cannot carry (no point within their reach, no
            // rows) leaves the first fit there.
            let row = (first + k) * self.m;
            if let Ok(Some(refit)) = self.refit(i, traj, row, alpha, spec) {
                // Where the flat map explains the impact, its force stands for the window.
                let flat = self.map.and_then(|map| self.flat(i, traj, row, alpha, map));
                out.push(flat.unwrap_or(refit));
            }
        }
        Ok(out)
    }

    /// Rows refitted before and after a peak.
    fn reach(&self) -> (usize, usize) {
        let rate = self.signals[0].rate;
        (
            (SPIKE_BEFORE_S * rate).ceil() as usize,
            (SPIKE_AFTER_S * rate).ceil() as usize,
        )
    }

    /// Axle `i`'s force about row `peak` fitted on the pulse answers, on knots every
    /// `fine` rows, in place of the first fit's knots there.
    fn refit(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        alpha: f64,
        spec: &WheelForceSpec,
    ) -> Result<Option<Spike>, EstimateError> {
        let (before, after) = self.reach();
        let Some(w) = self.window(i, traj, peak, before, after) else {
            return Ok(None);
        };
        let gamma = smoothed(
            &w.n,
            &w.rhs,
            w.yy,
            (w.rows, self.noise_var),
            spec.spike_smoothing,
        )?;
        let fine = self.fine;
        let at = |q: usize| q.checked_sub(w.qa).and_then(|k| gamma.get(k)).copied();
        Ok(Some(self.seen(w.span.clone(), |b| {
            let (q, f) = (b / fine, (b % fine) as f64 / fine as f64);
            alpha + (1.0 - f) * at(q).unwrap_or(0.0) + f * at(q + 1).unwrap_or(0.0)
        })))
    }

    /// A force over rows `span` (in N_f, by row) as the site's chain passes it.
    pub(super) fn seen(
        &self,
        span: std::ops::RangeInclusive<usize>,
        force: impl Fn(usize) -> f64,
    ) -> Spike {
        let first_sample = *span.start();
        let mut seen: Vec<f64> = span.map(force).collect();
        if let Some(chain) = self.chain {
            chain.apply_in_place(&mut seen, FilterStart::SteadyState);
        }
        Spike {
            first_sample,
            seen,
            flat: None,
        }
    }

    /// The normal equations of axle `i`'s force from `before` rows before row `peak` to
    /// `after` rows after it on knots every `fine` rows of the pulse answers, on the rows
    /// less every other load's first fit and this axle's outside the window. None where
    /// no point's answers reach the window.
    pub(super) fn window(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        before: usize,
        after: usize,
    ) -> Option<Window> {
        let (k0, own) = self.beta[i].as_ref()?;
        let (m, fine) = (self.m, self.fine);
        // The first fit's knots given up, and the fine knots over their hats' span.
        let ja = peak.saturating_sub(before).div_ceil(m).max(*k0).max(1);
        let jb = ((peak + after) / m).min(k0 + own.len() - 1);
        if ja > jb {
            return None;
        }
        let (span_lo, span_hi) = ((ja - 1) * m, (jb + 1) * m);
        let (qa, qb) = ((span_lo / fine).max(1), span_hi.div_ceil(fine));
        let nq = qb - qa + 1;
        let (mut n, mut rhs) = (DMatrix::zeros(nq, nq), DVector::zeros(nq));
        let (mut yy, mut rows) = (0.0, 0usize);
        let mut d = vec![0.0; nq];
        for (p, s) in self.signals.iter().enumerate() {
            let res = &self.residual[p];
            let (lo, hi) = (
                (qa - 1) * fine,
                (span_hi + fine + self.table.len).min(res.len()),
            );
            // The force's offset from the point at each knot, track coordinates.
            let offsets: Vec<f64> = (qa..=qb)
                .map(|q| self.dir * traj.past(s.position, s.start + (q * fine) as f64 / s.rate))
                .collect();
            for (b, r) in res.iter().enumerate().take(hi).skip(lo) {
                let y = r - self.first_fit(p, b, i, ja..=jb);
                for (c, (q, off)) in d.iter_mut().zip((qa..=qb).zip(&offsets)) {
                    let s0 = (q - 1) * fine;
                    *c = if b >= s0 {
                        self.table.at(s.bank_point, *off, b - s0)
                    } else {
                        0.0
                    };
                }
                for a in 0..nq {
                    if d[a] == 0.0 {
                        continue;
                    }
                    rhs[a] += d[a] * y;
                    for c in 0..=a {
                        n[(a, c)] += d[a] * d[c];
                    }
                }
                yy += y * y;
                rows += 1;
            }
        }
        for a in 0..nq {
            for c in 0..a {
                n[(c, a)] = n[(a, c)];
            }
        }
        if rows == 0 || n.diagonal().iter().all(|&d| d <= 0.0) {
            return None;
        }
        Some(Window {
            n,
            rhs,
            yy,
            rows,
            qa,
            span: span_lo..=span_hi,
        })
    }

    /// The first fit's strain at row `b` of point `p`, less axle `skip`'s knots `window`.
    fn first_fit(
        &self,
        p: usize,
        b: usize,
        skip: usize,
        window: std::ops::RangeInclusive<usize>,
    ) -> f64 {
        let (j, f) = (b / self.m, (b % self.m) as f64 / self.m as f64);
        let mut sum = 0.0;
        for (i, seg) in self.cols.segments[p].iter().enumerate() {
            let (Some(seg), Some((k0, beta))) = (seg, &self.beta[i]) else {
                continue;
            };
            if !(seg.first..seg.end()).contains(&b) {
                continue;
            }
            let knot = |jj: usize| -> f64 {
                if i == skip && window.contains(&jj) {
                    return 0.0;
                }
                jj.checked_sub(*k0)
                    .and_then(|k| beta.get(k))
                    .copied()
                    .unwrap_or(0.0)
            };
            sum += seg.values[b - seg.first] * ((1.0 - f) * knot(j) + f * knot(j + 1));
        }
        sum
    }
}

/// The robust standard deviation (1.4826 × MAD) of `forces` about `centre`.
pub(super) fn robust_sigma(forces: &[f64], centre: f64) -> f64 {
    let mut dev: Vec<f64> = forces.iter().map(|q| (q - centre).abs()).collect();
    dev.sort_by(f64::total_cmp);
    1.4826 * dev.get(dev.len() / 2).copied().unwrap_or(0.0)
}

/// The knot values of the normal equations `n`·γ = `rhs` (data Σy² = `yy` over `rows`
/// rows of noise variance `noise_var`) under the most second-difference smoothing whose
/// residual stays the noise's (Morozov), at least `least` (relative to the mean
/// diagonal), by bisection over decades.
fn smoothed(
    n: &DMatrix<f64>,
    rhs: &DVector<f64>,
    yy: f64,
    (rows, noise_var): (usize, f64),
    least: f64,
) -> Result<Vec<f64>, EstimateError> {
    let target = rows as f64 * noise_var;
    let k = n.nrows();
    let mean_diag = n.diagonal().sum() / k.max(1) as f64;
    let mut pen = DMatrix::<f64>::identity(k, k) * 1e-6;
    for j in 1..k.saturating_sub(1) {
        let w = [(j - 1, 1.0), (j, -2.0), (j + 1, 1.0)];
        for &(a, wa) in &w {
            for &(b, wb) in &w {
                pen[(a, b)] += wa * wb;
            }
        }
    }
    let solve = |weight: f64| -> Result<(Vec<f64>, f64), EstimateError> {
        let m = n + &pen * (weight * mean_diag);
        let chol = m.cholesky().ok_or_else(|| EstimateError::RankDeficient {
            what: "a wheel's impact on the pulse answers".into(),
        })?;
        let g = chol.solve(rhs);
        let rss = yy - 2.0 * g.dot(rhs) + g.dot(&(n * &g));
        Ok((g.as_slice().to_vec(), rss))
    };
    // Where the model itself leaves more than the noise (the other loads' first fit, the
    // force's travel within a hat), the smoothing may add what the noise alone would
    // have: the knots' count times σ² over the least-smoothed residual.
    most_smoothing(least, |rss| target.max(rss + k as f64 * noise_var), solve)
}
