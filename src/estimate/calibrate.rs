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
//! use, in parallel), the rest analytic; every step solved by QR of the damped system.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

use faer::linalg::solvers::Solve;
use faer::prelude::*;
use faer::Mat;
use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::assembly::{block_len, block_means, columns, point_signals, Columns, PointSignal};
use super::basis::{BasisBank, BasisError, BasisParams};
use super::trajectory::{trajectories, AxleTrajectory};
use super::{estimate, EstimateError, EstimatorConfig};
use crate::model::track::WeakSleeper;
use crate::pass::{Direction, PassRecording, Side};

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
    #[error("the fit is ill-conditioned: {parameter} {why}; refused")]
    IllConditioned { parameter: String, why: String },
    #[error("calibration setting `{field}` = {value} is invalid: {why}")]
    Setting {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
}

/// The reference train's wheel loads (`known.toml`), in running order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KnownTrain {
    /// What the reference is, e.g. "loco class 193, weighed 2026-11-02".
    #[serde(default)]
    pub name: Option<String>,
    /// Standard uncertainty of each wheel load, relative, independent between wheels.
    #[serde(default = "default_wheel_uncertainty")]
    pub wheel_uncertainty: f64,
    /// Standard uncertainty common to every load of the train, relative (the
    /// weighbridge's own calibration).
    #[serde(default)]
    pub scale_uncertainty: f64,
    pub axles: Vec<KnownAxle>,
    /// Optional: the reference's measured geometry, each axle's distance behind the
    /// first, m. Given, it replaces the message's distances and detector times (only the
    /// train's position as a whole is then unknown); otherwise every axle's position in
    /// the message is a nuisance unknown.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axle_distances_m: Option<Vec<f64>>,
}

fn default_wheel_uncertainty() -> f64 {
    0.005
}

/// One axle of the reference: the train's left and right wheels facing its travel.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct KnownAxle {
    pub left_kn: f64,
    pub right_kn: f64,
}

impl KnownTrain {
    /// Parses and checks a loads file; errors name the origin and the field.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<KnownTrain, CalibrationError> {
        let bad = |message: String| CalibrationError::Known {
            origin: origin.to_string(),
            message,
        };
        let k: KnownTrain = toml::from_str(text).map_err(|e| bad(e.to_string()))?;
        if k.axles.is_empty() {
            return Err(bad("`axles` is empty".into()));
        }
        for (i, a) in k.axles.iter().enumerate() {
            for (side, v) in [("left_kn", a.left_kn), ("right_kn", a.right_kn)] {
                if !(v.is_finite() && v > 0.0) {
                    return Err(bad(format!(
                        "axle {}: `{side}` = {v} must be a positive load",
                        i + 1
                    )));
                }
            }
        }
        if let Some(d) = &k.axle_distances_m {
            let increasing = d.windows(2).all(|w| w[1] > w[0]);
            if d.len() != k.axles.len() || d.first() != Some(&0.0) || !increasing {
                return Err(bad(format!(
                    "`axle_distances_m` must give {} increasing distances starting at 0",
                    k.axles.len()
                )));
            }
        }
        for (field, v) in [
            ("wheel_uncertainty", k.wheel_uncertainty),
            ("scale_uncertainty", k.scale_uncertainty),
        ] {
            if !(v.is_finite() && (0.0..0.5).contains(&v)) {
                return Err(bad(format!(
                    "`{field}` = {v} must be a relative uncertainty in [0, 0.5)"
                )));
            }
        }
        Ok(k)
    }

    /// The loads of a simulated pass's ground truth, e.g. for tests and demos.
    pub fn from_truth(pass: &PassRecording, wheel_uncertainty: f64) -> Option<KnownTrain> {
        let truth = pass.truth.as_ref()?;
        Some(KnownTrain {
            name: Some(format!("ground truth of {}", pass.pass_id)),
            wheel_uncertainty,
            scale_uncertainty: 0.0,
            axles: truth
                .axles
                .iter()
                .map(|a| KnownAxle {
                    left_kn: a.left_n / 1e3,
                    right_kn: a.right_n / 1e3,
                })
                .collect(),
            axle_distances_m: None,
        })
    }

    /// The file text of [`KnownTrain::from_toml_str`].
    pub fn to_toml(&self) -> String {
        toml::to_string(self).unwrap_or_default()
    }
}

