//! The JSON payloads of a pass recording's topics: the serde types of `/pass`
//! ([`PassHeader`]), `/train` ([`TrainPayload`]), `/truth` ([`TruthPayload`]) and
//! `/strain/<point>/<side>` ([`StrainBatch`]), a station recording's `/fit/<point>/<side>`
//! ([`ChannelFitPayload`]), and how a [`PassRecording`] maps to them.
//!
//! The doc comments of these types are the descriptions in the JSON Schemas embedded in
//! every file (`schemars` derives the schemas from them, see `schema.rs`): they say what
//! each field holds and in which unit, as the file holds it.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{
    fit_topic, strain_topic, CHANNEL_FIT_SCHEMA_NAME, FORMAT_VERSION, PASS_HEADER_SCHEMA_NAME,
    STRAIN_BATCH_SCHEMA_NAME, TRAIN_SCHEMA_NAME, TRUTH_SCHEMA_NAME,
};
use crate::estimate::ChannelFit;
use crate::pass::{GroundTruth, PassRecording, Side, TrainMessage};

/// Header of a railwim pass recording (the `/pass` message): format version and the strain
/// channels the file must contain, in order.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = PASS_HEADER_SCHEMA_NAME)]
pub struct PassHeader {
    /// Format identifier and version (`FORMAT_VERSION`); a reader rejects any other value.
    #[schemars(extend("const" = FORMAT_VERSION))]
    pub format: String,
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    /// The strain channels in recording order (that of `PassRecording::channels`).
    pub channels: Vec<HeaderChannel>,
    /// Whether the file contains a `/truth` message.
    pub has_truth: bool,
}

/// One strain channel as listed in the `/pass` header.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct HeaderChannel {
    /// The channel's topic, `/strain/<point>/<side>`.
    pub topic: String,
    /// Measure point identifier, e.g. `m1`.
    pub point: String,
    /// Rail side.
    pub side: Side,
    /// Track position of the measure point, m.
    pub position_m: f64,
    /// Sample rate, Hz.
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub sample_rate_hz: f64,
    /// Time of the first sample, ns since the Unix epoch.
    pub start_ns: u64,
    /// Total number of samples over all batches.
    pub sample_count: u64,
    /// How many of them are `null`: missing (a gap, or a non-finite value on the live
    /// bus). Only station recordings have missing samples; absent means none.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub missing_samples: u64,
}

fn is_zero(v: &u64) -> bool {
    *v == 0
}

/// A batch of consecutive rail-foot strain samples of one channel (measure point and rail
/// side): a `/strain/<point>/<side>` message in the file, and a
/// `wim/<station>/strain/<point>/<side>` sample on the live bus.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = STRAIN_BATCH_SCHEMA_NAME)]
pub struct StrainBatch {
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    /// Measure point identifier, e.g. `m1`.
    pub point: String,
    /// Track position of the measure point, m.
    pub position_m: f64,
    /// Rail side.
    pub side: Side,
    /// Sample rate, Hz.
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub sample_rate_hz: f64,
    /// Time of the first sample of this batch, ns since the Unix epoch.
    pub start_ns: u64,
    /// Batch index within the channel, from 0, no gaps.
    pub seq: u64,
    /// Rail-foot longitudinal strain, microstrain (µε), tension positive; `null` for a
    /// missing sample (NaN in memory: a gap, or a non-finite value on the live bus), as
    /// many as the header's `missing_samples`.
    #[schemars(with = "Vec<Option<f64>>")]
    pub samples: Vec<f64>,
}

impl StrainBatch {
    /// The MCAP topic of this batch's channel.
    pub fn topic(&self) -> String {
        strain_topic(&self.point, self.side)
    }
}

/// One channel's fit in a station recording (a `/fit/<point>/<side>` message): the rows the
/// estimator fitted (the channel's strain after its gain and zero, averaged over blocks of
/// travel), the fitted model and the residual, for plotting: Foxglove's Plot panel draws
/// them against the row index (the shipped layout does).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = CHANNEL_FIT_SCHEMA_NAME)]
pub struct ChannelFitPayload {
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    /// Measure point identifier, e.g. `m1`.
    pub point: String,
    /// Rail side.
    pub side: Side,
    /// Time of row 0, ns since the Unix epoch; row k is at `start_ns + k · 10⁹ / rate_hz`.
    pub start_ns: u64,
    /// Rows per second, Hz.
    #[schemars(extend("exclusiveMinimum" = 0))]
    pub rate_hz: f64,
    /// The strain the estimator fitted, µε to 0.001 µε, one value per row (`null`: not
    /// finite).
    #[schemars(with = "Vec<Option<f32>>")]
    pub measured: Vec<f32>,
    /// The fitted model (the wheel loads' elementary functions and the channel's zero), µε.
    #[schemars(with = "Vec<Option<f32>>")]
    pub fitted: Vec<f32>,
    /// `measured − fitted` (before rounding), µε.
    #[schemars(with = "Vec<Option<f32>>")]
    pub residual: Vec<f32>,
}

