//! The station layout: where the measure points and the wheel detector are.
//!
//! Measure points sit on the rail foot between two sleepers (paper Eq. 4, Table 12);
//! each has a left and a right strain channel. The wheel detector is the reference
//! position of the speed/axle message.

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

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
