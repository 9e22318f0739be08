//! The vehicle model of paper section 3.2 (Fig. 8) and the train description file.
//!
//! A train is data, not code: a TOML file lists vehicle types (masses, inertias,
//! suspensions, geometry) and the consist (which types, in which order, with what payload
//! and left/right load share). Each vehicle becomes a planar half model: carbody and bogies
//! with bounce and pitch, wheelsets with bounce, primary and secondary suspension stages.
//! Masses and inertias are halved (one rail), stiffness and damping are not.
//!
//! Conventions: y upward, pitch φ positive when the front rises, longitudinal offsets
//! positive forward (towards the front of the train).

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::pass::Side;

/// Gravitational acceleration used throughout, m/s² (gives the paper's 86655 N exactly).
pub const GRAVITY: f64 = 9.81;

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
fn axle_offsets(t: &VehicleType) -> Vec<(f64, Option<usize>)> {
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

/// One axle of the built train.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Axle {
    pub vehicle: usize,
    /// Distance behind the train's first axle, m.
    pub behind_first: f64,
    pub contact: ContactParams,
}

/// A vehicle's planar half model for one rail: y_c, φ_c, then (y_b, φ_b) per bogie, then
/// y_w per wheelset (running order).
#[derive(Debug, Clone)]
pub struct HalfVehicle {
    pub id: String,
    pub mass: DMatrix<f64>,
    pub stiffness: DMatrix<f64>,
    pub damping: DMatrix<f64>,
    /// Constant external load: gravity (and the left/right load transfer), N.
    pub load: DVector<f64>,
    /// DOF index of each wheelset, running order.
    pub wheel_dofs: Vec<usize>,
    /// Index into the train's axle list of each wheelset.
    pub axles: Vec<usize>,
}

impl HalfVehicle {
    pub fn n_dofs(&self) -> usize {
        self.mass.nrows()
    }

    /// Static wheel loads (N, positive pressing on the rail) with every wheel on a rigid
    /// support: the vehicle's own statics, independent of the track.
    pub fn rigid_support_loads(&self) -> Option<Vec<f64>> {
        let n = self.n_dofs();
        let free: Vec<usize> = (0..n).filter(|d| !self.wheel_dofs.contains(d)).collect();
        let kff = DMatrix::from_fn(free.len(), free.len(), |i, j| {
            self.stiffness[(free[i], free[j])]
        });
        let ff = DVector::from_fn(free.len(), |i, _| self.load[free[i]]);
        let qf = kff
            .lu()
            .solve(&ff)
            .unwrap_or_else(|| DVector::zeros(free.len()));
        let loads = self
            .wheel_dofs
            .iter()
            .map(|&w| {
                // Reaction R = K_wf q_f − f_w is what the support must push up with.
                let mut r = -self.load[w];
                for (i, &d) in free.iter().enumerate() {
                    r += self.stiffness[(w, d)] * qf[i];
                }
                r
            })
            .collect::<Vec<f64>>();
        loads.iter().all(|q| q.is_finite()).then_some(loads)
    }
}

/// The fictitious load of paper section 4.2 (Fig. 15, Table 8): one wheelset on a
/// contact spring, pressing on the rail with a constant wheel load N_f.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FictitiousLoad {
    /// Contact stiffness K_f, N/m.
    pub stiffness: f64,
    /// Contact damping C_f, N·s/m.
    pub damping: f64,
    /// Contact segment β_f, m.
    pub segment: f64,
    /// Wheelset mass m_wf (whole; the half model carries half), kg.
    pub wheelset_mass: f64,
    /// Wheel load N_f, N.
    pub load: f64,
}

impl Default for FictitiousLoad {
    fn default() -> Self {
        FictitiousLoad {
            stiffness: 1.0e8,
            damping: 4.5e4,
            segment: 0.01,
            wheelset_mass: 2000.0,
            load: 65_000.0,
        }
    }
}

/// The train built from its description: axles and, per rail side, half vehicles.
#[derive(Debug, Clone)]
pub struct Train {
    pub name: String,
    pub axles: Vec<Axle>,
    pub vehicle_ids: Vec<String>,
    /// Total mass of each vehicle, kg.
    pub vehicle_masses: Vec<f64>,
    pub max_masses: Vec<Option<f64>>,
    left: Vec<HalfVehicle>,
    right: Vec<HalfVehicle>,
}

