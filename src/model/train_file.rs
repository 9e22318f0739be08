//! The train description file: the TOML format a train is given in, its parsing and
//! its validation.
//!
//! A train is data, not code: a TOML file lists vehicle types (masses, inertias,
//! suspensions, geometry) and the consist (which types, in which order, with what payload
//! and left/right load share). Masses and inertias are whole-vehicle values; stiffness
//! and damping are per side. The multibody model built from a description (paper section
//! 3.2, Fig. 8) is in [`super::vehicle`].
//!
//! Conventions: longitudinal offsets positive forward (towards the front of the train).

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::tread::WheelDefects;

#[derive(Debug, Error)]
pub enum TrainError {
    #[error("cannot read train file {path}")]
    Read {
        path: String,
        source: std::io::Error,
    },
    #[error("train file {path}: {message}")]
    Parse { path: String, message: String },
    #[error("train `{train}`: {message}")]
    Invalid { train: String, message: String },
}

/// A spring–damper stage, per side (not halved).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Suspension {
    /// N/m.
    pub stiffness: f64,
    /// N·s/m.
    pub damping: f64,
}

/// Wheel–rail contact (paper Table 5).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ContactParams {
    /// Contact stiffness K_c, N/m.
    pub stiffness: f64,
    /// Contact damping C_c, N·s/m.
    pub damping: f64,
    /// Contact segment length β, m.
    pub segment: f64,
}

impl Default for ContactParams {
    fn default() -> Self {
        ContactParams {
            stiffness: 1.0e8,
            damping: 4.5e4,
            segment: 0.01,
        }
    }
}

/// The bogies of a vehicle type.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BogieType {
    /// Bogie frame mass (whole, both sides), kg.
    pub mass: f64,
    /// Bogie pitch inertia (whole), kg·m².
    pub inertia: f64,
    /// Axle spacing within the bogie, m.
    pub wheelbase: f64,
    /// Bogie centre positions relative to the carbody centre, m, positive forward.
    pub centres: Vec<f64>,
    /// Secondary suspension between carbody and each bogie.
    pub secondary: Suspension,
}

/// A vehicle type: everything about a vehicle but its payload.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VehicleType {
    /// Carbody mass (whole, both sides), kg.
    pub body_mass: f64,
    /// Carbody pitch inertia (whole), kg·m².
    pub body_inertia: f64,
    /// Wheelset mass, kg.
    pub wheelset_mass: f64,
    /// Wheel radius, m (geometry only: the model works in displacements).
    pub wheel_radius: f64,
    /// Primary suspension between a bogie (or the carbody) and each wheelset.
    pub primary: Suspension,
    /// Bogies; absent for a two-axle wagon whose wheelsets hang from the carbody.
    #[serde(default)]
    pub bogies: Option<BogieType>,
    /// Axle positions relative to the carbody centre for a vehicle without bogies, m.
    #[serde(default)]
    pub axle_positions: Option<Vec<f64>>,
    /// Distance from the front axle to the front coupling plane, m.
    pub front_overhang: f64,
    /// Distance from the rear axle to the rear coupling plane, m.
    pub rear_overhang: f64,
    /// Maximum permitted total mass, kg, when known.
    #[serde(default)]
    pub max_mass: Option<f64>,
    /// Contact parameters for this type's wheels (default: the train's).
    #[serde(default)]
    pub contact: Option<ContactParams>,
}

/// Payload carried by a vehicle.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Payload {
    /// Payload mass (whole), kg.
    pub mass: f64,
    /// Longitudinal offset of its centre of mass from the carbody centre, m, forward.
    #[serde(default)]
    pub offset: f64,
    /// Pitch inertia of the payload about its own centre (whole), kg·m².
    #[serde(default)]
    pub inertia: f64,
}

/// Share of an axle's load carried by the left wheel: one value for all axles of the
/// vehicle, or one per axle.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum LeftShare {
    All(f64),
    PerAxle(Vec<f64>),
}

