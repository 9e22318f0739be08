//! The estimator against known loads: the paper's validation case (section 5.1).

use railwim::estimate::basis::{BasisBank, BasisParams};
use railwim::estimate::paper;
use railwim::model::simulate::{simulate, SimulationSpec};

use crate::common::*;

#[test]
fn paper_method_weighs_the_benchmark_train_within_0_1_percent() {
    // Benchmark train at 15.4 km/h over the two-point layout, no disturbances.
    let v = 15.4 / 3.6;
    let sim = simulate(
        &benchmark_train(),
        &layout("two-point"),
        &SimulationSpec {
            speed: v,
            ..SimulationSpec::default()
        },
        &|_| {},
    )
    .unwrap();
    let bank = BasisBank::build(
        &BasisParams {
            speed_min: v,
            speed_max: v,
            speeds: 1,
            ..BasisParams::default()
        },
        &[60.3, 65.1],
        &|_| {},
    )
    .unwrap();
    let est = paper::estimate(&bank, &sim.recording).unwrap();
    let truth = sim.recording.truth.as_ref().unwrap();
    println!("axle  nominal N  estimated N   error (Table 10 layout)");
    let mut worst: f64 = 0.0;
    for (k, (n_hat, ax)) in est.wheel_loads.iter().zip(&truth.axles).enumerate() {
        let n = ax.mean_wheel_load_n();
        let e = (n_hat - n) / n;
        worst = worst.max(e.abs());
        println!(
            "{:>4}  {n:>9.0}  {n_hat:>11.1}  {:>+8.4} %",
            k + 1,
            100.0 * e
        );
    }
    println!(
        "fit residual RMS {:.4} µε; max |e| {:.4} %",
        est.residual_rms,
        100.0 * worst
    );
    assert!(worst <= 1e-3, "max |e| = {} %", 100.0 * worst);
}