/// A tuning parameter of the elementary model (Table 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tuning {
    SleeperMass,
    SleeperStiffness,
    SleeperDamping,
    ContactStiffness,
    ContactDamping,
    WheelsetMass,
}

impl Tuning {
    pub const ALL: [Tuning; 6] = [
        Tuning::SleeperMass,
        Tuning::SleeperStiffness,
        Tuning::SleeperDamping,
        Tuning::ContactStiffness,
        Tuning::ContactDamping,
        Tuning::WheelsetMass,
    ];

    /// The configuration key.
    pub fn key(self) -> &'static str {
        match self {
            Tuning::SleeperMass => "basis.track.sleeper_mass",
            Tuning::SleeperStiffness => "basis.track.sleeper_stiffness",
            Tuning::SleeperDamping => "basis.track.sleeper_damping",
            Tuning::ContactStiffness => "basis.fictitious.stiffness",
            Tuning::ContactDamping => "basis.fictitious.damping",
            Tuning::WheelsetMass => "basis.fictitious.wheelset_mass",
        }
    }

    pub fn get(self, p: &BasisParams) -> f64 {
        match self {
            Tuning::SleeperMass => p.track.sleeper_mass,
            Tuning::SleeperStiffness => p.track.sleeper_stiffness,
            Tuning::SleeperDamping => p.track.sleeper_damping,
            Tuning::ContactStiffness => p.fictitious.stiffness,
            Tuning::ContactDamping => p.fictitious.damping,
            Tuning::WheelsetMass => p.fictitious.wheelset_mass,
        }
    }

    pub fn set(self, p: &mut BasisParams, v: f64) {
        match self {
            Tuning::SleeperMass => p.track.sleeper_mass = v,
            Tuning::SleeperStiffness => p.track.sleeper_stiffness = v,
            Tuning::SleeperDamping => p.track.sleeper_damping = v,
            Tuning::ContactStiffness => p.fictitious.stiffness = v,
            Tuning::ContactDamping => p.fictitious.damping = v,
            Tuning::WheelsetMass => p.fictitious.wheelset_mass = v,
        }
    }

    /// K_t sets the static influence line and must come from the data; the others act
    /// through the dynamics and carry the prior.
    fn has_prior(self) -> bool {
        self != Tuning::SleeperStiffness
    }
}

/// One fitted parameter of the elementary model: a Table 9 parameter, or the support
/// stiffness of one sleeper near a measure point (a factor on K_t there: the sleepers
/// under the gauges shape the influence line most, and a real track's differ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ModelParam {
    Tuning(Tuning),
    /// The support stiffness of the sleeper at this position, m.
    Sleeper(f64),
    /// Its support damping.
    SleeperDamping(f64),
}

impl ModelParam {
    pub fn key(self) -> String {
        match self {
            ModelParam::Tuning(t) => t.key().to_string(),
            ModelParam::Sleeper(x) => format!("basis.track.weak_sleepers[{x:.3}].stiffness_factor"),
            ModelParam::SleeperDamping(x) => {
                format!("basis.track.weak_sleepers[{x:.3}].damping_factor")
            }
        }
    }

    fn has_prior(self) -> bool {
        match self {
            ModelParam::Tuning(t) => t.has_prior(),
            ModelParam::Sleeper(_) | ModelParam::SleeperDamping(_) => true,
        }
    }

    /// The value in `base` scaled by e^u: the parameter's value, or the sleeper's
    /// stiffness factor (composed with any weak sleeper `base` already has there).
    fn apply(self, base: &BasisParams, p: &mut BasisParams, u: f64) {
        match self {
            ModelParam::Tuning(t) => t.set(p, t.get(base) * u.exp()),
            ModelParam::Sleeper(x) | ModelParam::SleeperDamping(x) => {
                let l = p.track.sleeper_spacing;
                let grid = (x / l).round();
                let w = match p
                    .track
                    .weak_sleepers
                    .iter()
                    .position(|w| (w.position / l).round() == grid)
                {
                    Some(i) => &mut p.track.weak_sleepers[i],
                    None => {
                        p.track.weak_sleepers.push(WeakSleeper {
                            position: x,
                            stiffness_factor: 1.0,
                            damping_factor: 1.0,
                        });
                        p.track.weak_sleepers.last_mut().expect("just pushed")
                    }
                };
                if matches!(self, ModelParam::Sleeper(_)) {
                    w.stiffness_factor *= u.exp();
                } else {
                    w.damping_factor *= u.exp();
                }
            }
        }
    }

