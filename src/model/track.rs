//! The infrastructure model of paper section 3.1: an Euler–Bernoulli rail (Eq. 1) on
//! Kisiłowski one-DOF sleeper–ballast systems (Eq. 3, Table 2), discretised with Hermite
//! cubic elements on a graded mesh, with Rayleigh damping on the rail (Eq. 2).
//!
//! DOF layout: node `i` carries the vertical displacement v (index 2i, upward positive)
//! and the rotation θ = ∂v/∂x (index 2i+1). Each sleeper sits under a node and its lumped
//! mass moves with it. The matrices are banded with half-bandwidth 3.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::banded::SymBand;

#[derive(Debug, Error, PartialEq)]
pub enum TrackError {
    #[error("track parameter `{field}` = {value} is invalid: {why}")]
    Invalid {
        field: &'static str,
        value: f64,
        why: &'static str,
    },
    #[error("position {position} m is outside the track ({start} m to {end} m)")]
    OutsideTrack { position: f64, start: f64, end: f64 },
}

/// Longest track the model accepts, in sleepers (60 km at 0.6 m).
pub const MAX_SLEEPERS: usize = 100_000;

/// Most DOFs a mesh may have.
pub const MAX_DOFS: usize = 4_000_000;

/// Rail and sleeper–ballast parameters: paper Tables 1 and 2.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TrackParams {
    /// Young's modulus E, Pa.
    pub young_modulus: f64,
    /// Density ρ, kg/m³.
    pub density: f64,
    /// Section area A, m².
    pub area: f64,
    /// Second moment of area I, m⁴.
    pub inertia: f64,
    /// Rayleigh mass coefficient α_r, 1/s (Eq. 2).
    pub rayleigh_alpha: f64,
    /// Rayleigh stiffness coefficient β_r, s (Eq. 2).
    pub rayleigh_beta: f64,
    /// Distance y_f from the neutral axis to the rail foot, m (negative: below).
    pub foot_distance: f64,
    /// Sleeper–ballast lumped mass m_t, kg.
    pub sleeper_mass: f64,
    /// Sleeper–ballast stiffness K_t, N/m.
    pub sleeper_stiffness: f64,
    /// Sleeper–ballast damping C_t, N·s/m.
    pub sleeper_damping: f64,
    /// Sleeper spacing l, m.
    pub sleeper_spacing: f64,
    /// Position of the first sleeper L_I, m.
    pub start: f64,
    /// Number of sleepers N_t. The track ends at L_F = L_I + (N_t − 1)·l.
    pub sleepers: usize,
    /// How the sleepers support the rail.
    pub support: Support,
    /// Scatter of the sleepers about the nominal m_t, K_t, C_t: each sleeper's stiffness
    /// and damping are scaled by independent factors drawn uniformly in [1 − s, 1 + s]
    /// (a real track: "sleepers differ"). 0 (the default) is the paper's uniform track.
    /// Discrete support only, as are `weak_sleepers`.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub sleeper_scatter: f64,
    /// Seed of that scatter; the factors depend on the sleeper's place on the sleeper
    /// grid (its position / spacing), not on where the modelled track starts.
    #[serde(default, skip_serializing_if = "is_zero_u64")]
    pub scatter_seed: u64,
    /// Sleepers whose support differs from the rest (a hanging or a stiffened sleeper).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub weak_sleepers: Vec<WeakSleeper>,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_u64(x: &u64) -> bool {
    *x == 0
}

/// One sleeper with its own support, on top of any scatter.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WeakSleeper {
    /// Position of the sleeper, m (the nearest sleeper of the grid is taken).
    pub position: f64,
    /// Factor on its stiffness K_t (e.g. 0.2 for a hanging sleeper).
    pub stiffness_factor: f64,
    /// Factor on its damping C_t.
    #[serde(default = "one")]
    pub damping_factor: f64,
}

fn one() -> f64 {
    1.0
}

/// Support of the rail.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Support {
    /// The paper's model: one Kisiłowski system under every sleeper node.
    Discrete,
    /// A Winkler foundation: the sleeper stiffness, damping and mass smeared at K_t/l,
    /// C_t/l and m_t/l per metre. Only for checks against closed forms.
    Smeared,
}

