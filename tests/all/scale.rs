//! Scale: the 204-axle freight train through the whole model.

use railwim::model::integrator::{run, Kinematics, RunRequest};
use railwim::model::statics::static_equilibrium;
use railwim::model::track::{Mesh, MeshParams, Track, TrackParams};
use railwim::model::vehicle::{Train, TrainSpec, GRAVITY};
use railwim::pass::Side;

use crate::common::*;

fn freight() -> Train {
    Train::build(&TrainSpec::load(&fixture("trains/freight-50.toml")).expect("freight file"))
        .expect("freight train")
}

#[test]
fn freight_train_description_expands_to_204_axles_with_its_problem_wagons() {
    let train = freight();
    assert_eq!(train.axles.len(), 4 + 50 * 4);
    assert_eq!(train.vehicle_ids.len(), 51);
    let left = train.static_wheel_loads(Side::Left);
    let right = train.static_wheel_loads(Side::Right);
    // Every vehicle's wheel loads add up to its weight.
    for (vi, mass) in train.vehicle_masses.iter().enumerate() {
        let sum: f64 = train
            .axles
            .iter()
            .enumerate()
            .filter(|(_, a)| a.vehicle == vi)
            .map(|(k, _)| left[k] + right[k])
            .sum();
        assert!(
            rel_err(sum, mass * GRAVITY) < 1e-9,
            "vehicle {vi}: {sum} vs {}",
            mass * GRAVITY
        );
    }
    let axle_t = |k: usize| (left[k] + right[k]) / GRAVITY / 1000.0;
    let find = |id: &str| train.vehicle_ids.iter().position(|v| v == id).expect(id);
    let first_axle = |vi: usize| train.axles.iter().position(|a| a.vehicle == vi).unwrap();
    // The lateral imbalance: 60 % on the left wheel.
    let k = first_axle(find("unbalanced-lateral"));
    assert!((left[k] / (left[k] + right[k]) - 0.6).abs() < 1e-12);
    // The longitudinal imbalance: the front bogie carries more than the rear.
    let k = first_axle(find("unbalanced-longitudinal"));
    assert!(
        axle_t(k) > 1.2 * axle_t(k + 3),
        "{} vs {}",
        axle_t(k),
        axle_t(k + 3)
    );
    // The overloaded wagon is above line category E (25 t per axle) and its maximum mass.
    let vi = find("overloaded");
    let k = first_axle(vi);
    assert!(axle_t(k) > 25.0, "{} t", axle_t(k));
    assert!(train.vehicle_masses[vi] > train.max_masses[vi].unwrap());
}

#[test]
fn freight_train_static_equilibrium_and_a_short_run_on_a_long_track() {
    let train = freight();
    let span = train.axle_span();
    let params = TrackParams::default().covering(-span - 5.0, 80.0);
    let mesh = Mesh::build(&params, &MeshParams::default(), &[60.3, 65.1]).unwrap();
    let track = Track::assemble(&params, mesh).unwrap();
    let first = 52.15;
    let x: Vec<f64> = train.axles.iter().map(|a| first - a.behind_first).collect();
    let side = Side::Left;
    let st = static_equilibrium(&track, train.half_vehicles(side), &train.axles, &x).unwrap();
    let rigid = train.static_wheel_loads(side);
    for (k, (f, q)) in st.contact_forces.iter().zip(&rigid).enumerate() {
        eprintln!("axle {}: static {:.2e}", k + 1, rel_err(*f, *q));
        assert!(
            rel_err(*f, *q) < 1e-12,
            "axle {}: {f} on the track vs {q} rigid",
            k + 1
        );
    }
    // A short dynamic run exercises the banded 204-wheel contact system.
    let req = RunRequest {
        track: &track,
        vehicles: train.half_vehicles(side),
        axles: &train.axles,
        kinematics: Kinematics {
            first_axle: first,
            speed: 20.0,
            accel: 0.0,
        },
        duration: 0.2,
        output_rate: 1000.0,
        dt_max: 5e-4,
        max_step_travel: 0.01,
        points: &[60.3],
        record_contact: true,
        side: railwim::pass::Side::Left,
    };
    let out = run(&req, &mut |_| {}).unwrap();
    for (k, forces) in out.contact.iter().enumerate() {
        eprintln!(
            "axle {}: dynamic worst {:.2e}",
            k + 1,
            forces
                .iter()
                .map(|f| rel_err(*f, rigid[k]))
                .fold(0.0, f64::max)
        );
        for f in forces {
            assert!(
                rel_err(*f, rigid[k]) < 0.02,
                "axle {}: {f} vs {}",
                k + 1,
                rigid[k]
            );
        }
    }
}