    /// The reported value: the parameter, or the sleeper's total stiffness factor.
    fn value(self, p: &BasisParams) -> f64 {
        match self {
            ModelParam::Tuning(t) => t.get(p),
            ModelParam::Sleeper(x) => p.track.sleeper_factors(x).0,
            ModelParam::SleeperDamping(x) => p.track.sleeper_factors(x).1,
        }
    }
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

/// The result of [`calibrate`].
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

/// The bank's speed step and the grid speeds `passes` need.
fn needed_speeds(
    basis: &BasisParams,
    runs: &[Run],
    passes: &[ReferencePass],
) -> Result<Vec<f64>, CalibrationError> {
    let grid = basis.speed_grid();
    let (min, max) = (grid[0], grid[grid.len() - 1]);
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for (run, rp) in runs.iter().zip(passes) {
        for (i, tr) in run.traj.iter().enumerate() {
            for x in [run.span.0, run.span.1] {
                let t = tr.time_past(x, 0.0).unwrap_or(tr.t_ref);
                let v = tr.speed(t);
                if !(v >= min - 1e-9 && v <= max + 1e-9) {
                    return Err(CalibrationError::SpeedOutsideBank {
                        pass: rp.name.clone(),
                        axle: i + 1,
                        speed: v,
                        min,
                        max,
                    });
                }
                lo = lo.min(v);
                hi = hi.max(v);
            }
        }
    }
    let i0 = grid.iter().rposition(|&g| g <= lo + 1e-9).unwrap_or(0);
    let i1 = grid
        .iter()
        .position(|&g| g >= hi - 1e-9)
        .unwrap_or(grid.len() - 1);
    let mut speeds = grid[i0..=i1.max(i0)].to_vec();
    if speeds.len() == 1 && grid.len() > 1 {
        // Two grid speeds keep the bank's interpolation as the station does it.
        speeds = if i0 + 1 < grid.len() {
            grid[i0..=i0 + 1].to_vec()
        } else {
            grid[i0 - 1..=i0].to_vec()
        };
    }
    Ok(speeds)
}

/// A reference pass prepared for the fit.
struct Run {
    traj: Vec<AxleTrajectory>,
    /// Each axle's position unknown (all 0 when the geometry is known).
    shift_map: Vec<usize>,
    /// Track span over which the axles' speeds matter, m.
    span: (f64, f64),
    /// Block length of the fit, samples.
    q: usize,
    /// Known wheel loads [axle][track side: 0 left, 1 right], N.
    known: Vec<[f64; 2]>,
}

/// The model's strain columns of every pass at one set of model parameters.
struct Model<'a> {
    per_pass: Vec<(Vec<PointSignal<'a>>, Columns)>,
}

/// The state of the unknowns.
#[derive(Debug, Clone)]
struct State {
    /// ln(θ_j / θ_j,0) per model parameter.
    tuning: Vec<f64>,
    /// ln(f_n / f_n,0).
    cutoff: f64,
    /// ln k_c per channel.
    gains: Vec<f64>,
    /// Offset per pass and channel, µε.
    offsets: Vec<Vec<f64>>,
    /// η per pass, axle, track side.
    eta: Vec<Vec<[f64; 2]>>,
    /// Common load scale s.
    scale: f64,
    /// Axle-position error of the message per pass and axle, m (along travel).
    shift: Vec<Vec<f64>>,
}

/// A converged round: state, its bank and model, Jacobian, iterations.
type Solution<'a> = (State, BasisBank, Model<'a>, Mat<f64>, usize);

/// Index map of the unknowns in the Jacobian.
struct Index {
    cutoff: Option<usize>,
    gain0: usize,
    offset0: Vec<usize>,
    load0: Vec<usize>,
    shift0: Vec<usize>,
    scale: Option<usize>,
    n: usize,
}

struct Problem<'a> {
    passes: &'a [ReferencePass<'a>],
    model_params: Vec<ModelParam>,
    runs: Vec<Run>,
    basis0: BasisParams,
    cutoff0: Option<f64>,
    points: Vec<f64>,
    /// (point id, position) in track order: channel c = 2·point + side.
    channels: Vec<(String, f64)>,
    speeds: Vec<f64>,
    settings: &'a CalibrationSettings,
    index: Index,
    wheel_u: Vec<f64>,
    scale_u: f64,
}

