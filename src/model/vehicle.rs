//! The vehicle model of paper section 3.2 (Fig. 8): the multibody train built from its
//! description.
//!
//! Each vehicle of a [`TrainSpec`] (the train file, [`super::train_file`]) becomes a
//! planar half model: carbody and bogies with bounce and pitch, wheelsets with bounce,
//! primary and secondary suspension stages. Masses and inertias are halved (one rail),
//! stiffness and damping are not. Also here: the axles of the built train and the
//! fictitious load of paper section 4.2.
//!
//! The train file's types are re-exported here, so that they stay reachable as
//! `crate::model::vehicle::X`.
//!
//! Conventions: y upward, pitch φ positive when the front rises, longitudinal offsets
//! positive forward (towards the front of the train).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};

use super::train_file::axle_offsets;
pub use super::train_file::{
    BogieType, ConsistEntry, ContactParams, LeftShare, Payload, Suspension, TrainError, TrainSpec,
    VehicleType,
};
use super::tread::{Tread, WheelDefects};
use crate::pass::Side;

/// Gravitational acceleration used throughout, m/s² (gives the paper's 86655 N exactly).
pub const GRAVITY: f64 = 9.81;

/// One axle of the built train.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Axle {
    pub vehicle: usize,
    /// Distance behind the train's first axle, m.
    pub behind_first: f64,
    pub contact: ContactParams,
    /// The treads of its left and right wheel (the train's sides), with their radius.
    pub treads: [Tread; 2],
    /// Its wheels' defects as the train file gives them (the truth's description).
    pub defects: Vec<WheelDefects>,
}

impl Axle {
    /// The tread of the wheel on `side` (the train's).
    pub fn tread(&self, side: Side) -> &Tread {
        &self.treads[side as usize]
    }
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
            for (k, &(off, _)) in offsets.iter().enumerate() {
                let radius = entry.wheel_radius(t, k);
                let defects: Vec<WheelDefects> = entry
                    .defects
                    .iter()
                    .filter(|d| d.axle == k + 1)
                    .cloned()
                    .collect();
                let tread = |side: Side| {
                    let on: Vec<_> = defects.iter().filter(|d| d.side == side).collect();
                    Tread::new(radius, &on)
                };
                axles.push(Axle {
                    vehicle: vi,
                    behind_first: front_of_vehicle + (front_offset - off),
                    contact,
                    treads: [tread(Side::Left), tread(Side::Right)],
                    defects,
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
                treads: [Tread::round(1.0), Tread::round(1.0)],
                defects: Vec::new(),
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
