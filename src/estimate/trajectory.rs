//! Axle trajectories through the station, from the speed/axle message.
//!
//! The paper (Eqs. 13–15) moves every axle at one speed V, anchored at the first axle's
//! passage of the reference point: x_i(t) = x_ref + V·t − d_i. A train that brakes or
//! accelerates through the site breaks that model, so the station's default uses each
//! axle's own passage time t_i at the wheel detector and a constant acceleration a fitted
//! over the message: x_i(t) = x_ref + v_i·(t − t_i) + ½·a·(t − t_i)².
//!
//! With further detectors in the message (`detectors`), the first axle's travel
//! v₀·t + ½·a·t² is fitted to every passage of every axle at every detector and the axles
//! move rigidly with it.
//!
//! Times are seconds relative to the first axle's passage (`first_axle_time_ns`), so that
//! epoch nanoseconds never pass through an f64. Positions are track positions; a train
//! running `down` moves towards decreasing positions and is handled by the sign `dir`.

use serde::{Deserialize, Serialize};

use super::EstimateError;
use crate::pass::{Direction, TrainMessage};

/// How axle positions in time are derived from the message.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, schemars::JsonSchema,
)]
#[serde(rename_all = "kebab-case")]
pub enum Timing {
    /// The paper's model: one speed for the whole train, positions from the axle
    /// distances behind the first axle.
    Constant,
    /// Each axle's own passage time at the detector, its own speed there when the message
    /// gives it, and one constant acceleration fitted over the axles. Falls back to
    /// [`Timing::Constant`] when the message carries no per-axle times.
    #[default]
    PerAxle,
    /// Each axle's own passage time and speed at the detector, held through the site
    /// (no acceleration): the common practice, kept as a baseline. A train changing
    /// speed is misplaced by ½·a·τ² once its axles are τ past the detector. Falls back to
    /// [`Timing::Constant`] without per-axle times.
    PerAxleSpeed,
}

/// One axle's motion: position(t) = x_ref + dir·(v·τ + ½·a·τ²), τ = t − t_ref.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AxleTrajectory {
    /// Reference time, s after the first axle's passage of the detector.
    pub t_ref: f64,
    /// Track position at `t_ref`, m.
    pub x_ref: f64,
    /// Speed at `t_ref`, m/s (positive).
    pub v: f64,
    /// Acceleration along the direction of travel, m/s².
    pub a: f64,
    /// +1 running up (increasing positions), −1 running down.
    pub dir: f64,
}

impl AxleTrajectory {
    /// Distance run along the direction of travel since `t_ref`, m.
    pub fn travel(&self, t: f64) -> f64 {
        let tau = t - self.t_ref;
        self.v * tau + 0.5 * self.a * tau * tau
    }

    /// Distance past the track position `x`, along the direction of travel, at time t.
    pub fn past(&self, x: f64, t: f64) -> f64 {
        self.travel(t) - self.dir * (x - self.x_ref)
    }

    /// Speed at time t, m/s.
    pub fn speed(&self, t: f64) -> f64 {
        self.v + self.a * (t - self.t_ref)
    }

    /// Time at which the axle is `s` metres past track position `x` (moving forward),
    /// or None if it stops before.
    pub fn time_past(&self, x: f64, s: f64) -> Option<f64> {
        // Solve v·τ + ½aτ² = d for the first non-negative-speed root.
        let d = s + self.dir * (x - self.x_ref);
        if self.a == 0.0 {
            return Some(self.t_ref + d / self.v);
        }
        let disc = self.v * self.v + 2.0 * self.a * d;
        if disc < 0.0 {
            return None;
        }
        let den = self.v + disc.sqrt();
        if den <= 0.0 {
            return None;
        }
        Some(self.t_ref + 2.0 * d / den)
    }
}