/// One entry of the consist.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ConsistEntry {
    /// Name of a vehicle type.
    #[serde(rename = "type")]
    pub kind: String,
    /// How many identical vehicles in a row.
    #[serde(default = "one")]
    pub count: usize,
    /// Identity (e.g. the wagon number); with `count` > 1 a suffix `-k` is added.
    #[serde(default)]
    pub id: Option<String>,
    #[serde(default)]
    pub payload: Option<Payload>,
    #[serde(default)]
    pub left_share: Option<LeftShare>,
    /// Overrides the type's maximum mass, kg.
    #[serde(default)]
    pub max_mass: Option<f64>,
    /// Each wheelset's rolling radius, front first, m (default: the type's
    /// `wheel_radius`); the rotation angle of a defect depends on it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wheel_radii: Option<Vec<f64>>,
    /// Tread defects (flats, out-of-roundness), wheel by wheel; with `count` > 1, on every
    /// one of the vehicles.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub defects: Vec<WheelDefects>,
}

impl ConsistEntry {
    /// Rolling radius of axle `k` (0-based, front first) of this entry's vehicles, of
    /// type `t`.
    pub fn wheel_radius(&self, t: &VehicleType, k: usize) -> f64 {
        self.wheel_radii
            .as_ref()
            .and_then(|r| r.get(k).copied())
            .unwrap_or(t.wheel_radius)
    }
}

fn one() -> usize {
    1
}

/// A train description file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// Default contact parameters for every wheel.
    #[serde(default)]
    pub contact: ContactParams,
    pub vehicle_types: BTreeMap<String, VehicleType>,
    pub vehicles: Vec<ConsistEntry>,
}

impl TrainSpec {
    pub fn from_toml_str(text: &str, origin: &str) -> Result<TrainSpec, TrainError> {
        let spec: TrainSpec = toml::from_str(text).map_err(|e| TrainError::Parse {
            path: origin.to_string(),
            message: e.to_string(),
        })?;
        spec.validate()?;
        Ok(spec)
    }