impl Train {
    pub fn build(spec: &TrainSpec) -> Result<Train, TrainError> {
        spec.validate()?;
        let mut axles = Vec::new();
        let mut ids = Vec::new();
        let mut masses = Vec::new();
        let mut max_masses = Vec::new();
        let mut left = Vec::new();
        let mut right = Vec::new();
        let mut front_of_vehicle = 0.0; // distance of this vehicle's front axle behind the train's first
        let mut prev_rear_overhang: Option<f64> = None;
        for (vi, (id, t, entry)) in spec.expanded().into_iter().enumerate() {
            if let Some(r) = prev_rear_overhang {
                front_of_vehicle += r + t.front_overhang;
            }
            let offsets = axle_offsets(t);
            let front_offset = offsets[0].0;
            let contact = t.contact.unwrap_or(spec.contact);
            let first_axle = axles.len();
            for &(off, _) in &offsets {
                axles.push(Axle {
                    vehicle: vi,
                    behind_first: front_of_vehicle + (front_offset - off),
                    contact,
                });
            }
            let rear_offset = offsets[offsets.len() - 1].0;
            front_of_vehicle += front_offset - rear_offset;
            prev_rear_overhang = Some(t.rear_overhang);

            let payload = entry.payload.unwrap_or(Payload {
                mass: 0.0,
                offset: 0.0,
                inertia: 0.0,
            });
            let n_bogies = t.bogies.as_ref().map_or(0, |b| b.centres.len());
            let total = t.body_mass
                + payload.mass
                + n_bogies as f64 * t.bogies.as_ref().map_or(0.0, |b| b.mass)
                + offsets.len() as f64 * t.wheelset_mass;
            ids.push(id.clone());
            masses.push(total);
            max_masses.push(entry.max_mass.or(t.max_mass));
            let sym = half_vehicle(&id, t, &payload, &offsets, first_axle);
            let shares: Vec<f64> = match &entry.left_share {
                None => vec![0.5; offsets.len()],
                Some(LeftShare::All(s)) => vec![*s; offsets.len()],
                Some(LeftShare::PerAxle(s)) => s.clone(),
            };
            let q = sym
                .rigid_support_loads()
                .ok_or_else(|| TrainError::Invalid {
                    train: spec.name.clone(),
                    message: format!(
                        "vehicle {id} is not held by its wheels (singular suspension)"
                    ),
                })?;
            for (side, out) in [(Side::Left, &mut left), (Side::Right, &mut right)] {
                let mut hv = sym.clone();
                for (k, &w) in hv.wheel_dofs.clone().iter().enumerate() {
                    // Lateral load transfer: the left wheel carries share·(2Q), the right
                    // (1−share)·(2Q). Applied as a constant force on the wheelset.
                    let s = match side {
                        Side::Left => shares[k],
                        Side::Right => 1.0 - shares[k],
                    };
                    hv.load[w] -= (2.0 * s - 1.0) * q[k];
                }
                out.push(hv);
            }
        }
        Ok(Train {
            name: spec.name.clone(),
            axles,
            vehicle_ids: ids,
            vehicle_masses: masses,
            max_masses,
            left,
            right,
        })
    }

    /// A one-axle "train" carrying the fictitious load, the same on both rails.
    pub fn fictitious(f: &FictitiousLoad) -> Train {
        let m = 0.5 * f.wheelset_mass;
        let hv = HalfVehicle {
            id: "fictitious".into(),
            mass: DMatrix::from_element(1, 1, m),
            stiffness: DMatrix::zeros(1, 1),
            damping: DMatrix::zeros(1, 1),
            // The wheel's weight plus the rest of N_f as a constant force.
            load: DVector::from_element(1, -f.load),
            wheel_dofs: vec![0],
            axles: vec![0],
        };
        Train {
            name: "fictitious load".into(),
            axles: vec![Axle {
                vehicle: 0,
                behind_first: 0.0,
                contact: ContactParams {
                    stiffness: f.stiffness,
                    damping: f.damping,
                    segment: f.segment,
                },
            }],
            vehicle_ids: vec![hv.id.clone()],
            vehicle_masses: vec![f.load / GRAVITY],
            max_masses: vec![None],
            left: vec![hv.clone()],
            right: vec![hv],
        }
    }