impl Default for TrackParams {
    fn default() -> Self {
        TrackParams {
            young_modulus: 2.1e11,
            density: 7.8e3,
            area: 7.686e-3,
            inertia: 3.055e-5,
            rayleigh_alpha: 30.0,
            rayleigh_beta: 0.003,
            foot_distance: -0.081,
            sleeper_mass: 10.0,
            sleeper_stiffness: 5.0e7,
            sleeper_damping: 2.5e5,
            sleeper_spacing: 0.6,
            start: 0.0,
            sleepers: 201,
            support: Support::Discrete,
            sleeper_scatter: 0.0,
            scatter_seed: 0,
            weak_sleepers: Vec::new(),
        }
    }
}

impl TrackParams {
    pub fn ei(&self) -> f64 {
        self.young_modulus * self.inertia
    }

    /// Rail mass per metre ρA, kg/m.
    pub fn rho_a(&self) -> f64 {
        self.density * self.area
    }

    pub fn end(&self) -> f64 {
        self.start + (self.sleepers.saturating_sub(1)) as f64 * self.sleeper_spacing
    }

    pub fn validate(&self) -> Result<(), TrackError> {
        let positive = [
            ("young_modulus", self.young_modulus),
            ("density", self.density),
            ("area", self.area),
            ("inertia", self.inertia),
            ("sleeper_stiffness", self.sleeper_stiffness),
            ("sleeper_spacing", self.sleeper_spacing),
        ];
        if let Some((field, value)) = crate::model::first_non_positive(&positive) {
            return Err(TrackError::Invalid {
                field,
                value,
                why: crate::model::NOT_POSITIVE,
            });
        }
        let non_negative = [
            ("rayleigh_alpha", self.rayleigh_alpha),
            ("rayleigh_beta", self.rayleigh_beta),
            ("sleeper_mass", self.sleeper_mass),
            ("sleeper_damping", self.sleeper_damping),
        ];
        for (field, value) in non_negative {
            if !(value.is_finite() && value >= 0.0) {
                return Err(TrackError::Invalid {
                    field,
                    value,
                    why: "must be a non-negative finite number",
                });
            }
        }
        if !(self.foot_distance.is_finite() && self.foot_distance != 0.0) {
            return Err(TrackError::Invalid {
                field: "foot_distance",
                value: self.foot_distance,
                why: "must be a non-zero finite number",
            });
        }
        if self.sleepers > MAX_SLEEPERS {
            return Err(TrackError::Invalid {
                field: "sleepers",
                value: self.sleepers as f64,
                why: "more than 100,000 sleepers: the train or layout positions are absurd",
            });
        }
        if self.sleepers < 3 {
            return Err(TrackError::Invalid {
                field: "sleepers",
                value: self.sleepers as f64,
                why: "at least 3 sleepers are needed",
            });
        }
        if !(self.sleeper_scatter.is_finite() && (0.0..1.0).contains(&self.sleeper_scatter)) {
            return Err(TrackError::Invalid {
                field: "sleeper_scatter",
                value: self.sleeper_scatter,
                why: "must lie in [0, 1)",
            });
        }
        for w in &self.weak_sleepers {
            for (field, value) in [
                ("weak_sleepers.position", w.position),
                ("weak_sleepers.stiffness_factor", w.stiffness_factor),
                ("weak_sleepers.damping_factor", w.damping_factor),
            ] {
                if !value.is_finite() || (field != "weak_sleepers.position" && value < 0.0) {
                    return Err(TrackError::Invalid {
                        field,
                        value,
                        why: "must be finite (factors non-negative)",
                    });
                }
            }
        }
        if !self.start.is_finite() {
            return Err(TrackError::Invalid {
                field: "start",
                value: self.start,
                why: "must be finite",
            });
        }
        Ok(())
    }

    /// Stiffness and damping factors of the sleeper at `x` (a grid position): the scatter
    /// then any weak sleeper there. (1, 1) on the paper's uniform track.
    pub fn sleeper_factors(&self, x: f64) -> (f64, f64) {
        let l = self.sleeper_spacing;
        let grid = (x / l).round() as i64;
        let (mut k, mut c) = (1.0, 1.0);
        if self.sleeper_scatter > 0.0 {
            let s = self.sleeper_scatter;
            k *= 1.0 + s * unit_draw(self.scatter_seed, grid, 0);
            c *= 1.0 + s * unit_draw(self.scatter_seed, grid, 1);
        }
        for w in &self.weak_sleepers {
            if (w.position / l).round() as i64 == grid {
                k *= w.stiffness_factor;
                c *= w.damping_factor;
            }
        }
        (k, c)
    }

