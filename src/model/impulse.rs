//! The track's answer to a short pulse of wheel force (#17): the rail-foot strain at a
//! measure point while a force hat acts at a fixed position near it, for every position
//! at once.
//!
//! A wheel's force reaches a gauge through the rail's dynamics, M·ü + C·u̇ + K·u = f
//! (Eqs. 1–2). For a force that changes slowly the answer is the elementary function of
//! the basis bank times the force; a landing's spike lasts a millisecond, where the rail's
//! inertia and its Rayleigh damping take part of it. For such a force the gauge's strain
//! is the superposition of its answers to short pulses: ε_p(t) = Σ_k q_k·h_p(ξ_k, t − t_k)
//! for the force's hats q_k·B(t − t_k) at the wheel's positions ξ_k.
//!
//! h_p(ξ, s) is found for every ξ from one run, by reciprocity (Maxwell–Betti): M, C and
//! K are symmetric, and so is the BDF2 transfer (K + C·φ(z) + M·φ(z)²)⁻¹ at every z, so
//! the strain ε_p = s_pᵀu under the force g(ξ)·B(t) (g the contact patch's load vector,
//! Eq. 6) equals the patch's mean displacement g(ξ)ᵀu under the generalised force
//! s_p·B(t) (s_p the strain functional, Eq. 5). The run starts at rest.

use super::track::{SparseVec, Track};
use super::ModelError;

/// The pulse and the run that answers it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pulse {
    /// Half-width of the hat: it rises from 0 to 1 over this time and falls back over
    /// the same, s.
    pub half_width_s: f64,
    /// Output sample rate, Hz: sample k is at k / rate after the hat starts.
    pub rate: f64,
    /// Length of the answer kept, s.
    pub duration_s: f64,
    /// Largest integration step, s.
    pub dt_max: f64,
    /// Length of the contact patch the force is spread over, m (Eqs. 6–8).
    pub segment: f64,
}

/// The strain at one point under a unit hat at each of a list of positions.
#[derive(Debug, Clone, PartialEq)]
pub struct PulseResponse {
    /// The force's positions relative to the point, m, ascending.
    pub offsets: Vec<f64>,
    /// Samples of each answer, from the hat's start at the pulse's rate.
    pub len: usize,
    /// Strain per newton of the hat's peak, `[offset · len + k]`.
    pub strain: Vec<f64>,
}

impl PulseResponse {
    /// The answer to a hat at offset index `j`.
    pub fn at(&self, j: usize) -> &[f64] {
        &self.strain[j * self.len..(j + 1) * self.len]
    }
}

/// The hat B(t): 0 → 1 over [0, w], 1 → 0 over [w, 2w], 0 elsewhere.
pub fn hat(t: f64, w: f64) -> f64 {
    (1.0 - (t - w).abs() / w).max(0.0)
}

/// Runs `track` from rest under the strain functional of `point` times the hat, and
/// records each offset's patch displacement: by reciprocity, the strain at `point` under
/// a unit hat of force at `point + offset`.
pub fn pulse_response(
    track: &Track,
    point: f64,
    offsets: &[f64],
    pulse: &Pulse,
) -> Result<PulseResponse, ModelError> {
    if let Some((field, value)) = super::first_non_positive(&[
        ("half_width_s", pulse.half_width_s),
        ("rate", pulse.rate),
        ("duration_s", pulse.duration_s),
        ("dt_max", pulse.dt_max),
        ("segment", pulse.segment),
    ]) {
        return Err(ModelError::Setting {
            field,
            value,
            why: super::NOT_POSITIVE,
        });
    }
    let load = track.strain_functional(point)?;
    let patches: Vec<SparseVec> = offsets
        .iter()
        .map(|&o| track.patch(point + o, pulse.segment).map(|(g, _)| g))
        .collect::<Result<_, _>>()?;
    let (len, strain) = answer(track, &load, &patches, pulse)?;
    Ok(PulseResponse {
        offsets: offsets.to_vec(),
        len,
        strain,
    })
}

