//! Helpers shared by the integration tests.

use std::path::PathBuf;

use railwim::layout::Layout;
use railwim::model::track::{Mesh, MeshParams, SparseVec, Track, TrackParams};
use railwim::model::vehicle::TrainSpec;

pub fn fixture(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures")
        .join(rel)
}

pub fn benchmark_train() -> TrainSpec {
    TrainSpec::load(&fixture("trains/benchmark.toml")).expect("benchmark train")
}

pub fn layout(name: &str) -> Layout {
    Layout::load(&fixture(&format!("layouts/{name}.toml"))).expect("layout")
}

/// Static rail-foot strain (µε) at `at` under a load vector `load` (N per DOF).
pub fn static_strain(track: &Track, load: &SparseVec, at: f64) -> f64 {
    let mut u = vec![0.0; track.n_dofs()];
    load.axpy(1.0, &mut u);
    track
        .stiffness
        .cholesky()
        .expect("SPD")
        .solve_in_place(&mut u);
    track.strain_functional(at).expect("on track").dot(&u) * 1e6
}

/// A track and mesh refined at `points`.
pub fn track_with(params: &TrackParams, mesh: &MeshParams, points: &[f64]) -> Track {
    Track::assemble(params, Mesh::build(params, mesh, points).expect("mesh")).expect("track")
}

pub fn rel_err(a: f64, b: f64) -> f64 {
    (a - b).abs() / b.abs()
}
