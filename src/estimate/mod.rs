//! The WIM estimator of paper section 4: from the measured rail-foot strains and the
//! speed/axle message, every wheel and axle load.
//!
//! Data flow: [`basis`] holds the precomputed elementary functions; [`trajectory`] turns
//! the axle message into axle motions; [`assembly`] builds the sparse columns of A;
//! [`normal`] solves the banded normal equations; [`fit`] runs a method and reports
//! loads, uncertainties and fit quality; [`grouping`] groups axles into bogies and
//! vehicles; [`paper`] is the paper's dense least-squares solve, kept as the baseline;
//! [`crosscheck`] corrects the message's axle positions from the strain; [`axles`] finds
//! the axles in the strain alone, when there is no message, and [`detector`] checks a
//! message against them; [`calibrate`]
//! tunes the elementary model on a known train.

pub mod assembly;
pub mod axles;
pub mod basis;
pub mod calibrate;
pub mod chain;
pub mod crosscheck;
pub mod detector;
pub mod fit;
pub mod flat;
pub mod flat_map;
pub mod flat_scan;
pub mod grouping;
pub mod normal;
pub mod out_of_round;
pub mod paper;
pub mod pulse;
pub mod spike;
pub mod trajectory;
pub mod wheel_force;
pub mod zero;

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use fit::{estimate, estimate_with_fits, ChannelFit};

use crate::config::{ConfigError, Layers};
use crate::layout::LayoutSection;
use crate::pass::Side;
use basis::BasisError;
use trajectory::Timing;

#[derive(Debug, Error)]
pub enum EstimateError {
    #[error("the pass has no strain channels")]
    NoChannels,
    #[error("the pass has no {side} channel for measure point {point}")]
    MissingChannel { point: String, side: Side },
    #[error(
        "the left and right channels of measure point {point} differ in start time, rate or length"
    )]
    MisalignedChannels { point: String },
    #[error(
        "measure point {point} at {position} m is not in the basis bank (its points: {bank:?})"
    )]
    PointNotInBank {
        point: String,
        position: f64,
        bank: Vec<f64>,
    },
    #[error("sample {index} of channel {point}/{side} is not finite")]
    NonFinite {
        point: String,
        side: Side,
        index: usize,
    },
    #[error("the axle message has no axles")]
    NoAxles,
    #[error("axles from the strain: {why}")]
    AxleDetection { why: String },
    #[error("axle message field `{field}`: {why}")]
    AxleMessage { field: &'static str, why: String },
    #[error("axle {axle} stops before it reaches the measure points")]
    AxleStops { axle: usize },
    #[error(
        "axle {axle} passes the measure points at {speed:.3} m/s, outside the basis bank \
         ({min} to {max} m/s); rebuild the bank over a wider speed range"
    )]
    SpeedOutsideBank {
        axle: usize,
        speed: f64,
        min: f64,
        max: f64,
    },
    #[error(
        "too few samples: {samples} samples for {unknowns} unknowns (the recording must \
         cover every axle's passage of the measure points)"
    )]
    TooFewSamples { samples: usize, unknowns: usize },
    #[error("the least-squares problem is rank deficient: {what} is not determined by the signal")]
    RankDeficient { what: String },
    #[error("estimator setting `{field}` = {value} is invalid: {why}")]
    Setting {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error(transparent)]
    Basis(#[from] BasisError),
    #[error("the track's answer to a force pulse: {0}")]
    Pulse(#[source] crate::model::ModelError),
    #[error("the flat map: {why}")]
    FlatMap { why: String },
    /// A whole map, but of other settings than those asked for.
    #[error(
        "the flat map: {path}: it was built for another grid, track, reference wagon or map \
         version"
    )]
    FlatMapOfOtherSettings { path: String },
    /// A map written by another railwim, in another form (version 0: before the version
    /// was kept in the map).
    #[error(
        "the flat map: {path}: it is of map version {version}, and this railwim reads \
         version {}",
        flat_map::MAP_VERSION
    )]
    FlatMapOfAnotherVersion { path: String, version: u64 },
    /// A file that is no flat map of any version (not JSON, no spec and cells, not a
    /// regular file): perhaps another file named by mistake.
    #[error("the flat map: {path} is not a flat map ({why})")]
    NotAFlatMap { path: String, why: String },
}