    /// The stretch of this track that covers `from..to` with whole sleepers of its grid
    /// (shortened where the track is longer, extended where it is shorter). A model of
    /// a few metres needs no more: the rail's deflection under a load decays within a
    /// few metres on its foundation.
    pub fn spanning(&self, from: f64, to: f64) -> TrackParams {
        let l = self.sleeper_spacing;
        let mut t = self.clone();
        if from > t.start {
            let drop = ((from - t.start) / l).floor() as usize;
            let drop = drop.min(t.sleepers.saturating_sub(3));
            t.start += drop as f64 * l;
            t.sleepers -= drop;
        }
        if to < t.end() {
            let drop = ((t.end() - to) / l).floor() as usize;
            let drop = drop.min(t.sleepers.saturating_sub(3));
            t.sleepers -= drop;
        }
        t.covering(from, to)
    }

    /// The same track, extended by whole sleepers on the sleeper grid so that it covers
    /// `from..to` (never shortened). Callers check the result with [`TrackParams::validate`],
    /// which bounds the track length.
    pub fn covering(&self, from: f64, to: f64) -> TrackParams {
        let l = self.sleeper_spacing;
        let mut t = self.clone();
        if from < t.start {
            let extra = ((t.start - from) / l).ceil().min(MAX_SLEEPERS as f64) as usize;
            t.start -= extra as f64 * l;
            t.sleepers = t.sleepers.saturating_add(extra);
        }
        if to > t.end() {
            let extra = ((to - t.end()) / l).ceil().min(MAX_SLEEPERS as f64) as usize;
            t.sleepers = t.sleepers.saturating_add(extra);
        }
        t
    }
}

/// A reproducible draw in [−1, 1] for sleeper `grid`, stream `which` (SplitMix64 of the
/// seed and the sleeper's grid index).
fn unit_draw(seed: u64, grid: i64, which: u64) -> f64 {
    let mut z = seed
        .wrapping_add((grid as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15))
        .wrapping_add(which.wrapping_mul(0xD1B5_4A32_D192_ED03));
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    2.0 * ((z >> 11) as f64 / (1u64 << 53) as f64) - 1.0
}

/// How the rail is discretised.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MeshParams {
    /// Element size far from the measure points, m.
    pub coarse: f64,
    /// Element size at a measure point, m.
    pub fine: f64,
    /// Half-width of the zone of uniform fine elements around each measure point, m.
    pub fine_half_width: f64,
    /// Growth of the element size with distance beyond the fine zone (m per m), i.e. a
    /// geometric grading with ratio 1 + growth between neighbouring elements.
    pub growth: f64,
}

impl Default for MeshParams {
    fn default() -> Self {
        MeshParams {
            coarse: 0.3,
            fine: 0.002,
            fine_half_width: 0.02,
            growth: 0.25,
        }
    }
}

/// A graded 1-D mesh with nodes at every sleeper and every measure point.
#[derive(Debug, Clone)]
pub struct Mesh {
    pub nodes: Vec<f64>,
    /// Node index of every sleeper.
    pub sleeper_nodes: Vec<usize>,
}

