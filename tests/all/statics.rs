//! Static checks of the rail model against closed forms and the paper's nominal loads.

use railwim::model::statics::static_equilibrium;
use railwim::model::track::{MeshParams, SparseVec, Support, TrackParams};
use railwim::model::vehicle::Train;
use railwim::pass::Side;

use crate::common::*;

const P: f64 = 65_000.0;

fn point_load(track: &railwim::model::track::Track, x: f64) -> SparseVec {
    let node = track.mesh.node_at(x).expect("load at a node");
    SparseVec {
        idx: vec![2 * node],
        val: vec![-P],
    }
}

/// Exact static curvature under a point load at mid-bay of a symmetric beam on discrete
/// springs, by the transfer-matrix method over the half beam (independent of the FEM).
fn transfer_matrix_curvature(params: &TrackParams, half_bays: usize) -> f64 {
    // State [w, w', w'', w'''] along the half beam from the load (x = 0+) to the free end.
    let ei = params.ei();
    let l = params.sleeper_spacing;
    let k = params.sleeper_stiffness;
    let propagate = |s: [f64; 4], d: f64| -> [f64; 4] {
        [
            s[0] + s[1] * d + s[2] * d * d / 2.0 + s[3] * d * d * d / 6.0,
            s[1] + s[2] * d + s[3] * d * d / 2.0,
            s[2] + s[3] * d,
            s[3],
        ]
    };
    let end_state = |w0: f64, k0: f64, shear: f64| -> [f64; 4] {
        let mut s = [w0, 0.0, k0, shear];
        // First sleeper half a bay from the load, then one every bay; the beam ends at the
        // last sleeper (free end just past the spring).
        s = propagate(s, 0.5 * l);
        for bay in 0..half_bays {
            s[3] -= k * s[0] / ei; // EI·[w'''] = −k·w: the spring pushes back
            if bay + 1 < half_bays {
                s = propagate(s, l);
            }
        }
        s
    };
    // Linear in (w0, k0): end conditions w'' = 0, w''' = 0.
    let base = end_state(0.0, 0.0, -P / (2.0 * ei));
    let dw = end_state(1.0, 0.0, 0.0);
    let dk = end_state(0.0, 1.0, 0.0);
    let (a11, a12, b1) = (dw[2], dk[2], -base[2]);
    let (a21, a22, b2) = (dw[3], dk[3], -base[3]);
    let det = a11 * a22 - a12 * a21;
    let k0 = (a11 * b2 - a21 * b1) / det;
    -params.foot_distance * k0 * 1e6
}

#[test]
fn point_load_at_mid_bay_matches_exact_discrete_support_solution() {
    // 20 sleepers, load at mid-bay in the centre (5.7 m): symmetric, 10 sleepers a side.
    let params = TrackParams {
        sleepers: 20,
        ..TrackParams::default()
    };
    let exact = transfer_matrix_curvature(&params, 10);
    // Nodes at sleepers and at the load only: Hermite elements are then exact.
    let mesh = MeshParams {
        coarse: 0.3,
        fine: 0.3,
        fine_half_width: 0.0,
        growth: 1.0,
    };
    let track = track_with(&params, &mesh, &[5.7]);
    let fem = static_strain(&track, &point_load(&track, 5.7), 5.7);
    println!("discrete support: FEM {fem:.6} µε, transfer matrix {exact:.6} µε");
    assert!(rel_err(fem, exact) < 1e-9, "{fem} vs {exact}");
    assert!(fem > 150.0 && fem < 175.0);
}

#[test]
fn smeared_support_matches_winkler_closed_form() {
    let params = TrackParams {
        support: Support::Smeared,
        ..TrackParams::default()
    };
    let k = params.sleeper_stiffness / params.sleeper_spacing;
    let beta = (k / (4.0 * params.ei())).powf(0.25);
    let m0 = P / (4.0 * beta);
    let closed = -params.foot_distance * m0 / params.ei() * 1e6;
    let mesh = MeshParams {
        coarse: 0.05,
        fine: 0.005,
        ..MeshParams::default()
    };
    let track = track_with(&params, &mesh, &[60.3]);
    let fem = static_strain(&track, &point_load(&track, 60.3), 60.3);
    println!("Winkler: FEM {fem:.4} µε, closed form {closed:.4} µε");
    assert!((closed - 152.84).abs() < 0.01, "closed form {closed}");
    assert!(rel_err(fem, closed) < 1e-3, "{fem} vs {closed}");
}

