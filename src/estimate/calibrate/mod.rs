//! Commissioning: the station's elementary model fitted on passes of a train whose wheel
//! loads are known (the paper's "estimation on a known train", section 4.2, by nonlinear
//! least squares, its NLSO).
//!
//! Fitted: the tuning parameters of Table 9 (the sleepers' m_t, K_t, C_t and the
//! fictitious load's K_f, C_f, m_wf), the measurement chain's cut-off f_n (Eq. 11) and a
//! sensitivity k_c for every strain channel (measured µε per modelled µε; the channel's
//! gain is divided by it).
//!
//! The objective puts the known loads and the strain residual in one likelihood. Every
//! strain sample (block means, as the estimator fits) is modelled as
//!
//!   y_c(t) = k_c · Σ_i (N_i / N_f) · ε_f,c(θ; t, i) + o_c
//!
//! (Eqs. 19–22 with the loads N_i given), with the true wheel loads as nuisance unknowns
//! N_i = N_i,known · (1 + s) · (1 + η_i) whose priors are the reference's uncertainties
//! (η_i ~ σ_wheel independent per wheel, s ~ σ_scale common to the train), so that the
//! load uncertainty flows into the fitted values' uncertainty. Strain residuals are
//! weighted by each channel's noise, estimated from the residual of a first fit.
//!
//! The weighting that makes one pass at one speed hold at other speeds: the strain
//! residual at one speed pins the quasi-static influence line (K_t, the gains, f_n through
//! its delay), which is what carries over to every speed, but says little about the
//! parameters that only act through dynamics (m_t, C_t, K_f, C_f, m_wf). Those carry a
//! prior, one standard deviation a factor `prior_factor` about their configured value,
//! in log space, so a single pass cannot push them to values that explain its own noise
//! or model error and fail at other speeds; more passes at other speeds overrule the
//! prior where they carry information. K_t, f_n and the gains have no prior: they must
//! be determined by the data, and the fit is refused when they are not.
//!
//! Levenberg–Marquardt on the log parameters, the Jacobian of the model parameters by
//! forward differences (each a basis bank rebuilt at the few grid speeds the passes
//! use, in parallel), the rest analytic; every step solved by QR of the damped system,
//! and a fresh Jacobian's step followed by chord steps on it while they gain.
//!
//! The code, in the order [`calibrate`] runs it: `known` parses and checks the reference's
//! loads; `setup` prepares the passes and lays out the unknowns, `parameters` the fitted
//! model parameters (which, their log scaling and bounds, how they set the basis);
//! `problem` holds the unknowns, the forward model and the residual, `jacobian` its
//! derivatives; `solve` runs Levenberg–Marquardt in two rounds of weights; `report` turns
//! the solution into values, uncertainties and correlations, refuses what the data do
//! not determine, and weighs the passes before and after.

mod jacobian;
mod known;
mod parameters;
mod problem;
mod report;
mod setup;
mod solve;
mod watch;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::basis::{BasisError, BasisParams};
use super::{EstimateError, EstimatorConfig};
use crate::pass::PassRecording;
use problem::Problem;

pub use known::{KnownAxle, KnownTrain};
pub use parameters::{ModelParam, Tuning};
pub use report::{
    apply_sensitivities, Calibration, CalibrationRecord, FittedGain, FittedParameter, PassReport,
};

/// Errors of a calibration; each names the pass, parameter or value at fault.
#[derive(Debug, Error)]
pub enum CalibrationError {
    #[error("known loads {origin}: {message}")]
    Known { origin: String, message: String },
    #[error(
        "reference pass {pass} has {recorded} axles but the known loads list {known}: \
         the wrong train or the wrong loads file"
    )]
    AxleCount {
        pass: String,
        recorded: usize,
        known: usize,
    },
    #[error(
        "reference pass {pass}: axle {axle} runs at {speed:.2} m/s, outside the basis bank's \
         speeds ({min} to {max} m/s; basis.speed_min, basis.speed_max)"
    )]
    SpeedOutsideBank {
        pass: String,
        axle: usize,
        speed: f64,
        min: f64,
        max: f64,
    },
    #[error("reference pass {pass}: {source}")]
    Pass {
        pass: String,
        #[source]
        source: EstimateError,
    },
    #[error("building the basis: {0}")]
    Basis(#[from] BasisError),
    #[error(
        "the calibration did not converge in {iterations} iterations (cost still changing \
         by {change:.2e} relative, largest step {step:.2e}); raise --max-iterations or \
         check the reference passes and loads"
    )]
    NoConvergence {
        iterations: usize,
        change: f64,
        step: f64,
    },
    #[error(
        "the fit puts {parameter} at its bound ({value:.6e}, bound {bound:.6e}): the reference \
         passes or loads do not fit this track model; refused"
    )]
    AtBound {
        parameter: String,
        value: f64,
        bound: f64,
    },
    #[error(
        "the fit sends {parameter} away ({how}, at {value:.6e} after {iterations} \
         iterations): {cause}; refused"
    )]
    RunsAway {
        parameter: String,
        how: String,
        value: f64,
        iterations: usize,
        cause: String,
    },
    #[error(
        "reference pass {pass} does not look band-limited at {cutoff_hz} Hz \
         (estimator.cutoff_hz): it fits {ratio:.0}× better without a filter. Were the \
         reference passes recorded through the station's filter? Set estimator.cutoff_hz to \
         the chain's cut-off, or leave it out for an unfiltered chain; refused"
    )]
    NotBandLimited {
        pass: String,
        cutoff_hz: f64,
        ratio: f64,
    },
    #[error("the fit is ill-conditioned: {parameter} {why}; refused")]
    IllConditioned { parameter: String, why: String },
    #[error("calibration setting `{field}` = {value} is invalid: {why}")]
    Setting {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
}

