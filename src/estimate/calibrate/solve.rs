//! The Levenberg–Marquardt solve: Marquardt-scaled damping, every step solved by QR of
//! the damped system and applied within the bounds, and the two rounds of the fit (a
//! common weight, then each channel weighted by its residual noise).

use faer::prelude::*;
use faer::Mat;

use super::problem::{dot, Model, Problem, State};
use super::watch::Watch;
use super::CalibrationError;
use crate::estimate::basis::BasisBank;

/// A converged round: state, its bank and model, Jacobian, iterations.
pub(super) struct Solution<'a> {
    pub(super) state: State,
    pub(super) bank: BasisBank,
    pub(super) model: Model<'a>,
    pub(super) jacobian: Mat<f64>,
    pub(super) iterations: usize,
}

impl<'a> Problem<'a> {
    /// The fit from `start` (whose bank is `start_bank`): round 1 on a common weight (the noise floor), round 2
    /// weighted by each channel's residual noise in round 1, where that changes the
    /// weights. Its `iterations` are both rounds'.
    pub(super) fn fit_in_two_rounds(
        &self,
        start: State,
        start_bank: BasisBank,
        progress: &dyn Fn(&str),
    ) -> Result<Solution<'a>, CalibrationError> {
        // Round 1 on a common weight; round 2 weighted by each channel's residual noise.
        let floor = self.settings.noise_floor_ue.max(1e-9);
        let w1 = vec![1.0 / floor; 2 * self.channels.len()];
        let round1 = self.solve(start, start_bank, &w1, progress)?;
        let rms1 = self.channel_rms(&round1.state, &round1.model);
        let it1 = round1.iterations;
        progress(&format!("round 1: {it1} iterations"));
        let w2: Vec<f64> = rms1.iter().map(|r| 1.0 / r.max(floor)).collect();
        // Round 2 only where the weights change (a channel noisier than the floor).
        let mut fit = if w2.iter().zip(&w1).all(|(a, b)| (a / b - 1.0).abs() < 0.05) {
            Solution {
                iterations: 0,
                ..round1
            }
        } else {
            self.solve(round1.state, round1.bank, &w2, progress)?
        };
        progress(&format!("round 2: {} iterations", fit.iterations));
        fit.iterations += it1;
        Ok(fit)
    }

    /// Levenberg–Marquardt from `st` with fixed weights; `bank` is the state's own.
    pub(super) fn solve(
        &self,
        mut st: State,
        bank: BasisBank,
        weights: &[f64],
        progress: &dyn Fn(&str),
    ) -> Result<Solution<'a>, CalibrationError> {
        let (mut bank, mut model, mut r) = self.evaluate_on(bank, &st, weights)?;
        let mut cost = dot(&r, &r);
        let mut watch = Watch::new(self);
        let mut lambda: f64 = 1e-3;
        let (mut change, mut step) = (f64::INFINITY, f64::INFINITY);
        for it in 1..=self.settings.max_iterations {
            let j = self.jacobian(&st, &bank, &model, &r, weights)?;
            let n = self.index.n;
            // Marquardt scaling: the damping follows the diagonal of JᵀJ.
            let scale: Vec<f64> = (0..n)
                .map(|c| {
                    let s: f64 = (0..j.nrows()).map(|k| j[(k, c)] * j[(k, c)]).sum();
                    s.sqrt().max(1e-12)
                })
                .collect();
            let mut accepted = false;
            for _ in 0..12 {
                let rows = j.nrows();
                let mut a = Mat::<f64>::zeros(rows + n, n);
                let mut b = Mat::<f64>::zeros(rows + n, 1);
                for c in 0..n {
                    for k in 0..rows {
                        a[(k, c)] = j[(k, c)];
                    }
                    a[(rows + c, c)] = lambda.sqrt() * scale[c];
                }
                for k in 0..rows {
                    b[(k, 0)] = -r[k];
                }
                let x = a.qr().solve_lstsq(&b);
                let d: Vec<f64> = (0..n).map(|c| x[(c, 0)]).collect();
                let trial = self.unpack_step(&st, &d);
                let (b2, m2, r2) = self.evaluate(&trial, weights)?;
                let c2 = dot(&r2, &r2);
                if c2.is_finite() && c2 <= cost {
                    change = (cost - c2) / cost.max(f64::MIN_POSITIVE);
                    step = d[..self.index.offset0[0]]
                        .iter()
                        .fold(0.0f64, |m, v| m.max(v.abs()));
                    st = trial;
                    bank = b2;
                    model = m2;
                    r = r2;
                    cost = c2;
                    lambda = (lambda / 3.0).max(1e-12);
                    accepted = true;
                    watch.after_step(self, &st, &d, change, it)?;
                    let (max_it, tol) = (self.settings.max_iterations, self.settings.tolerance);
                    progress(&watch.line(it, cost, step, max_it, tol));
                    break;
                }
                lambda *= 4.0;
            }
            if !accepted || change < self.settings.tolerance || step < 1e-6 {
                let j = self.jacobian(&st, &bank, &model, &r, weights)?;
                return Ok(Solution {
                    state: st,
                    bank,
                    model,
                    jacobian: j,
                    iterations: it,
                });
            }
        }
        Err(CalibrationError::NoConvergence {
            iterations: self.settings.max_iterations,
            change,
            step,
        })
    }

    /// The state after step `d`: the log model parameters, the cut-off and the
    /// sensitivities clamped to their bounds, η and s kept above −0.9.
    pub(super) fn unpack_step(&self, st: &State, d: &[f64]) -> State {
        let mut s = st.clone();
        let lb = self.settings.bound_factor.ln();
        for (u, dk) in s.tuning.iter_mut().zip(d) {
            *u = (*u + dk).clamp(-lb, lb);
        }
        if let Some(ci) = self.index.cutoff {
            let (lo, hi) = self.cutoff_bounds();
            s.cutoff = (s.cutoff + d[ci]).clamp(lo, hi);
        }
        let gb = self.settings.gain_bound_factor.ln();
        for (c, g) in s.gains.iter_mut().enumerate() {
            *g = (*g + d[self.index.gain0 + c]).clamp(-gb, gb);
        }
        for (r, o) in s.offsets.iter_mut().enumerate() {
            for (c, v) in o.iter_mut().enumerate() {
                *v += d[self.index.offset0[r] + c];
            }
        }
        for (r, eta) in s.eta.iter_mut().enumerate() {
            for (i, e) in eta.iter_mut().enumerate() {
                for side in 0..2 {
                    e[side] = (e[side] + d[self.index.load0[r] + 2 * i + side]).max(-0.9);
                }
            }
        }
        for (r, shift) in s.shift.iter_mut().enumerate() {
            for (i, v) in shift.iter_mut().enumerate() {
                *v += d[self.index.shift0[r] + i];
            }
        }
        if let Some(si) = self.index.scale {
            s.scale = (s.scale + d[si]).max(-0.9);
        }
        s
    }

    /// RMS of the strain residual per channel, µε (unweighted).
    pub(super) fn channel_rms(&self, st: &State, model: &Model) -> Vec<f64> {
        let ones = vec![1.0; self.channels.len() * 2];
        let r = self.strain_residual(st, model, &ones);
        let mut sum = vec![0.0; ones.len()];
        let mut count = vec![0usize; ones.len()];
        let mut row = 0;
        for (signals, _) in &model.per_pass {
            for s in signals {
                let c0 = 2 * self.channel(&s.point);
                for side in 0..2 {
                    for v in &r[row..row + s.len()] {
                        sum[c0 + side] += v * v;
                    }
                    count[c0 + side] += s.len();
                    row += s.len();
                }
            }
        }
        sum.iter()
            .zip(&count)
            .map(|(s, &c)| if c > 0 { (s / c as f64).sqrt() } else { 0.0 })
            .collect()
    }
}
