//! What the calibration reports and refuses: the fitted values with their standard
//! uncertainties from the posterior covariance, the data's share of each prior-held
//! parameter, the correlations, the refusals (a bound reached, a parameter without prior
//! not determined, two such not separable), the strain residual and each reference
//! pass's weighing errors before and after; the outputs ([`Calibration`], the
//! [`CalibrationRecord`] of the fragment) and the sensitivities applied to a pass.

use faer::linalg::solvers::Solve;
use faer::Mat;
use serde::{Deserialize, Serialize};

use super::known::KnownTrain;
use super::problem::{dot, side_index, Banks, Model, Problem, State};
use super::solve::Solution;
use super::CalibrationError;
use crate::estimate::basis::BasisParams;
use crate::estimate::{estimate, EstimatorConfig, PassEstimate};
use crate::pass::{PassRecording, Side};

/// A fitted model parameter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedParameter {
    /// Configuration key, e.g. `basis.track.sleeper_stiffness` or `estimator.cutoff_hz`.
    pub key: String,
    pub initial: f64,
    pub value: f64,
    /// Standard uncertainty, same unit.
    pub u: f64,
    /// Whether a prior held it (m_t, C_t, K_f, C_f, m_wf).
    pub prior: bool,
    /// Share of its information that comes from the data rather than the prior
    /// (1 − posterior variance / prior variance; 1 without prior).
    pub data_share: f64,
}

/// A fitted channel sensitivity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FittedGain {
    pub point: String,
    pub side: Side,
    /// Measured µε per modelled µε: the configured gain is divided by it.
    pub sensitivity: f64,
    pub u: f64,
}

/// Weighing errors of one reference pass before and after calibration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PassReport {
    pub name: String,
    pub speed_mps: f64,
    /// Largest |N̂ − N| / N over the axles, with the configuration as given.
    pub max_error_before: f64,
    /// The same with the calibrated model and gains.
    pub max_error_after: f64,
    /// RMS of the strain residual of the fit with the known loads, µε, before and after.
    pub residual_rms_before_ue: f64,
    pub residual_rms_after_ue: f64,
}

/// What was calibrated, when and on which passes: the `[calibration]` table of the
/// fragment `railwim calibrate` writes (the fitted values are in their own sections).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CalibrationRecord {
    /// When, RFC 3339 UTC.
    pub at: String,
    /// The program and version that fitted it.
    pub by: String,
    /// The reference passes (file names) and their loads files.
    pub passes: Vec<String>,
    pub loads: Vec<String>,
    pub iterations: usize,
    /// RMS of the strain residual with the known loads, µε.
    pub residual_rms_ue: f64,
    pub parameters: Vec<FittedParameter>,
    pub gains: Vec<FittedGain>,
    pub reports: Vec<PassReport>,
}

/// The result of [`calibrate`](super::calibrate).
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub basis: BasisParams,
    pub cutoff_hz: Option<f64>,
    pub parameters: Vec<FittedParameter>,
    pub gains: Vec<FittedGain>,
    /// Names of the correlation matrix's rows: the parameter keys, then `<point>.<side>`.
    pub names: Vec<String>,
    pub correlation: Vec<Vec<f64>>,
    pub passes: Vec<PassReport>,
    pub iterations: usize,
    pub residual_rms_ue: f64,
}

/// The fitted values of a converged fit, before the refusals.
pub(super) struct Fitted {
    /// The model parameters, then the cut-off (when fitted).
    pub(super) parameters: Vec<FittedParameter>,
    pub(super) gains: Vec<FittedGain>,
    /// Names of the correlation matrix's rows: the parameter keys, then `<point>.<side>`.
    pub(super) names: Vec<String>,
    pub(super) correlation: Vec<Vec<f64>>,
}

/// Unknown `i`'s posterior variance (clamped at 0).
fn variance(cov: &Mat<f64>, i: usize) -> f64 {
    cov[(i, i)].max(0.0)
}