/// Every axle's trajectory, in running order.
pub fn trajectories(
    msg: &TrainMessage,
    timing: Timing,
) -> Result<Vec<AxleTrajectory>, EstimateError> {
    let n = msg.axle_count();
    if n == 0 {
        return Err(EstimateError::NoAxles);
    }
    let bad = |field: &'static str, why: String| EstimateError::AxleMessage { field, why };
    if !(msg.speed_mps.is_finite() && msg.speed_mps > 0.0) {
        return Err(bad(
            "speed_mps",
            format!("{} is not a positive speed", msg.speed_mps),
        ));
    }
    if !msg.reference_position_m.is_finite() {
        return Err(bad("reference_position_m", "is not finite".into()));
    }
    for (k, w) in msg.axle_distances_m.windows(2).enumerate() {
        if !(w[0].is_finite() && w[1].is_finite() && w[1] >= w[0]) {
            return Err(bad(
                "axle_distances_m",
                format!(
                    "entry {} ({}) is not finite or is less than the one before ({})",
                    k + 2,
                    w[1],
                    w[0]
                ),
            ));
        }
    }
    if msg.axle_distances_m[0] != 0.0 {
        return Err(bad(
            "axle_distances_m",
            format!("the first entry is {}, not 0", msg.axle_distances_m[0]),
        ));
    }
    let dir = match msg.direction {
        Direction::Up => 1.0,
        Direction::Down => -1.0,
    };
    let x0 = msg.reference_position_m;
    let constant = || {
        msg.axle_distances_m
            .iter()
            .map(|d| AxleTrajectory {
                t_ref: 0.0,
                x_ref: x0 - dir * d,
                v: msg.speed_mps,
                a: 0.0,
                dir,
            })
            .collect::<Vec<_>>()
    };
    if let (Timing::PerAxle, Some(dets)) = (timing, &msg.detectors) {
        if !dets.is_empty() {
            return several_detectors(msg, dets, dir);
        }
    }
    let times = match (timing, &msg.axle_times_ns) {
        (Timing::Constant, _) | (Timing::PerAxle | Timing::PerAxleSpeed, None) => {
            return Ok(constant())
        }
        (Timing::PerAxle | Timing::PerAxleSpeed, Some(t)) => t,
    };
    if times.len() != n {
        return Err(bad(
            "axle_times_ns",
            format!("{} entries for {} axles", times.len(), n),
        ));
    }
    let t: Vec<f64> = times
        .iter()
        .map(|&ns| (ns as i128 - msg.first_axle_time_ns as i128) as f64 * 1e-9)
        .collect();
    if let Some(k) = t.windows(2).position(|w| w[1] < w[0]) {
        return Err(bad(
            "axle_times_ns",
            format!("entry {} is earlier than the one before", k + 2),
        ));
    }
    let speeds = match &msg.axle_speeds_mps {
        Some(v) => {
            if v.len() != n {
                return Err(bad(
                    "axle_speeds_mps",
                    format!("{} entries for {} axles", v.len(), n),
                ));
            }
            if let Some(k) = v.iter().position(|s| !(s.is_finite() && *s > 0.0)) {
                return Err(bad(
                    "axle_speeds_mps",
                    format!("entry {} ({}) is not a positive speed", k + 1, v[k]),
                ));
            }
            Some(v)
        }
        None => None,
    };
    let (speeds, a) = match speeds {
        // Speeds at the detector: the acceleration is the slope of v against t.
        Some(v) => {
            let a = slope(&t, v).unwrap_or(0.0);
            (v.clone(), a)
        }
        // Times only: fit the first axle's travel d_i = v₀·t_i + ½·a·t_i² (d_i being how
        // far the first axle had run when axle i passed the detector).
        None => {
            let (v0, a) =
                quadratic_travel(&t, &msg.axle_distances_m).unwrap_or((msg.speed_mps, 0.0));
            (t.iter().map(|ti| v0 + a * ti).collect(), a)
        }
    };
    let a = if timing == Timing::PerAxleSpeed {
        0.0
    } else {
        a
    };
    Ok(t.iter()
        .zip(&speeds)
        .map(|(&ti, &vi)| AxleTrajectory {
            t_ref: ti,
            x_ref: x0,
            v: vi,
            a,
            dir,
        })
        .collect())
}

