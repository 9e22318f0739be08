//! Dynamic runs: the moving fictitious load against the paper's reference peaks, and
//! convergence with element size and time step.

use std::time::Instant;

use railwim::model::track::{MeshParams, TrackParams};

use crate::common::*;

/// Peak strain (µε) at 60.3 m under the fictitious load passing at `speed`.
pub fn fictitious_peak(speed: f64, mesh: &MeshParams, dt_max: f64) -> (f64, f64) {
    fictitious_peak_from(speed, mesh, dt_max, 4.0)
}

pub fn fictitious_peak_from(speed: f64, mesh: &MeshParams, dt_max: f64, lead: f64) -> (f64, f64) {
    let params = TrackParams::default();
    let track = track_with(&params, mesh, &[60.3]);
    let start = 60.3 - lead;
    let t = Instant::now();
    let strain = fictitious_strain(
        &track,
        60.3,
        start,
        speed,
        (lead + 4.0) / speed,
        1.0 / dt_max,
        dt_max,
    );
    let peak = refined_peak(&strain) * 1e6;
    (peak, t.elapsed().as_secs_f64())
}

/// Peak of a sampled signal refined by a parabola through the three samples around it.
pub fn refined_peak(x: &[f64]) -> f64 {
    let (k, _) =
        x.iter().enumerate().fold(
            (0, f64::NEG_INFINITY),
            |a, (i, &v)| if v > a.1 { (i, v) } else { a },
        );
    if k == 0 || k + 1 >= x.len() {
        return x[k];
    }
    let (a, b, c) = (x[k - 1], x[k], x[k + 1]);
    let den = a - 2.0 * b + c;
    if den >= 0.0 {
        return b;
    }
    b - 0.125 * (c - a) * (c - a) / den
}

#[test]
fn fictitious_load_peaks_match_reference() {
    // Reference figures (an independent implementation): 153.9 µε at 10 m/s, 129.9 µε at
    // 40 m/s. Rayleigh β lowers and delays the peak as the speed rises.
    let mesh = MeshParams::default();
    let (p10, _) = fictitious_peak(10.0, &mesh, 1e-4);
    let (p40, _) = fictitious_peak(40.0, &mesh, 1e-4);
    println!("fictitious load peak at 60.3 m: {p10:.3} µε at 10 m/s, {p40:.3} µε at 40 m/s");
    assert!(rel_err(p10, 153.9) < 1e-3, "10 m/s: {p10}");
    assert!(rel_err(p40, 129.9) < 5e-3, "40 m/s: {p40}");
    assert!(p10 - p40 > 20.0);
}

/// Successive differences of a refinement sequence, and whether they shrink like a
/// convergent sequence of order `order` (refinement ratio 2).
fn assert_converges(label: &str, values: &[f64], order: f64) {
    let d: Vec<f64> = values.windows(2).map(|w| (w[1] - w[0]).abs()).collect();
    println!("{label}: {values:.4?}, differences {d:.2?}");
    for w in d.windows(2) {
        // Each halving shrinks the change by at least 2^(order−1).
        assert!(
            w[1] <= w[0] / 2f64.powf(order - 1.0),
            "{label}: not converging: {d:?}"
        );
    }
    let last = values[values.len() - 1];
    assert!(
        d[d.len() - 1] / last < 5e-4,
        "{label}: last change {:.2e} too large",
        d[d.len() - 1]
    );
}

#[test]
fn mid_bay_peak_converges_with_element_size() {
    for v in [10.0, 40.0] {
        let peaks: Vec<f64> = [0.008, 0.004, 0.002]
            .iter()
            .map(|&fine| {
                let mesh = MeshParams {
                    fine,
                    ..MeshParams::default()
                };
                fictitious_peak(v, &mesh, 1e-4).0
            })
            .collect();
        assert_converges(&format!("element size 8/4/2 mm at {v} m/s"), &peaks, 2.0);
    }
}

#[test]
fn mid_bay_peak_converges_with_time_step() {
    for v in [10.0, 40.0] {
        let peaks: Vec<f64> = [8e-4, 4e-4, 2e-4, 1e-4]
            .iter()
            .map(|&dt| fictitious_peak(v, &MeshParams::default(), dt).0)
            .collect();
        assert_converges(
            &format!("time step 0.8/0.4/0.2/0.1 ms at {v} m/s"),
            &peaks,
            2.0,
        );
    }
}
