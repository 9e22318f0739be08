//! The station configuration of `railwim serve`: `config/estimator.toml` (the
//! estimator's commented defaults) under `config/station.toml` (the station's, embedded
//! as its default), then the files given, then `RAILWIM__<SECTION>__<KEY>` overrides,
//! through the one loader of [`crate::config`]. Unknown keys are refused by name.
//!
//! Each section is defined beside the component it builds: `[layout]` in
//! [`crate::layout`], `[estimator]` and `[basis]` in [`crate::estimate`], `[passes]`,
//! `[alarms]` and `[drift]` in [`crate::station`], `[zenoh]` beside the service's bus;
//! this file holds the sections of the daemon's own tasks (`[station]`, `[data]`,
//! `[http]`, `[demo]`) and the whole.

use std::path::Path;

use serde::{Deserialize, Serialize};

pub use crate::config::ConfigError;
use crate::config::Layers;
use crate::estimate::basis::BasisParams;
use crate::estimate::calibrate::CalibrationRecord;
use crate::estimate::flat_map::FlatMapSpec;
use crate::estimate::wheel_force::WheelForceSpec;
use crate::estimate::{EstimationConfig, EstimatorConfig};
use crate::layout::{Layout, LayoutSection};
use crate::pass::Side;
use crate::station::alarms::AlarmConfig;
use crate::station::drift::DriftConfig;
use crate::station::passes::PassSection;
use crate::station::weigh::Weighing;

use super::bus::ZenohSection;

/// Names the station configuration in errors.
const WHAT: &str = "station configuration";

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
    pub drift: DriftConfig,
    pub wheel_forces: WheelForceSpec,
    pub flat_map: FlatMapSpec,
    /// What `railwim calibrate` fitted, when and on which passes (present in the
    /// fragment it writes; the fitted values themselves are in their own sections).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub calibration: Option<CalibrationRecord>,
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
    /// How far strain and axle times may run ahead of the station clock, s: clock
    /// offsets between the amplifiers, the detector and the station, and a replay at
    /// full speed running a pass ahead. Later input is refused (`clock`).
    pub max_clock_lead_s: f64,
}

impl Default for StationSection {
    fn default() -> Self {
        StationSection {
            id: "demo".into(),
            status_period_s: 5.0,
            max_pass_s: 600.0,
            shutdown_timeout_s: 10.0,
            max_clock_lead_s: 60.0,
        }
    }
}

/// The `[data]` section: where the store, recordings and bank live, and how long and how
/// much of the recordings is kept (the retention sweep).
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

impl Default for DataSection {
    fn default() -> Self {
        DataSection {
            dir: "data".into(),
            retention_days: 90.0,
            max_recording_bytes: 20_000_000_000,
        }
    }
}

/// The `[http]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct HttpSection {
    pub bind: String,
}

impl Default for HttpSection {
    fn default() -> Self {
        HttpSection {
            bind: "127.0.0.1:8080".into(),
        }
    }
}

