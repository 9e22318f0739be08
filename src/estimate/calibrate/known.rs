//! The known loads: the reference train's wheel loads (`known.toml`), their parsing and
//! validation, and their uncertainties (independent per wheel, common to the train), which
//! the fit takes as the priors of the true loads.

use serde::{Deserialize, Serialize};

use super::CalibrationError;
use crate::pass::PassRecording;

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