impl Mesh {
    /// Builds the mesh; `points` (the measure points) become refined nodes.
    pub fn build(
        track: &TrackParams,
        mesh: &MeshParams,
        points: &[f64],
    ) -> Result<Mesh, TrackError> {
        if let Some((field, value)) = crate::model::first_non_positive(&[
            ("mesh.coarse", mesh.coarse),
            ("mesh.fine", mesh.fine),
            ("mesh.growth", mesh.growth),
        ]) {
            return Err(TrackError::Invalid {
                field,
                value,
                why: crate::model::NOT_POSITIVE,
            });
        }
        track.validate()?;
        if mesh.fine > mesh.coarse {
            return Err(TrackError::Invalid {
                field: "mesh.fine",
                value: mesh.fine,
                why: "must not exceed mesh.coarse",
            });
        }
        let (start, end) = (track.start, track.end());
        // A rough element count, to refuse meshes that cannot fit in memory.
        let coarse_elems = (end - start) / mesh.coarse;
        let fine_elems = points.len() as f64
            * (2.0 * mesh.fine_half_width / mesh.fine
                + 2.0 / mesh.growth * (mesh.coarse / mesh.fine).ln());
        if 2.0 * (coarse_elems + fine_elems) > MAX_DOFS as f64 {
            return Err(TrackError::Invalid {
                field: "mesh.fine",
                value: mesh.fine,
                why: "the mesh would exceed 4 million DOFs",
            });
        }
        for &p in points {
            if !(p > start && p < end) {
                return Err(TrackError::OutsideTrack {
                    position: p,
                    start,
                    end,
                });
            }
        }
        let size_at = |x: f64| -> f64 {
            let mut h = mesh.coarse;
            for &p in points {
                let d = ((x - p).abs() - mesh.fine_half_width).max(0.0);
                h = h.min(mesh.fine + mesh.growth * d);
            }
            h
        };
        let l = track.sleeper_spacing;
        let mut breaks: Vec<f64> = (0..track.sleepers).map(|k| start + k as f64 * l).collect();
        breaks.extend_from_slice(points);
        breaks.sort_by(f64::total_cmp);
        breaks.dedup_by(|a, b| (*a - *b).abs() < 1e-9);
        let mut nodes = vec![breaks[0]];
        for w in breaks.windows(2) {
            let (a, b) = (w[0], w[1]);
            // March with the local size, then stretch the steps to end exactly at b.
            let mut steps = Vec::new();
            let mut x = a;
            while x < b - 1e-12 {
                let h0 = size_at(x);
                let h = size_at(x + 0.5 * h0).min(h0);
                steps.push(h);
                x += h;
            }
            // Drop a last sliver by stretching the others, unless that would make an
            // element longer than the coarse size.
            if steps.len() > 1 {
                let overshoot = x - b;
                let last = steps[steps.len() - 1];
                let rest: f64 = steps[..steps.len() - 1].iter().sum();
                let longest = steps[..steps.len() - 1].iter().cloned().fold(0.0, f64::max);
                if overshoot > 0.5 * last && longest * (b - a) / rest <= mesh.coarse * 1.001 {
                    steps.pop();
                }
            }
            let total: f64 = steps.iter().sum();
            let scale = (b - a) / total;
            let mut x = a;
            for (k, h) in steps.iter().enumerate() {
                x = if k + 1 == steps.len() {
                    b
                } else {
                    x + h * scale
                };
                nodes.push(x);
            }
        }
        let sleeper_nodes = (0..track.sleepers)
            .map(|k| {
                let xs = start + k as f64 * l;
                nearest_node(&nodes, xs)
            })
            .collect();
        Ok(Mesh {
            nodes,
            sleeper_nodes,
        })
    }

    pub fn n_dofs(&self) -> usize {
        2 * self.nodes.len()
    }

    pub fn n_elements(&self) -> usize {
        self.nodes.len() - 1
    }

    /// Index of the element containing x (at an interior node, the element to its right),
    /// if on the mesh.
    pub fn element_at(&self, x: f64) -> Option<usize> {
        let n = self.nodes.len();
        if !(x >= self.nodes[0] && x <= self.nodes[n - 1]) {
            return None;
        }
        let k = self.nodes.partition_point(|&p| p <= x);
        Some(k.saturating_sub(1).min(n - 2))
    }

    /// Node index at position x (within 1 µm), if there is one.
    pub fn node_at(&self, x: f64) -> Option<usize> {
        let k = nearest_node(&self.nodes, x);
        ((self.nodes[k] - x).abs() < 1e-6).then_some(k)
    }

    /// Smallest element length.
    pub fn min_element(&self) -> f64 {
        self.nodes
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(f64::INFINITY, f64::min)
    }
}

fn nearest_node(nodes: &[f64], x: f64) -> usize {
    let k = nodes.partition_point(|&p| p < x);
    if k == 0 {
        0
    } else if k == nodes.len() {
        nodes.len() - 1
    } else if (nodes[k] - x).abs() < (x - nodes[k - 1]).abs() {
        k
    } else {
        k - 1
    }
}