    pub fn half_vehicles(&self, side: Side) -> &[HalfVehicle] {
        match side {
            Side::Left => &self.left,
            Side::Right => &self.right,
        }
    }

    /// Length from the first to the last axle, m.
    pub fn axle_span(&self) -> f64 {
        self.axles.last().map_or(0.0, |a| a.behind_first)
    }

    /// True static wheel load of every axle on one side (rigid support), N.
    pub fn static_wheel_loads(&self, side: Side) -> Vec<f64> {
        let mut out = vec![0.0; self.axles.len()];
        for hv in self.half_vehicles(side) {
            // Built vehicles are held by their wheels (checked in `Train::build`).
            for (k, q) in hv
                .rigid_support_loads()
                .unwrap_or_default()
                .into_iter()
                .enumerate()
            {
                out[hv.axles[k]] = q;
            }
        }
        out
    }
}

/// Builds the symmetric half model (no lateral transfer yet).
fn half_vehicle(
    id: &str,
    t: &VehicleType,
    payload: &Payload,
    offsets: &[(f64, Option<usize>)],
    first_axle: usize,
) -> HalfVehicle {
    let n_bogies = t.bogies.as_ref().map_or(0, |b| b.centres.len());
    let n = 2 + 2 * n_bogies + offsets.len();
    let mut m = DMatrix::zeros(n, n);
    let mut k = DMatrix::zeros(n, n);
    let mut c = DMatrix::zeros(n, n);
    let mut f = DVector::zeros(n);
    // Carbody plus payload, referred to the carbody centre (half of everything).
    let mb = 0.5 * (t.body_mass + payload.mass);
    let s = 0.5 * payload.mass * payload.offset;
    let ib =
        0.5 * (t.body_inertia + payload.inertia + payload.mass * payload.offset * payload.offset);
    m[(0, 0)] = mb;
    m[(0, 1)] = s;
    m[(1, 0)] = s;
    m[(1, 1)] = ib;
    f[0] = -mb * GRAVITY;
    f[1] = -s * GRAVITY;
    // A spring between two points: Δ = cᵀq.
    let mut spring = |coef: &[(usize, f64)], susp: &Suspension| {
        for &(i, a) in coef {
            for &(j, b) in coef {
                k[(i, j)] += susp.stiffness * a * b;
                c[(i, j)] += susp.damping * a * b;
            }
        }
    };
    if let Some(b) = &t.bogies {
        for (bi, &centre) in b.centres.iter().enumerate() {
            let (yb, pb) = (2 + 2 * bi, 3 + 2 * bi);
            m[(yb, yb)] = 0.5 * b.mass;
            m[(pb, pb)] = 0.5 * b.inertia;
            f[yb] = -0.5 * b.mass * GRAVITY;
            spring(&[(0, 1.0), (1, centre), (yb, -1.0)], &b.secondary);
        }
    }
    let mut wheel_dofs = Vec::new();
    for (ai, &(off, bogie)) in offsets.iter().enumerate() {
        let w = 2 + 2 * n_bogies + ai;
        m[(w, w)] = 0.5 * t.wheelset_mass;
        f[w] = -0.5 * t.wheelset_mass * GRAVITY;
        match (bogie, &t.bogies) {
            (Some(bi), Some(b)) => {
                let local = off - b.centres[bi];
                spring(
                    &[(2 + 2 * bi, 1.0), (3 + 2 * bi, local), (w, -1.0)],
                    &t.primary,
                );
            }
            _ => spring(&[(0, 1.0), (1, off), (w, -1.0)], &t.primary),
        }
        wheel_dofs.push(w);
    }
    HalfVehicle {
        id: id.to_string(),
        mass: m,
        stiffness: k,
        damping: c,
        load: f,
        wheel_dofs,
        axles: (first_axle..first_axle + offsets.len()).collect(),
    }
}
