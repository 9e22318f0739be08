//! The Jacobian of the residual: the model parameters and the cut-off by forward
//! differences (a basis bank rebuilt per model parameter on a coarser integration step,
//! the banks built in parallel),
//! the axle positions by one common forward shift, the gains, offsets, loads and priors
//! analytic.

use faer::Mat;

use super::problem::{Banks, Model, Problem, State};
use super::CalibrationError;
use crate::estimate::basis::BasisParams;

/// Integration step and travel per step of the Jacobian's banks: the pass simulator's
/// defaults (the basis's own are four to five times finer).
const COARSE_DT_S: f64 = 5e-4;
const COARSE_TRAVEL_M: f64 = 0.01;

/// `params` on the Jacobian's coarser integration step.
fn coarse(mut params: BasisParams) -> BasisParams {
    params.dt_max = params.dt_max.max(COARSE_DT_S);
    params.max_step_travel = params.max_step_travel.max(COARSE_TRAVEL_M);
    params
}

impl Problem<'_> {
    /// Banks for several parameter sets, built in parallel (with their speeds; results
    /// in the order of `params`).
    pub(super) fn banks(&self, params: &[BasisParams]) -> Result<Vec<Banks>, CalibrationError> {
        use rayon::prelude::*;
        let banks: Vec<Result<Banks, CalibrationError>> =
            params.par_iter().map(|p| self.bank(p)).collect();
        banks.into_iter().collect()
    }

    /// The Jacobian of the residual at `st` (whose bank, model and residual are given).
    pub(super) fn jacobian(
        &self,
        st: &State,
        bank: &Banks,
        model: &Model,
        r0: &[f64],
        weights: &[f64],
    ) -> Result<Mat<f64>, CalibrationError> {
        let rows = r0.len();
        let n = self.index.n;
        let mut j = Mat::<f64>::zeros(rows, n);
        let h = 1e-3;
        // Model parameters by forward differences, every bank (the base one too) at the
        // pass simulator's coarser integration step: the difference of two runs on one
        // step keeps the derivative, at a quarter of the cost; the residual, and so the
        // solution, stays on the bank's own step.
        let cutoff = self.params(st).1;
        let mut variants: Vec<BasisParams> = (0..self.n_tuning())
            .map(|k| {
                let mut s = st.clone();
                s.tuning[k] += h;
                coarse(self.params(&s).0)
            })
            .collect();
        variants.push(coarse(self.params(st).0));
        let mut banks = self.banks(&variants)?;
        // (`banks` holds one per variant, the base last.)
        let base_bank = banks.split_off(self.n_tuning());
        let base = self.residual(st, &self.model(&base_bank[0], cutoff, &st.shift)?, weights);
        for (k, bank) in banks.iter().enumerate() {
            let mut s = st.clone();
            s.tuning[k] += h;
            let m = self.model(bank, cutoff, &st.shift)?;
            let rk = self.residual(&s, &m, weights);
            for row in 0..rows {
                j[(row, k)] = (rk[row] - base[row]) / h;
            }
        }
        if let Some(ci) = self.index.cutoff {
            let mut s = st.clone();
            s.cutoff += h;
            let m = self.model(bank, self.params(&s).1, &st.shift)?;
            let rk = self.residual(&s, &m, weights);
            for row in 0..rows {
                j[(row, ci)] = (rk[row] - r0[row]) / h;
            }
        }
        // Axle positions: every axle moved by hx at once, each column its own axle's.
        let hx = 1e-4;
        let moved: Vec<Vec<f64>> = st
            .shift
            .iter()
            .map(|s| s.iter().map(|v| v + hx).collect())
            .collect();
        let shifted = self.model(bank, cutoff, &moved)?;
        // Gains, offsets, loads: analytic, on the strain rows.
        let nf = self.basis0.fictitious.load;
        let mut row = 0;
        for (r, (signals, cols)) in model.per_pass.iter().enumerate() {
            for (p, s) in signals.iter().enumerate() {
                let c0 = 2 * self.channel(&s.point);
                for side in 0..2 {
                    let c = c0 + side;
                    let k = st.gains[c].exp();
                    let w = weights[c];
                    let m = self.load_sum(st, model, r, p, side);
                    let n_ch = 2 * self.channels.len();
                    for (b, (mk, tau)) in m.iter().zip(Problem::tau(m.len())).enumerate() {
                        j[(row + b, self.index.gain0 + c)] = -w * k * mk;
                        j[(row + b, self.index.offset0[r] + c)] = -w;
                        if self.zero_terms > 1 {
                            j[(row + b, self.index.offset0[r] + n_ch + c)] = -w * tau;
                        }
                        if let Some(si) = self.index.scale {
                            j[(row + b, si)] = -w * k * mk / (1.0 + st.scale);
                        }
                    }
                    for (i, seg) in cols.segments[p].iter().enumerate() {
                        let Some(seg) = seg else { continue };
                        let col = self.index.load0[r] + 2 * i + side;
                        let nk = self.runs[r].known[i][side] * (1.0 + st.scale);
                        for (kk, v) in seg.values.iter().enumerate() {
                            let b = seg.first + kk;
                            if b < m.len() {
                                j[(row + b, col)] = -w * k * nk / nf * v;
                            }
                        }
                        // d/dshift: (moved column − column) / hx, scaled by the load.
                        let ni = nk * (1.0 + st.eta[r][i][side]);
                        let f = -w * k * ni / nf / hx;
                        let col = self.index.shift0[r] + self.runs[r].shift_map[i];
                        for (kk, v) in seg.values.iter().enumerate() {
                            let b = seg.first + kk;
                            if b < m.len() {
                                j[(row + b, col)] -= f * v;
                            }
                        }
                        if let Some(moved) = &shifted.per_pass[r].1.segments[p][i] {
                            for (kk, v) in moved.values.iter().enumerate() {
                                let b = moved.first + kk;
                                if b < m.len() {
                                    j[(row + b, col)] += f * v;
                                }
                            }
                        }
                    }
                    row += m.len();
                }
            }
        }
        // Prior rows.
        let sp = self.settings.prior_factor.ln();
        for (k, t) in self.model_params.iter().enumerate() {
            if t.has_prior() {
                j[(row, k)] = 1.0 / sp;
                row += 1;
            }
        }
        for (r, eta) in st.eta.iter().enumerate() {
            for i in 0..eta.len() {
                for side in 0..2 {
                    j[(row, self.index.load0[r] + 2 * i + side)] = 1.0 / self.wheel_u[r];
                    row += 1;
                }
            }
        }
        for (r, shift) in st.shift.iter().enumerate() {
            for i in 0..shift.len() {
                j[(row, self.index.shift0[r] + i)] = 1.0 / self.settings.position_uncertainty_m;
                row += 1;
            }
        }
        if let Some(si) = self.index.scale {
            j[(row, si)] = 1.0 / self.scale_u;
        }
        Ok(j)
    }
}
