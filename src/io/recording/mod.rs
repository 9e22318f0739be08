//! The pass recording format: one MCAP file per pass (format `railwim.pass/1`).
//!
//! This module owns the on-disk form of a [`PassRecording`](crate::pass::PassRecording)
//! and the JSON payloads that go with it. It is split by concern:
//! - this file: the topic names, the constants of the format, the error type, and the
//!   re-exports that make up the public API (`crate::io::recording::X`);
//! - `schema`: the JSON Schemas embedded in every file ([`MessageSchema`]), generated
//!   from the payload types with `schemars`;
//! - `payload`: the message payload types ([`PassHeader`], [`TrainPayload`],
//!   [`TruthPayload`], [`StrainBatch`]) that the live publisher reuses, and how a pass
//!   maps to them;
//! - `write`: writing ([`write_pass`], [`write_pass_to`]);
//! - `read`: reading with full verification ([`read_pass`], [`read_pass_from_bytes`]).
//!
//! Topics, all `message_encoding = "json"` with `jsonschema` schemas:
//! - `/pass`: one header message (format version, station, pass id, channel list);
//! - `/train`: one speed/axle message;
//! - `/truth`: one ground-truth message, simulated passes only;
//! - `/strain/<point>/<side>`: the channel's samples in batches, `seq` 0, 1, 2, ...;
//! - `/result` and `/fit/<point>/<side>`: the station's result and each channel's fit,
//!   station recordings only; `/wheel_forces`: every wheel's force history, station
//!   recordings at a wheel-condition site.
//!
//! `foxglove` makes the Foxglove layout that opens a recording ready to read.
//!
//! The full specification is `docs/formats.md`; the schemas it refers to are the generated
//! copies in `docs/schemas/recording-*.schema.json` (`railwim schemas`).

use std::path::PathBuf;

use crate::pass::Side;

pub mod foxglove;
mod payload;
mod read;
mod schema;
mod write;

pub use payload::{
    pass_header, strain_batches, train_payload, truth_payload, ChannelFitPayload, HeaderChannel,
    PassHeader, StrainBatch, TrainPayload, TruthPayload,
};
pub use read::{read_pass, read_pass_from_bytes, read_result, read_wheel_forces};
pub use schema::{file_text as schema_file_text, MessageSchema};
pub use write::{write_pass, write_pass_to, write_pass_with_result, ResultMessage, WriteOptions};

/// Format identifier written in the `/pass` header; readers reject any other value.
pub const FORMAT_VERSION: &str = "railwim.pass/1";
/// Topic of the header message.
pub const PASS_TOPIC: &str = "/pass";
/// Topic of the speed/axle message.
pub const TRAIN_TOPIC: &str = "/train";
/// Topic of the ground-truth message (simulated passes only).
pub const TRUTH_TOPIC: &str = "/truth";
/// Topic of the station's result of the pass (station recordings only).
pub const RESULT_TOPIC: &str = "/result";
pub const RESULT_SCHEMA_NAME: &str = "railwim.PassResult";
/// Topic of every wheel's force history (station recordings at a wheel-condition site).
pub const WHEEL_FORCES_TOPIC: &str = "/wheel_forces";
pub const WHEEL_FORCES_SCHEMA_NAME: &str = "railwim.WheelForces";
/// Message encoding of every topic.
pub const MESSAGE_ENCODING: &str = "json";
/// Schema encoding of every schema.
pub const SCHEMA_ENCODING: &str = "jsonschema";
/// Unit of strain samples, as written in the strain channels' metadata.
pub const STRAIN_UNIT: &str = "microstrain";
/// Default number of samples per strain message.
pub const DEFAULT_BATCH_SAMPLES: usize = 100;

/// Schema names as stored in the MCAP schema records.
pub const PASS_HEADER_SCHEMA_NAME: &str = "railwim.PassHeader";
pub const TRAIN_SCHEMA_NAME: &str = "railwim.Train";
pub const TRUTH_SCHEMA_NAME: &str = "railwim.Truth";
pub const STRAIN_BATCH_SCHEMA_NAME: &str = "railwim.StrainBatch";
pub const CHANNEL_FIT_SCHEMA_NAME: &str = "railwim.ChannelFit";

