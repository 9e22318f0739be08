//! The station configuration: one TOML file (`config/station.toml`, fully commented,
//! embedded as the default), with unknown keys rejected by name and environment
//! variables overriding any key.
//!
//! An override is `RAILWIM__<SECTION>__<KEY>=<value>`, the path in upper case with `__`
//! between its parts, e.g. `RAILWIM__HTTP__BIND=0.0.0.0:8080` or
//! `RAILWIM__ESTIMATOR__CUTOFF_HZ=25`. The value is read as a TOML value (a number, a
//! boolean, a quoted string or an array) and falls back to a plain string.

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::alarms::AlarmConfig;
use crate::estimate::basis::BasisParams;
use crate::estimate::calibrate::CalibrationRecord;
use crate::estimate::EstimatorConfig;
use crate::layout::{Layout, MeasurePoint};
use crate::pass::Side;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("cannot read station configuration {path}: {source}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("station configuration {origin}: {message}")]
    Parse { origin: String, message: String },
    #[error("environment variable {var}: {message}")]
    Env { var: String, message: String },
    #[error("station configuration: `{key}` {message}")]
    Invalid { key: String, message: String },
}

/// The whole station configuration.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationConfig {
    pub station: StationSection,
    pub zenoh: ZenohSection,
    pub layout: LayoutSection,
    pub estimator: EstimatorConfig,
    pub basis: BasisParams,
    pub alarms: AlarmConfig,
    pub passes: PassSection,
    pub data: DataSection,
    pub http: HttpSection,
    pub demo: DemoSection,
    pub drift: super::drift::DriftConfig,
    /// What `railwim calibrate` fitted, when and on which passes (present in the
    /// fragment it writes; the fitted values themselves are in their own sections).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationRecord>,
}

/// The built-in traffic generator of `railwim serve --demo`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DemoSection {
    /// Time from one demo train's end to the next one's start, s.
    pub interval_s: f64,
    /// Seed of the demo's measurement noise.
    pub seed: u64,
    /// Samples per published strain batch.
    pub batch_samples: usize,
}