/// The `[demo]` section: the built-in traffic generator of `railwim serve --demo`.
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
            drift: DriftConfig::default(),
            wheel_forces: WheelForceSpec::default(),
            flat_map: FlatMapSpec::default(),
            calibration: None,
        }
    }
}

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
    /// then the fragment `railwim calibrate` wrote), over the embedded defaults; then the
    /// overrides in `env`, then validation.
    pub fn load_files<P: AsRef<Path>>(
        paths: &[P],
        env: impl IntoIterator<Item = (String, String)>,
    ) -> Result<StationConfig, ConfigError> {
        Self::defaults()?
            .files(paths)?
            .env(env)?
            .build::<StationConfig>()?
            .validated()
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
        let mut l = Self::defaults()?;
        for (text, origin) in layers {
            l = l.text(text, origin)?;
        }
        l.env(env)?.build::<StationConfig>()?.validated()
    }

    /// The embedded defaults: the estimator's file, then the station's over it, so that
    /// every key missing from the files given takes the value these files show.
    fn defaults() -> Result<Layers, ConfigError> {
        Layers::new(WHAT)
            .embedded(EstimationConfig::DEFAULT_TOML, "config/estimator.toml")?
            .embedded(Self::DEFAULT_TOML, "config/station.toml")
    }

    fn validated(self) -> Result<StationConfig, ConfigError> {
        self.validate()?;
        Ok(self)
    }

    /// Whether each wheel alarm's levels can tell a wheel: a dynamic ratio of peak over
    /// static at 1 or below is met by every wheel, a flat longer than the flat map's
    /// longest is never measured (such a flat reads as the longest, `beyond_map`), and a
    /// force history's knots closer than the site's samples are no knots. Checked where the
    /// wheel forces are fitted.
    fn wheel_levels_can_fire(&self) -> Result<(), (&'static str, String)> {
        let (a, wf) = (&self.alarms, &self.wheel_forces);
        if !wf.enabled {
            return Ok(());
        }
        if a.dynamic_ratio_warning <= 1.0 {
            let why = format!(
                "= {} is met by every wheel (peak over static)",
                a.dynamic_ratio_warning
            );
            return Err(("alarms.dynamic_ratio_warning", why));
        }
        let longest = self.flat_map.lengths_mm.last().copied().unwrap_or(0.0);
        for (key, level) in [
            ("alarms.flat_length_warning_mm", a.flat_length_warning_mm),
            ("alarms.flat_length_alarm_mm", a.flat_length_alarm_mm),
        ] {
            if level >= longest {
                let why = format!(
                    "= {level} is not below the flat map's longest flat ({longest} mm), as which \
                     a longer one reads"
                );
                return Err((key, why));
            }
        }
        let rate = self.layout.sample_rate_hz;
        for (key, spacing) in [
            ("wheel_forces.knot_spacing_s", wf.knot_spacing_s),
            ("wheel_forces.spike_knot_spacing_s", wf.spike_knot_spacing_s),
        ] {
            if spacing * rate < 1.0 {
                let why =
                    format!("= {spacing} is shorter than the site's sample period (1/{rate} s)");
                return Err((key, why));
            }
        }
        Ok(())
    }

    fn validate(&self) -> Result<(), ConfigError> {
        let invalid = |key: &str, message: String| ConfigError::Invalid {
            what: WHAT,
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
        self.layout
            .validate(id)
            .map_err(|(key, message)| invalid(&key, message))?;
        let rate = self.layout.sample_rate_hz;
        if let Some(fc) = self.estimator.cutoff_hz {
            if !(fc > 0.0 && fc < 0.5 * rate) {
                return Err(invalid(
                    "estimator.cutoff_hz",
                    format!("= {fc} must lie between 0 and half the sample rate ({rate} Hz)"),
                ));
            }
        }
        for (key, v) in [
            ("passes.pre_trigger_s", self.passes.pre_trigger_s),
            ("passes.close_margin_m", self.passes.close_margin_m),
            ("passes.message_wait_s", self.passes.message_wait_s),
            ("passes.trigger_ue", self.passes.trigger_ue),
            ("station.status_period_s", self.station.status_period_s),
            ("station.max_pass_s", self.station.max_pass_s),
            ("station.max_clock_lead_s", self.station.max_clock_lead_s),
            (
                "station.shutdown_timeout_s",
                self.station.shutdown_timeout_s,
            ),
            ("demo.interval_s", self.demo.interval_s),
            (
                "alarms.wheel_impact_warning_kn",
                self.alarms.wheel_impact_warning_kn,
            ),
            (
                "alarms.wheel_impact_alarm_kn",
                self.alarms.wheel_impact_alarm_kn,
            ),
            (
                "alarms.dynamic_ratio_warning",
                self.alarms.dynamic_ratio_warning,
            ),
            (
                "alarms.dynamic_ratio_alarm",
                self.alarms.dynamic_ratio_alarm,
            ),
            (
                "alarms.flat_length_warning_mm",
                self.alarms.flat_length_warning_mm,
            ),
            (
                "alarms.flat_length_alarm_mm",
                self.alarms.flat_length_alarm_mm,
            ),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(invalid(key, format!("= {v} must be positive")));
            }
        }
        for (key, warning, alarm) in [
            (
                "alarms.wheel_impact_alarm_kn",
                self.alarms.wheel_impact_warning_kn,
                self.alarms.wheel_impact_alarm_kn,
            ),
            (
                "alarms.dynamic_ratio_alarm",
                self.alarms.dynamic_ratio_warning,
                self.alarms.dynamic_ratio_alarm,
            ),
            (
                "alarms.flat_length_alarm_mm",
                self.alarms.flat_length_warning_mm,
                self.alarms.flat_length_alarm_mm,
            ),
        ] {
            if alarm < warning {
                return Err(invalid(
                    key,
                    format!("= {alarm} is below its warning level {warning}"),
                ));
            }
        }
        crate::estimate::wheel_sections(&self.wheel_forces, &self.flat_map)
            .map_err(|(key, why)| invalid(&key, why))?;
        if self.wheel_forces.enabled {
            let (rate, cutoff) = (self.layout.sample_rate_hz, self.estimator.cutoff_hz);
            crate::estimate::wheel_force::assessable(rate, cutoff)
                .map_err(|why| invalid("wheel_forces.enabled", format!("= true, but {why}")))?;
        }
        self.wheel_levels_can_fire()
            .map_err(|(key, why)| invalid(key, why))?;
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
        self.layout.channels(&self.station.id)
    }

    /// The sections weighing one pass reads.
    pub fn weighing(&self) -> Weighing<'_> {
        Weighing {
            station: &self.station.id,
            layout: &self.layout,
            estimator: &self.estimator,
            alarms: &self.alarms,
            drift: &self.drift,
            wheel_forces: &self.wheel_forces,
        }
    }

    /// The station layout the estimator and simulator use.
    pub fn layout(&self) -> Result<Layout, crate::layout::LayoutError> {
        self.layout.layout(&self.station.id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::env;

    #[test]
    fn the_shipped_file_is_the_default() {
        let c = StationConfig::load(None, env(&[])).unwrap();
        assert_eq!(c, StationConfig::default());
        assert_eq!(c.zenoh.listen, vec!["tcp/127.0.0.1:7447"]);
        assert!(!c.zenoh.multicast_scouting);
        assert_eq!(
            c.layout
                .channel_key(&c.station.id, &c.layout.points[1], Side::Right),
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
            c.layout
                .channel_key(&c.station.id, &c.layout.points[0], Side::Left),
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
    fn a_wheel_condition_site_refuses_alarms_no_wheel_or_every_wheel_raises() {
        let site = include_str!("../../config/wheel-condition.toml");
        let ok = StationConfig::from_layers(&[(site, "wheel-condition.toml")], env(&[]));
        assert!(ok.is_ok(), "{ok:?}");
        for (text, key) in [
            (
                "[wheel_forces]\nspike_knot_spacing_s = 5.0e-5\n",
                "wheel_forces.spike_knot_spacing_s",
            ),
            (
                "[alarms]\ndynamic_ratio_warning = 0.5\ndynamic_ratio_alarm = 0.8\n",
                "alarms.dynamic_ratio_warning",
            ),
            (
                "[alarms]\nflat_length_warning_mm = 150.0\nflat_length_alarm_mm = 200.0\n",
                "alarms.flat_length_warning_mm",
            ),
            // A flat at the map's longest, 100 mm, is what a longer one reads as.
            (
                "[alarms]\nflat_length_alarm_mm = 100.0\n",
                "alarms.flat_length_alarm_mm",
            ),
        ] {
            let layers = [(site, "wheel-condition.toml"), (text, "site.toml")];
            let e = StationConfig::from_layers(&layers, env(&[])).unwrap_err();
            assert!(e.to_string().contains(key), "{text}: {e}");
        }
        // Where no wheel force is fitted, no wheel alarm's level is held against it.
        let plain = "[alarms]\nflat_length_alarm_mm = 120.0\n";
        assert!(StationConfig::from_toml_str(plain, "plain.toml", env(&[])).is_ok());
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
            ("[wheel_forces]\nsmoothing = nan\n", "wheel_forces.smoothing"),
        ] {
            let e = StationConfig::from_toml_str(text, "s.toml", env(&[])).unwrap_err();
            assert!(e.to_string().contains(key), "{text}: {e}");
        }
    }
}