/// The topic of a strain channel: `/strain/<point>/<side>`.
pub fn strain_topic(point: &str, side: Side) -> String {
    format!("/strain/{point}/{side}")
}

/// The topic of a channel's fit in a station recording: `/fit/<point>/<side>`.
pub fn fit_topic(point: &str, side: Side) -> String {
    format!("/fit/{point}/{side}")
}

/// Everything that can go wrong writing or reading a pass recording.
///
/// `file` is the path of the file (or `<memory>` / `<sink>` for the in-memory variants),
/// `topic` the MCAP topic and `field` the JSON field concerned.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum RecordingError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{file}: not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap { file: String },
    #[error("{file}: MCAP file is truncated (no end magic; was the writer finished?)")]
    Truncated { file: String },
    #[error("{file}: MCAP error: {source}")]
    Mcap {
        file: String,
        #[source]
        source: mcap::McapError,
    },
    #[error("{file}: no `/pass` header message: not a railwim pass recording")]
    MissingHeader { file: String },
    #[error(
        "{file}: topic /pass: unsupported format version {found:?} (this reader understands {expected:?})"
    )]
    UnsupportedVersion {
        file: String,
        found: String,
        expected: &'static str,
    },
    #[error("{file}: no `/train` message")]
    MissingTrain { file: String },
    #[error("{file}: the /pass header announces a `/truth` message but there is none")]
    MissingTruth { file: String },
    #[error("{file}: topic {topic} has {count} messages, expected exactly one")]
    DuplicateMessage {
        file: String,
        topic: String,
        count: usize,
    },
    #[error("{file}: topic {topic}: message encoding is {found:?}, expected \"json\"")]
    WrongEncoding {
        file: String,
        topic: String,
        found: String,
    },
    #[error("{file}: topic {topic}: malformed JSON: {source}")]
    MalformedJson {
        file: String,
        topic: String,
        #[source]
        source: serde_json::Error,
    },
    #[error("{file}: topic {topic}: field `{field}` is {found}, expected {expected}")]
    FieldMismatch {
        file: String,
        topic: String,
        field: String,
        found: String,
        expected: String,
    },
    #[error("{file}: topic {topic}: field `{field}` is invalid: {reason}")]
    InvalidField {
        file: String,
        topic: String,
        field: String,
        reason: String,
    },
    #[error("{file}: channel {topic}: non-contiguous batch at seq {seq}: {detail}")]
    NonContiguous {
        file: String,
        topic: String,
        seq: u64,
        detail: String,
    },
    #[error(
        "{file}: channel {topic}: batch seq {seq} has sample rate {found} Hz, but the channel's is {expected} Hz"
    )]
    SampleRateMismatch {
        file: String,
        topic: String,
        seq: u64,
        found: f64,
        expected: f64,
    },
    #[error(
        "{file}: channel {topic}: batch seq {seq}: sample {index} is null (NaN and infinities cannot be recorded)"
    )]
    NullSample {
        file: String,
        topic: String,
        seq: u64,
        /// Index of the sample within the batch.
        index: usize,
    },
    #[error(
        "{file}: channel {topic}: {found} samples in the batches, but the /pass header says {expected}"
    )]
    SampleCount {
        file: String,
        topic: String,
        found: u64,
        expected: u64,
    },
    #[error("{file}: topic {topic} is not listed in the /pass header")]
    UnlistedChannel { file: String, topic: String },
    #[error("cannot record this pass: topic {topic}: field `{field}`: {reason}")]
    InvalidPass {
        topic: String,
        field: String,
        reason: String,
    },
    #[error("invalid write options: {reason}")]
    InvalidOptions { reason: String },
    #[error("topic {topic}: cannot encode JSON: {source}")]
    Encode {
        topic: String,
        #[source]
        source: serde_json::Error,
    },
}