/// Estimation method.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's unweighted least squares on the unfiltered basis, one speed, dense QR
    /// (Eq. 27). The reference baseline.
    Paper,
    /// The station's method: the basis through the measurement-chain filter, a strain
    /// offset per channel, per-axle timing, sparse banded solve.
    #[default]
    Default,
    /// The default method with per-channel noise weights estimated from a first fit's
    /// residuals (the paper's WLSO).
    Wlso,
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Paper => "paper",
            Method::Default => "default",
            Method::Wlso => "wlso",
        })
    }
}

/// Estimator configuration (the `[estimator]` table of the station configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimatorConfig {
    pub method: Method,
    /// Cut-off f_n of the measurement chain's 2nd-order Butterworth low-pass, Hz (Eq. 11),
    /// applied to the basis by the default and WLSO methods; None: the chain is not
    /// band-limited.
    pub cutoff_hz: Option<f64>,
    /// Axle timing for the default and WLSO methods (the paper method always uses one
    /// speed).
    pub timing: Timing,
    /// Fit an unknown strain offset per channel (default and WLSO methods).
    pub offsets: bool,
    /// The default and WLSO methods fit block means of the samples spanning at most this
    /// much travel at the fastest axle (10 cm: 5 samples at 20 m/s and 1 kHz), m; 0 fits
    /// every sample. The columns are filtered at the full rate first, so the model is
    /// exact; the information lost is the signal content above the blocks' bandwidth.
    pub block_travel_m: f64,
    /// Tikhonov weight on the load difference of axles closer than `tikhonov_gap_m`,
    /// relative to the mean diagonal of AᵀWA; 0 disables it.
    pub tikhonov: f64,
    pub tikhonov_gap_m: f64,
    /// Consecutive axles closer than this belong to one bogie, m.
    pub bogie_max_gap_m: f64,
    /// Known vehicle types, named when their axle spacings are met (see [`grouping`]).
    pub vehicle_types: Vec<grouping::VehicleType>,
    /// Tolerance on each axle spacing when vehicles are recognised, m.
    pub vehicle_spacing_tolerance_m: f64,
    /// A fit whose relative residual ‖r‖/‖b‖ exceeds this is flagged.
    pub max_relative_residual: f64,
    /// A stretch of 2 m of travel whose residual RMS exceeds this multiple of the
    /// median stretch (the noise floor) is flagged.
    pub max_local_residual_ratio: f64,
    /// Lowest noise floor assumed for that test, µε (a clean signal is never that quiet
    /// at a real station).
    pub residual_floor_ue: f64,
    /// An axle whose wheel load is below this is flagged (a phantom axle or a wrong
    /// axle message), N.
    pub min_wheel_load_n: f64,
    /// How each channel's zero may change over the pass (with `offsets`).
    pub drift: Drift,
    /// Correct each axle's position in the message from the strain signals.
    pub refine_positions: bool,
    /// Flag a pass whose strain and detector disagree on an axle by more than this, m.
    pub max_position_mismatch_m: f64,
    /// Standard uncertainty of the detector's axle positions, m: the prior of the
    /// correction.
    pub position_uncertainty_m: f64,
    /// How axles are found in the strain when there is no axle message to weigh on.
    pub detection: axles::DetectionConfig,
    /// How the axle message is checked against the strain ([`detector`]).
    pub detector: detector::DetectorCheck,
}

impl Default for EstimatorConfig {
    fn default() -> Self {
        EstimatorConfig {
            method: Method::Default,
            cutoff_hz: None,
            timing: Timing::PerAxle,
            offsets: true,
            block_travel_m: 0.1,
            tikhonov: 0.0,
            tikhonov_gap_m: 2.7,
            bogie_max_gap_m: 2.7,
            vehicle_types: Vec::new(),
            vehicle_spacing_tolerance_m: 0.05,
            max_relative_residual: 0.3,
            max_local_residual_ratio: 2.5,
            residual_floor_ue: 1.0,
            min_wheel_load_n: 5000.0,
            drift: Drift::Auto,
            refine_positions: true,
            max_position_mismatch_m: 0.05,
            position_uncertainty_m: 0.003,
            detection: axles::DetectionConfig::default(),
            detector: detector::DetectorCheck::default(),
        }
    }
}

