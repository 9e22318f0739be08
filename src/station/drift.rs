//! Gain drift in service: reference vehicles recognised in ordinary traffic, and each
//! strain channel's sensitivity followed from them with a bounded, slow update.
//!
//! A reference vehicle (a locomotive class of known wheel loads, `[[drift.references]]`)
//! is recognised by its axle-spacing pattern in the axle message, or named in the
//! message's optional `vehicles` tags. Each recognition gives, per channel, an observed
//! sensitivity: the reference's wheel loads as that channel's measure point alone weighs
//! them, over their known values. The tracked sensitivity s_c moves towards it by
//! `weight` of the difference, at most `max_step` per observation, so one odd pass (a
//! loaded locomotive, a wrong recognition) cannot move it far; with `apply` the station
//! divides each channel's samples by s_c before weighing. Every update is logged and
//! counted, and a channel whose |s_c − 1| exceeds `alarm_limit` raises a `gain-drift`
//! alarm (time to recalibrate). The tracked values are kept in the store across restarts.

use serde::{Deserialize, Serialize};

use std::collections::BTreeMap;

use crate::estimate::basis::BasisBank;
use crate::estimate::calibrate::KnownAxle;
use crate::estimate::{estimate, EstimatorConfig, PassEstimate};
use crate::pass::{Direction, PassRecording, Side, TrainMessage};

/// Tracked sensitivity per channel (point id, side); a channel never seen is at 1.
pub type Sensitivities = BTreeMap<(String, Side), f64>;

/// Divides each channel's samples by its tracked sensitivity.
pub fn correct(pass: &mut PassRecording, tracked: &Sensitivities) {
    for c in &mut pass.channels {
        if let Some(s) = tracked.get(&(c.point.clone(), c.side)) {
            if s.is_finite() && *s > 0.0 && *s != 1.0 {
                let inv = 1.0 / s;
                c.samples.iter_mut().for_each(|v| *v *= inv);
            }
        }
    }
}

/// The updates of every channel of `rec` (already corrected by `tracked`) from the
/// reference vehicles `found`: each point weighed alone with `estimator`, each rail's
/// loads of the references over their known loads.
pub fn track(
    estimator: &EstimatorConfig,
    config: &DriftConfig,
    bank: &BasisBank,
    rec: &PassRecording,
    found: &[Recognised],
    tracked: &Sensitivities,
) -> Vec<DriftUpdate> {
    let mut out = Vec::new();
    let mut points: Vec<(String, f64)> = Vec::new();
    for c in &rec.channels {
        if !points.iter().any(|(id, _)| *id == c.point) {
            points.push((c.point.clone(), c.position_m));
        }
    }
    for (id, position) in points {
        let alone = rec.at_points(&[position]);
        let Ok(e) = estimate(bank, &alone, estimator) else {
            continue;
        };
        if !e.flags.is_empty() {
            continue;
        }
        for side in Side::BOTH {
            let Some(ratio) = observe(found, config, &e, rec.train.direction, side) else {
                continue;
            };
            let before = tracked.get(&(id.clone(), side)).copied().unwrap_or(1.0);
            // With `apply` the samples were divided by `before`: the channel shows
            // before × ratio.
            let observed = if config.apply { before * ratio } else { ratio };
            out.push(DriftUpdate {
                point: id.clone(),
                side,
                observed,
                before,
                after: update(before, observed, config),
            });
        }
    }
    out
}

/// The `[drift]` section.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DriftConfig {
    /// Follow the channels' sensitivity on recognised reference vehicles.
    pub enabled: bool,
    /// Divide each channel's samples by its tracked sensitivity before weighing.
    pub apply: bool,
    /// Fraction of an observation's departure taken per update.
    pub weight: f64,
    /// Largest change of a sensitivity per observation (relative).
    pub max_step: f64,
    /// Alarm when a tracked sensitivity departs from 1 by more than this (relative).
    pub alarm_limit: f64,
    /// Tolerance on each axle spacing when matching a reference's pattern, m.
    pub spacing_tolerance_m: f64,
    /// The reference vehicles.
    pub references: Vec<ReferenceVehicle>,
}

impl Default for DriftConfig {
    fn default() -> Self {
        DriftConfig {
            enabled: true,
            apply: true,
            weight: 0.1,
            max_step: 0.002,
            alarm_limit: 0.02,
            spacing_tolerance_m: 0.05,
            references: Vec::new(),
        }
    }
}

