//! The pass: everything the station knows about one train passing the measure points.
//!
//! This is the in-memory form of the *pass recording format* (see `docs/formats.md`):
//! strain channels (one per measure point and rail side), the speed/axle message (the
//! paper's external inputs V, n, x_a), and, for simulated passes only, the ground truth.
//! The simulator produces it, the MCAP recorder writes it, `replay` and `estimate` read it.

use serde::{Deserialize, Serialize};

/// Rail side of a strain channel or a wheel.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    Hash,
    PartialOrd,
    Ord,
    Serialize,
    Deserialize,
    schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    Left,
    Right,
}

impl Side {
    pub const BOTH: [Side; 2] = [Side::Left, Side::Right];

    /// The other rail (or wheel).
    pub fn opposite(self) -> Side {
        match self {
            Side::Left => Side::Right,
            Side::Right => Side::Left,
        }
    }

    pub fn as_str(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

impl std::fmt::Display for Side {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// One contiguous record of rail-foot strain at one measure point on one rail.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StrainChannel {
    /// Measure point identifier, e.g. `m1`.
    pub point: String,
    /// Longitudinal position of the measure point along the track, m.
    pub position_m: f64,
    pub side: Side,
    /// Sample rate, Hz.
    pub sample_rate_hz: f64,
    /// Time of the first sample, ns since the Unix epoch.
    pub start_ns: u64,
    /// Rail-foot longitudinal strain, microstrain (µε), tension positive.
    pub samples: Vec<f64>,
}

impl StrainChannel {
    /// Time of sample `k`, ns since the Unix epoch.
    pub fn sample_time_ns(&self, k: usize) -> u64 {
        self.start_ns
            .saturating_add(((k as f64) * 1e9 / self.sample_rate_hz).round() as u64)
    }
}

/// Direction of travel relative to increasing track position.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Direction {
    /// Towards increasing track position (the measure points are passed in order m1, m2, ...).
    Up,
    /// Towards decreasing track position.
    Down,
}

impl Direction {
    /// The direction as the result, the store and the pages spell it.
    pub fn as_str(self) -> &'static str {
        match self {
            Direction::Up => "up",
            Direction::Down => "down",
        }
    }

    /// The direction `as_str` spells `s`, if any.
    pub fn parse(s: &str) -> Option<Direction> {
        [Direction::Up, Direction::Down]
            .into_iter()
            .find(|d| d.as_str() == s)
    }
}

/// The speed/axle message: what the wheel detectors tell the station about a train.
///
/// These are the paper's external inputs (V, n, x_a): the speed, the axle count and each
/// axle's distance behind the first axle, anchored in time by the instant at which the
/// first axle passes a reference position (the wheel detector).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct TrainMessage {
    /// Train identifier assigned by the station or the interlocking.
    pub train_id: String,
    /// Train speed measured at the reference position as the first axle passes, m/s
    /// (positive). Trains that change speed also carry `axle_speeds_mps`.
    pub speed_mps: f64,
    /// Direction of travel: `up` = towards increasing track position.
    pub direction: Direction,
    /// Track position of the reference point (wheel detector), m.
    pub reference_position_m: f64,
    /// Time at which the first axle passes the reference position, ns since the Unix epoch.
    pub first_axle_time_ns: u64,
    /// Distance of every axle behind the first one, m, in running order (first entry 0).
    pub axle_distances_m: Vec<f64>,
    /// Optional: time at which each axle passes the reference position, ns since the Unix
    /// epoch (for trains that accelerate or brake through the site).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axle_times_ns: Option<Vec<u64>>,
    /// Optional: each axle's speed at the reference position, m/s.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub axle_speeds_mps: Option<Vec<f64>>,
    /// Optional: vehicles the interlocking or an RFID reader identified, by class (a
    /// reference vehicle of the station's `[drift]` section is then recognised by name).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vehicles: Option<Vec<VehicleTag>>,
    /// Optional: further wheel detectors, each with every axle's passage time; the
    /// train's speed and acceleration are then fitted over all detectors and axles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detectors: Option<Vec<DetectorPassages>>,
}

/// The axles' passages of one more wheel detector.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DetectorPassages {
    /// Track position of the detector, m.
    pub position_m: f64,
    /// Time at which each axle passes it, ns since the Unix epoch, in running order.
    pub axle_times_ns: Vec<u64>,
}

/// A vehicle named in the axle message.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct VehicleTag {
    /// 1-based first axle of the vehicle in running order.
    pub first_axle: usize,
    /// Class or identity, e.g. "BR-193".
    pub class: String,
}

impl TrainMessage {
    pub fn axle_count(&self) -> usize {
        self.axle_distances_m.len()
    }
}

/// True static load of one axle, for simulated passes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct AxleTruth {
    /// Index of the vehicle in the consist, from the front, from 0.
    pub vehicle: usize,
    /// Static wheel load on the left rail, N.
    pub left_n: f64,
    /// Static wheel load on the right rail, N.
    pub right_n: f64,
    /// Position of the axle along the track at simulation time zero, m.
    pub initial_position_m: f64,
    /// Rolling radius of its wheels, m (recorded since tread defects came in).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_radius_m: Option<f64>,
    /// The tread defects of its wheels, as the train file gives them (`axle` counts
    /// within the vehicle, `side` is the train's); none for round wheels.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub defects: Vec<WheelDefects>,
}

