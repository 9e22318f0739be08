//! The Levenberg–Marquardt solve: Marquardt-scaled damping, every step solved by QR of
//! the damped system and applied within the bounds, and the two rounds of the fit (a
//! common weight, then each channel weighted by its residual noise).

use faer::prelude::*;
use faer::Mat;

use super::problem::{dot, Banks, Model, Problem, State};
use super::watch::Watch;
use super::CalibrationError;

/// A converged round: state, its bank and model, Jacobian, iterations.
pub(super) struct Solution<'a> {
    pub(super) state: State,
    pub(super) bank: Banks,
    pub(super) model: Model<'a>,
    pub(super) jacobian: Mat<f64>,
    /// Whether `jacobian` was made at `state` (else at the state one small step before).
    pub(super) jacobian_at_state: bool,
    pub(super) iterations: usize,
}

impl<'a> Problem<'a> {
    /// The fit from `start` (whose banks are `start_bank`): round 1 on a common weight
    /// (the noise floor), round 2 weighted by each channel's residual noise in round 1,
    /// where that changes the weights. Its `iterations` are both rounds'.
    pub(super) fn fit_in_two_rounds(
        &self,
        start: State,
        start_bank: Banks,
        progress: &dyn Fn(&str),
    ) -> Result<Solution<'a>, CalibrationError> {
        // Round 1 on a common weight; round 2 weighted by each channel's residual noise.
        let floor = self.settings.noise_floor_ue.max(1e-9);
        let w1 = vec![1.0 / floor; 2 * self.channels.len()];
        let round1 = self.solve(start, start_bank, &w1, None, progress)?;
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
            // Round 1's Jacobian serves round 2's first step: only the weights change.
            let j = self.reweighed(&round1, &w1, &w2);
            self.solve(round1.state, round1.bank, &w2, j, progress)?
        };
        progress(&format!("round 2: {} iterations", fit.iterations));
        fit.iterations += it1;
        Ok(fit)
    }

    /// Levenberg–Marquardt from `st` with fixed weights; `bank` is the state's own.
    ///
    /// The Jacobian costs a basis bank per model parameter, the step's trial one bank. So
    /// after a step on a fresh Jacobian, the next steps first reuse it on the new
    /// residual (chord steps, as in Shamanskii's method), while each lowers the cost by
    /// more than the tolerance; one that does not is dropped and the Jacobian made
    /// afresh at the same state. Chord steps count as iterations, not as looks for the
    /// runaway watch. Convergence is judged on fresh Jacobians only. `first` is the
    /// Jacobian at `st` on these weights, if known.
    pub(super) fn solve(
        &self,
        mut st: State,
        bank: Banks,
        weights: &[f64],
        first: Option<Mat<f64>>,
        progress: &dyn Fn(&str),
    ) -> Result<Solution<'a>, CalibrationError> {
        let (mut bank, mut model, mut r) = self.evaluate_on(bank, &st, weights)?;
        let mut cost = dot(&r, &r);
        let mut watch = Watch::new(self);
        let mut lambda: f64 = 1e-3;
        let (mut change, mut step) = (f64::INFINITY, f64::INFINITY);
        let mut chord: Option<Mat<f64>> = None;
        let mut first = first;
        // The model parameters' move since the Jacobian in hand was made.
        let mut since = vec![0.0; self.index.offset0[0]];
        let mut it = 0;
        while it < self.settings.max_iterations {
            let (j, fresh) = match (first.take(), chord.take()) {
                (Some(j), _) => (j, true),
                (None, Some(j)) => (j, false),
                (None, None) => (self.jacobian(&st, &bank, &model, &r, weights)?, true),
            };
            // A chord step gets one try, at the damping that served last, and must lower
            // the cost by more than the tolerance: a chord step that gains less would
            // stand in for a better step on a fresh Jacobian.
            let tries = if fresh { 12 } else { 1 };
            let kept = lambda;
            let tol = self.settings.tolerance;
            let limit = if fresh { cost } else { cost * (1.0 - tol) };
            let found = self.damped_step(&j, &r, &mut lambda, tries, |d| {
                let trial = self.unpack_step(&st, d);
                let (b2, m2, r2) = self.evaluate(&trial, weights)?;
                let c2 = dot(&r2, &r2);
                Ok((c2.is_finite() && c2 <= limit).then_some((trial, b2, m2, r2, c2)))
            })?;
            let Some(((trial, b2, m2, r2, c2), dx)) = found else {
                if fresh {
                    // No damping lowers the cost: st is the minimum, and j its Jacobian.
                    return Ok(self.solution(st, bank, model, j, it.max(1)));
                }
                lambda = kept;
                continue;
            };
            it += 1;
            change = (cost - c2) / cost.max(f64::MIN_POSITIVE);
            step = dx[..since.len()].iter().fold(0.0f64, |m, v| m.max(v.abs()));
            if fresh {
                since.iter_mut().for_each(|v| *v = 0.0);
            }
            since.iter_mut().zip(&dx).for_each(|(s, d)| *s += d);
            (st, bank, model, r, cost) = (trial, b2, m2, r2, c2);
            watch.after_step(self, &st, &dx, change, it, fresh)?;
            let max_it = self.settings.max_iterations;
            progress(&watch.line(it, cost, step, max_it, tol));
            if fresh && (change < tol || step < 1e-6) {
                return self.finish(st, bank, model, j, &since, it, &r, weights);
            }
            chord = Some(j);
        }
        Err(CalibrationError::NoConvergence {
            iterations: self.settings.max_iterations,
            change,
            step,
        })
    }

    /// The solution at `st`, whose parameters moved by `since` after `j` was made: its
    /// Jacobian stands for the solution's when the move is under 0.1 % (the
    /// uncertainties change in the third digit at most); a longer one is re-linearised.
    #[allow(clippy::too_many_arguments)]
    fn finish(
        &self,
        st: State,
        bank: Banks,
        model: Model<'a>,
        j: Mat<f64>,
        since: &[f64],
        iterations: usize,
        r: &[f64],
        weights: &[f64],
    ) -> Result<Solution<'a>, CalibrationError> {
        let moved = since.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let (j, at_state) = if moved < 1e-3 {
            (j, false)
        } else {
            (self.jacobian(&st, &bank, &model, r, weights)?, true)
        };
        let mut fit = self.solution(st, bank, model, j, iterations);
        fit.jacobian_at_state = at_state;
        Ok(fit)
    }

    fn solution(
        &self,
        state: State,
        bank: Banks,
        model: Model<'a>,
        jacobian: Mat<f64>,
        iterations: usize,
    ) -> Solution<'a> {
        Solution {
            state,
            bank,
            model,
            jacobian,
            jacobian_at_state: true,
            iterations,
        }
    }

    /// A solution's Jacobian on weights `to` instead of `from`: each strain row of
    /// channel c scaled by to[c]/from[c] (the residual is linear in the weights; the
    /// prior rows do not depend on them). None unless it was made at the solution.
    fn reweighed(&self, fit: &Solution, from: &[f64], to: &[f64]) -> Option<Mat<f64>> {
        if !fit.jacobian_at_state {
            return None;
        }
        let mut j = fit.jacobian.clone();
        let mut row = 0;
        for (r, (signals, _)) in fit.model.per_pass.iter().enumerate() {
            for (p, s) in signals.iter().enumerate() {
                let c0 = 2 * self.channel(&s.point);
                for side in 0..2 {
                    let f = to[c0 + side] / from[c0 + side];
                    let rows = self.load_sum(&fit.state, &fit.model, r, p, side).len();
                    for k in row..row + rows {
                        for c in 0..j.ncols() {
                            j[(k, c)] *= f;
                        }
                    }
                    row += rows;
                }
            }
        }
        Some(j)
    }

    /// The Levenberg–Marquardt step on Jacobian `j` and residual `r`: up to `tries`
    /// dampings (Marquardt-scaled: the damping follows the diagonal of JᵀJ), each step
    /// solved by QR of the damped system and offered to `accept`, which returns what the
    /// step gave if it lowered the cost. `lambda` is divided by 3 on success and
    /// multiplied by 4 per failure.
    fn damped_step<T>(
        &self,
        j: &Mat<f64>,
        r: &[f64],
        lambda: &mut f64,
        tries: usize,
        mut accept: impl FnMut(&[f64]) -> Result<Option<T>, CalibrationError>,
    ) -> Result<Option<(T, Vec<f64>)>, CalibrationError> {
        let n = self.index.n;
        let rows = j.nrows();
        let scale: Vec<f64> = (0..n)
            .map(|c| {
                let s: f64 = (0..rows).map(|k| j[(k, c)] * j[(k, c)]).sum();
                s.sqrt().max(1e-12)
            })
            .collect();
        for _ in 0..tries {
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
            if let Some(t) = accept(&d)? {
                *lambda = (*lambda / 3.0).max(1e-12);
                return Ok(Some((t, d)));
            }
            *lambda *= 4.0;
        }
        Ok(None)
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