/// How the fit runs and when it is refused.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CalibrationSettings {
    /// Most Levenberg–Marquardt iterations (each round).
    pub max_iterations: usize,
    /// Converged when an accepted step lowers the cost by less than this fraction.
    pub tolerance: f64,
    /// One standard deviation of the prior on m_t, C_t, K_f, C_f, m_wf: this factor
    /// about the configured value.
    pub prior_factor: f64,
    /// Bounds of the model parameters: this factor either side of the configured value.
    pub bound_factor: f64,
    /// Bounds of each channel's sensitivity: this factor either side of 1.
    pub gain_bound_factor: f64,
    /// Fit the measurement chain's cut-off (needs `estimator.cutoff_hz`).
    pub fit_cutoff: bool,
    /// Refuse when a sensitivity's standard uncertainty exceeds this (relative).
    pub max_gain_uncertainty: f64,
    /// Refuse when K_t's or f_n's standard uncertainty exceeds this (relative).
    pub max_parameter_uncertainty: f64,
    /// Refuse when two parameters without prior correlate more than this.
    pub max_correlation: f64,
    /// Standard uncertainty of each axle's position in the reference's axle message, m:
    /// the positions are nuisance unknowns with this prior (Table 6's ±5 mm uniform
    /// with a 1 mm bias is about 3 mm).
    pub position_uncertainty_m: f64,
    /// Lowest noise assumed for the strain weights, µε: below it the residual is the
    /// model's own error, not noise, and the priors keep their say.
    pub noise_floor_ue: f64,
    /// Fit the support stiffness of every sleeper within this distance of a measure
    /// point, m (0: none; the track model stays uniform).
    pub local_sleepers_m: f64,
    /// Fit those sleepers' support damping too (their stiffness always).
    pub local_damping: bool,
}

impl Default for CalibrationSettings {
    fn default() -> Self {
        CalibrationSettings {
            max_iterations: 30,
            tolerance: 1e-4,
            prior_factor: 2.0,
            bound_factor: 10.0,
            gain_bound_factor: 2.0,
            fit_cutoff: true,
            max_gain_uncertainty: 0.02,
            max_parameter_uncertainty: 0.25,
            max_correlation: 0.995,
            noise_floor_ue: 1.0,
            position_uncertainty_m: 0.003,
            local_sleepers_m: 1.5,
            local_damping: true,
        }
    }
}

/// One reference pass: the recording (channel gains of the configuration applied) and
/// the train's known loads.
pub struct ReferencePass<'a> {
    pub name: String,
    pub pass: &'a PassRecording,
    pub known: &'a KnownTrain,
}

/// Fits the elementary model, the cut-off and the channel gains on reference passes.
/// `basis` and `estimator` are the station's configuration (its gains already applied
/// to the passes' samples). `progress` hears a line per stage.
pub fn calibrate(
    passes: &[ReferencePass],
    basis: &BasisParams,
    estimator: &EstimatorConfig,
    settings: &CalibrationSettings,
    progress: &dyn Fn(&str),
) -> Result<Calibration, CalibrationError> {
    check_settings(settings, passes)?;
    let problem = Problem::set_up(passes, basis, estimator, settings)?;
    let start = problem.start();
    progress(&problem.summary());
    // The configured model's banks: the fit's start, and the report's "before".
    let start_bank = problem.bank(&problem.params(&start).0)?;
    problem.check_band_limit(estimator, &start_bank)?;
    let fit = problem.fit_in_two_rounds(start.clone(), start_bank.clone(), progress)?;
    let cov = problem.posterior_covariance(&fit.jacobian)?;
    let (params, cutoff) = problem.params(&fit.state);
    let fitted = problem.fitted_values(&fit.state, &cov, &params, cutoff);
    problem.refuse_unfit(&fit.state, &fitted, &params, cutoff)?;
    let residual_rms_ue = problem.residual_rms(&fit.state, &fit.model);
    let reports =
        problem.before_and_after(estimator, &start, &start_bank, &fit, &fitted.gains, cutoff)?;
    Ok(Calibration {
        basis: params,
        cutoff_hz: cutoff,
        parameters: fitted.parameters,
        gains: fitted.gains,
        names: fitted.names,
        correlation: fitted.correlation,
        passes: reports,
        iterations: fit.iterations,
        residual_rms_ue,
    })
}

/// The settings' factors above 1 and at least one iteration; at least one reference pass.
fn check_settings(
    settings: &CalibrationSettings,
    passes: &[ReferencePass],
) -> Result<(), CalibrationError> {
    for (field, v, ok) in [
        (
            "max_iterations",
            settings.max_iterations as f64,
            settings.max_iterations >= 1,
        ),
        (
            "prior_factor",
            settings.prior_factor,
            settings.prior_factor > 1.0,
        ),
        (
            "bound_factor",
            settings.bound_factor,
            settings.bound_factor > 1.0,
        ),
        (
            "gain_bound_factor",
            settings.gain_bound_factor,
            settings.gain_bound_factor > 1.0,
        ),
    ] {
        if !(ok && v.is_finite()) {
            return Err(CalibrationError::Setting {
                field,
                value: v,
                why: "must be finite and above 1 (max_iterations: at least 1)",
            });
        }
    }
    if passes.is_empty() {
        return Err(CalibrationError::Setting {
            field: "passes",
            value: 0.0,
            why: "at least one reference pass is needed",
        });
    }
    Ok(())
}
