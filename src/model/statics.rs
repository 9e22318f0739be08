//! Static equilibrium of the coupled track–train system under gravity.
//!
//! The dynamic run starts from this state so that no drop of the train onto the rail
//! reaches the measure points. The coupled stiffness (banded rail, vehicle blocks and the
//! contact springs of Eqs. 6–9 linking them) is assembled as a sparse matrix and solved
//! once with faer's sparse Cholesky.

use faer::prelude::*;
use faer::sparse::{SparseColMat, Triplet};
use nalgebra::DVector;

use super::track::Track;
use super::vehicle::{Axle, HalfVehicle};
use super::ModelError;

/// The static state: rail DOFs, each vehicle's DOFs and each wheel's contact force.
#[derive(Debug, Clone)]
pub struct StaticState {
    pub track: Vec<f64>,
    pub vehicles: Vec<DVector<f64>>,
    /// Contact force of every axle (N, positive pressing on the rail), train order.
    pub contact_forces: Vec<f64>,
}

/// Solves K·x = f for the coupled system with every wheel at `positions` (one per axle).
pub fn static_equilibrium(
    track: &Track,
    vehicles: &[HalfVehicle],
    axles: &[Axle],
    positions: &[f64],
) -> Result<StaticState, ModelError> {
    let n = track.n_dofs();
    let mut offsets = Vec::with_capacity(vehicles.len());
    let mut total = n;
    for v in vehicles {
        offsets.push(total);
        total += v.n_dofs();
    }
    let mut trip: Vec<Triplet<usize, usize, f64>> = Vec::new();
    let k = &track.stiffness;
    for i in 0..n {
        for j in i.saturating_sub(k.kd())..=i {
            let a = k.get(i, j);
            if a != 0.0 {
                trip.push(Triplet::new(i, j, a));
                if i != j {
                    trip.push(Triplet::new(j, i, a));
                }
            }
        }
    }
    let mut rhs = vec![0.0; total];
    let mut patches = Vec::with_capacity(axles.len());
    for (vi, v) in vehicles.iter().enumerate() {
        let o = offsets[vi];
        for i in 0..v.n_dofs() {
            rhs[o + i] = v.load[i];
            for j in 0..v.n_dofs() {
                let a = v.stiffness[(i, j)];
                if a != 0.0 {
                    trip.push(Triplet::new(o + i, o + j, a));
                }
            }
        }
        for (&w, &ax) in v.wheel_dofs.iter().zip(&v.axles) {
            let axle = &axles[ax];
            let kc = axle.contact.stiffness;
            let (g, _) = track.patch(positions[ax], axle.contact.segment)?;
            let y = o + w;
            for (&i, &gi) in g.idx.iter().zip(&g.val) {
                for (&j, &gj) in g.idx.iter().zip(&g.val) {
                    trip.push(Triplet::new(i, j, kc * gi * gj));
                }
                trip.push(Triplet::new(i, y, -kc * gi));
                trip.push(Triplet::new(y, i, -kc * gi));
            }
            trip.push(Triplet::new(y, y, kc));
            patches.push((ax, y, g));
        }
    }
    let mat = SparseColMat::<usize, f64>::try_new_from_triplets(total, total, &trip)
        .map_err(|e| ModelError::Numeric(format!("assembling the static system: {e:?}")))?;
    let llt = mat.sp_cholesky(faer::Side::Lower).map_err(|e| {
        ModelError::Numeric(format!("static system is not positive definite: {e:?}"))
    })?;
    let mut x = Mat::<f64>::from_fn(total, 1, |i, _| rhs[i]);
    llt.solve_in_place(x.as_mut());
    let sol: Vec<f64> = (0..total).map(|i| x[(i, 0)]).collect();
    if sol.iter().any(|v| !v.is_finite()) {
        return Err(ModelError::Numeric("static solution is not finite".into()));
    }
    let mut contact_forces = vec![0.0; axles.len()];
    for (ax, y, g) in &patches {
        let f = g.dot(&sol[..n]);
        contact_forces[*ax] = axles[*ax].contact.stiffness * (f - sol[*y]);
        if contact_forces[*ax] <= 0.0 {
            return Err(ModelError::Numeric(format!(
                "axle {} lifts off the rail in static equilibrium",
                ax + 1
            )));
        }
    }
    let vehicles_state = vehicles
        .iter()
        .zip(&offsets)
        .map(|(v, &o)| DVector::from_fn(v.n_dofs(), |i, _| sol[o + i]))
        .collect();
    Ok(StaticState {
        track: sol[..n].to_vec(),
        vehicles: vehicles_state,
        contact_forces,
    })
}