/// A vehicle of known wheel loads, e.g. a locomotive class.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ReferenceVehicle {
    /// Class or identity, as the axle message's `vehicles` tags name it.
    pub class: String,
    /// Distance from each axle to the next, m, in running order (n − 1 values).
    pub axle_spacings_m: Vec<f64>,
    /// Wheel loads per axle, the vehicle's left and right facing its travel.
    pub axles: Vec<KnownAxle>,
}

impl DriftConfig {
    /// Checks the section; the error names the key.
    pub fn validate(&self) -> Result<(), (String, String)> {
        for (key, v, lo, hi) in [
            ("drift.weight", self.weight, 0.0, 1.0),
            ("drift.max_step", self.max_step, 0.0, 0.5),
            ("drift.alarm_limit", self.alarm_limit, 0.0, 1.0),
            (
                "drift.spacing_tolerance_m",
                self.spacing_tolerance_m,
                0.0,
                1.0,
            ),
        ] {
            if !(v.is_finite() && v > lo && v <= hi) {
                return Err((key.into(), format!("= {v} must lie in ({lo}, {hi}]")));
            }
        }
        for (i, r) in self.references.iter().enumerate() {
            let key = format!("drift.references[{i}] ({})", r.class);
            if r.axles.len() < 2 || r.axle_spacings_m.len() + 1 != r.axles.len() {
                return Err((
                    key,
                    format!(
                        "has {} axles and {} spacings: n axles need n − 1 spacings, n ≥ 2",
                        r.axles.len(),
                        r.axle_spacings_m.len()
                    ),
                ));
            }
            if r.axle_spacings_m
                .iter()
                .any(|d| !(d.is_finite() && *d > 0.0))
            {
                return Err((key, "has a spacing that is not a positive length".into()));
            }
            if r.axles.iter().any(|a| {
                !(a.left_kn.is_finite()
                    && a.left_kn > 0.0
                    && a.right_kn.is_finite()
                    && a.right_kn > 0.0)
            }) {
                return Err((key, "has a wheel load that is not positive".into()));
            }
        }
        Ok(())
    }
}

/// One reference vehicle found in a train.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Recognised {
    pub class: String,
    /// 1-based first axle in the train.
    pub first_axle: usize,
    /// "tag" (named in the message) or "pattern" (its axle spacings).
    pub by: String,
}

/// The reference vehicles in a train: the message's tags first, then the spacing
/// patterns on the axles left, front to back, never overlapping.
pub fn recognise(msg: &TrainMessage, config: &DriftConfig) -> Vec<Recognised> {
    let d = &msg.axle_distances_m;
    let n = d.len();
    let mut taken = vec![false; n];
    let mut out = Vec::new();
    let fits = |r: &ReferenceVehicle, a: usize| {
        a + r.axles.len() <= n
            && r.axle_spacings_m
                .iter()
                .enumerate()
                .all(|(k, s)| (d[a + k + 1] - d[a + k] - s).abs() <= config.spacing_tolerance_m)
    };
    for tag in msg.vehicles.iter().flatten() {
        let Some(r) = config.references.iter().find(|r| r.class == tag.class) else {
            continue;
        };
        let a = tag.first_axle.wrapping_sub(1);
        if a < n && fits(r, a) && !taken[a..a + r.axles.len()].iter().any(|t| *t) {
            take(&mut taken, &mut out, r, a, "tag");
        }
    }
    let mut a = 0;
    while a < n {
        let found = config
            .references
            .iter()
            .find(|r| fits(r, a) && !taken[a..a + r.axles.len()].iter().any(|t| *t));
        match found {
            Some(r) => {
                take(&mut taken, &mut out, r, a, "pattern");
                a += r.axles.len();
            }
            None => a += 1,
        }
    }
    out.sort_by_key(|r| r.first_axle);
    out
}

/// Marks the axles of reference `r` from axle index `a` as taken and records it.
fn take(taken: &mut [bool], out: &mut Vec<Recognised>, r: &ReferenceVehicle, a: usize, by: &str) {
    taken[a..a + r.axles.len()]
        .iter_mut()
        .for_each(|t| *t = true);
    out.push(Recognised {
        class: r.class.clone(),
        first_axle: a + 1,
        by: by.into(),
    });
}