/// Hermite cubic shape functions on an element of length h at local coordinate ξ ∈ [0, 1]:
/// values, first and second derivatives with respect to x.
pub fn hermite(h: f64, xi: f64) -> ([f64; 4], [f64; 4], [f64; 4]) {
    let (x2, x3) = (xi * xi, xi * xi * xi);
    let n = [
        1.0 - 3.0 * x2 + 2.0 * x3,
        h * (xi - 2.0 * x2 + x3),
        3.0 * x2 - 2.0 * x3,
        h * (x3 - x2),
    ];
    let d = [
        (-6.0 * xi + 6.0 * x2) / h,
        1.0 - 4.0 * xi + 3.0 * x2,
        (6.0 * xi - 6.0 * x2) / h,
        3.0 * x2 - 2.0 * xi,
    ];
    let dd = [
        (-6.0 + 12.0 * xi) / (h * h),
        (-4.0 + 6.0 * xi) / h,
        (6.0 - 12.0 * xi) / (h * h),
        (-2.0 + 6.0 * xi) / h,
    ];
    (n, d, dd)
}

/// ∫₀^ξ N(s) ds · h: the antiderivatives (in x) of the Hermite shape functions.
fn hermite_integral(h: f64, xi: f64) -> [f64; 4] {
    let (x2, x3, x4) = (xi * xi, xi * xi * xi, xi * xi * xi * xi);
    [
        h * (xi - x3 + 0.5 * x4),
        h * h * (0.5 * x2 - 2.0 / 3.0 * x3 + 0.25 * x4),
        h * (x3 - 0.5 * x4),
        h * h * (0.25 * x4 - x3 / 3.0),
    ]
}

/// A sparse vector over track DOFs.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SparseVec {
    pub idx: Vec<usize>,
    pub val: Vec<f64>,
}

impl SparseVec {
    pub fn dot(&self, x: &[f64]) -> f64 {
        self.idx
            .iter()
            .zip(&self.val)
            .map(|(&i, &v)| v * x[i])
            .sum()
    }

    /// x += s·self.
    pub fn axpy(&self, s: f64, x: &mut [f64]) {
        for (&i, &v) in self.idx.iter().zip(&self.val) {
            x[i] += s * v;
        }
    }

    /// Adds `v` at index `i` (merging with an existing entry).
    pub fn push(&mut self, i: usize, v: f64) {
        if let Some(k) = self.idx.iter().rposition(|&j| j == i) {
            self.val[k] += v;
        } else {
            self.idx.push(i);
            self.val.push(v);
        }
    }
}

/// The assembled track: mesh plus banded mass, stiffness and damping matrices.
#[derive(Debug, Clone)]
pub struct Track {
    pub params: TrackParams,
    pub mesh: Mesh,
    pub mass: SymBand,
    pub stiffness: SymBand,
    pub damping: SymBand,
}

impl Track {
    pub fn assemble(params: &TrackParams, mesh: Mesh) -> Result<Track, TrackError> {
        params.validate()?;
        let n = mesh.n_dofs();
        let mut mrail = SymBand::zeros(n, 3);
        let mut krail = SymBand::zeros(n, 3);
        let mut kfound = SymBand::zeros(n, 3);
        let mut cfound = SymBand::zeros(n, 3);
        let mut mfound = SymBand::zeros(n, 3);
        let (ei, rho_a) = (params.ei(), params.rho_a());
        for e in 0..mesh.n_elements() {
            let h = mesh.nodes[e + 1] - mesh.nodes[e];
            let ke = element_stiffness(ei, h);
            let me = element_mass(rho_a, h);
            let dofs = [2 * e, 2 * e + 1, 2 * e + 2, 2 * e + 3];
            for a in 0..4 {
                for b in 0..=a {
                    krail.add(dofs[a], dofs[b], ke[a][b]);
                    mrail.add(dofs[a], dofs[b], me[a][b]);
                }
            }
            if params.support == Support::Smeared {
                // ∫NNᵀ dx is the element mass matrix divided by ρA.
                let nn = element_mass(1.0, h);
                let l = params.sleeper_spacing;
                for a in 0..4 {
                    for b in 0..=a {
                        kfound.add(dofs[a], dofs[b], params.sleeper_stiffness / l * nn[a][b]);
                        cfound.add(dofs[a], dofs[b], params.sleeper_damping / l * nn[a][b]);
                        mfound.add(dofs[a], dofs[b], params.sleeper_mass / l * nn[a][b]);
                    }
                }
            }
        }
        // Eq. (2): Rayleigh damping on the rail only.
        let mut damping = mrail
            .combine(params.rayleigh_alpha, &krail, params.rayleigh_beta)
            .combine(1.0, &cfound, 1.0);
        let mut mass = mrail.combine(1.0, &mfound, 1.0);
        let mut stiffness = krail.combine(1.0, &kfound, 1.0);
        if params.support == Support::Discrete {
            for &node in &mesh.sleeper_nodes {
                let d = 2 * node;
                let (fk, fc) = params.sleeper_factors(mesh.nodes[node]);
                mass.add(d, d, params.sleeper_mass);
                stiffness.add(d, d, fk * params.sleeper_stiffness);
                damping.add(d, d, fc * params.sleeper_damping);
            }
        }
        Ok(Track {
            params: params.clone(),
            mesh,
            mass,
            stiffness,
            damping,
        })
    }