impl<'a> Problem<'a> {
    /// Posterior covariance (JᵀJ)⁻¹ of the unknowns at the solution's Jacobian; refused
    /// as ill-conditioned, naming the unknown the data says least about, when JᵀJ is
    /// singular.
    pub(super) fn posterior_covariance(&self, j: &Mat<f64>) -> Result<Mat<f64>, CalibrationError> {
        let n = self.index.n;
        // Posterior covariance (JᵀJ)⁻¹ by Cholesky of the normal matrix.
        let jtj = j.transpose() * j;
        let llt = jtj.llt(faer::Side::Lower).map_err(|_| {
            // Name the unknown the data says least about (an empty column of J, or the
            // smallest one relative to the largest).
            let norms: Vec<f64> = (0..n).map(|i| jtj[(i, i)].sqrt()).collect();
            let i = (0..n)
                .min_by(|&a, &b| norms[a].total_cmp(&norms[b]))
                .unwrap_or(0);
            CalibrationError::IllConditioned {
                parameter: self.unknown(i),
                why: "is not determined by the reference passes (a singular information matrix)"
                    .into(),
            }
        })?;
        Ok(llt.solve(Mat::<f64>::identity(n, n)))
    }

    /// The fitted parameters and gains of state `st` (whose basis parameters and cut-off
    /// are `params`, `cutoff`) with their uncertainties and correlations.
    pub(super) fn fitted_values(
        &self,
        st: &State,
        cov: &Mat<f64>,
        params: &BasisParams,
        cutoff: Option<f64>,
    ) -> Fitted {
        let mut names = Vec::new();
        let mut idx = Vec::new();
        let parameters = self.fitted_parameters(cov, params, cutoff, &mut names, &mut idx);
        let gains = self.fitted_gains(st, cov, &mut names, &mut idx);
        let correlation = correlation(cov, &idx);
        Fitted {
            parameters,
            gains,
            names,
            correlation,
        }
    }

    /// The model parameters, then the cut-off, each with its uncertainty and the data's
    /// share of its information; their names and unknowns are pushed on `names`, `idx`.
    fn fitted_parameters(
        &self,
        cov: &Mat<f64>,
        params: &BasisParams,
        cutoff: Option<f64>,
        names: &mut Vec<String>,
        idx: &mut Vec<usize>,
    ) -> Vec<FittedParameter> {
        let var = |i: usize| variance(cov, i);
        // Parameters.
        let sp = self.settings.prior_factor.ln();
        let mut fitted = Vec::new();
        for (k, t) in self.model_params.iter().enumerate() {
            let v = t.value(params);
            let data_share = if t.has_prior() {
                (1.0 - var(k) / (sp * sp)).clamp(0.0, 1.0)
            } else {
                1.0
            };
            fitted.push(FittedParameter {
                key: t.key(),
                initial: t.value(&self.basis0),
                value: v,
                u: v * var(k).sqrt(),
                prior: t.has_prior(),
                data_share,
            });
            names.push(t.key());
            idx.push(k);
        }
        if let (Some(ci), Some(f)) = (self.index.cutoff, cutoff) {
            fitted.push(FittedParameter {
                key: "estimator.cutoff_hz".into(),
                initial: self.cutoff0.unwrap_or(f),
                value: f,
                u: f * var(ci).sqrt(),
                prior: false,
                data_share: 1.0,
            });
            names.push("estimator.cutoff_hz".into());
            idx.push(ci);
        }
        fitted
    }

    /// Every channel's sensitivity with its uncertainty, in channel order; their names
    /// (`<point>.<side>`) and unknowns are pushed on `names`, `idx`.
    fn fitted_gains(
        &self,
        st: &State,
        cov: &Mat<f64>,
        names: &mut Vec<String>,
        idx: &mut Vec<usize>,
    ) -> Vec<FittedGain> {
        let gain0 = self.index.gain0;
        let mut gains = Vec::new();
        for (p, (id, _)) in self.channels.iter().enumerate() {
            for side in Side::BOTH {
                let c = 2 * p + side_index(side);
                let k = st.gains[c].exp();
                gains.push(FittedGain {
                    point: id.clone(),
                    side,
                    sensitivity: k,
                    u: k * variance(cov, gain0 + c).sqrt(),
                });
                names.push(format!("{id}.{side}"));
                idx.push(gain0 + c);
            }
        }
        gains
    }

    /// Refusals: a bound reached, a parameter without prior not determined, two such
    /// parameters not separable (in this order, the first refusal found).
    pub(super) fn refuse_unfit(
        &self,
        st: &State,
        fitted: &Fitted,
        params: &BasisParams,
        cutoff: Option<f64>,
    ) -> Result<(), CalibrationError> {
        self.refuse_at_bound(st, params, cutoff)?;
        self.refuse_gains(&fitted.gains)?;
        self.refuse_undetermined(&fitted.parameters)?;
        self.refuse_inseparable(fitted)
    }