/// Several detectors: the first axle's travel v₀·t + ½·a·t² fitted to every passage of
/// every axle at every detector (axle i passes a detector at X when the first axle has run
/// dir·(X − x_ref) + d_i), and each axle moving rigidly with it.
fn several_detectors(
    msg: &TrainMessage,
    dets: &[crate::pass::DetectorPassages],
    dir: f64,
) -> Result<Vec<AxleTrajectory>, EstimateError> {
    let bad = |field: &'static str, why: String| EstimateError::AxleMessage { field, why };
    let n = msg.axle_count();
    let x0 = msg.reference_position_m;
    let rel = |ns: u64| (ns as i128 - msg.first_axle_time_ns as i128) as f64 * 1e-9;
    let (mut t, mut d) = (Vec::new(), Vec::new());
    match &msg.axle_times_ns {
        Some(times) if times.len() == n => {
            t.extend(times.iter().map(|&ns| rel(ns)));
            d.extend(msg.axle_distances_m.iter().copied());
        }
        Some(times) => {
            return Err(bad(
                "axle_times_ns",
                format!("{} entries for {} axles", times.len(), n),
            ))
        }
        None => {
            t.push(0.0);
            d.push(0.0);
        }
    }
    for (k, det) in dets.iter().enumerate() {
        if !det.position_m.is_finite() || det.axle_times_ns.len() != n {
            return Err(bad(
                "detectors",
                format!(
                    "detector {} at {} m has {} passage times for {} axles",
                    k + 1,
                    det.position_m,
                    det.axle_times_ns.len(),
                    n
                ),
            ));
        }
        if det.axle_times_ns.windows(2).any(|w| w[1] < w[0]) {
            return Err(bad(
                "detectors",
                format!("detector {}: a passage earlier than the one before", k + 1),
            ));
        }
        for (&ns, di) in det.axle_times_ns.iter().zip(&msg.axle_distances_m) {
            t.push(rel(ns));
            d.push(dir * (det.position_m - x0) + di);
        }
    }
    let (v0, a) = quadratic_travel(&t, &d).ok_or_else(|| {
        bad(
            "detectors",
            "the passages give no positive speed (detectors in the wrong order?)".into(),
        )
    })?;
    Ok(msg
        .axle_distances_m
        .iter()
        .map(|di| AxleTrajectory {
            t_ref: 0.0,
            x_ref: x0 - dir * di,
            v: v0,
            a,
            dir,
        })
        .collect())
}

/// Least-squares slope of y against x, None when x has no spread.
fn slope(x: &[f64], y: &[f64]) -> Option<f64> {
    let n = x.len() as f64;
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxx: f64 = x.iter().map(|v| (v - mx).powi(2)).sum();
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    (sxx > 1e-12 * n).then(|| sxy / sxx)
}

/// Least-squares (v₀, a) of d = v₀·t + ½·a·t²; None with fewer than three distinct times.
fn quadratic_travel(t: &[f64], d: &[f64]) -> Option<(f64, f64)> {
    let (mut s11, mut s12, mut s22, mut r1, mut r2) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for (&ti, &di) in t.iter().zip(d) {
        let (f1, f2) = (ti, 0.5 * ti * ti);
        s11 += f1 * f1;
        s12 += f1 * f2;
        s22 += f2 * f2;
        r1 += f1 * di;
        r2 += f2 * di;
    }
    let det = s11 * s22 - s12 * s12;
    if det.is_nan() || det <= 1e-12 * s11 * s22 {
        return None;
    }
    let v0 = (r1 * s22 - r2 * s12) / det;
    let a = (s11 * r2 - s12 * r1) / det;
    (v0 > 0.0).then_some((v0, a))
}