    pub fn n_dofs(&self) -> usize {
        self.mesh.n_dofs()
    }

    /// Consistent load vector of a unit load spread uniformly over the contact segment
    /// [x − β/2, x + β/2] (Eqs. 6–8), and its derivative with respect to x. The same
    /// vector gives the mean rail displacement under the segment, f = gᵀu (Eq. 6).
    pub fn patch(&self, x: f64, beta: f64) -> Result<(SparseVec, SparseVec), TrackError> {
        let mut g = SparseVec::default();
        let mut dg = SparseVec::default();
        self.patch_into(x, beta, &mut g, &mut dg)?;
        Ok((g, dg))
    }

    /// [`Track::patch`] into reused buffers.
    pub fn patch_into(
        &self,
        x: f64,
        beta: f64,
        g: &mut SparseVec,
        dg: &mut SparseVec,
    ) -> Result<(), TrackError> {
        g.idx.clear();
        g.val.clear();
        dg.idx.clear();
        dg.val.clear();
        let nodes = &self.mesh.nodes;
        let (a, b) = (x - 0.5 * beta, x + 0.5 * beta);
        let (start, end) = (nodes[0], nodes[nodes.len() - 1]);
        if !(a >= start && b <= end) {
            return Err(TrackError::OutsideTrack {
                position: x,
                start,
                end,
            });
        }
        let first = self.mesh.element_at(a).unwrap_or(0);
        let mut e = first;
        let mut last = first;
        while e < self.mesh.n_elements() && nodes[e] < b {
            let (x0, x1) = (nodes[e], nodes[e + 1]);
            let h = x1 - x0;
            let s = (a.max(x0) - x0) / h;
            let t = (b.min(x1) - x0) / h;
            if t > s {
                let fs = hermite_integral(h, s);
                let ft = hermite_integral(h, t);
                for k in 0..4 {
                    g.push(2 * e + k, (ft[k] - fs[k]) / beta);
                }
            }
            last = e;
            e += 1;
        }
        // d/dx ∫_a^b N = N(b) − N(a), each taken in the element that holds it.
        for (el, pos, sign) in [(last, b, 1.0), (first, a, -1.0)] {
            let (x0, x1) = (nodes[el], nodes[el + 1]);
            let h = x1 - x0;
            let (n, _, _) = hermite(h, ((pos - x0) / h).clamp(0.0, 1.0));
            for (k, nk) in n.iter().enumerate() {
                dg.push(2 * el + k, sign * nk / beta);
            }
        }
        Ok(())
    }

    /// Sparse functional giving the rail-foot strain ε = −y_f·∂²v/∂x² (Eq. 5) at x, in
    /// strain. At a node the curvatures of the two adjacent elements are averaged.
    pub fn strain_functional(&self, x: f64) -> Result<SparseVec, TrackError> {
        let nodes = &self.mesh.nodes;
        let yf = self.params.foot_distance;
        let mut s = SparseVec::default();
        let mut add_element = |e: usize, xi: f64, w: f64| {
            let h = nodes[e + 1] - nodes[e];
            let (_, _, dd) = hermite(h, xi);
            for (k, ddk) in dd.iter().enumerate() {
                s.push(2 * e + k, -yf * w * ddk);
            }
        };
        match self.mesh.node_at(x) {
            Some(i) if i > 0 && i + 1 < nodes.len() => {
                add_element(i - 1, 1.0, 0.5);
                add_element(i, 0.0, 0.5);
            }
            _ => {
                let e = self.mesh.element_at(x).ok_or(TrackError::OutsideTrack {
                    position: x,
                    start: nodes[0],
                    end: nodes[nodes.len() - 1],
                })?;
                let h = nodes[e + 1] - nodes[e];
                add_element(e, (x - nodes[e]) / h, 1.0);
            }
        }
        Ok(s)
    }
}

