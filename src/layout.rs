//! The station layout: where the measure points and the wheel detector are ([`Layout`],
//! the layout files of `fixtures/layouts/`), and a station's own `[layout]` section
//! ([`LayoutSection`]): the same geometry with each channel's Zenoh key, sample rate and
//! calibration.
//!
//! Measure points sit on the rail foot between two sleepers (paper Eq. 4, Table 12);
//! each has a left and a right strain channel. The wheel detector is the reference
//! position of the speed/axle message.

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::pass::Side;

#[derive(Debug, Error)]
pub enum LayoutError {
    #[error("cannot read layout file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("layout file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("layout `{layout}`: {message}")]
    Invalid { layout: String, message: String },
}

/// One measure point.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MeasurePoint {
    /// Identifier used in channel names and Zenoh keys, e.g. `m1`.
    pub id: String,
    /// Track position, m.
    pub position: f64,
}

/// A station layout file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Layout {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Track position of the wheel detector that anchors the axle message, m.
    pub detector_position: f64,
    pub points: Vec<MeasurePoint>,
    /// The measurement chain the layout is built for, if it names one: what `railwim
    /// simulate` samples and filters at unless told otherwise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chain: Option<ChainSpec>,
}

/// A site's measurement chain: its sample rate and its low-pass (a wheel-condition site
/// samples at 10–20 kHz behind a 1–2 kHz filter, where the paper's weighing chain has
/// 1 kHz and 20 Hz).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ChainSpec {
    /// Hz.
    pub sample_rate_hz: f64,
    /// Cut-off of the chain's second-order Butterworth low-pass (Eq. 11), Hz; none: no
    /// filter.
    #[serde(default)]
    pub cutoff_hz: Option<f64>,
}

impl Layout {
    pub fn from_toml_str(text: &str, origin: &str) -> Result<Layout, LayoutError> {
        let layout: Layout = toml::from_str(text).map_err(|e| LayoutError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        layout.validate()?;
        Ok(layout)
    }

    pub fn load(path: &Path) -> Result<Layout, LayoutError> {
        let text = std::fs::read_to_string(path).map_err(|source| LayoutError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    pub fn validate(&self) -> Result<(), LayoutError> {
        let invalid = |message: String| LayoutError::Invalid {
            layout: self.name.clone(),
            message,
        };
        if self.points.is_empty() {
            return Err(invalid("`points` is empty".into()));
        }
        if !self.detector_position.is_finite() {
            return Err(invalid(format!(
                "detector_position = {} must be finite",
                self.detector_position
            )));
        }
        if let Some(c) = &self.chain {
            if !(c.sample_rate_hz.is_finite() && c.sample_rate_hz > 0.0) {
                return Err(invalid(format!(
                    "chain.sample_rate_hz = {} must be positive",
                    c.sample_rate_hz
                )));
            }
            if let Some(fc) = c
                .cutoff_hz
                .filter(|&f| !(f > 0.0 && f < 0.5 * c.sample_rate_hz))
            {
                return Err(invalid(format!(
                    "chain.cutoff_hz = {fc} must lie between 0 and half the sample rate"
                )));
            }
        }
        for (k, p) in self.points.iter().enumerate() {
            if !p.position.is_finite() {
                return Err(invalid(format!(
                    "points[{k}].position = {} must be finite",
                    p.position
                )));
            }
            if p.id.is_empty()
                || !p
                    .id
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-')
            {
                return Err(invalid(format!(
                    "points[{k}].id = \"{}\" must be non-empty ASCII letters, digits, '_' or '-'",
                    p.id
                )));
            }
            if self.points[..k].iter().any(|q| q.id == p.id) {
                return Err(invalid(format!(
                    "points[{k}].id = \"{}\" is used twice",
                    p.id
                )));
            }
        }
        Ok(())
    }

    pub fn positions(&self) -> Vec<f64> {
        self.points.iter().map(|p| p.position).collect()
    }

    /// The first and last measure point positions.
    pub fn extent(&self) -> (f64, f64) {
        let p = self.positions();
        (
            p.iter().cloned().fold(f64::INFINITY, f64::min),
            p.iter().cloned().fold(f64::NEG_INFINITY, f64::max),
        )
    }
}

/// One strain channel's calibration: µε = gain · (raw − zero).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ChannelCalibration {
    pub gain: f64,
    pub zero: f64,
}

impl Default for ChannelCalibration {
    fn default() -> Self {
        ChannelCalibration {
            gain: 1.0,
            zero: 0.0,
        }
    }
}

/// One measure point of a station, with its two channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PointConfig {
    pub id: String,
    /// Track position, m.
    pub position: f64,
    /// Zenoh keys of the channels; default `wim/<station>/strain/<id>/<side>`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub left_key: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub right_key: Option<String>,
    #[serde(default)]
    pub left: ChannelCalibration,
    #[serde(default)]
    pub right: ChannelCalibration,
}

impl PointConfig {
    /// The calibration of this point's channel on `side`.
    pub fn calibration(&self, side: Side) -> ChannelCalibration {
        match side {
            Side::Left => self.left,
            Side::Right => self.right,
        }
    }
}

/// A station's `[layout]` section: the wheel detector, the channels' sample rate and
/// the measure points with their channels.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayoutSection {
    /// Track position of the wheel detector, m.
    pub detector_position: f64,
    /// Sample rate of the strain channels, Hz.
    pub sample_rate_hz: f64,
    pub points: Vec<PointConfig>,
}