    /// A model parameter or the cut-off at its bound.
    fn refuse_at_bound(
        &self,
        st: &State,
        params: &BasisParams,
        cutoff: Option<f64>,
    ) -> Result<(), CalibrationError> {
        let lb = self.settings.bound_factor.ln();
        for (k, t) in self.model_params.iter().enumerate() {
            if st.tuning[k].abs() >= lb * (1.0 - 1e-6) {
                let bound = t.value(&self.basis0) * (st.tuning[k].signum() * lb).exp();
                return Err(CalibrationError::AtBound {
                    parameter: t.key(),
                    value: t.value(params),
                    bound,
                });
            }
        }
        if let (Some(_), Some(f)) = (self.index.cutoff, cutoff) {
            let (lo, hi) = self.cutoff_bounds();
            if st.cutoff <= lo + 1e-6 || st.cutoff >= hi - 1e-6 {
                let f0 = self.cutoff0.unwrap_or(f);
                return Err(CalibrationError::AtBound {
                    parameter: "estimator.cutoff_hz".into(),
                    value: f,
                    bound: if st.cutoff <= lo + 1e-6 {
                        f0 * lo.exp()
                    } else {
                        f0 * hi.exp()
                    },
                });
            }
        }
        Ok(())
    }

    /// A sensitivity at its bound or not determined, channel by channel.
    fn refuse_gains(&self, gains: &[FittedGain]) -> Result<(), CalibrationError> {
        let settings = self.settings;
        let gb = settings.gain_bound_factor.ln();
        for g in gains {
            if g.sensitivity.ln().abs() >= gb * (1.0 - 1e-6) {
                return Err(CalibrationError::AtBound {
                    parameter: format!("the gain of {}.{}", g.point, g.side),
                    value: g.sensitivity,
                    bound: (g.sensitivity.ln().signum() * gb).exp(),
                });
            }
            let rel = g.u / g.sensitivity;
            if rel > settings.max_gain_uncertainty {
                return Err(not_determined(
                    format!("the gain of {}.{}", g.point, g.side),
                    rel,
                    settings.max_gain_uncertainty,
                    2,
                ));
            }
        }
        Ok(())
    }

    /// A parameter without prior (K_t, f_n) not determined.
    fn refuse_undetermined(&self, fitted: &[FittedParameter]) -> Result<(), CalibrationError> {
        let settings = self.settings;
        for f in fitted.iter().filter(|f| !f.prior) {
            let rel = f.u / f.value;
            if rel > settings.max_parameter_uncertainty {
                return Err(not_determined(
                    f.key.clone(),
                    rel,
                    settings.max_parameter_uncertainty,
                    1,
                ));
            }
        }
        Ok(())
    }

    /// Two parameters or gains without prior that these passes cannot tell apart.
    fn refuse_inseparable(&self, fitted: &Fitted) -> Result<(), CalibrationError> {
        let settings = self.settings;
        let (names, correlation) = (&fitted.names, &fitted.correlation);
        let fitted = &fitted.parameters;
        let free: Vec<usize> = (0..names.len())
            .filter(|&a| a >= fitted.len() || !fitted[a].prior)
            .collect();
        for (ia, &a) in free.iter().enumerate() {
            for &b in &free[ia + 1..] {
                let c = correlation[a][b];
                if c.abs() > settings.max_correlation {
                    let label = |i: usize| {
                        if i < fitted.len() {
                            names[i].clone()
                        } else {
                            format!("the gain of {}", names[i])
                        }
                    };
                    return Err(CalibrationError::IllConditioned {
                        parameter: format!("{} and {}", label(a), label(b)),
                        why: format!(
                            "cannot be told apart by these passes (correlation {c:.4}, limit {})",
                            settings.max_correlation
                        ),
                    });
                }
            }
        }
        Ok(())
    }

    /// RMS of the strain residual with the known loads over every pass, µε (unweighted).
    pub(super) fn residual_rms(&self, st: &State, model: &Model) -> f64 {
        let rows: usize = model
            .per_pass
            .iter()
            .map(|(s, _)| 2 * s.iter().map(|p| p.len()).sum::<usize>())
            .sum();
        let w_ones = vec![1.0; 2 * self.channels.len()];
        let strain = self.strain_residual(st, model, &w_ones);
        (dot(&strain, &strain) / rows.max(1) as f64).sqrt()
    }