/// Euler–Bernoulli beam element stiffness (Hermite cubics).
pub fn element_stiffness(ei: f64, h: f64) -> [[f64; 4]; 4] {
    let c = ei / (h * h * h);
    let (h2, h1) = (h * h, h);
    [
        [12.0 * c, 6.0 * h1 * c, -12.0 * c, 6.0 * h1 * c],
        [6.0 * h1 * c, 4.0 * h2 * c, -6.0 * h1 * c, 2.0 * h2 * c],
        [-12.0 * c, -6.0 * h1 * c, 12.0 * c, -6.0 * h1 * c],
        [6.0 * h1 * c, 2.0 * h2 * c, -6.0 * h1 * c, 4.0 * h2 * c],
    ]
}

/// Consistent mass matrix of a Hermite beam element.
pub fn element_mass(rho_a: f64, h: f64) -> [[f64; 4]; 4] {
    let c = rho_a * h / 420.0;
    let h2 = h * h;
    [
        [156.0 * c, 22.0 * h * c, 54.0 * c, -13.0 * h * c],
        [22.0 * h * c, 4.0 * h2 * c, 13.0 * h * c, -3.0 * h2 * c],
        [54.0 * c, 13.0 * h * c, 156.0 * c, -22.0 * h * c],
        [-13.0 * h * c, -3.0 * h2 * c, -22.0 * h * c, 4.0 * h2 * c],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patch_vector_carries_unit_load_and_moves_consistently() {
        let tp = TrackParams::default();
        let mesh = Mesh::build(&tp, &MeshParams::default(), &[60.3]).unwrap();
        let track = Track::assemble(&tp, mesh).unwrap();
        for &x in &[30.02, 60.3, 60.301, 60.0, 59.995] {
            let (g, dg) = track.patch(x, 0.01).unwrap();
            // Sum of vertical components = 1 (the shape functions of v sum to one).
            let total: f64 = g
                .idx
                .iter()
                .zip(&g.val)
                .filter(|(i, _)| *i % 2 == 0)
                .map(|(_, v)| v)
                .sum();
            assert!((total - 1.0).abs() < 1e-12, "x={x}: {total}");
            // Derivative against a finite difference.
            let eps = 1e-7;
            let (gp, _) = track.patch(x + eps, 0.01).unwrap();
            let (gm, _) = track.patch(x - eps, 0.01).unwrap();
            let u: Vec<f64> = (0..track.n_dofs())
                .map(|i| ((i as f64) * 0.013).sin())
                .collect();
            let fd = (gp.dot(&u) - gm.dot(&u)) / (2.0 * eps);
            assert!(
                (fd - dg.dot(&u)).abs() < 1e-5 * (1.0 + fd.abs()),
                "x={x}: {fd} vs {}",
                dg.dot(&u)
            );
        }
    }

    #[test]
    fn mesh_has_nodes_at_sleepers_and_points_and_is_graded() {
        let tp = TrackParams::default();
        let mp = MeshParams::default();
        let mesh = Mesh::build(&tp, &mp, &[60.3, 65.1]).unwrap();
        assert!(mesh.node_at(60.3).is_some() && mesh.node_at(65.1).is_some());
        for (k, &node) in mesh.sleeper_nodes.iter().enumerate() {
            assert!((mesh.nodes[node] - 0.6 * k as f64).abs() < 1e-9);
        }
        assert!(mesh.min_element() > 0.5 * mp.fine);
        let max = mesh
            .nodes
            .windows(2)
            .map(|w| w[1] - w[0])
            .fold(0.0, f64::max);
        assert!(max <= mp.coarse * 1.01, "{max}");
    }
}