impl AxleTruth {
    /// The paper's N_ij: the mean of the left and right wheel loads, N.
    pub fn mean_wheel_load_n(&self) -> f64 {
        0.5 * (self.left_n + self.right_n)
    }
}

// Tread defects: what a simulated wheel carries (the train file's `[[vehicles.defects]]`,
// the truth's `defects`); their profile is `model::tread`'s.

/// A flat's shape.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "lowercase")]
pub enum FlatShape {
    /// A chord of the tread circle, as a locked wheel grinds it.
    #[default]
    Fresh,
    /// The worn cosine dip of a flat rolled on.
    Rounded,
}

/// A wheel flat.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Flat {
    /// Length of the flat (its chord), m.
    pub length_m: f64,
    /// Depth at its middle, m. Default: the chord's sagitta R − √(R² − L²/4).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub depth_m: Option<f64>,
    #[serde(default)]
    pub shape: FlatShape,
    /// Length of a rounded flat's dip, m (default: `length_m`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rounded_length_m: Option<f64>,
    /// Angle from the contact point to the flat's middle at the start of the run, in the
    /// direction of rolling, degrees: the flat first meets the rail after R·angle of
    /// travel. Default 180 (the flat on top).
    #[serde(default = "half_turn")]
    pub angle_deg: f64,
}

fn half_turn() -> f64 {
    180.0
}

/// One harmonic of an out-of-round wheel's radius.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Harmonic {
    /// Order n: lobes around the wheel (1 eccentric, 2 oval, more: polygonal).
    pub order: u32,
    /// Amplitude A_n of the radius deviation, m.
    pub amplitude_m: f64,
    /// Phase φ_n, degrees: the radius deviates by A_n·cos(nθ + φ_n), θ the rotation from
    /// the start of the run.
    #[serde(default)]
    pub phase_deg: f64,
}

/// The defects on one wheel of a train description (`[[vehicles.defects]]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WheelDefects {
    /// Axle within its vehicle, from 1 at the front.
    pub axle: usize,
    /// The wheel's side, facing the direction of travel.
    pub side: Side,
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flats: Vec<Flat>,
    /// Out-of-roundness, one entry per harmonic.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub polygon: Vec<Harmonic>,
}

/// Ground truth of a simulated pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct GroundTruth {
    /// True static loads, one entry per axle in running order.
    pub axles: Vec<AxleTruth>,
    /// Time of simulation time zero, ns since the Unix epoch.
    pub t0_ns: u64,
    /// Train speed at time zero, m/s.
    pub speed_mps: f64,
    /// Constant longitudinal acceleration, m/s².
    pub acceleration_mps2: f64,
    /// Everything the model was run with (track, train, layout, settings, disturbances),
    /// free-form JSON, kept exactly.
    pub model: serde_json::Value,
    /// Every wheel's contact force over the pass, when simulated with them (by default
    /// when the train has tread defects).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_forces: Option<WheelForces>,
}

/// The true contact force of every wheel while it is near the measure points, sampled as
/// the strain is (sample 0 at the truth's `t0_ns`), before any measurement chain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct WheelForces {
    /// Hz.
    pub sample_rate_hz: f64,
    /// One per wheel: axle by axle in running order, left then right.
    pub wheels: Vec<WheelForce>,
}

/// One wheel's true contact force Q(t).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct WheelForce {
    /// Axle, from 1 at the front of the train.
    pub axle: usize,
    /// The train's side.
    pub side: Side,
    /// Static wheel load, N.
    pub static_n: f64,
    /// Index (at the truth's `sample_rate_hz` from `t0_ns`) of the first sample: the
    /// force is kept while the wheel is within 4 m of the measure points.
    pub first_sample: usize,
    /// Contact force, N, compression positive: each sample the mean over the sample
    /// period centred on it (a box prefilter before the sampling; 0 for a period the wheel
    /// flies throughout; sample 0, at t0, the static force).
    pub samples_n: Vec<f64>,
}

/// A complete pass, as recorded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PassRecording {
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    pub channels: Vec<StrainChannel>,
    pub train: TrainMessage,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub truth: Option<GroundTruth>,
}

impl PassRecording {
    /// The pass restricted to the channels of the measure points at `positions` (m).
    pub fn at_points(&self, positions: &[f64]) -> PassRecording {
        PassRecording {
            station: self.station.clone(),
            pass_id: self.pass_id.clone(),
            channels: self
                .channels
                .iter()
                .filter(|c| positions.iter().any(|x| (x - c.position_m).abs() < 1e-6))
                .cloned()
                .collect(),
            train: self.train.clone(),
            truth: self.truth.clone(),
        }
    }

    /// The channel of a measure point and side, if recorded.
    pub fn channel(&self, point: &str, side: Side) -> Option<&StrainChannel> {
        self.channels
            .iter()
            .find(|c| c.point == point && c.side == side)
    }
}