fn side_index(s: Side) -> usize {
    match s {
        Side::Left => 0,
        Side::Right => 1,
    }
}

impl<'a> Problem<'a> {
    fn params(&self, st: &State) -> (BasisParams, Option<f64>) {
        let mut p = self.basis0.clone();
        for (j, m) in self.model_params.iter().enumerate() {
            m.apply(&self.basis0, &mut p, st.tuning[j]);
        }
        (p, self.cutoff0.map(|f| f * st.cutoff.exp()))
    }

    fn bank(&self, params: &BasisParams) -> Result<BasisBank, CalibrationError> {
        Ok(BasisBank::build_on(
            params,
            &self.points,
            self.speeds.clone(),
            &|_| {},
        )?)
    }

    /// Banks for several parameter sets, built in parallel.
    fn banks(&self, params: &[BasisParams]) -> Result<Vec<BasisBank>, CalibrationError> {
        let threads = std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
            .min(params.len())
            .max(1);
        let next = AtomicUsize::new(0);
        let out: Mutex<Vec<Option<Result<BasisBank, CalibrationError>>>> =
            Mutex::new((0..params.len()).map(|_| None).collect());
        std::thread::scope(|s| {
            for _ in 0..threads {
                s.spawn(|| loop {
                    let k = next.fetch_add(1, Ordering::Relaxed);
                    if k >= params.len() {
                        break;
                    }
                    let b = self.bank(&params[k]);
                    if let Ok(mut o) = out.lock() {
                        o[k] = Some(b);
                    }
                });
            }
        });
        out.into_inner()
            .unwrap_or_default()
            .into_iter()
            .map(|b| {
                b.unwrap_or(Err(CalibrationError::Setting {
                    field: "threads",
                    value: 0.0,
                    why: "a basis worker stopped",
                }))
            })
            .collect()
    }