impl Default for DemoSection {
    fn default() -> Self {
        DemoSection {
            interval_s: 20.0,
            seed: 1,
            batch_samples: 100,
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StationSection {
    /// Station identifier, used in every Zenoh key (`wim/<id>/...`).
    pub id: String,
    /// Period of the `wim/<id>/status` message, s.
    pub status_period_s: f64,
    /// Longest pass the station buffers (a long freight train at low speed), s.
    pub max_pass_s: f64,
    /// Bound on a graceful shutdown (closing open passes, draining results), s.
    pub shutdown_timeout_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ZenohSection {
    /// "peer" or "client".
    pub mode: String,
    pub listen: Vec<String>,
    pub connect: Vec<String>,
    pub multicast_scouting: bool,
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

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LayoutSection {
    /// Track position of the wheel detector, m.
    pub detector_position: f64,
    /// Sample rate of the strain channels, Hz.
    pub sample_rate_hz: f64,
    pub points: Vec<PointConfig>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PassSection {
    /// Samples kept before a pass opens, s.
    pub pre_trigger_s: f64,
    /// A pass closes when its last axle is this far past the last measure point, m.
    pub close_margin_m: f64,
    /// A strain-triggered pass waits this long for its axle message, s, and is then kept
    /// and flagged.
    pub message_wait_s: f64,
    /// Strain above this (µε, after zeroing) opens a pass without an axle message.
    pub trigger_ue: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DataSection {
    /// Directory of the store, recordings and basis bank.
    pub dir: String,
    /// Recordings older than this are deleted, days (0: keep).
    pub retention_days: f64,
    /// Recordings beyond this total size are deleted oldest first, bytes (0: no limit).
    pub max_recording_bytes: u64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSection {
    pub bind: String,
}

impl Default for StationSection {
    fn default() -> Self {
        StationSection {
            id: "demo".into(),
            status_period_s: 5.0,
            max_pass_s: 600.0,
            shutdown_timeout_s: 10.0,
        }
    }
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

impl Default for PassSection {
    fn default() -> Self {
        PassSection {
            pre_trigger_s: 2.0,
            close_margin_m: 2.0,
            message_wait_s: 10.0,
            trigger_ue: 20.0,
        }
    }
}

impl Default for DataSection {
    fn default() -> Self {
        DataSection {
            dir: "data".into(),
            retention_days: 90.0,
            max_recording_bytes: 20_000_000_000,
        }
    }
}

impl Default for HttpSection {
    fn default() -> Self {
        HttpSection {
            bind: "127.0.0.1:8080".into(),
        }
    }
}

impl Default for StationConfig {
    fn default() -> Self {
        StationConfig {
            station: StationSection::default(),
            zenoh: ZenohSection::default(),
            layout: LayoutSection::default(),
            estimator: EstimatorConfig {
                cutoff_hz: Some(20.0),
                ..EstimatorConfig::default()
            },
            basis: BasisParams::default(),
            alarms: AlarmConfig::default(),
            passes: PassSection::default(),
            data: DataSection::default(),
            http: HttpSection::default(),
            demo: DemoSection::default(),
            drift: super::drift::DriftConfig::default(),
            calibration: None,
        }
    }
}

/// Overlays `over` on `base`: tables merge key by key, anything else replaces.
pub fn merge_tables(base: &mut toml::Table, over: toml::Table) {
    merge(base, over)
}

fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

/// Prefix of the environment overrides.
pub const ENV_PREFIX: &str = "RAILWIM__";

impl StationConfig {
    /// The embedded default configuration file.
    pub const DEFAULT_TOML: &'static str = include_str!("../../config/station.toml");

    /// Reads `path` (or the embedded default), applies the overrides in `env` and
    /// validates the result.
    pub fn load(
        path: Option<&Path>,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<StationConfig, ConfigError> {
        Self::load_files(path.as_slice(), env)
    }

    /// Reads `paths` in order, each laid over the ones before (e.g. the station file,
    /// then the fragment `railwim calibrate` wrote), over the embedded default; then the
    /// overrides in `env`, then validation.
    pub fn load_files<P: AsRef<Path>>(
        paths: &[P],
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<StationConfig, ConfigError> {
        let mut layers = Vec::with_capacity(paths.len());
        for p in paths {
            let p = p.as_ref();
            let text = std::fs::read_to_string(p).map_err(|source| ConfigError::Read {
                path: p.display().to_string(),
                source,
            })?;
            layers.push((text, p.display().to_string()));
        }
        let layers: Vec<(&str, &str)> = layers
            .iter()
            .map(|(t, o)| (t.as_str(), o.as_str()))
            .collect();
        Self::from_layers(&layers, env)
    }

    /// Parses configuration text, applies the environment overrides and validates.
    pub fn from_toml_str(
        text: &str,
        origin: &str,
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<StationConfig, ConfigError> {
        Self::from_layers(&[(text, origin)], env)
    }

    /// [`StationConfig::from_toml_str`] for several files (text, origin), later over earlier.
    pub fn from_layers(
        layers: &[(&str, &str)],
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<StationConfig, ConfigError> {
        // Every key missing from the files takes the embedded default's value (tables
        // merge key by key, arrays and values replace), so that "defaults to the value
        // shown" holds for every key of config/station.toml.
        let mut value: toml::Table =
            toml::from_str(Self::DEFAULT_TOML).expect("the embedded configuration parses");
        for (text, origin) in layers {
            let given: toml::Table = toml::from_str(text).map_err(|e| ConfigError::Parse {
                origin: origin.to_string(),
                message: e.to_string(),
            })?;
            merge(&mut value, given);
        }
        let origin = if layers.is_empty() {
            "(embedded default)".to_string()
        } else {
            layers
                .iter()
                .map(|(_, o)| *o)
                .collect::<Vec<_>>()
                .join(" + ")
        };
        let origin = origin.as_str();
        let mut applied: Vec<String> = Vec::new();
        for (var, raw) in env {
            let Some(path) = var.strip_prefix(ENV_PREFIX) else {
                continue;
            };
            applied.push(var.clone());
            let keys: Vec<String> = path.split("__").map(|k| k.to_ascii_lowercase()).collect();
            if keys.iter().any(|k| k.is_empty()) {
                return Err(ConfigError::Env {
                    var,
                    message: "has an empty key".into(),
                });
            }
            let parsed = parse_value(&raw);
            set_path(&mut value, &keys, parsed).map_err(|message| ConfigError::Env {
                var: var.clone(),
                message,
            })?;
        }
        let config: StationConfig =
            toml::Value::Table(value)
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse {
                    origin: if applied.is_empty() {
                        origin.to_string()
                    } else {
                        format!("{origin} with {}", applied.join(", "))
                    },
                    message: e.to_string(),
                })?;
        config.validate()?;
        Ok(config)
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            key: key.into(),
            message,
        };
        let id = &self.station.id;
        if id.is_empty()
            || !id
                .chars()
                .all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
        {
            return Err(invalid(
                "station.id",
                format!("= {id:?} must be non-empty ASCII letters, digits, '-' or '_'"),
            ));
        }
        if !matches!(self.zenoh.mode.as_str(), "peer" | "client") {
            return Err(invalid(
                "zenoh.mode",
                format!("= {:?} must be \"peer\" or \"client\"", self.zenoh.mode),
            ));
        }
        let rate = self.layout.sample_rate_hz;
        if !(rate.is_finite() && rate > 0.0) {
            return Err(invalid(
                "layout.sample_rate_hz",
                format!("= {rate} must be positive"),
            ));
        }
        if let Some(fc) = self.estimator.cutoff_hz {
            if !(fc > 0.0 && fc < 0.5 * rate) {
                return Err(invalid(
                    "estimator.cutoff_hz",
                    format!("= {fc} must lie between 0 and half the sample rate ({rate} Hz)"),
                ));
            }
        }
        self.layout()
            .map_err(|e| invalid("layout.points", e.to_string()))?;
        let mut keys: Vec<String> = Vec::new();
        for p in &self.layout.points {
            for side in Side::BOTH {
                let cal = match side {
                    Side::Left => p.left,
                    Side::Right => p.right,
                };
                if !(cal.gain.is_finite() && cal.gain != 0.0 && cal.zero.is_finite()) {
                    return Err(invalid(
                        &format!("layout.points.{}.{side}", p.id),
                        format!(
                            "gain {} and zero {} must be finite, gain non-zero",
                            cal.gain, cal.zero
                        ),
                    ));
                }
                let key = self.channel_key(p, side);
                if keys.contains(&key) {
                    return Err(invalid(
                        &format!("layout.points.{}.{side}_key", p.id),
                        format!("= {key:?} is used by two channels"),
                    ));
                }
                keys.push(key);
            }
        }
        for (key, v) in [
            ("passes.pre_trigger_s", self.passes.pre_trigger_s),
            ("passes.close_margin_m", self.passes.close_margin_m),
            ("passes.message_wait_s", self.passes.message_wait_s),
            ("passes.trigger_ue", self.passes.trigger_ue),
            ("station.status_period_s", self.station.status_period_s),
            ("station.max_pass_s", self.station.max_pass_s),
            (
                "station.shutdown_timeout_s",
                self.station.shutdown_timeout_s,
            ),
            ("demo.interval_s", self.demo.interval_s),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, format!("= {v} must be positive")));
            }
        }
        self.drift
            .validate()
            .map_err(|(key, message)| invalid(&key, message))?;
        if self.http.bind.parse::<std::net::SocketAddr>().is_err() {
            return Err(invalid(
                "http.bind",
                format!("= {:?} is not an address:port", self.http.bind),
            ));
        }
        Ok(())
    }

    /// Every strain channel as (Zenoh key, point id, side), each point's left then right:
    /// the order of the pass assembler's channels.
    pub fn channels(&self) -> Vec<(String, String, Side)> {
        self.layout
            .points
            .iter()
            .flat_map(|p| Side::BOTH.map(|s| (self.channel_key(p, s), p.id.clone(), s)))
            .collect()
    }

    /// The Zenoh key of a channel.
    pub fn channel_key(&self, p: &PointConfig, side: Side) -> String {
        let given = match side {
            Side::Left => &p.left_key,
            Side::Right => &p.right_key,
        };
        given
            .clone()
            .unwrap_or_else(|| format!("wim/{}/strain/{}/{side}", self.station.id, p.id))
    }

    /// The station layout the estimator and simulator use.
    pub fn layout(&self) -> Result<Layout, crate::layout::LayoutError> {
        let layout = Layout {
            name: self.station.id.clone(),
            description: format!("station {}", self.station.id),
            detector_position: self.layout.detector_position,
            points: self
                .layout
                .points
                .iter()
                .map(|p| MeasurePoint {
                    id: p.id.clone(),
                    position: p.position,
                })
                .collect(),
        };
        layout.validate()?;
        Ok(layout)
    }
}

/// An override's value: a TOML number, boolean, quoted string or array when it parses
/// as one, a plain string otherwise (so `0.0.0.0:8080` stays an address, not a time).
fn parse_value(raw: &str) -> toml::Value {
    let wrapped = format!("v = {raw}");
    match toml::from_str::<toml::Table>(&wrapped).map(|mut t| t.remove("v")) {
        Ok(Some(
            v @ (toml::Value::Integer(_)
            | toml::Value::Float(_)
            | toml::Value::Boolean(_)
            | toml::Value::String(_)
            | toml::Value::Array(_)),
        )) => v,
        _ => toml::Value::String(raw.into()),
    }
}

/// Sets `keys` in `table`, creating intermediate tables.
fn set_path(table: &mut toml::Table, keys: &[String], value: toml::Value) -> Result<(), String> {
    let (last, parents) = keys.split_last().ok_or("names no key")?;
    let mut t = table;
    for (k, key) in parents.iter().enumerate() {
        let entry = t
            .entry(key.clone())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = entry
            .as_table_mut()
            .ok_or_else(|| format!("`{}` is not a table", keys[..=k].join(".")))?;
    }
    t.insert(last.clone(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(pairs: &[(&str, &str)]) -> Vec<(String, String)> {
        pairs
            .iter()
            .map(|(a, b)| (a.to_string(), b.to_string()))
            .collect()
    }

    #[test]
    fn the_shipped_file_is_the_default() {
        let c = StationConfig::load(None, env(&[])).unwrap();
        assert_eq!(c, StationConfig::default());
        assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7447"]);
        assert!(!c.zenoh.multicast_scouting);
        assert_eq!(
            c.channel_key(&c.layout.points[1], Side::Right),
            "wim/demo/strain/m2/right"
        );
    }

    #[test]
    fn unknown_keys_are_named() {
        let text = format!("{}\n[zenoh.extra]\nx = 1\n", StationConfig::DEFAULT_TOML);
        let e = StationConfig::from_toml_str(&text, "s.toml", env(&[])).unwrap_err();
        assert!(e.to_string().contains("extra"), "{e}");
        let e =
            StationConfig::from_toml_str("[http]\nbnd = \"x\"\n", "s.toml", env(&[])).unwrap_err();
        assert!(
            e.to_string().contains("bnd") && e.to_string().contains("s.toml"),
            "{e}"
        );
    }

    #[test]
    fn environment_variables_override_keys() {
        let c = StationConfig::from_toml_str(
            "",
            "empty",
            env(&[
                ("RAILWIM__HTTP__BIND", "0.0.0.0:9000"),
                ("RAILWIM__ESTIMATOR__CUTOFF_HZ", "25"),
                ("RAILWIM__STATION__ID", "gotthard-n"),
                ("RAILWIM__ZENOH__CONNECT", "[\"tcp/10.0.0.1:7447\"]"),
                ("PATH", "/usr/bin"),
            ]),
        )
        .unwrap();
        assert_eq!(c.http.bind, "0.0.0.0:9000");
        assert_eq!(c.estimator.cutoff_hz, Some(25.0));
        assert_eq!(c.zenoh.connect, vec!["tcp/10.0.0.1:7447"]);
        assert_eq!(
            c.channel_key(&c.layout.points[0], Side::Left),
            "wim/gotthard-n/strain/m1/left"
        );
        let e =
            StationConfig::from_toml_str("", "empty", env(&[("RAILWIM__HTTP__BIND", "nowhere")]))
                .unwrap_err();
        assert!(e.to_string().contains("http.bind"), "{e}");
        let e = StationConfig::from_toml_str("", "empty", env(&[("RAILWIM__HTTP__BIND__X", "1")]))
            .unwrap_err();
        assert!(e.to_string().contains("RAILWIM__HTTP__BIND__X"), "{e}");
    }

    #[test]
    fn a_partial_table_keeps_the_shown_defaults_of_its_other_keys() {
        let c = StationConfig::from_toml_str(
            "[estimator]\nmethod = \"wlso\"\n[passes]\ntrigger_ue = 30.0\n",
            "partial",
            env(&[]),
        )
        .unwrap();
        assert_eq!(
            c.estimator.cutoff_hz,
            Some(20.0),
            "not the offline tool's None"
        );
        assert_eq!(c.passes.trigger_ue, 30.0);
        assert_eq!(c.passes.close_margin_m, 2.0);
        assert_eq!(c.layout.points.len(), 2);
    }

    #[test]
    fn invalid_values_are_named() {
        for (text, key) in [
            ("[estimator]\ncutoff_hz = 600.0\n", "estimator.cutoff_hz"),
            ("[station]\nid = \"a/b\"\n", "station.id"),
            ("[zenoh]\nmode = \"router\"\n", "zenoh.mode"),
            (
                "[layout]\n[[layout.points]]\nid = \"m1\"\nposition = 1.0\n[[layout.points]]\nid = \"m1\"\nposition = 2.0\n",
                "layout.points",
            ),
            (
                "[layout]\n[[layout.points]]\nid = \"m1\"\nposition = 1.0\nleft_key = \"k\"\nright_key = \"k\"\n",
                "right_key",
            ),
            ("[passes]\nmessage_wait_s = 0.0\n", "passes.message_wait_s"),
        ] {
            let e = StationConfig::from_toml_str(text, "s.toml", env(&[])).unwrap_err();
            assert!(e.to_string().contains(key), "{text}: {e}");
        }
    }
}