/// A channel's observed sensitivity from the reference vehicles of one pass: the
/// loads its point alone gives them over their known loads, on the channel's rail.
/// `per_point` is the estimate of the pass from that point alone.
pub fn observe(
    found: &[Recognised],
    config: &DriftConfig,
    per_point: &PassEstimate,
    direction: Direction,
    side: Side,
) -> Option<f64> {
    // The train's wheels on this (track) rail.
    let wheel = match direction {
        Direction::Up => side,
        Direction::Down => side.opposite(),
    };
    let (mut est, mut known) = (0.0, 0.0);
    for f in found {
        let r = config.references.iter().find(|r| r.class == f.class)?;
        for (k, a) in r.axles.iter().enumerate() {
            let e = per_point.axles.get(f.first_axle - 1 + k)?;
            let (got, want) = match wheel {
                Side::Left => (e.left_n, a.left_kn * 1e3),
                Side::Right => (e.right_n, a.right_kn * 1e3),
            };
            est += got;
            known += want;
        }
    }
    (known > 0.0 && est.is_finite() && est > 0.0).then(|| est / known)
}

/// The bounded update of a tracked sensitivity from an observation.
pub fn update(current: f64, observed: f64, config: &DriftConfig) -> f64 {
    let step =
        (config.weight * (observed / current - 1.0)).clamp(-config.max_step, config.max_step);
    current * (1.0 + step)
}

/// A channel's tracked sensitivity after a pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct DriftUpdate {
    pub point: String,
    pub side: Side,
    /// What the reference vehicles of this pass showed.
    pub observed: f64,
    /// The tracked sensitivity before and after (measured µε per µε the configured gain
    /// expects; the station divides the samples by it when `drift.apply`).
    pub before: f64,
    pub after: f64,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn loco() -> ReferenceVehicle {
        ReferenceVehicle {
            class: "BoBo".into(),
            axle_spacings_m: vec![2.6, 7.8, 2.6],
            axles: vec![
                KnownAxle {
                    left_kn: 110.0,
                    right_kn: 110.0
                };
                4
            ],
        }
    }

    fn msg(distances: Vec<f64>) -> TrainMessage {
        TrainMessage {
            train_id: "t".into(),
            speed_mps: 10.0,
            direction: Direction::Up,
            reference_position_m: 55.0,
            first_axle_time_ns: 0,
            axle_distances_m: distances,
            axle_times_ns: None,
            axle_speeds_mps: None,
            vehicles: None,
            detectors: None,
        }
    }

    #[test]
    fn a_locomotive_is_recognised_by_its_spacings_and_a_wagon_is_not() {
        let config = DriftConfig {
            references: vec![loco()],
            ..DriftConfig::default()
        };
        // Loco, then a wagon with 1.8 m bogies.
        let m = msg(vec![0.0, 2.6, 10.41, 13.0, 16.4, 18.2, 32.4, 34.2]);
        let found = recognise(&m, &config);
        assert_eq!(found.len(), 1);
        assert_eq!((found[0].first_axle, found[0].by.as_str()), (1, "pattern"));
        // Off by more than the tolerance: not the class.
        let m = msg(vec![0.0, 2.7, 10.6, 13.2]);
        assert!(recognise(&m, &config).is_empty());
    }

    #[test]
    fn a_tagged_reference_is_recognised_by_name_and_its_spacings_still_checked() {
        use crate::pass::VehicleTag;
        let config = DriftConfig {
            references: vec![loco()],
            ..DriftConfig::default()
        };
        // Two locomotives; the message names the second one.
        let mut m = msg(vec![0.0, 2.6, 10.4, 13.0, 16.4, 19.0, 26.8, 29.4]);
        m.vehicles = Some(vec![VehicleTag {
            first_axle: 5,
            class: "BoBo".into(),
        }]);
        let found = recognise(&m, &config);
        let got: Vec<(usize, &str)> = found
            .iter()
            .map(|r| (r.first_axle, r.by.as_str()))
            .collect();
        assert_eq!(got, vec![(1, "pattern"), (5, "tag")]);
        // A tag whose axles do not have the class's spacings is not taken.
        m.vehicles = Some(vec![VehicleTag {
            first_axle: 2,
            class: "BoBo".into(),
        }]);
        let found = recognise(&m, &config);
        assert!(found.iter().all(|r| r.by == "pattern"), "{found:?}");
    }

    #[test]
    fn the_update_is_bounded_and_slow() {
        let c = DriftConfig::default();
        assert!((update(1.0, 1.01, &c) - 1.001).abs() < 1e-12);
        assert!((update(1.0, 1.5, &c) - 1.002).abs() < 1e-12);
        assert!((update(1.0, 0.5, &c) - 0.998).abs() < 1e-12);
        let mut s = 1.0;
        for _ in 0..200 {
            s = update(s, 1.03, &c);
        }
        assert!((s - 1.03).abs() < 1e-4, "{s}");
    }
}