    /// The columns of every pass with each axle moved `shifts[pass][axle]` metres ahead
    /// along its travel (the axle-position errors of the message).
    fn model(
        &self,
        bank: &BasisBank,
        cutoff: Option<f64>,
        shifts: &[Vec<f64>],
    ) -> Result<Model<'a>, CalibrationError> {
        let mut per_pass = Vec::with_capacity(self.passes.len());
        for ((rp, run), shift) in self.passes.iter().zip(&self.runs).zip(shifts) {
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
            let signals = point_signals(bank, rp.pass).map_err(err)?;
            let cols = columns(bank, &signals, &traj, cutoff).map_err(err)?;
            per_pass.push(block_means(signals, cols, run.q));
        }
        Ok(Model { per_pass })
    }

    fn channel(&self, point: &str) -> usize {
        self.channels
            .iter()
            .position(|(id, _)| id == point)
            .unwrap_or(0)
    }

    /// Σ_i N_i/N_f · column_i on the rows of (pass, point, side), without gain.
    fn load_sum(&self, st: &State, model: &Model, r: usize, p: usize, side: usize) -> Vec<f64> {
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

    /// The weighted strain residuals (pass, point, side, block in that order).
    fn strain_residual(&self, st: &State, model: &Model, weights: &[f64]) -> Vec<f64> {
        let mut out = Vec::new();
        for (r, (signals, _)) in model.per_pass.iter().enumerate() {
            for (p, s) in signals.iter().enumerate() {
                let c0 = 2 * self.channel(&s.point);
                for side in 0..2 {
                    let c = c0 + side;
                    let y = if side == 0 { &s.left } else { &s.right };
                    let m = self.load_sum(st, model, r, p, side);
                    let k = st.gains[c].exp();
                    let o = st.offsets[r][c];
                    for (yk, mk) in y.iter().zip(&m) {
                        out.push(weights[c] * (yk - k * mk - o));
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

    fn residual(&self, st: &State, model: &Model, weights: &[f64]) -> Vec<f64> {
        let mut r = self.strain_residual(st, model, weights);
        r.extend(self.prior_residual(st));
        r
    }

    /// Forward model at a state: bank, columns, residual.
    fn evaluate(
        &self,
        st: &State,
        weights: &[f64],
    ) -> Result<(BasisBank, Model<'a>, Vec<f64>), CalibrationError> {
        let (params, cutoff) = self.params(st);
        let bank = self.bank(&params)?;
        let model = self.model(&bank, cutoff, &st.shift)?;
        let r = self.residual(st, &model, weights);
        Ok((bank, model, r))
    }

    fn n_tuning(&self) -> usize {
        self.model_params.len()
    }

    /// The Jacobian of the residual at `st` (whose bank, model and residual are given).
    fn jacobian(
        &self,
        st: &State,
        bank: &BasisBank,
        model: &Model,
        r0: &[f64],
        weights: &[f64],
    ) -> Result<Mat<f64>, CalibrationError> {
        let rows = r0.len();
        let n = self.index.n;
        let mut j = Mat::<f64>::zeros(rows, n);
        let h = 1e-3;
        // Model parameters by forward differences.
        let cutoff = self.params(st).1;
        let variants: Vec<BasisParams> = (0..self.n_tuning())
            .map(|k| {
                let mut s = st.clone();
                s.tuning[k] += h;
                self.params(&s).0
            })
            .collect();
        let banks = self.banks(&variants)?;
        for (k, bank) in banks.iter().enumerate() {
            let mut s = st.clone();
            s.tuning[k] += h;
            let m = self.model(bank, cutoff, &st.shift)?;
            let rk = self.residual(&s, &m, weights);
            for row in 0..rows {
                j[(row, k)] = (rk[row] - r0[row]) / h;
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
                    for (b, mk) in m.iter().enumerate() {
                        j[(row + b, self.index.gain0 + c)] = -w * k * mk;
                        j[(row + b, self.index.offset0[r] + c)] = -w;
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

    fn unpack_step(&self, st: &State, d: &[f64]) -> State {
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

    /// What unknown `i` of the fit is, for a refusal.
    fn unknown(&self, i: usize) -> String {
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
            return format!(
                "pass {}'s offset of {}",
                self.passes[r].name,
                channel(i - ix.offset0[r])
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

    /// ln bounds of f_n / f_n,0: 0.5 Hz to 0.45 × the slowest channel's rate.
    fn cutoff_bounds(&self) -> (f64, f64) {
        let f0 = self.cutoff0.unwrap_or(1.0);
        let rate = self
            .passes
            .iter()
            .flat_map(|p| p.pass.channels.iter().map(|c| c.sample_rate_hz))
            .fold(f64::INFINITY, f64::min);
        ((0.5 / f0).ln().min(0.0), (0.45 * rate / f0).ln().max(0.0))
    }

    /// Levenberg–Marquardt from `st` with fixed weights.
    fn solve(
        &self,
        mut st: State,
        weights: &[f64],
        progress: &dyn Fn(&str),
    ) -> Result<Solution<'a>, CalibrationError> {
        let (mut bank, mut model, mut r) = self.evaluate(&st, weights)?;
        let mut cost = dot(&r, &r);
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
                    progress(&format!(
                        "  iteration {it}: cost {cost:.6e}, largest step {step:.2e}"
                    ));
                    break;
                }
                lambda *= 4.0;
            }
            if !accepted || change < self.settings.tolerance || step < 1e-6 {
                let j = self.jacobian(&st, &bank, &model, &r, weights)?;
                return Ok((st, bank, model, j, it));
            }
        }
        Err(CalibrationError::NoConvergence {
            iterations: self.settings.max_iterations,
            change,
            step,
        })
    }

    /// RMS of the strain residual per channel, µε (unweighted).
    fn channel_rms(&self, st: &State, model: &Model) -> Vec<f64> {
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

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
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
    // Points: every channel's point, in track order.
    let mut channels: Vec<(String, f64)> = Vec::new();
    for rp in passes {
        for c in &rp.pass.channels {
            if !channels.iter().any(|(id, _)| *id == c.point) {
                channels.push((c.point.clone(), c.position_m));
            }
        }
    }
    channels.sort_by(|a, b| a.1.total_cmp(&b.1));
    let points: Vec<f64> = channels.iter().map(|c| c.1).collect();
    let (p_lo, p_hi) = (
        points.first().copied().unwrap_or(0.0),
        points.last().copied().unwrap_or(0.0),
    );
    let mut runs = Vec::with_capacity(passes.len());
    for rp in passes {
        let msg = &rp.pass.train;
        if msg.axle_count() != rp.known.axles.len() {
            return Err(CalibrationError::AxleCount {
                pass: rp.name.clone(),
                recorded: msg.axle_count(),
                known: rp.known.axles.len(),
            });
        }
        // With the reference's geometry known, its distances replace the message's and
        // the train moves as one (one position unknown); else each axle has its own.
        let (msg_used, shift_map) = match &rp.known.axle_distances_m {
            Some(d) => {
                let mut m = msg.clone();
                m.axle_distances_m = d.clone();
                m.axle_times_ns = None;
                m.axle_speeds_mps = None;
                (std::borrow::Cow::Owned(m), vec![0; d.len()])
            }
            None => (
                std::borrow::Cow::Borrowed(msg),
                (0..msg.axle_count()).collect(),
            ),
        };
        let traj =
            trajectories(&msg_used, estimator.timing).map_err(|source| CalibrationError::Pass {
                pass: rp.name.clone(),
                source,
            })?;
        let span = (p_lo - basis.before, p_hi + basis.after);
        let known = rp
            .known
            .axles
            .iter()
            .map(|a| {
                let (l, r) = (a.left_kn * 1e3, a.right_kn * 1e3);
                // Track sides: a train running down has its left wheels on the right rail.
                match msg.direction {
                    Direction::Up => [l, r],
                    Direction::Down => [r, l],
                }
            })
            .collect();
        runs.push(Run {
            traj,
            shift_map,
            span,
            q: 1,
            known,
        });
    }
    let speeds = needed_speeds(basis, &runs, passes)?;
    // Block length as the estimator chooses it, from the fastest axle.
    for (run, rp) in runs.iter_mut().zip(passes) {
        let rate = rp
            .pass
            .channels
            .iter()
            .map(|c| c.sample_rate_hz)
            .fold(f64::INFINITY, f64::min);
        let v_max = run
            .traj
            .iter()
            .map(|tr| {
                let t = tr.time_past(0.5 * (p_lo + p_hi), 0.0).unwrap_or(tr.t_ref);
                tr.speed(t)
            })
            .fold(0.0, f64::max);
        run.q = block_len(estimator.block_travel_m, rate, v_max);
    }
    let fit_cutoff = settings.fit_cutoff && estimator.cutoff_hz.is_some();
    let n_ch = 2 * channels.len();
    // The Table 9 parameters, then the sleepers near the points.
    let mut model_params: Vec<ModelParam> =
        Tuning::ALL.iter().map(|&t| ModelParam::Tuning(t)).collect();
    if settings.local_sleepers_m > 0.0 {
        let l = basis.track.sleeper_spacing;
        let (a, b) = (
            ((p_lo - settings.local_sleepers_m) / l).ceil() as i64,
            ((p_hi + settings.local_sleepers_m) / l).floor() as i64,
        );
        for g in a..=b {
            let x = g as f64 * l;
            if points
                .iter()
                .any(|p| (p - x).abs() <= settings.local_sleepers_m + 1e-9)
            {
                model_params.push(ModelParam::Sleeper(x));
                if settings.local_damping {
                    model_params.push(ModelParam::SleeperDamping(x));
                }
            }
        }
    }
    let mut n = model_params.len();
    let cutoff_i = fit_cutoff.then(|| {
        n += 1;
        n - 1
    });
    let gain0 = n;
    n += n_ch;
    let mut offset0 = Vec::new();
    for _ in passes {
        offset0.push(n);
        n += n_ch;
    }
    let mut load0 = Vec::new();
    for rp in passes {
        load0.push(n);
        n += 2 * rp.known.axles.len();
    }
    let mut shift0 = Vec::new();
    for run in &runs {
        shift0.push(n);
        n += run.shift_map.iter().max().map_or(0, |m| m + 1);
    }
    let scale_u = passes
        .iter()
        .map(|p| p.known.scale_uncertainty)
        .fold(0.0, f64::max);
    let scale = (scale_u > 0.0).then(|| {
        n += 1;
        n - 1
    });
    let problem = Problem {
        passes,
        model_params,
        runs,
        basis0: basis.clone(),
        cutoff0: estimator.cutoff_hz,
        points,
        channels,
        speeds,
        settings,
        index: Index {
            cutoff: cutoff_i,
            gain0,
            offset0,
            load0,
            shift0,
            scale,
            n,
        },
        wheel_u: passes
            .iter()
            .map(|p| p.known.wheel_uncertainty.max(1e-6))
            .collect(),
        scale_u,
    };
    let start = State {
        tuning: vec![0.0; problem.model_params.len()],
        cutoff: 0.0,
        gains: vec![0.0; n_ch],
        offsets: vec![vec![0.0; n_ch]; passes.len()],
        eta: problem
            .runs
            .iter()
            .map(|r| vec![[0.0; 2]; r.known.len()])
            .collect(),
        scale: 0.0,
        shift: problem
            .runs
            .iter()
            .map(|r| vec![0.0; r.shift_map.iter().max().map_or(0, |m| m + 1)])
            .collect(),
    };
    progress(&format!(
        "{} reference pass(es), {} channels, basis at {} grid speed(s) {:.1}–{:.1} m/s",
        passes.len(),
        n_ch,
        problem.speeds.len(),
        problem.speeds[0],
        problem.speeds[problem.speeds.len() - 1]
    ));
    // Round 1 on a common weight; round 2 weighted by each channel's residual noise.
    let floor = settings.noise_floor_ue.max(1e-9);
    let w1 = vec![1.0 / floor; n_ch];
    let (st1, bank1, model1, j1, it1) = problem.solve(start.clone(), &w1, progress)?;
    let rms1 = problem.channel_rms(&st1, &model1);
    progress(&format!("round 1: {it1} iterations"));
    let w2: Vec<f64> = rms1.iter().map(|r| 1.0 / r.max(floor)).collect();
    // Round 2 only where the weights change (a channel noisier than the floor).
    let (st, bank1, model, j, it2) = if w2.iter().zip(&w1).all(|(a, b)| (a / b - 1.0).abs() < 0.05)
    {
        (st1, bank1, model1, j1, 0)
    } else {
        problem.solve(st1, &w2, progress)?
    };
    progress(&format!("round 2: {it2} iterations"));
    // Posterior covariance (JᵀJ)⁻¹ by Cholesky of the normal matrix.
    let jtj = j.transpose() * &j;
    let llt = jtj.llt(faer::Side::Lower).map_err(|_| {
        // Name the unknown the data says least about (an empty column of J, or the
        // smallest one relative to the largest).
        let norms: Vec<f64> = (0..n).map(|i| jtj[(i, i)].sqrt()).collect();
        let i = (0..n)
            .min_by(|&a, &b| norms[a].total_cmp(&norms[b]))
            .unwrap_or(0);
        CalibrationError::IllConditioned {
            parameter: problem.unknown(i),
            why: "is not determined by the reference passes (a singular information matrix)".into(),
        }
    })?;
    let cov = llt.solve(Mat::<f64>::identity(n, n));
    let var = |i: usize| cov[(i, i)].max(0.0);
    let (params, cutoff) = problem.params(&st);
    // Parameters.
    let sp = settings.prior_factor.ln();
    let mut fitted = Vec::new();
    let mut names = Vec::new();
    let mut idx = Vec::new();
    for (k, t) in problem.model_params.iter().enumerate() {
        let v = t.value(&params);
        let data_share = if t.has_prior() {
            (1.0 - var(k) / (sp * sp)).clamp(0.0, 1.0)
        } else {
            1.0
        };
        fitted.push(FittedParameter {
            key: t.key(),
            initial: t.value(basis),
            value: v,
            u: v * var(k).sqrt(),
            prior: t.has_prior(),
            data_share,
        });
        names.push(t.key());
        idx.push(k);
    }
    if let (Some(ci), Some(f)) = (cutoff_i, cutoff) {
        fitted.push(FittedParameter {
            key: "estimator.cutoff_hz".into(),
            initial: estimator.cutoff_hz.unwrap_or(f),
            value: f,
            u: f * var(ci).sqrt(),
            prior: false,
            data_share: 1.0,
        });
        names.push("estimator.cutoff_hz".into());
        idx.push(ci);
    }
    let mut gains = Vec::new();
    for (p, (id, _)) in problem.channels.iter().enumerate() {
        for side in Side::BOTH {
            let c = 2 * p + side_index(side);
            let k = st.gains[c].exp();
            gains.push(FittedGain {
                point: id.clone(),
                side,
                sensitivity: k,
                u: k * var(gain0 + c).sqrt(),
            });
            names.push(format!("{id}.{side}"));
            idx.push(gain0 + c);
        }
    }
    let correlation: Vec<Vec<f64>> = idx
        .iter()
        .map(|&a| {
            idx.iter()
                .map(|&b| cov[(a, b)] / (var(a) * var(b)).sqrt().max(f64::MIN_POSITIVE))
                .collect()
        })
        .collect();
    // Refusals: a bound reached, a parameter without prior not determined, two such
    // parameters not separable.
    let lb = settings.bound_factor.ln();
    for (k, t) in problem.model_params.iter().enumerate() {
        if st.tuning[k].abs() >= lb * (1.0 - 1e-6) {
            let bound = t.value(basis) * (st.tuning[k].signum() * lb).exp();
            return Err(CalibrationError::AtBound {
                parameter: t.key(),
                value: t.value(&params),
                bound,
            });
        }
    }
    if let (Some(_), Some(f)) = (cutoff_i, cutoff) {
        let (lo, hi) = problem.cutoff_bounds();
        if st.cutoff <= lo + 1e-6 || st.cutoff >= hi - 1e-6 {
            let f0 = estimator.cutoff_hz.unwrap_or(f);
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
    let gb = settings.gain_bound_factor.ln();
    for g in &gains {
        if g.sensitivity.ln().abs() >= gb * (1.0 - 1e-6) {
            return Err(CalibrationError::AtBound {
                parameter: format!("the gain of {}.{}", g.point, g.side),
                value: g.sensitivity,
                bound: (g.sensitivity.ln().signum() * gb).exp(),
            });
        }
        let rel = g.u / g.sensitivity;
        if rel > settings.max_gain_uncertainty {
            return Err(CalibrationError::IllConditioned {
                parameter: format!("the gain of {}.{}", g.point, g.side),
                why: format!(
                    "is not determined by the reference passes (standard uncertainty {:.2} %, \
                     limit {:.2} %)",
                    100.0 * rel,
                    100.0 * settings.max_gain_uncertainty
                ),
            });
        }
    }
    for f in fitted.iter().filter(|f| !f.prior) {
        let rel = f.u / f.value;
        if rel > settings.max_parameter_uncertainty {
            return Err(CalibrationError::IllConditioned {
                parameter: f.key.clone(),
                why: format!(
                    "is not determined by the reference passes (standard uncertainty {:.1} %, \
                     limit {:.1} %)",
                    100.0 * rel,
                    100.0 * settings.max_parameter_uncertainty
                ),
            });
        }
    }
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
    let rows: usize = model
        .per_pass
        .iter()
        .map(|(s, _)| 2 * s.iter().map(|p| p.len()).sum::<usize>())
        .sum();
    let w_ones = vec![1.0; n_ch];
    let strain = problem.strain_residual(&st, &model, &w_ones);
    let residual_rms_ue = (dot(&strain, &strain) / rows.max(1) as f64).sqrt();
    // Before and after, per pass: weigh with the estimator, and the known-load residual.
    let bank0 = problem.bank(basis)?;
    let model0 = problem.model(&bank0, estimator.cutoff_hz, &start.shift)?;
    let mut reports = Vec::new();
    let mut after_config = estimator.clone();
    after_config.cutoff_hz = cutoff;
    for (r, rp) in passes.iter().enumerate() {
        let err = |source| CalibrationError::Pass {
            pass: rp.name.clone(),
            source,
        };
        let corrected = apply_sensitivities(rp.pass, &gains);
        let before = estimate(&bank0, rp.pass, estimator).map_err(err)?;
        let after = estimate(&bank1, &corrected, &after_config).map_err(err)?;
        let max_err = |e: &super::PassEstimate| {
            e.axles
                .iter()
                .zip(&rp.known.axles)
                .map(|(a, k)| {
                    let truth = (k.left_kn + k.right_kn) * 1e3;
                    (2.0 * a.wheel_load_n - truth).abs() / truth
                })
                .fold(0.0, f64::max)
        };
        // Residual with the known loads: before with the configured model, the
        // sensitivities at 1 and offsets fitted as in the start state (zero), after
        // with the fit.
        let rms_of = |st: &State, m: &Model| {
            let res = problem.strain_residual(st, m, &w_ones);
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
        };
        let mut st0 = start.clone();
        st0.offsets = st.offsets.clone();
        reports.push(PassReport {
            name: rp.name.clone(),
            speed_mps: rp.pass.train.speed_mps,
            max_error_before: max_err(&before),
            max_error_after: max_err(&after),
            residual_rms_before_ue: rms_of(&st0, &model0),
            residual_rms_after_ue: rms_of(&st, &model),
        });
    }
    Ok(Calibration {
        basis: params,
        cutoff_hz: cutoff,
        parameters: fitted,
        gains,
        names,
        correlation,
        passes: reports,
        iterations: it1 + it2,
        residual_rms_ue,
    })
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