impl Default for LayoutSection {
    fn default() -> Self {
        let point = |id: &str, position| PointConfig {
            id: id.into(),
            position,
            left_key: None,
            right_key: None,
            left: ChannelCalibration::default(),
            right: ChannelCalibration::default(),
        };
        LayoutSection {
            detector_position: 55.0,
            sample_rate_hz: 1000.0,
            points: vec![point("m1", 60.3), point("m2", 65.1)],
        }
    }
}

impl LayoutSection {
    /// Every strain channel of station `station` as (Zenoh key, point id, side), each
    /// point's left then right: the order of the pass assembler's channels.
    pub fn channels(&self, station: &str) -> Vec<(String, String, Side)> {
        self.points
            .iter()
            .flat_map(|p| Side::BOTH.map(|s| (self.channel_key(station, p, s), p.id.clone(), s)))
            .collect()
    }

    /// The Zenoh key of a channel of station `station`.
    pub fn channel_key(&self, station: &str, p: &PointConfig, side: Side) -> String {
        let given = match side {
            Side::Left => &p.left_key,
            Side::Right => &p.right_key,
        };
        given
            .clone()
            .unwrap_or_else(|| format!("wim/{station}/strain/{}/{side}", p.id))
    }

    /// The layout the estimator and simulator use, named after station `station`.
    pub fn layout(&self, station: &str) -> Result<Layout, LayoutError> {
        let layout = Layout {
            name: station.to_string(),
            description: format!("station {station}"),
            detector_position: self.detector_position,
            points: self
                .points
                .iter()
                .map(|p| MeasurePoint {
                    id: p.id.clone(),
                    position: p.position,
                })
                .collect(),
            chain: None,
        };
        layout.validate()?;
        Ok(layout)
    }

    /// Checks the section for station `station`: `(key, message)` of the first
    /// invalid value (the geometry, a channel's calibration, a key used twice).
    pub fn validate(&self, station: &str) -> Result<(), (String, String)> {
        let rate = self.sample_rate_hz;
        if !(rate.is_finite() && rate > 0.0) {
            return Err((
                "layout.sample_rate_hz".into(),
                format!("= {rate} must be positive"),
            ));
        }
        self.layout(station)
            .map_err(|e| ("layout.points".to_string(), e.to_string()))?;
        let mut keys: Vec<String> = Vec::new();
        for p in &self.points {
            for side in Side::BOTH {
                let cal = p.calibration(side);
                if !(cal.gain.is_finite() && cal.gain != 0.0 && cal.zero.is_finite()) {
                    return Err((
                        format!("layout.points.{}.{side}", p.id),
                        format!(
                            "gain {} and zero {} must be finite, gain non-zero",
                            cal.gain, cal.zero
                        ),
                    ));
                }
                let key = self.channel_key(station, p, side);
                if keys.contains(&key) {
                    return Err((
                        format!("layout.points.{}.{side}_key", p.id),
                        format!("= {key:?} is used by two channels"),
                    ));
                }
                keys.push(key);
            }
        }
        Ok(())
    }
}
