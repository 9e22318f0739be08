//! Alarms on weighed passes: the problem-wagons fixture raises exactly its alarms.

use railwim::estimate::{estimate, EstimatorConfig};
use railwim::model::simulate::{simulate, SimulationSpec};
use railwim::model::vehicle::TrainSpec;
use railwim::station::alarms::{Alarm, AlarmConfig, LineCategory};

use crate::common::*;
use crate::estimate::bank_10_40;

#[test]
fn problem_wagons_raise_their_alarms_and_the_reference_wagon_none() {
    let train = TrainSpec::load(&fixture("trains/problem-wagons.toml")).unwrap();
    let sim = simulate(
        &train,
        &layout("nine-point"),
        &SimulationSpec {
            speed: 20.0,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap();
    let est = estimate(bank_10_40(), &sim.recording, &EstimatorConfig::default()).unwrap();
    assert!(est.flags.is_empty(), "{:?}", est.flags);
    // Locomotive and four wagons, grouped from the axle spacing alone.
    assert_eq!(est.vehicles.len(), 5);
    for v in &est.vehicles {
        println!(
            "vehicle {}: {:.2} t, bogies {:?} kN, left {:.1} kN, right {:.1} kN",
            v.vehicle, v.mass_t, v.bogie_loads_kn, v.left_kn, v.right_kn
        );
    }
    let max_mass: Vec<Option<f64>> = vec![Some(90.0); 5];
    let alarms = AlarmConfig::default().check(&est, &max_mass);
    for a in &alarms {
        println!("{}", serde_json::to_string(a).unwrap());
    }
    let of = |v: usize| {
        alarms.iter().filter(move |a| match a {
            Alarm::AxleOverload { vehicle, .. }
            | Alarm::WheelImbalance { vehicle, .. }
            | Alarm::WheelImpact { vehicle, .. }
            | Alarm::WheelDynamicRatio { vehicle, .. }
            | Alarm::WheelFlat { vehicle, .. } => *vehicle == Some(v),
            Alarm::BogieImbalance { vehicle, .. } | Alarm::VehicleOverMass { vehicle, .. } => {
                *vehicle == v
            }
            Alarm::Unreliable { .. }
            | Alarm::SensorFault { .. }
            | Alarm::GainDrift { .. }
            | Alarm::NotWeighed { .. }
            | Alarm::DetectorFault { .. } => false,
        })
    };
    assert_eq!(
        of(1).count() + of(2).count(),
        0,
        "locomotive and reference wagon"
    );
    // Wagon 2 (vehicle 3): 60/40 on every axle.
    assert_eq!(of(3).count(), 4);
    assert!(of(3)
        .all(|a| matches!(a, Alarm::WheelImbalance { ratio, .. } if (ratio - 1.5).abs() < 0.02)));
    // Wagon 3 (vehicle 4): front/rear, and the shifted payload overloads the two
    // front axles (22.8 t).
    assert_eq!(of(4).count(), 3);
    assert!(of(4)
        .any(|a| matches!(a, Alarm::BogieImbalance { ratio, .. } if *ratio > 1.7 && *ratio < 2.0)));
    assert!(of(4).any(|a| matches!(a, Alarm::AxleOverload { axle: 13, .. })));
    assert!(of(4).any(|a| matches!(a, Alarm::AxleOverload { axle: 14, .. })));
    // Wagon 4 (vehicle 5): four overloaded axles (26.2 t) and the vehicle over 90 t.
    let overloads: Vec<_> = of(5)
        .filter(|a| matches!(a, Alarm::AxleOverload { .. }))
        .collect();
    assert_eq!(overloads.len(), 4);
    for a in overloads {
        let Alarm::AxleOverload {
            mass_t,
            u_t,
            limit_t,
            ..
        } = a
        else {
            unreachable!()
        };
        eprintln!("overloaded axle: {mass_t:.4} t ± {u_t:.4} t");
        assert!(
            (mass_t - 26.2).abs() < 0.04 && *u_t < 0.004 && *limit_t == 22.5,
            "{a:?}"
        );
    }
    assert!(of(5).any(
        |a| matches!(a, Alarm::VehicleOverMass { mass_t, .. } if (mass_t - 104.8).abs() < 0.15)
    ));
    // On a category E line the reference wagon (20 t per axle) is still fine and the
    // overloaded one still alarms.
    let e = AlarmConfig {
        line_category: LineCategory::E,
        ..AlarmConfig::default()
    };
    // (The front-heavy wagon's 22.8 t axles are within E's 25 t.)
    assert_eq!(
        e.check(&est, &[])
            .iter()
            .filter(|a| matches!(a, Alarm::AxleOverload { .. }))
            .count(),
        4
    );
}

#[test]
fn a_flagged_pass_is_reported_unreliable() {
    let sim = crate::estimate::simulate_benchmark(
        "two-point",
        SimulationSpec {
            speed: 20.0,
            ..SimulationSpec::default()
        },
    );
    let mut pass = sim.recording.clone();
    // Drop the last axle from the message: the signal is not explained.
    let m = &mut pass.train;
    m.axle_distances_m.pop();
    m.axle_times_ns.as_mut().unwrap().pop();
    m.axle_speeds_mps.as_mut().unwrap().pop();
    let est = estimate(bank_10_40(), &pass, &EstimatorConfig::default()).unwrap();
    let alarms = AlarmConfig::default().check(&est, &[]);
    assert!(
        alarms.iter().any(|a| matches!(a, Alarm::Unreliable { .. })),
        "{alarms:?}"
    );
}