impl ChannelFitPayload {
    /// The `/fit` message of `fit`, a channel of the pass `pass_id` whose first axle passed
    /// the detector at `first_axle_time_ns` (the fit's time origin).
    pub fn new(station: &str, pass_id: &str, first_axle_time_ns: u64, fit: &ChannelFit) -> Self {
        let start = first_axle_time_ns as i128 + (fit.start_s * 1e9).round() as i128;
        let single = |v: &[f64]| v.iter().map(|&x| to_nano_strain(x)).collect();
        ChannelFitPayload {
            station: station.to_string(),
            pass_id: pass_id.to_string(),
            point: fit.point.clone(),
            side: fit.side,
            start_ns: start.clamp(0, u64::MAX as i128) as u64,
            rate_hz: fit.rate_hz,
            measured: single(&fit.measured),
            fitted: single(&fit.fitted),
            residual: fit
                .measured
                .iter()
                .zip(&fit.fitted)
                .map(|(y, f)| to_nano_strain(y - f))
                .collect(),
        }
    }

    /// The MCAP topic of this fit: `/fit/<point>/<side>`.
    pub fn topic(&self) -> String {
        fit_topic(&self.point, self.side)
    }
}

/// A strain in µε rounded to 0.001 µε, far below a gauge's resolution and the noise, so
/// that the JSON holds a few digits, not the nine of an `f32`'s shortest form.
fn to_nano_strain(x: f64) -> f32 {
    ((x * 1e3).round() / 1e3) as f32
}

/// Speed/axle message from the wheel detectors (the `/train` message): speed, axle count
/// and axle distances, anchored in time at the reference position, plus the pass it
/// belongs to. A pass without an axle message has a placeholder with no axles and speed 0.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = TRAIN_SCHEMA_NAME)]
pub struct TrainPayload {
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    #[serde(flatten)]
    pub train: TrainMessage,
}

/// Ground truth of a simulated pass (the `/truth` message), plus the pass it belongs to.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[schemars(title = TRUTH_SCHEMA_NAME)]
pub struct TruthPayload {
    /// Station identifier.
    pub station: String,
    /// Pass identifier, unique at the station.
    pub pass_id: String,
    #[serde(flatten)]
    pub truth: GroundTruth,
}

/// What a strain message looks like on the way in: samples may be `null`.
#[derive(Deserialize)]
pub(super) struct StrainBatchIn {
    pub(super) station: String,
    pub(super) pass_id: String,
    pub(super) point: String,
    pub(super) position_m: f64,
    pub(super) side: Side,
    pub(super) sample_rate_hz: f64,
    pub(super) start_ns: u64,
    pub(super) seq: u64,
    pub(super) samples: Vec<Option<f64>>,
}

/// Time of sample `k` of a channel, ns since the Unix epoch, saturating instead of
/// overflowing (same rounding as
/// [`StrainChannel::sample_time_ns`](crate::pass::StrainChannel::sample_time_ns)).
fn offset_time_ns(start_ns: u64, k: usize, sample_rate_hz: f64) -> u64 {
    start_ns.saturating_add(((k as f64) * 1e9 / sample_rate_hz).round() as u64)
}

/// The strain messages of a pass, in recording order: by batch start time, ties in channel
/// order. Each channel is cut into batches of `batch_samples` samples (the last one may be
/// shorter; `0` is treated as 1); an empty channel has no batches.
pub fn strain_batches(pass: &PassRecording, batch_samples: usize) -> Vec<StrainBatch> {
    let size = batch_samples.max(1);
    let mut batches: Vec<StrainBatch> = Vec::new();
    for ch in &pass.channels {
        for (seq, chunk) in ch.samples.chunks(size).enumerate() {
            batches.push(StrainBatch {
                station: pass.station.clone(),
                pass_id: pass.pass_id.clone(),
                point: ch.point.clone(),
                position_m: ch.position_m,
                side: ch.side,
                sample_rate_hz: ch.sample_rate_hz,
                start_ns: offset_time_ns(ch.start_ns, seq * size, ch.sample_rate_hz),
                seq: seq as u64,
                samples: chunk.to_vec(),
            });
        }
    }
    // Stable: equal start times keep channel order, and seq order within a channel.
    batches.sort_by_key(|b| b.start_ns);
    batches
}

/// The `/train` payload of a pass.
pub fn train_payload(pass: &PassRecording) -> TrainPayload {
    TrainPayload {
        station: pass.station.clone(),
        pass_id: pass.pass_id.clone(),
        train: pass.train.clone(),
    }
}

/// The `/truth` payload of a pass, if it has ground truth.
pub fn truth_payload(pass: &PassRecording) -> Option<TruthPayload> {
    pass.truth.as_ref().map(|truth| TruthPayload {
        station: pass.station.clone(),
        pass_id: pass.pass_id.clone(),
        truth: truth.clone(),
    })
}

/// The `/pass` header of a pass.
pub fn pass_header(pass: &PassRecording) -> PassHeader {
    PassHeader {
        format: FORMAT_VERSION.to_string(),
        station: pass.station.clone(),
        pass_id: pass.pass_id.clone(),
        channels: pass
            .channels
            .iter()
            .map(|c| HeaderChannel {
                topic: strain_topic(&c.point, c.side),
                point: c.point.clone(),
                side: c.side,
                position_m: c.position_m,
                sample_rate_hz: c.sample_rate_hz,
                start_ns: c.start_ns,
                sample_count: c.samples.len() as u64,
                missing_samples: c.samples.iter().filter(|v| v.is_nan()).count() as u64,
            })
            .collect(),
        has_truth: pass.truth.is_some(),
    }
}
