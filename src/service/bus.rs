//! The station's Zenoh bus: the session built from the `[zenoh]` configuration, the key
//! expressions of one station, and the payloads that travel on them (JSON with the Zenoh
//! encoding `application/json`; see `docs/interfaces.md`).
//!
//! In: `wim/<station>/strain/<point>/<left|right>` ([`StrainBatchIn`]) and
//! `wim/<station>/train` ([`TrainIn`]). Out: `wim/<station>/pass`, `…/alarm`,
//! `…/status`, and the queryable `wim/<station>/passes/**`.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use thiserror::Error;
use zenoh::bytes::Encoding;
use zenoh::Session;

use crate::pass::{Side, TrainMessage};

#[derive(Debug, Error)]
pub enum BusError {
    #[error("zenoh configuration `{key}` = {value}: {message}")]
    Config {
        key: String,
        value: String,
        message: String,
    },
    #[error("zenoh: {0}")]
    Zenoh(String),
}

impl BusError {
    pub fn zenoh(e: impl std::fmt::Display) -> BusError {
        BusError::Zenoh(e.to_string())
    }
}

/// The key expressions of one station.
#[derive(Debug, Clone)]
pub struct Keys {
    pub station: String,
}

impl Keys {
    pub fn new(station: &str) -> Keys {
        Keys {
            station: station.into(),
        }
    }
    pub fn strain(&self, point: &str, side: Side) -> String {
        format!("wim/{}/strain/{point}/{side}", self.station)
    }
    pub fn train(&self) -> String {
        format!("wim/{}/train", self.station)
    }
    pub fn pass(&self) -> String {
        format!("wim/{}/pass", self.station)
    }
    pub fn alarm(&self) -> String {
        format!("wim/{}/alarm", self.station)
    }
    pub fn status(&self) -> String {
        format!("wim/{}/status", self.station)
    }
    /// `wim/<station>/passes`: the queryable answers `…/passes/**`, each reply on
    /// `…/passes/<pass_id>`.
    pub fn passes(&self) -> String {
        format!("wim/{}/passes", self.station)
    }
}

/// The `[zenoh]` section: the session's mode and endpoints.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSection {
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
}

impl Default for ZenohSection {
    fn default() -> Self {
        ZenohSection {
            mode: "peer".into(),
            listen: vec!["tcp/127.0.0.1:7447".into()],
            connect: Vec::new(),
            multicast_scouting: false,
        }
    }
}

/// The Zenoh configuration of a `[zenoh]` section.
pub fn zenoh_config(z: &ZenohSection) -> Result<zenoh::Config, BusError> {
    let mut c = zenoh::Config::default();
    let entries: [(&str, String); 4] = [
        ("mode", to_json(&z.mode)),
        ("listen/endpoints", to_json(&z.listen)),
        ("connect/endpoints", to_json(&z.connect)),
        ("scouting/multicast/enabled", to_json(&z.multicast_scouting)),
    ];
    for (key, value) in entries {
        c.insert_json5(key, &value).map_err(|e| BusError::Config {
            key: format!("zenoh/{key}"),
            value: value.clone(),
            message: e.to_string(),
        })?;
    }
    Ok(c)
}

/// A configuration value as JSON text (for `insert_json5`).
fn to_json<T: Serialize>(v: &T) -> String {
    serde_json::to_string(v).expect("configuration values serialise")
}

/// Opens a session on the configured endpoints.
pub async fn open(z: &ZenohSection) -> Result<Session, BusError> {
    zenoh::open(zenoh_config(z)?).await.map_err(BusError::zenoh)
}

/// The encoding of every railwim payload, with the payload's schema name.
pub fn json_encoding(schema: &str) -> Encoding {
    Encoding::APPLICATION_JSON.with_schema(schema)
}

/// Publishes `value` as JSON on `key`, blocking rather than dropping when the link is
/// congested (Zenoh's default drops): strain, results and alarms must all arrive.
pub async fn put_json<T: Serialize>(
    session: &Session,
    key: &str,
    schema: &str,
    value: &T,
) -> Result<(), BusError> {
    let bytes = serde_json::to_vec(value).map_err(BusError::zenoh)?;
    session
        .put(key, bytes)
        .encoding(json_encoding(schema))
        .congestion_control(zenoh::qos::CongestionControl::Block)
        .await
        .map_err(BusError::zenoh)
}

/// Why an input payload was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum PayloadError {
    #[error("encoding {0} is not application/json")]
    Encoding(String),
    #[error("{0}")]
    Malformed(String),
    #[error("{0}")]
    Mismatch(String),
}

/// Accepts `application/json` (any schema suffix) and `text/json`.
pub fn check_encoding(e: &Encoding) -> Result<(), PayloadError> {
    let text = e.to_string();
    let base = text.split(';').next().unwrap_or("");
    if base == "application/json" || base == "text/json" {
        Ok(())
    } else {
        Err(PayloadError::Encoding(text))
    }
}

/// A strain batch as it arrives on `wim/<station>/strain/<point>/<side>`: consecutive
/// samples of one channel. The fields a pass recording adds (`station`, `pass_id`,
/// `point`, `side`, `position_m`, `seq`) may be present and are then checked against
/// the key; an amplifier need only send the rate, the start time and the samples.
#[derive(Debug, Clone, Deserialize, JsonSchema)]
pub struct StrainBatchIn {
    #[serde(default)]
    pub station: Option<String>,
    #[serde(default)]
    pub pass_id: Option<String>,
    #[serde(default)]
    pub point: Option<String>,
    #[serde(default)]
    pub side: Option<Side>,
    /// Track position of the measure point, m (informative).
    #[serde(default)]
    pub position_m: Option<f64>,
    /// Sample rate, Hz: must be the station's.
    pub sample_rate_hz: f64,
    /// Time of the first sample, ns since the Unix epoch, on the channel's sample grid.
    pub start_ns: u64,
    /// Batch counter (informative).
    #[serde(default)]
    pub seq: Option<u64>,
    /// Rail-foot strain, µε, before the channel's gain and zero; `null` for a sample the
    /// amplifier could not take.
    pub samples: Vec<Option<f64>>,
}

