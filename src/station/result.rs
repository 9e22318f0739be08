//! The result of a pass as the station publishes, stores and serves it: one
//! [`PassResult`] per train pass, on `wim/<station>/pass`, in the store and at
//! `GET /passes/{id}`; one [`AlarmMessage`] per alarm on `wim/<station>/alarm`; and the
//! periodic [`StatusMessage`].

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::alarms::Alarm;
use super::passes::{PassFlag, Trigger};
use crate::estimate::PassEstimate;
use crate::pass::Direction;

/// Whether a pass's loads may be reported as a weighing.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum PassStatus {
    /// Weighed, with nothing flagged: the loads are the station's result.
    Weighed,
    /// Weighed, but the assembly or the estimator flagged something (a sensor fault, a
    /// poor fit, a missing channel). Following the metrological rule that a scale which
    /// detects a malfunction does not report a weight, its loads are diagnostic only.
    Flagged,
    /// Not weighed: no usable channel or train in the strain, or the estimator could not
    /// run. The raw pass is kept in its recording.
    NotWeighed,
}

impl PassStatus {
    pub fn as_str(self) -> &'static str {
        match self {
            PassStatus::Weighed => "weighed",
            PassStatus::Flagged => "flagged",
            PassStatus::NotWeighed => "not-weighed",
        }
    }

    pub fn parse(s: &str) -> Option<PassStatus> {
        [
            PassStatus::Weighed,
            PassStatus::Flagged,
            PassStatus::NotWeighed,
        ]
        .into_iter()
        .find(|v| v.as_str() == s)
    }
}

/// The full result of one pass (`wim/<station>/pass`, `GET /passes/{id}`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PassResult {
    pub station: String,
    /// `<station>-<n>`, n counting up over the station's life.
    pub pass_id: String,
    /// From the axle message, when one came.
    pub train_id: Option<String>,
    /// From the axle message, when one came: `up` towards increasing track position.
    #[serde(default)]
    pub direction: Option<Direction>,
    pub status: PassStatus,
    pub trigger: Trigger,
    /// The first axle's passage at the wheel detector, ns since the Unix epoch.
    pub first_axle_time_ns: Option<u64>,
    /// The recorded window, ns since the Unix epoch.
    pub window_start_ns: u64,
    pub window_end_ns: u64,
    /// When the pass closed, station clock, ns since the Unix epoch.
    pub closed_ns: u64,
    /// What pass assembly found wrong (missing samples, sensor faults, no axle message).
    pub assembly_flags: Vec<PassFlag>,
    /// Measure points left out of the fit because a channel of theirs was faulty.
    pub excluded_points: Vec<String>,
    /// The loads; absent when the pass was not weighed.
    pub estimate: Option<PassEstimate>,
    /// Why the pass was not weighed.
    pub not_weighed: Option<String>,
    pub alarms: Vec<Alarm>,
    /// Reference vehicles recognised in the train (`[drift]`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub references: Vec<crate::station::drift::Recognised>,
    /// The channels' tracked sensitivities this pass updated.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub drift: Vec<crate::station::drift::DriftUpdate>,
    /// Each wheel's dynamic force indicators, at a wheel-condition site
    /// (`[wheel_forces] enabled`); the force histories are at
    /// `GET /passes/{id}/wheel-forces`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_condition: Option<crate::station::wheels::WheelConditionReport>,
    /// File name of the pass recording under the recordings directory (served at
    /// `GET /passes/{id}/recording`), written just after the result goes out; absent when it
    /// could not be written, or once expired.
    pub recording: Option<String>,
}

/// One alarm (`wim/<station>/alarm`, `GET /alarms`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct AlarmMessage {
    pub station: String,
    pub pass_id: String,
    pub train_id: Option<String>,
    /// When the pass closed, ns since the Unix epoch.
    pub time_ns: u64,
    #[serde(flatten)]
    pub alarm: Alarm,
}

impl Alarm {
    /// The alarm's kind, as in its `alarm` field.
    pub fn kind(&self) -> &'static str {
        match self {
            Alarm::AxleOverload { .. } => "axle-overload",
            Alarm::WheelImbalance { .. } => "wheel-imbalance",
            Alarm::BogieImbalance { .. } => "bogie-imbalance",
            Alarm::VehicleOverMass { .. } => "vehicle-over-mass",
            Alarm::Unreliable { .. } => "unreliable",
            Alarm::SensorFault { .. } => "sensor-fault",
            Alarm::GainDrift { .. } => "gain-drift",
            Alarm::NotWeighed { .. } => "not-weighed",
            Alarm::DetectorFault { .. } => "detector-fault",
            Alarm::WheelImpact { .. } => "wheel-impact",
            Alarm::WheelDynamicRatio { .. } => "wheel-dynamic-ratio",
            Alarm::WheelFlat { .. } => "wheel-flat",
        }
    }
}

/// One channel in the status.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ChannelStatus {
    pub key: String,
    pub point: String,
    pub side: crate::pass::Side,
    /// Time just past the newest sample, ns since the Unix epoch.
    pub last_sample_ns: Option<u64>,
    /// When the station last received a batch, ns since the Unix epoch on its clock.
    #[serde(default)]
    pub last_received_ns: Option<u64>,
    /// Samples per second taken in over the last status period.
    pub rate_hz: f64,
    /// `ok`, `silent` (no batch received for 2 s, whatever times the batches carried) or
    /// `never` (no sample since start).
    pub health: String,
    pub samples_total: u64,
}

/// The station status (`wim/<station>/status` every `station.status_period_s`,
/// `GET /status`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StatusMessage {
    pub station: String,
    pub version: String,
    pub uptime_s: f64,
    /// Station clock, ns since the Unix epoch.
    pub time_ns: u64,
    pub zenoh: ZenohStatus,
    pub channels: Vec<ChannelStatus>,
    pub basis: BasisStatus,
    pub passes_total: u64,
    pub alarms_total: u64,
    pub open_passes: usize,
    pub demo: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ZenohStatus {
    pub zid: String,
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    /// Zenoh ids of the peers and routers this session is connected to.
    pub peers: Vec<String>,
    pub routers: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct BasisStatus {
    /// The bank's parameter hash, hex.
    pub hash: String,
    pub speed_min_mps: f64,
    pub speed_max_mps: f64,
    pub speeds: usize,
    pub points: usize,
    /// Where it came from: a file path, or "built at start".
    pub source: String,
}

/// File name of a pass's recording.
pub fn recording_file(pass_id: &str) -> String {
    format!("{pass_id}.mcap")
}

/// File name of a pass's plot (SVG), beside its recording.
pub fn plot_file(pass_id: &str) -> String {
    format!("{pass_id}.svg")
}
