//! The least-squares problem: its unknowns (the log model parameters and cut-off, the
//! channels' log sensitivities and offsets, the true loads' η and s, the axle-position
//! errors) and their index, the forward model (basis banks at the passes' grid speeds,
//! one per run of consecutive speeds; the strain columns of every pass), and the
//! residual: the channel-weighted strain residual of Eqs. 19–22 with the loads given,
//! then the priors' rows.

use super::parameters::ModelParam;
use super::{CalibrationError, CalibrationSettings, ReferencePass};
use crate::estimate::assembly::{
    block_columns, block_signals, point_signals, Columns, PointSignal,
};
use crate::estimate::basis::{BasisBank, BasisParams};
use crate::estimate::trajectory::AxleTrajectory;
use crate::pass::Side;

/// A reference pass prepared for the fit.
pub(super) struct Run {
    pub(super) traj: Vec<AxleTrajectory>,
    /// Each axle's position unknown (all 0 when the geometry is known).
    pub(super) shift_map: Vec<usize>,
    /// Track span over which the axles' speeds matter, m.
    pub(super) span: (f64, f64),
    /// Block length of the fit, samples.
    pub(super) q: usize,
    /// Known wheel loads [axle][track side: 0 left, 1 right], N.
    pub(super) known: Vec<[f64; 2]>,
}

/// The model's strain columns of every pass at one set of model parameters.
pub(super) struct Model<'a> {
    pub(super) per_pass: Vec<(Vec<PointSignal<'a>>, Columns)>,
}

/// The state of the unknowns.
#[derive(Debug, Clone)]
pub(super) struct State {
    /// ln(θ_j / θ_j,0) per model parameter.
    pub(super) tuning: Vec<f64>,
    /// ln(f_n / f_n,0).
    pub(super) cutoff: f64,
    /// ln k_c per channel.
    pub(super) gains: Vec<f64>,
    /// Zero per pass and channel, µε: the offsets of every channel, then (with drift)
    /// their slopes, the coefficient of τ ∈ [−1, 1] over the pass's rows.
    pub(super) offsets: Vec<Vec<f64>>,
    /// η per pass, axle, track side.
    pub(super) eta: Vec<Vec<[f64; 2]>>,
    /// Common load scale s.
    pub(super) scale: f64,
    /// Axle-position error of the message per pass and axle, m (along travel).
    pub(super) shift: Vec<Vec<f64>>,
}

/// Index map of the unknowns in the Jacobian.
pub(super) struct Index {
    pub(super) cutoff: Option<usize>,
    pub(super) gain0: usize,
    pub(super) offset0: Vec<usize>,
    pub(super) load0: Vec<usize>,
    pub(super) shift0: Vec<usize>,
    pub(super) scale: Option<usize>,
    pub(super) n: usize,
}

/// The calibration's least-squares problem: the reference passes prepared for the fit,
/// the configured model the unknowns scale, and the unknowns' layout.
pub(super) struct Problem<'a> {
    pub(super) passes: &'a [ReferencePass<'a>],
    pub(super) model_params: Vec<ModelParam>,
    pub(super) runs: Vec<Run>,
    pub(super) basis0: BasisParams,
    pub(super) cutoff0: Option<f64>,
    /// Terms of each channel's zero: 1 (an offset) or 2 (and a slope over the pass).
    pub(super) zero_terms: usize,
    pub(super) points: Vec<f64>,
    /// (point id, position) in track order: channel c = 2·point + side.
    pub(super) channels: Vec<(String, f64)>,
    /// The runs of consecutive grid speeds the passes need, and each pass's run.
    pub(super) spans: Vec<Vec<f64>>,
    pub(super) span_of: Vec<usize>,
    pub(super) settings: &'a CalibrationSettings,
    pub(super) index: Index,
    pub(super) wheel_u: Vec<f64>,
    pub(super) scale_u: f64,
}

/// The basis banks of one parameter set: one per run of grid speeds, and each pass's.
#[derive(Clone)]
pub(super) struct Banks {
    banks: Vec<BasisBank>,
    of_pass: Vec<usize>,
}

impl Banks {
    /// The bank pass `r` is weighed on.
    pub(super) fn of(&self, r: usize) -> &BasisBank {
        &self.banks[self.of_pass[r]]
    }
}