/// The estimation part of a station configuration: the `[estimator]` and `[basis]`
/// tables (see `config/estimator.toml`, the commented default).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EstimationConfig {
    pub estimator: EstimatorConfig,
    pub basis: basis::BasisParams,
    pub wheel_forces: wheel_force::WheelForceSpec,
    pub flat_map: flat_map::FlatMapSpec,
    /// A station layout's channel calibration (µε = gain · (raw − zero) per point and
    /// side), applied to a recording's samples by point id: a station's recordings hold
    /// the raw samples. Absent: the samples are µε already.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub layout: Option<LayoutSection>,
    /// The record of a calibration fragment (`railwim calibrate`), when one is given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<calibrate::CalibrationRecord>,
}

impl EstimationConfig {
    /// The embedded default configuration file.
    pub const DEFAULT_TOML: &'static str = include_str!("../../config/estimator.toml");

    /// Parses a configuration file's text over the embedded default; errors name the
    /// origin and the key.
    pub fn from_toml_str(text: &str, origin: &str) -> Result<EstimationConfig, ConfigError> {
        Self::from_layers(&[(text, origin)])
    }

    /// Several files (text, origin), each laid over the ones before, table by table,
    /// over the embedded default (e.g. `config/estimator.toml` then a calibration
    /// fragment).
    pub fn from_layers(layers: &[(&str, &str)]) -> Result<EstimationConfig, ConfigError> {
        let mut l = Self::defaults()?;
        for (text, origin) in layers {
            l = l.text(text, origin)?;
        }
        l.build::<EstimationConfig>()?.checked()
    }

    /// The files at `paths`, each laid over the ones before, over the embedded default.
    pub fn load_files<P: AsRef<Path>>(paths: &[P]) -> Result<EstimationConfig, ConfigError> {
        Self::defaults()?
            .files(paths)?
            .build::<EstimationConfig>()?
            .checked()
    }

    /// The configuration, where its wheel-condition sections keep their own bounds.
    fn checked(self) -> Result<EstimationConfig, ConfigError> {
        wheel_sections(&self.wheel_forces, &self.flat_map).map_err(|(key, message)| {
            ConfigError::Invalid {
                what: "configuration",
                key,
                message,
            }
        })?;
        Ok(self)
    }

    fn defaults() -> Result<Layers, ConfigError> {
        Layers::new("configuration").embedded(Self::DEFAULT_TOML, "config/estimator.toml")
    }
}

/// Whether `[wheel_forces]` and `[flat_map]` keep their own bounds: else the key at fault
/// (`wheel_forces.smoothing`) and why. A station's configuration and the command line's
/// both check them here.
pub fn wheel_sections(
    wheel_forces: &wheel_force::WheelForceSpec,
    flat_map: &flat_map::FlatMapSpec,
) -> Result<(), (String, String)> {
    wheel_force::check(wheel_forces).map_err(|e| match e {
        EstimateError::Setting { field, value, why } => {
            (format!("wheel_forces.{field}"), format!("= {value} {why}"))
        }
        other => ("wheel_forces".to_string(), other.to_string()),
    })?;
    flat_map
        .check()
        .map_err(|(field, why)| (format!("flat_map.{field}"), why))
}

/// The estimate of one axle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct AxleEstimate {
    /// 1-based, in running order.
    pub axle: usize,
    /// The paper's N̂: mean of the left and right wheel loads, N.
    pub wheel_load_n: f64,
    /// Standard uncertainty of `wheel_load_n`, N.
    pub wheel_load_u_n: f64,
    /// Axle load 2·N̂, kN, and as a mass, t.
    pub axle_load_kn: f64,
    pub axle_mass_t: f64,
    /// Wheel loads from each rail fitted on its own, N, with standard uncertainties: the
    /// train's left and right wheels, facing its direction of travel (a train running
    /// `down` has its left wheels on the track's right rail).
    pub left_n: f64,
    pub left_u_n: f64,
    pub right_n: f64,
    pub right_u_n: f64,
    /// Speed as it passed the middle of the station, m/s.
    pub speed_mps: f64,
    /// Distance behind the first axle, m.
    pub distance_m: f64,
    /// 1-based bogie and vehicle, when they could be inferred.
    pub bogie: Option<usize>,
    pub vehicle: Option<usize>,
    /// Its arrival at each measure point as the strain saw it (with `refine_positions`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub arrivals: Vec<crosscheck::PointArrival>,
    /// Its speed through the measure points from those arrivals, m/s: the strain's own
    /// measure, independent of the wheel detector (two or more points).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub strain_speed_mps: Option<f64>,
    /// With axles found in the strain alone: how sure the detection is of it, in [0, 1].
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detection_confidence: Option<f64>,
}