    pub fn load(path: &Path) -> Result<TrainSpec, TrainError> {
        let text = std::fs::read_to_string(path).map_err(|source| TrainError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml_str(&text, &path.display().to_string())
    }

    fn invalid(&self, message: String) -> TrainError {
        TrainError::Invalid {
            train: self.name.clone(),
            message,
        }
    }

    pub fn validate(&self) -> Result<(), TrainError> {
        if self.vehicles.is_empty() {
            return Err(self.invalid("`vehicles` is empty".into()));
        }
        check_contact(&self.contact, "contact").map_err(|m| self.invalid(m))?;
        for (name, t) in &self.vehicle_types {
            let f = |field: &str| format!("vehicle_types.{name}.{field}");
            let pos = |v: f64, field: &str| -> Result<(), TrainError> {
                if v.is_finite() && v > 0.0 {
                    Ok(())
                } else {
                    Err(self.invalid(format!("{} = {v} must be positive", f(field))))
                }
            };
            let nonneg = |v: f64, field: &str| -> Result<(), TrainError> {
                if v.is_finite() && v >= 0.0 {
                    Ok(())
                } else {
                    Err(self.invalid(format!("{} = {v} must be non-negative", f(field))))
                }
            };
            pos(t.body_mass, "body_mass")?;
            pos(t.body_inertia, "body_inertia")?;
            pos(t.wheelset_mass, "wheelset_mass")?;
            pos(t.wheel_radius, "wheel_radius")?;
            pos(t.primary.stiffness, "primary.stiffness")?;
            nonneg(t.primary.damping, "primary.damping")?;
            nonneg(t.front_overhang, "front_overhang")?;
            nonneg(t.rear_overhang, "rear_overhang")?;
            if let Some(m) = t.max_mass {
                if !(m.is_finite() && m > 0.0) {
                    return Err(self.invalid(format!("{} = {m} must be positive", f("max_mass"))));
                }
            }
            if let Some(c) = &t.contact {
                check_contact(c, &f("contact")).map_err(|m| self.invalid(m))?;
            }
            match (&t.bogies, &t.axle_positions) {
                (Some(b), None) => {
                    pos(b.mass, "bogies.mass")?;
                    pos(b.inertia, "bogies.inertia")?;
                    pos(b.wheelbase, "bogies.wheelbase")?;
                    pos(b.secondary.stiffness, "bogies.secondary.stiffness")?;
                    nonneg(b.secondary.damping, "bogies.secondary.damping")?;
                    if b.centres.is_empty() {
                        return Err(self.invalid(format!("{} is empty", f("bogies.centres"))));
                    }
                    if b.centres.iter().any(|c| !c.is_finite()) {
                        return Err(self.invalid(format!("{} must be finite", f("bogies.centres"))));
                    }
                    if !distinct_at_least_two(&b.centres) {
                        return Err(self.invalid(format!(
                            "{} needs at least two distinct positions to carry the carbody",
                            f("bogies.centres")
                        )));
                    }
                }
                (None, Some(a)) => {
                    if a.iter().any(|c| !c.is_finite()) || !distinct_at_least_two(a) {
                        return Err(self.invalid(format!(
                            "{} needs at least two distinct finite positions",
                            f("axle_positions")
                        )));
                    }
                }
                _ => {
                    return Err(self.invalid(format!(
                        "vehicle_types.{name}: give exactly one of `bogies` or `axle_positions`"
                    )))
                }
            }
        }
        for (k, v) in self.vehicles.iter().enumerate() {
            let Some(t) = self.vehicle_types.get(&v.kind) else {
                return Err(self.invalid(format!(
                    "vehicles[{k}].type = \"{}\" is not a vehicle type (known: {})",
                    v.kind,
                    self.vehicle_types
                        .keys()
                        .cloned()
                        .collect::<Vec<_>>()
                        .join(", ")
                )));
            };
            if v.count == 0 {
                return Err(self.invalid(format!("vehicles[{k}].count must be at least 1")));
            }
            if let Some(m) = v.max_mass {
                if !(m.is_finite() && m > 0.0) {
                    return Err(
                        self.invalid(format!("vehicles[{k}].max_mass = {m} must be positive"))
                    );
                }
            }
            if let Some(p) = &v.payload {
                if !(p.mass.is_finite()
                    && p.mass >= 0.0
                    && p.offset.is_finite()
                    && p.inertia.is_finite()
                    && p.inertia >= 0.0)
                {
                    return Err(self.invalid(format!(
                        "vehicles[{k}].payload: mass and inertia must be non-negative, offset finite"
                    )));
                }
            }
            let n_axles = axle_offsets(t).len();
            self.check_wheels(k, v, t, n_axles)?;
            match &v.left_share {
                Some(LeftShare::All(s)) if !(s.is_finite() && *s >= 0.0 && *s <= 1.0) => {
                    return Err(
                        self.invalid(format!("vehicles[{k}].left_share = {s} must lie in 0..1"))
                    );
                }
                Some(LeftShare::PerAxle(s)) => {
                    if s.len() != n_axles {
                        return Err(self.invalid(format!(
                            "vehicles[{k}].left_share has {} entries but type `{}` has {n_axles} axles",
                            s.len(),
                            v.kind
                        )));
                    }
                    if let Some(bad) = s
                        .iter()
                        .find(|s| !(s.is_finite() && **s >= 0.0 && **s <= 1.0))
                    {
                        return Err(self.invalid(format!(
                            "vehicles[{k}].left_share entry {bad} must lie in 0..1"
                        )));
                    }
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Checks consist entry `k`'s wheel radii and defects against its type `t`.
    fn check_wheels(
        &self,
        k: usize,
        v: &ConsistEntry,
        t: &VehicleType,
        n_axles: usize,
    ) -> Result<(), TrainError> {
        if let Some(r) = &v.wheel_radii {
            if r.len() != n_axles {
                return Err(self.invalid(format!(
                    "vehicles[{k}].wheel_radii has {} entries but type `{}` has {n_axles} axles",
                    r.len(),
                    v.kind
                )));
            }
            if let Some(bad) = r.iter().find(|r| !(r.is_finite() && **r > 0.0)) {
                return Err(self.invalid(format!(
                    "vehicles[{k}].wheel_radii entry {bad} must be positive"
                )));
            }
        }
        for (j, d) in v.defects.iter().enumerate() {
            let at = format!("vehicles[{k}].defects[{j}]");
            if !(1..=n_axles).contains(&d.axle) {
                return Err(self.invalid(format!(
                    "{at}.axle = {} is not an axle of type `{}` (axles 1 to {n_axles})",
                    d.axle, v.kind
                )));
            }
            if let Err(f) = d.check(v.wheel_radius(t, d.axle - 1)) {
                return Err(self.invalid(format!("{at}.{} = {}", f.field, f.why)));
            }
        }
        Ok(())
    }

    /// The train's length over its vehicles' ends, m: each vehicle's overhangs and the
    /// span of its axles.
    pub fn length(&self) -> f64 {
        self.expanded()
            .iter()
            .map(|(_, t, _)| {
                let x = axle_offsets(t);
                let span = x.first().map_or(0.0, |a| a.0) - x.last().map_or(0.0, |a| a.0);
                t.front_overhang + span + t.rear_overhang
            })
            .sum()
    }

    /// The consist, expanded (one entry per vehicle).
    pub fn expanded(&self) -> Vec<(String, &VehicleType, &ConsistEntry)> {
        let mut out = Vec::new();
        for v in &self.vehicles {
            let t = &self.vehicle_types[&v.kind];
            for k in 0..v.count {
                let id = match (&v.id, v.count) {
                    (Some(id), 1) => id.clone(),
                    (Some(id), _) => format!("{id}-{}", k + 1),
                    (None, _) => format!("{}-{}", v.kind, out.len() + 1),
                };
                out.push((id, t, v));
            }
        }
        out
    }
}

fn distinct_at_least_two(x: &[f64]) -> bool {
    x.iter().any(|a| x.iter().any(|b| (a - b).abs() > 1e-6))
}

fn check_contact(c: &ContactParams, field: &str) -> Result<(), String> {
    if !(c.stiffness.is_finite() && c.stiffness > 0.0) {
        return Err(format!(
            "{field}.stiffness = {} must be positive",
            c.stiffness
        ));
    }
    if !(c.damping.is_finite() && c.damping >= 0.0) {
        return Err(format!(
            "{field}.damping = {} must be non-negative",
            c.damping
        ));
    }
    if !(c.segment.is_finite() && c.segment > 0.0) {
        return Err(format!("{field}.segment = {} must be positive", c.segment));
    }
    Ok(())
}

/// Axle positions of a vehicle type relative to its carbody centre, front first, with
/// the index of the bogie each hangs from (None: from the carbody).
pub(super) fn axle_offsets(t: &VehicleType) -> Vec<(f64, Option<usize>)> {
    let mut axles: Vec<(f64, Option<usize>)> = match (&t.bogies, &t.axle_positions) {
        (Some(b), _) => b
            .centres
            .iter()
            .enumerate()
            .flat_map(|(k, &c)| {
                [
                    (c + 0.5 * b.wheelbase, Some(k)),
                    (c - 0.5 * b.wheelbase, Some(k)),
                ]
            })
            .collect(),
        (None, Some(a)) => a.iter().map(|&x| (x, None)).collect(),
        (None, None) => Vec::new(),
    };
    axles.sort_by(|a, b| b.0.total_cmp(&a.0));
    axles
}