/// Largest batch the station takes, samples.
pub const MAX_BATCH_SAMPLES: usize = 1 << 20;

/// A decoded strain batch: NaN for a missing sample.
#[derive(Debug, Clone, PartialEq)]
pub struct StrainIn {
    pub sample_rate_hz: f64,
    pub start_ns: u64,
    pub samples: Vec<f64>,
}

/// Decodes a strain payload for the channel `point`/`side` of `station`.
pub fn decode_strain(
    encoding: &Encoding,
    bytes: &[u8],
    station: &str,
    point: &str,
    side: Side,
) -> Result<StrainIn, PayloadError> {
    check_encoding(encoding)?;
    let b: StrainBatchIn =
        serde_json::from_slice(bytes).map_err(|e| PayloadError::Malformed(e.to_string()))?;
    if let Some(s) = &b.station {
        if s != station {
            return Err(PayloadError::Mismatch(format!(
                "station {s:?} on station {station:?}'s key"
            )));
        }
    }
    if b.point.as_deref().is_some_and(|p| p != point) || b.side.is_some_and(|s| s != side) {
        return Err(PayloadError::Mismatch(format!(
            "channel {}/{} on the key of {point}/{side}",
            b.point.as_deref().unwrap_or(point),
            b.side.unwrap_or(side)
        )));
    }
    if !(b.sample_rate_hz.is_finite() && b.sample_rate_hz > 0.0) {
        return Err(PayloadError::Malformed(format!(
            "sample_rate_hz = {} is not a positive rate",
            b.sample_rate_hz
        )));
    }
    if b.samples.is_empty() || b.samples.len() > MAX_BATCH_SAMPLES {
        return Err(PayloadError::Malformed(format!(
            "{} samples: a batch holds 1 to {MAX_BATCH_SAMPLES}",
            b.samples.len()
        )));
    }
    Ok(StrainIn {
        sample_rate_hz: b.sample_rate_hz,
        start_ns: b.start_ns,
        samples: b
            .samples
            .into_iter()
            .map(|v| v.unwrap_or(f64::NAN))
            .collect(),
    })
}

/// The speed/axle message as it arrives on `wim/<station>/train`: a [`TrainMessage`],
/// optionally with the `station` and `pass_id` a pass recording adds.
#[derive(Debug, Clone, Serialize, Deserialize, JsonSchema)]
pub struct TrainIn {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub station: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pass_id: Option<String>,
    #[serde(flatten)]
    pub train: TrainMessage,
}

/// Decodes an axle message for `station`.
pub fn decode_train(
    encoding: &Encoding,
    bytes: &[u8],
    station: &str,
) -> Result<TrainMessage, PayloadError> {
    check_encoding(encoding)?;
    let t: TrainIn =
        serde_json::from_slice(bytes).map_err(|e| PayloadError::Malformed(e.to_string()))?;
    if let Some(s) = &t.station {
        if s != station {
            return Err(PayloadError::Mismatch(format!(
                "station {s:?} on station {station:?}'s key"
            )));
        }
    }
    Ok(t.train)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_strain_batch_needs_only_rate_start_and_samples() {
        let b = decode_strain(
            &Encoding::APPLICATION_JSON,
            br#"{"sample_rate_hz": 1000.0, "start_ns": 5, "samples": [1.5, null, 2]}"#,
            "s",
            "m1",
            Side::Left,
        )
        .unwrap();
        assert_eq!(b.start_ns, 5);
        assert_eq!(b.samples[0], 1.5);
        assert!(b.samples[1].is_nan());
    }

    #[test]
    fn wrong_encodings_channels_and_json_are_refused() {
        let ok = br#"{"sample_rate_hz": 1000.0, "start_ns": 5, "samples": [1.0]}"#;
        let e = decode_strain(&Encoding::TEXT_PLAIN, ok, "s", "m1", Side::Left).unwrap_err();
        assert!(matches!(e, PayloadError::Encoding(_)), "{e}");
        let wrong =
            br#"{"point": "m2", "sample_rate_hz": 1000.0, "start_ns": 5, "samples": [1.0]}"#;
        let e =
            decode_strain(&Encoding::APPLICATION_JSON, wrong, "s", "m1", Side::Left).unwrap_err();
        assert!(matches!(e, PayloadError::Mismatch(_)), "{e}");
        let e =
            decode_strain(&Encoding::APPLICATION_JSON, b"{", "s", "m1", Side::Left).unwrap_err();
        assert!(matches!(e, PayloadError::Malformed(_)), "{e}");
        assert!(
            check_encoding(&json_encoding("railwim.StrainBatch")).is_ok(),
            "a schema suffix is fine"
        );
    }

    #[test]
    fn the_configuration_reaches_zenoh() {
        let z = ZenohSection::default();
        let c = zenoh_config(&z).unwrap();
        let listen = c.get_json("listen/endpoints").unwrap();
        assert!(listen.contains("tcp/127.0.0.1:7447"), "{listen}");
        let scouting = c.get_json("scouting/multicast/enabled").unwrap();
        assert_eq!(scouting, "false");
    }
}