/// Sums over one vehicle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VehicleEstimate {
    /// 1-based, in running order.
    pub vehicle: usize,
    /// 1-based first axle and axle count.
    pub first_axle: usize,
    pub axles: usize,
    /// Class, from the message's tag or a configured vehicle type.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub class: Option<String>,
    /// What gave the vehicle's extent: `tag`, `type` or `pattern`.
    #[serde(default)]
    pub source: grouping::VehicleSource,
    /// Gross: the sum of its axle loads, kN, and as a mass, t.
    pub load_kn: f64,
    pub mass_t: f64,
    pub left_kn: f64,
    pub right_kn: f64,
    /// Load per bogie (or free axle) in running order, kN.
    pub bogie_loads_kn: Vec<f64>,
}

/// Fit quality of the averaged (N̂) fit.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FitQuality {
    /// RMS of the residual, µε.
    pub residual_rms_ue: f64,
    /// ‖residual‖ / ‖signal‖.
    pub relative_residual: f64,
    /// 2-norm condition number of the column-scaled A.
    pub condition_number: f64,
    pub samples: usize,
    pub unknowns: usize,
    /// Fitted strain offset per measure point, µε (empty without offsets): the mean of
    /// its zero over the pass.
    pub offsets_ue: Vec<f64>,
    /// How far each measure point's fitted zero moved from the first row to the last, µε
    /// (empty when the zero is held constant; see [`Drift`]).
    #[serde(default)]
    pub zero_drift_ue: Vec<f64>,
    /// Each point's zero as Legendre coefficients over its rows (the estimator's own).
    #[serde(skip)]
    #[schemars(skip)]
    pub zeros: Vec<Vec<f64>>,
}

/// How each channel's zero (its strain offset) may change over a pass: the gauges' zero
/// drifts with the rail temperature, and a constant offset leaves that drift in the loads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Drift {
    /// A constant offset.
    None,
    /// Offset plus slope over the pass.
    Linear,
    /// Offset, slope and a quadratic term.
    Quadratic,
    /// Linear, and quadratic for passes of 20 s or more.
    #[default]
    Auto,
}

/// Why a result must not be trusted as it stands.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "flag", rename_all = "kebab-case")]
pub enum Flag {
    /// The signal is not explained by the axle message (wrong axle count, a sensor
    /// fault, a wrong basis).
    PoorFit { relative_residual: f64, limit: f64 },
    /// A stretch of the signal that the fit does not explain: a missing axle in the
    /// message, or a sensor fault. `time_s` is after the first axle's detector passage.
    LocalMisfit {
        point: String,
        time_s: f64,
        residual_rms_ue: f64,
        ratio: f64,
        limit: f64,
    },
    /// An axle load below the plausible minimum: a phantom axle in the message.
    ImplausibleLoad { axle: usize, wheel_load_n: f64 },
    /// The strain signals put an axle further from where the axle message does than
    /// `max_position_mismatch_m`: a wrong detector position, speed or axle list.
    DetectorMismatch {
        axle: usize,
        shift_m: f64,
        limit_m: f64,
    },
    /// Weighed on axles found in the strain alone: no axle message came (or the strain
    /// overruled it). `least_confidence` is the least sure axle's ([`axles`]).
    AxlesFromStrain { least_confidence: f64 },
    /// Two axles found in the strain closer than the chain resolves at that speed: they
    /// may be one, or hide a third.
    CloseAxles {
        axle: usize,
        gap_m: f64,
        resolution_m: f64,
    },
    /// The train slows towards a stop on the site (`speed_mps` at its slowest).
    Stopping { speed_mps: f64 },
    /// Fewer than half the measure points saw this axle where the others put it.
    PointsDisagree {
        axle: usize,
        seen: usize,
        points: usize,
    },
}