#[test]
fn paper_track_reference_strains() {
    let params = TrackParams::default();
    let mesh = MeshParams {
        fine: 0.0005,
        ..MeshParams::default()
    };
    let track = track_with(&params, &mesh, &[60.3, 60.0]);
    let (patch, _) = track.patch(60.3, 0.01).unwrap();
    let mut load = patch.clone();
    load.val.iter_mut().for_each(|v| *v *= -P);
    let spread = static_strain(&track, &load, 60.3);
    let point = static_strain(&track, &point_load(&track, 60.3), 60.3);
    let (patch, _) = track.patch(60.0, 0.01).unwrap();
    let mut load = patch.clone();
    load.val.iter_mut().for_each(|v| *v *= -P);
    let over_sleeper = static_strain(&track, &load, 60.0);
    println!(
        "1 cm patch {spread:.3} µε, point {point:.3} µε, patch over a sleeper {over_sleeper:.3} µε"
    );
    assert!((spread - 161.29).abs() < 0.01, "{spread}");
    assert!((point - 162.31).abs() < 0.01, "{point}");
    assert!((over_sleeper - 134.23).abs() < 0.01, "{over_sleeper}");
}

#[test]
fn benchmark_static_wheel_loads_match_table_4() {
    let train = Train::build(&benchmark_train()).unwrap();
    let nominal = [
        86655.0, 86655.0, 86655.0, 86655.0, 86655.0, 86655.0, 39240.0, 39240.0, 38013.75, 38013.75,
        38013.75, 38013.75,
    ];
    // Rigid support: the vehicle's own statics.
    for side in Side::BOTH {
        for (q, n) in train.static_wheel_loads(side).iter().zip(&nominal) {
            assert!(rel_err(*q, *n) < 1e-9, "rigid support {q} vs {n}");
        }
    }
    // On the flexible track, coupled through the contact springs.
    let params = TrackParams::default();
    let track = track_with(&params, &MeshParams::default(), &[60.3, 65.1]);
    let x: Vec<f64> = train.axles.iter().map(|a| 52.15 - a.behind_first).collect();
    let expected_x = [
        52.15, 50.0, 46.9, 44.75, 41.65, 39.5, 33.8, 24.8, 19.6, 17.8, 3.8, 2.0,
    ];
    for (a, b) in x.iter().zip(&expected_x) {
        assert!((a - b).abs() < 1e-9, "axle position {a} vs Table 4 {b}");
    }
    let st = static_equilibrium(&track, train.half_vehicles(Side::Left), &train.axles, &x).unwrap();
    for (k, (f, n)) in st.contact_forces.iter().zip(&nominal).enumerate() {
        println!("axle {}: {f:.2} N (nominal {n})", k + 1);
        assert!(rel_err(*f, *n) < 1e-3, "axle {}: {f} vs {n}", k + 1);
    }
}

#[test]
fn a_vehicle_its_wheels_cannot_hold_is_refused_naming_the_field() {
    let text = std::fs::read_to_string(fixture("trains/benchmark.toml")).unwrap();
    // The bogie wagon on a single bogie: its carbody pitch would be unrestrained.
    let one_bogie = text.replace("centres = [7.9, -7.9]", "centres = [7.9]");
    let err = railwim::model::vehicle::TrainSpec::from_toml_str(&one_bogie, "one-bogie.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("bogie_wagon.bogies.centres"), "{err}");
    // Two axles at the same place: the same problem for a two-axle wagon.
    let same = text.replace(
        "axle_positions = [4.5, -4.5]",
        "axle_positions = [4.5, 4.5]",
    );
    let err = railwim::model::vehicle::TrainSpec::from_toml_str(&same, "same.toml")
        .unwrap_err()
        .to_string();
    assert!(err.contains("two_axle_wagon.axle_positions"), "{err}");
}