/// The side's offset in a channel index (c = 2·point + side).
pub(super) fn side_index(s: Side) -> usize {
    match s {
        Side::Left => 0,
        Side::Right => 1,
    }
}

impl<'a> Problem<'a> {
    /// The basis banks of `params` at the measure points, one per run of grid speeds
    /// the passes need (built in parallel).
    pub(super) fn bank(&self, params: &BasisParams) -> Result<Banks, CalibrationError> {
        use rayon::prelude::*;
        let built: Vec<Result<BasisBank, CalibrationError>> = self
            .spans
            .par_iter()
            .map(|speeds| {
                Ok(BasisBank::build_on(
                    params,
                    &self.points,
                    speeds.clone(),
                    &|_| {},
                )?)
            })
            .collect();
        Ok(Banks {
            banks: built.into_iter().collect::<Result<_, _>>()?,
            of_pass: self.span_of.clone(),
        })
    }

    /// The columns of every pass with each axle moved `shifts[pass][axle]` metres ahead
    /// along its travel (the axle-position errors of the message).
    pub(super) fn model(
        &self,
        banks: &Banks,
        cutoff: Option<f64>,
        shifts: &[Vec<f64>],
    ) -> Result<Model<'a>, CalibrationError> {
        let mut per_pass = Vec::with_capacity(self.passes.len());
        for (r, ((rp, run), shift)) in self.passes.iter().zip(&self.runs).zip(shifts).enumerate() {
            let bank = banks.of(r);
            let err = |source| CalibrationError::Pass {
                pass: rp.name.clone(),
                source,
            };
            let traj: Vec<AxleTrajectory> = run
                .traj
                .iter()
                .zip(&run.shift_map)
                .map(|(t, &k)| AxleTrajectory {
                    x_ref: t.x_ref + t.dir * shift[k],
                    ..*t
                })
                .collect();
            let signals = block_signals(point_signals(bank, rp.pass).map_err(err)?, run.q);
            let (cols, _) = block_columns(bank, &signals, &traj, cutoff, false).map_err(err)?;
            per_pass.push((signals, cols));
        }
        Ok(Model { per_pass })
    }

    /// The channel pair of a measure point (its index in track order).
    pub(super) fn channel(&self, point: &str) -> usize {
        self.channels
            .iter()
            .position(|(id, _)| id == point)
            .unwrap_or(0)
    }

    /// Σ_i N_i/N_f · column_i on the rows of (pass, point, side), without gain.
    pub(super) fn load_sum(
        &self,
        st: &State,
        model: &Model,
        r: usize,
        p: usize,
        side: usize,
    ) -> Vec<f64> {
        let (signals, cols) = &model.per_pass[r];
        let nf = self.basis0.fictitious.load;
        let mut out = vec![0.0; signals[p].len()];
        for (i, seg) in cols.segments[p].iter().enumerate() {
            let Some(seg) = seg else { continue };
            let n = self.runs[r].known[i][side] * (1.0 + st.scale) * (1.0 + st.eta[r][i][side]);
            let w = n / nf;
            for (k, v) in seg.values.iter().enumerate() {
                if let Some(o) = out.get_mut(seg.first + k) {
                    *o += w * v;
                }
            }
        }
        out
    }

    /// τ of each of `rows` rows: −1 at the first, 1 at the last, as the estimator's.
    pub(super) fn tau(rows: usize) -> impl Iterator<Item = f64> {
        (0..rows).map(move |b| crate::estimate::zero::tau(b, rows))
    }

    /// Channel c's zero on the `rows` rows of pass r: offset + slope·τ.
    fn zero_of(&self, st: &State, r: usize, c: usize, rows: usize) -> impl Iterator<Item = f64> {
        let n_ch = 2 * self.channels.len();
        let o = st.offsets[r][c];
        let slope = if self.zero_terms > 1 {
            st.offsets[r][n_ch + c]
        } else {
            0.0
        };
        Self::tau(rows).map(move |t| o + slope * t)
    }

    /// The weighted strain residuals (pass, point, side, block in that order).
    pub(super) fn strain_residual(&self, st: &State, model: &Model, weights: &[f64]) -> Vec<f64> {
        let mut out = Vec::new();
        for (r, (signals, _)) in model.per_pass.iter().enumerate() {
            for (p, s) in signals.iter().enumerate() {
                let c0 = 2 * self.channel(&s.point);
                for side in 0..2 {
                    let c = c0 + side;
                    let y = if side == 0 { &s.left } else { &s.right };
                    let m = self.load_sum(st, model, r, p, side);
                    let k = st.gains[c].exp();
                    let zero = self.zero_of(st, r, c, m.len());
                    for ((yk, mk), z) in y.iter().zip(&m).zip(zero) {
                        out.push(weights[c] * (yk - k * mk - z));
                    }
                }
            }
        }
        out
    }

    /// Prior residuals: the dynamic tuning parameters, the wheel loads, the scale.
    fn prior_residual(&self, st: &State) -> Vec<f64> {
        let sp = self.settings.prior_factor.ln();
        let mut out = Vec::new();
        for (j, t) in self.model_params.iter().enumerate() {
            if t.has_prior() {
                out.push(st.tuning[j] / sp);
            }
        }
        for (r, eta) in st.eta.iter().enumerate() {
            for e in eta {
                out.extend(e.iter().map(|v| v / self.wheel_u[r]));
            }
        }
        for shift in &st.shift {
            out.extend(
                shift
                    .iter()
                    .map(|v| v / self.settings.position_uncertainty_m),
            );
        }
        if self.index.scale.is_some() {
            out.push(st.scale / self.scale_u);
        }
        out
    }

    /// The whole residual: the weighted strain residual, then the priors' rows.
    pub(super) fn residual(&self, st: &State, model: &Model, weights: &[f64]) -> Vec<f64> {
        let mut r = self.strain_residual(st, model, weights);
        r.extend(self.prior_residual(st));
        r
    }

    /// Forward model at a state: bank, columns, residual.
    pub(super) fn evaluate(
        &self,
        st: &State,
        weights: &[f64],
    ) -> Result<(Banks, Model<'a>, Vec<f64>), CalibrationError> {
        let bank = self.bank(&self.params(st).0)?;
        self.evaluate_on(bank, st, weights)
    }

    /// [`Problem::evaluate`] on `bank`, already built for the state's parameters.
    pub(super) fn evaluate_on(
        &self,
        bank: Banks,
        st: &State,
        weights: &[f64],
    ) -> Result<(Banks, Model<'a>, Vec<f64>), CalibrationError> {
        let model = self.model(&bank, self.params(st).1, &st.shift)?;
        let r = self.residual(st, &model, weights);
        Ok((bank, model, r))
    }

    /// How many model parameters are fitted.
    pub(super) fn n_tuning(&self) -> usize {
        self.model_params.len()
    }

    /// What unknown `i` of the fit is, for a refusal.
    pub(super) fn unknown(&self, i: usize) -> String {
        let ix = &self.index;
        let channel = |c: usize| format!("{}.{}", self.channels[c / 2].0, Side::BOTH[c % 2]);
        let pass_of = |starts: &[usize]| starts.iter().rposition(|&s| s <= i).unwrap_or(0);
        if i < self.model_params.len() {
            return self.model_params[i].key();
        }
        if ix.cutoff == Some(i) {
            return "estimator.cutoff_hz".into();
        }
        if ix.scale == Some(i) {
            return "the reference loads' common scale".into();
        }
        let n_ch = 2 * self.channels.len();
        if i < ix.gain0 + n_ch {
            return format!("the gain of {}", channel(i - ix.gain0));
        }
        if ix.load0.first().is_some_and(|&l| i < l) {
            let r = pass_of(&ix.offset0);
            let k = i - ix.offset0[r];
            let what = if k < n_ch { "offset" } else { "zero's slope" };
            return format!(
                "pass {}'s {what} of {}",
                self.passes[r].name,
                channel(k % n_ch)
            );
        }
        if ix.shift0.first().is_some_and(|&l| i < l) {
            let r = pass_of(&ix.load0);
            let k = i - ix.load0[r];
            return format!(
                "pass {}'s {} wheel load of axle {}",
                self.passes[r].name,
                Side::BOTH[k % 2],
                k / 2 + 1
            );
        }
        let r = pass_of(&ix.shift0);
        if self.runs[r].shift_map.iter().all(|&m| m == 0) {
            return format!("pass {}'s train position", self.passes[r].name);
        }
        format!(
            "pass {}'s position of axle {}",
            self.passes[r].name,
            i - ix.shift0[r] + 1
        )
    }
}

/// The dot product (the cost is a residual's with itself).
pub(super) fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}