impl std::fmt::Display for Flag {
    /// The flag in words, for people (the logs and the station's pages).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Flag::PoorFit {
                relative_residual,
                limit,
            } => write!(
                f,
                "poor fit: the residual is {:.1} % of the signal (limit {:.1} %)",
                100.0 * relative_residual,
                100.0 * limit
            ),
            Flag::LocalMisfit {
                point,
                time_s,
                ratio,
                limit,
                ..
            } => write!(
                f,
                "the fit misses a stretch at point {point}, {time_s:.2} s after the first \
                 axle ({ratio:.1}× the residual elsewhere, limit {limit:.1}×)"
            ),
            Flag::ImplausibleLoad { axle, wheel_load_n } => write!(
                f,
                "axle {axle} carries an implausible {:.1} kN per wheel (a phantom axle?)",
                wheel_load_n / 1000.0
            ),
            Flag::DetectorMismatch {
                axle,
                shift_m,
                limit_m,
            } => write!(
                f,
                "the strain puts axle {axle} {:.0} mm from where the wheel detector does \
                 (limit {:.0} mm)",
                1000.0 * shift_m,
                1000.0 * limit_m
            ),
            Flag::AxlesFromStrain { least_confidence } => write!(
                f,
                "weighed on axles found in the strain alone (least confidence {least_confidence:.2})"
            ),
            Flag::CloseAxles {
                axle,
                gap_m,
                resolution_m,
            } => write!(
                f,
                "axles {axle} and {} are {gap_m:.2} m apart, under the strain's resolution of \
                 {resolution_m:.2} m",
                axle + 1
            ),
            Flag::Stopping { speed_mps } => {
                write!(f, "the train slows to {speed_mps:.2} m/s on the site")
            }
            Flag::PointsDisagree { axle, seen, points } => write!(
                f,
                "axle {axle} was seen at {seen} of {points} measure points only"
            ),
        }
    }
}

/// The result of weighing one pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct PassEstimate {
    pub method: Method,
    pub timing: Timing,
    pub cutoff_hz: Option<f64>,
    /// Speed in the axle message, m/s.
    pub speed_mps: f64,
    /// The train's acceleration through the site along its direction of travel, m/s²
    /// (negative: braking), as the timing fitted it over the axle passages (0 with
    /// `constant` timing, or with one axle on one detector).
    #[serde(default)]
    pub acceleration_mps2: f64,
    pub axle_count: usize,
    pub axles: Vec<AxleEstimate>,
    pub vehicles: Vec<VehicleEstimate>,
    pub train_load_kn: f64,
    pub train_mass_t: f64,
    pub fit: FitQuality,
    pub flags: Vec<Flag>,
    /// Each axle's position correction from the strain signals, m along its travel
    /// (positive: further ahead than the message said); empty when not refined.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub position_corrections_m: Vec<f64>,
    /// What the axles were weighed on: the axle `message`, or the `strain` alone.
    #[serde(default)]
    pub axle_source: AxleSource,
    /// Where the axle message disagreed with the strain (the pass then weighed on the
    /// strain's axles).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub detector_faults: Vec<detector::DetectorFault>,
    /// At a wheel-condition site: the local misfits of the weighing that a wheel's flat
    /// explains, taken out of `flags` (the static model cannot follow a flat's strike;
    /// the force history does, and the loads stand: [`fit::explain_misfits`]).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub impact_misfits: Vec<ImpactMisfit>,
    /// Every stretch of the weighing's residual over the local-misfit limit, the worst
    /// first (that one is the flag): what [`fit::explain_misfits`] weighs, not published.
    #[serde(skip)]
    #[schemars(skip)]
    pub misfits: Vec<Flag>,
}

/// A local misfit of the weighing (a [`Flag::LocalMisfit`]) that a wheel's flat explains:
/// one of the flat's strikes lands within the misfit's window, near its point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct ImpactMisfit {
    pub point: String,
    /// s after the first axle's detector passage, as the flag's.
    pub time_s: f64,
    pub residual_rms_ue: f64,
    pub ratio: f64,
    /// The flat wheel whose strike it is.
    pub axle: usize,
    pub side: crate::pass::Side,
}

/// Where a pass's axle list came from.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum AxleSource {
    /// The wheel detector's axle message.
    #[default]
    Message,
    /// The strain signals alone ([`axles`]).
    Strain,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shipped_configuration_is_the_default() {
        let parsed =
            EstimationConfig::from_toml_str(EstimationConfig::DEFAULT_TOML, "estimator.toml")
                .expect("parses");
        assert_eq!(parsed, EstimationConfig::default());
    }

    #[test]
    fn an_unknown_key_is_named() {
        let e = EstimationConfig::from_toml_str("[estimator]\nmethd = \"paper\"\n", "x.toml")
            .unwrap_err()
            .to_string();
        assert!(e.contains("methd") && e.contains("x.toml"), "{e}");
    }
}