    /// Before and after, per pass: weigh with the estimator (the configured model and
    /// gains, then the fitted ones), and the known-load residual (from `start` with the
    /// fitted offsets, then at the fit). `bank0` is the configured model's, the start's.
    pub(super) fn before_and_after(
        &self,
        estimator: &EstimatorConfig,
        start: &State,
        bank0: &Banks,
        fit: &Solution,
        gains: &[FittedGain],
        cutoff: Option<f64>,
    ) -> Result<Vec<PassReport>, CalibrationError> {
        let (st, model) = (&fit.state, &fit.model);
        // Before and after, per pass: weigh with the estimator, and the known-load residual.
        let model0 = self.model(bank0, estimator.cutoff_hz, &start.shift)?;
        let mut reports = Vec::new();
        let mut after_config = estimator.clone();
        after_config.cutoff_hz = cutoff;
        for (r, rp) in self.passes.iter().enumerate() {
            let err = |source| CalibrationError::Pass {
                pass: rp.name.clone(),
                source,
            };
            let corrected = apply_sensitivities(rp.pass, gains);
            let before = estimate(bank0.of(r), rp.pass, estimator).map_err(err)?;
            let after = estimate(fit.bank.of(r), &corrected, &after_config).map_err(err)?;
            // Residual with the known loads: before with the configured model, the
            // sensitivities at 1 and offsets fitted as in the start state (zero), after
            // with the fit.
            let mut st0 = start.clone();
            st0.offsets = st.offsets.clone();
            reports.push(PassReport {
                name: rp.name.clone(),
                speed_mps: rp.pass.train.speed_mps,
                max_error_before: max_load_error(&before, rp.known),
                max_error_after: max_load_error(&after, rp.known),
                residual_rms_before_ue: self.pass_residual_rms(&st0, &model0, r),
                residual_rms_after_ue: self.pass_residual_rms(st, model, r),
            });
        }
        Ok(reports)
    }

    /// RMS of pass `r`'s strain residual with the known loads, µε (unweighted).
    fn pass_residual_rms(&self, st: &State, m: &Model, r: usize) -> f64 {
        let w_ones = vec![1.0; 2 * self.channels.len()];
        let res = self.strain_residual(st, m, &w_ones);
        let mut row = 0;
        let mut acc = (0.0, 0usize);
        for (q, (signals, _)) in m.per_pass.iter().enumerate() {
            let len: usize = 2 * signals.iter().map(|s| s.len()).sum::<usize>();
            if q == r {
                acc = (dot(&res[row..row + len], &res[row..row + len]), len);
            }
            row += len;
        }
        (acc.0 / acc.1.max(1) as f64).sqrt()
    }
}

/// The correlation matrix of the unknowns `idx`.
fn correlation(cov: &Mat<f64>, idx: &[usize]) -> Vec<Vec<f64>> {
    let var = |i: usize| variance(cov, i);
    idx.iter()
        .map(|&a| {
            idx.iter()
                .map(|&b| cov[(a, b)] / (var(a) * var(b)).sqrt().max(f64::MIN_POSITIVE))
                .collect()
        })
        .collect()
}

/// Largest |N̂ − N| / N over the axles of an estimate against the known loads.
fn max_load_error(e: &PassEstimate, known: &KnownTrain) -> f64 {
    e.axles
        .iter()
        .zip(&known.axles)
        .map(|(a, k)| {
            let truth = (k.left_kn + k.right_kn) * 1e3;
            (2.0 * a.wheel_load_n - truth).abs() / truth
        })
        .fold(0.0, f64::max)
}

/// The pass with each channel's samples divided by its fitted sensitivity (what the
/// station records once the corrected gains are in its configuration).
pub fn apply_sensitivities(pass: &PassRecording, gains: &[FittedGain]) -> PassRecording {
    let mut out = pass.clone();
    for c in &mut out.channels {
        if let Some(g) = gains
            .iter()
            .find(|g| g.point == c.point && g.side == c.side)
        {
            let inv = 1.0 / g.sensitivity;
            c.samples.iter_mut().for_each(|v| *v *= inv);
        }
    }
    out
}

/// The refusal of `parameter`, whose relative uncertainty `rel` exceeds `limit` (shown in
/// per cent with `digits` decimals).
fn not_determined(parameter: String, rel: f64, limit: f64, digits: usize) -> CalibrationError {
    CalibrationError::IllConditioned {
        parameter,
        why: format!(
            "is not determined by the reference passes (standard uncertainty {:.*} %, \
             limit {:.*} %)",
            digits,
            100.0 * rel,
            digits,
            100.0 * limit
        ),
    }
}