/// The run from rest under `load`·B(t): each of `outputs` dotted with u at every output
/// sample, `[output · len + k]`, and len.
fn answer(
    track: &Track,
    load: &SparseVec,
    outputs: &[SparseVec],
    pulse: &Pulse,
) -> Result<(usize, Vec<f64>), ModelError> {
    let period = 1.0 / pulse.rate;
    let substeps = (period / pulse.dt_max - 1e-9).ceil().max(1.0) as usize;
    let dt = period / substeps as f64;
    let len = (pulse.duration_s * pulse.rate).ceil() as usize + 1;
    let n = track.n_dofs();
    let c1 = 1.5 / dt;
    let factor = track
        .stiffness
        .combine(1.0, &track.damping, c1)
        .combine(1.0, &track.mass, c1 * c1)
        .cholesky()
        .map_err(|e| ModelError::Numeric(format!("pulse response: {e}")))?;
    let (mut u, mut u_prev) = (vec![0.0; n], vec![0.0; n]);
    let (mut v, mut v_prev) = (vec![0.0; n], vec![0.0; n]);
    let (mut a, mut b, mut rhs) = (vec![0.0; n], vec![0.0; n], vec![0.0; n]);
    let mut out = vec![0.0; outputs.len() * len];
    for step in 1..(len - 1) * substeps + 1 {
        // BDF2: u̇ₙ₊₁ = c1·uₙ₊₁ − aₙ, üₙ₊₁ = c1·u̇ₙ₊₁ − bₙ.
        for i in 0..n {
            a[i] = (2.0 * u[i] - 0.5 * u_prev[i]) / dt;
            b[i] = (2.0 * v[i] - 0.5 * v_prev[i]) / dt;
        }
        rhs.iter_mut().for_each(|r| *r = 0.0);
        load.axpy(hat(step as f64 * dt, pulse.half_width_s), &mut rhs);
        track.damping.mul_add(1.0, &a, &mut rhs);
        for i in 0..n {
            b[i] += c1 * a[i];
        }
        track.mass.mul_add(1.0, &b, &mut rhs);
        factor.solve_in_place(&mut rhs);
        std::mem::swap(&mut u_prev, &mut u);
        std::mem::swap(&mut u, &mut rhs);
        std::mem::swap(&mut v_prev, &mut v);
        for i in 0..n {
            v[i] = c1 * u[i] - a[i];
        }
        if step % substeps == 0 {
            let k = step / substeps;
            for (j, g) in outputs.iter().enumerate() {
                out[j * len + k] = g.dot(&u);
            }
        }
    }
    Ok((len, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::track::{Mesh, MeshParams, TrackParams};

    fn track() -> Track {
        let tp = TrackParams::default().spanning(40.0, 80.0);
        let mesh = Mesh::build(&tp, &MeshParams::default(), &[60.3]).unwrap();
        Track::assemble(&tp, mesh).unwrap()
    }

    #[test]
    fn the_answer_by_reciprocity_is_the_direct_one() {
        let t = track();
        let pulse = Pulse {
            half_width_s: 5e-4,
            rate: 10_000.0,
            duration_s: 0.01,
            dt_max: 2e-5,
            segment: 0.01,
        };
        let offsets = [-0.9, -0.3, 0.0, 0.25];
        let r = pulse_response(&t, 60.3, &offsets, &pulse).unwrap();
        let strain = t.strain_functional(60.3).unwrap();
        let peak = r.strain.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (j, &o) in offsets.iter().enumerate() {
            // The force at the offset, the strain at the point.
            let (g, _) = t.patch(60.3 + o, 0.01).unwrap();
            let (_, direct) = answer(&t, &g, std::slice::from_ref(&strain), &pulse).unwrap();
            for (a, b) in r.at(j).iter().zip(&direct) {
                assert!((a - b).abs() < 1e-6 * peak, "offset {o}: {a} against {b}");
            }
        }
    }

    #[test]
    fn a_slow_pulse_gives_the_static_influence_line() {
        // A hat of 8 s: at its peak the rail is in static equilibrium to within the lags
        // of its damping over the ramp (β_r = 3 ms and C_t/K_t = 5 ms against 8 s).
        // Measured: 0.04–0.18 % (the most at −0.6 m, where the line is small); 2 s gives
        // 0.17–0.73 %, a lag's 1/w.
        let t = track();
        let pulse = Pulse {
            half_width_s: 8.0,
            rate: 100.0,
            duration_s: 8.0,
            dt_max: 1e-3,
            segment: 0.01,
        };
        let offsets = [-0.6, -0.3, 0.0, 0.3, 1.2];
        let r = pulse_response(&t, 60.3, &offsets, &pulse).unwrap();
        let k = t.stiffness.cholesky().unwrap();
        let strain = t.strain_functional(60.3).unwrap();
        for (j, &o) in offsets.iter().enumerate() {
            let (g, _) = t.patch(60.3 + o, 0.01).unwrap();
            let mut u = vec![0.0; t.n_dofs()];
            g.axpy(1.0, &mut u);
            k.solve_in_place(&mut u);
            let statics = strain.dot(&u);
            let at_peak = r.at(j)[r.len - 1];
            assert!(
                (at_peak / statics - 1.0).abs() < 0.005,
                "offset {o}: {at_peak} against {statics}"
            );
        }
    }
}
