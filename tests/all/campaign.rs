//! The simulation campaign: one integration per speed serves every cut-off, seed and
//! layout subset.

use railwim::campaign::{cell_seed, grid, run, union_layout, CampaignSpec};
use railwim::estimate::{estimate, EstimatorConfig, Method};
use railwim::model::measurement::Disturbances;
use railwim::model::simulate::{simulate, SimulationSpec};

use crate::common::*;
use crate::estimate::bank_10_40;

#[test]
fn the_campaign_weighs_every_draw_from_its_strain_too_and_counts_the_axles_found() {
    let spec = CampaignSpec {
        train: benchmark_train(),
        layouts: vec![layout("nine-point"), layout("two-point")],
        speeds: vec![15.0, 32.0],
        cutoffs: vec![20.0],
        methods: vec![Method::Default],
        disturbances: Disturbances::default(),
        seed: 11,
        repeats: 2,
        simulation: SimulationSpec::default(),
        estimator: EstimatorConfig::default(),
        threads: 2,
        axles_from_strain: true,
    };
    let result = run(&spec, bank_10_40(), &|_| {}).unwrap();
    assert_eq!(result.cells.len(), 2 * 2);
    for c in &result.cells {
        let s = c.strain.as_ref().expect("weighed from the strain");
        println!(
            "{} {} m/s: {} of {} axles found, {} missed, {} phantom; e_max {:.3} % (message {:.3} %), gap {:.1} mm, speed {:.3} %",
            c.layout, c.speed_mps, s.found, s.axles, s.missed, s.phantoms,
            100.0 * s.e_max, 100.0 * c.e_max, 1e3 * s.gap_error_m, 100.0 * s.speed_error
        );
        assert_eq!(
            (s.axles, s.found, s.missed, s.phantoms, s.weighed),
            (24, 24, 0, 0, 2)
        );
        assert!(s.e_max <= 1.5 * c.e_max, "{} {}", s.e_max, c.e_max);
        assert!(s.speed_error < 2e-3);
        if c.layout == "nine-point" {
            assert!(s.gap_error_m < 0.01, "{}", s.gap_error_m);
        }
    }
}

#[test]
fn a_layout_weighed_as_a_subset_matches_its_own_simulation() {
    // Strain noise off, so that only the mesh (refined at 9 points or at 2) differs.
    let quiet = Disturbances {
        strain_mean: 0.0,
        strain_amplitude: 0.0,
        ..Disturbances::default()
    };
    let spec = CampaignSpec {
        train: benchmark_train(),
        layouts: vec![layout("nine-point"), layout("two-point")],
        speeds: vec![30.0],
        cutoffs: vec![15.0, 35.0],
        methods: vec![Method::Paper, Method::Default],
        disturbances: quiet,
        seed: 7,
        repeats: 1,
        simulation: SimulationSpec::default(),
        estimator: EstimatorConfig::default(),
        threads: 2,
        axles_from_strain: false,
    };
    let result = run(&spec, bank_10_40(), &|_| {}).unwrap();
    assert_eq!(result.cells.len(), 2 * 2 * 2);
    for (j, &fc) in spec.cutoffs.iter().enumerate() {
        let own = simulate(
            &benchmark_train(),
            &layout("two-point"),
            &SimulationSpec {
                speed: 30.0,
                cutoff: Some(fc),
                noise: Some(quiet),
                seed: cell_seed(7, 0, j),
                ..SimulationSpec::default()
            },
            &|_| {},
        )
        .unwrap()
        .recording;
        let truth = own.truth.as_ref().unwrap();
        for method in [Method::Paper, Method::Default] {
            let est = estimate(
                bank_10_40(),
                &own,
                &EstimatorConfig {
                    method,
                    cutoff_hz: Some(fc),
                    ..EstimatorConfig::default()
                },
            )
            .unwrap();
            let e_max = est
                .axles
                .iter()
                .zip(&truth.axles)
                .map(|(a, t)| {
                    ((a.wheel_load_n - t.mean_wheel_load_n()) / t.mean_wheel_load_n()).abs()
                })
                .fold(0.0, f64::max);
            let cell = result
                .cells
                .iter()
                .find(|c| c.layout == "two-point" && c.method == method && c.cutoff_hz == fc)
                .unwrap();
            println!(
                "f_n {fc} {method}: campaign {:.4} %, own simulation {:.4} %",
                100.0 * cell.e_max,
                100.0 * e_max
            );
            assert!(
                (cell.e_max - e_max).abs() < 2e-4,
                "{} vs {}",
                cell.e_max,
                e_max
            );
        }
    }
}

#[test]
fn cells_draw_distinct_seeds_and_layouts_must_share_the_detector() {
    let seeds: Vec<u64> = (0..10)
        .flat_map(|i| (0..10).map(move |j| cell_seed(1, i, j)))
        .collect();
    let mut unique = seeds.clone();
    unique.sort();
    unique.dedup();
    assert_eq!(unique.len(), seeds.len());
    assert_eq!(grid(10.0, 40.0, 100)[99], 40.0);
    assert!((grid(10.0, 40.0, 100)[1] - 10.303).abs() < 1e-3); // Table 11's ΔV
    let mut other = layout("two-point");
    other.detector_position = 50.0;
    let e = union_layout(&[layout("nine-point"), other]).unwrap_err();
    assert!(e.to_string().contains("detector"), "{e}");
}
