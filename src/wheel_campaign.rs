//! The wheel-condition campaign (#17): a train with a fresh flat on one wheel, swept over
//! flat length × speed × wagon load with the Table 6 noise (or none) at a wheel-condition site, each
//! pass simulated by the model and assessed as the station does (every wheel's force, its
//! impacts fitted on the flat map). It gives, per cell, whether the flat was found on the
//! map, its length and peak against the truth (the wheel's contact force through the same
//! chain), and over every defect-free wheel of every pass, any flat or wheel alarm
//! reported on it: a false alarm.

use serde::Serialize;

use crate::estimate::basis::BasisBank;
use crate::estimate::fit::estimate_wheel_forces;
use crate::estimate::wheel_force::{WheelForceEstimate, WheelForceSpec};
use crate::estimate::{EstimateError, EstimatorConfig};
use crate::layout::Layout;
use crate::model::measurement::{Butterworth2, FilterStart};
use crate::model::simulate::{simulate, SimulationSpec};
use crate::model::vehicle::{Train, TrainSpec};
use crate::model::ModelError;
use crate::pass::{PassRecording, Side};

/// The sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct WheelCampaignSpec {
    /// Flat lengths, mm (0: a round wheel).
    pub flats_mm: Vec<f64>,
    /// Speeds, m/s.
    pub speeds: Vec<f64>,
    /// Each wagon's payload, t (the locomotive keeps its own).
    pub payloads_t: Vec<f64>,
    /// Noise seeds: passes per cell.
    pub seeds: Vec<u64>,
    /// With the Table 6 noise; without it each cell is one pass (seed 0), and what is left
    /// of the length's and the peak's errors is the estimator's own, not the noise's.
    pub noise: bool,
    /// Sample rate and the chain's cut-off, Hz.
    pub rate: f64,
    pub cutoff: f64,
    /// The defect of the train's `vehicle` (0-based), whose first flat is set to each length.
    pub vehicle: usize,
    /// The force histories' settings (`[wheel_forces]`).
    pub forces: WheelForceSpec,
}

/// The wheel alarms' warning levels a defect-free wheel must stay under (a station's
/// `[alarms]`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WarningLevels {
    pub impact_kn: f64,
    pub dynamic_ratio: f64,
    pub flat_mm: f64,
}

/// One pass.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WheelPass {
    pub flat_mm: f64,
    pub speed_mps: f64,
    pub payload_t: f64,
    pub seed: u64,
    /// The flat wheel (axle, side), and whether its flat was found on the map.
    pub axle: usize,
    pub side: Side,
    pub found: bool,
    pub length_mm: Option<f64>,
    pub length_u_mm: Option<f64>,
    pub static_kn: f64,
    pub peak_kn: f64,
    /// The wheel's true contact force through the chain, largest over the estimate's span.
    pub true_peak_kn: f64,
    /// Defect-free wheels assessed, and those given a flat, a wheel alarm or an
    /// out-of-round line.
    pub round_wheels: usize,
    pub round_with_flat: usize,
    pub round_with_alarm: usize,
    pub round_out_of_round: usize,
    /// The round wheels' largest dynamic ratio, and their peak the furthest from its
    /// truth through the chain, % (signed).
    pub round_max_ratio: f64,
    pub round_worst_peak_pct: f64,
    /// The round wheels alarmed, and by what: `axle side: peak P kN / ratio R / I impacts`,
    /// `; `-separated (no comma: a CSV field).
    pub round_alarms: String,
    /// The estimate's wall time, ms.
    pub estimate_ms: f64,
}

/// Runs the sweep on `bank` (with its flat map set) over `layout`; `train` holds the flat
/// to vary on `spec.vehicle`'s first defect. `progress` hears each pass.
pub fn run(
    bank: &BasisBank,
    layout: &Layout,
    train: &TrainSpec,
    spec: &WheelCampaignSpec,
    alarms: &WarningLevels,
    progress: &mut dyn FnMut(&WheelPass),
) -> Result<Vec<WheelPass>, WheelCampaignError> {
    let flat_at = train
        .vehicles
        .get(spec.vehicle)
        .and_then(|v| v.defects.first())
        .filter(|d| !d.flats.is_empty())
        .ok_or(WheelCampaignError::NoFlat {
            vehicle: spec.vehicle,
        })?;
    if flat_at.flats[0].length_m <= 0.0 {
        return Err(WheelCampaignError::NoFlat {
            vehicle: spec.vehicle,
        });
    }
    // The flat wheel, in the train's running order.
    let wheel = flat_wheel(train, spec.vehicle)?;
    let config = EstimatorConfig {
        cutoff_hz: Some(spec.cutoff),
        ..EstimatorConfig::default()
    };
    // The track's pulse answers for the site's chain, made before the first pass is
    // timed, as a station makes them at its start.
    crate::estimate::wheel_force::prepare(bank, spec.rate, Some(spec.cutoff), &spec.forces)?;
    // Without noise a seed draws nothing: one pass a cell.
    let seeds = if spec.noise {
        &spec.seeds[..]
    } else {
        &[0][..]
    };
    let mut out = Vec::new();
    for &mm in &spec.flats_mm {
        for &v in &spec.speeds {
            for &t in &spec.payloads_t {
                for &seed in seeds {
                    let case = (mm, v, t, seed);
                    let p = one(bank, layout, train, spec, &config, alarms, wheel, case)?;
                    progress(&p);
                    out.push(p);
                }
            }
        }
    }
    Ok(out)
}

/// Why the campaign cannot run.
#[derive(Debug, thiserror::Error)]
pub enum WheelCampaignError {
    #[error("vehicle {vehicle} (0-based) of the train has no flat to vary")]
    NoFlat { vehicle: usize },
    #[error("the train: {0}")]
    Train(String),
    #[error("simulating a pass: {0}")]
    Model(#[from] ModelError),
    #[error("assessing a pass: {0}")]
    Estimate(#[from] EstimateError),
}

/// The wheel of `vehicle`'s first defect: its axle (1-based, running order) and side.
fn flat_wheel(train: &TrainSpec, vehicle: usize) -> Result<(usize, Side), WheelCampaignError> {
    let built = Train::build(train).map_err(|e| WheelCampaignError::Train(e.to_string()))?;
    let d = train.vehicles[vehicle]
        .defects
        .first()
        .ok_or(WheelCampaignError::NoFlat { vehicle })?;
    // The vehicle's index among the built ones (entries of `count` > 1 are expanded).
    let index: usize = train.vehicles[..vehicle].iter().map(|v| v.count).sum();
    let axle = built
        .axles
        .iter()
        .enumerate()
        .filter(|(_, a)| a.vehicle == index)
        .nth(d.axle.saturating_sub(1))
        .map(|(k, _)| k + 1)
        .ok_or_else(|| {
            WheelCampaignError::Train(format!("vehicle {vehicle} has no axle {}", d.axle))
        })?;
    Ok((axle, d.side))
}

/// Every wheel of `train` with a defect of any kind.
fn flat_wheel_defects(train: &TrainSpec) -> Vec<(usize, Side)> {
    Train::build(train).map_or(Vec::new(), |built| {
        built
            .axles
            .iter()
            .enumerate()
            .flat_map(|(k, a)| {
                Side::BOTH
                    .into_iter()
                    .filter(|&s| !a.tread(s).is_round())
                    .map(move |s| (k + 1, s))
            })
            .collect()
    })
}

#[allow(clippy::too_many_arguments)]
fn one(
    bank: &BasisBank,
    layout: &Layout,
    base: &TrainSpec,
    spec: &WheelCampaignSpec,
    config: &EstimatorConfig,
    alarms: &WarningLevels,
    (axle, side): (usize, Side),
    (mm, v, t, seed): (f64, f64, f64, u64),
) -> Result<WheelPass, WheelCampaignError> {
    let mut train = base.clone();
    let d = &mut train.vehicles[spec.vehicle].defects;
    if mm > 0.0 {
        d[0].flats[0].length_m = mm * 1e-3;
    } else {
        d.clear();
    }
    for w in &mut train.vehicles {
        if let Some(p) = w.payload.as_mut() {
            p.mass = t * 1e3;
        }
    }
    let sim = SimulationSpec {
        speed: v,
        rate: spec.rate,
        cutoff: Some(spec.cutoff),
        noise: spec.noise.then(Default::default),
        seed,
        wheel_forces: Some(true),
        ..SimulationSpec::default()
    };
    let pass = simulate(&train, layout, &sim, &|_| {})?;
    let started = std::time::Instant::now();
    let (_, wheels) = estimate_wheel_forces(bank, &pass.recording, config, &spec.forces)?;
    let estimate_ms = started.elapsed().as_secs_f64() * 1e3;
    let is_flat = |w: &WheelForceEstimate| w.axle == axle && w.side == side;
    // The train's other defects, as this pass has them, are not defect-free wheels; nor is
    // the flat wheel, round in the 0 mm passes only.
    let defective = flat_wheel_defects(&train);
    let round: Vec<&WheelForceEstimate> = wheels
        .iter()
        .filter(|w| (mm <= 0.0 || !is_flat(w)) && !defective.contains(&(w.axle, w.side)))
        .collect();
    let alarmed = |w: &WheelForceEstimate| {
        w.peak_n >= alarms.impact_kn * 1e3
            || w.dynamic_ratio >= alarms.dynamic_ratio
            || w.flat.is_some_and(|f| f.length_mm >= alarms.flat_mm)
    };
    let alarmed: Vec<&&WheelForceEstimate> = round.iter().filter(|w| alarmed(w)).collect();
    let w = wheels.iter().find(|w| is_flat(w));
    Ok(WheelPass {
        flat_mm: mm,
        speed_mps: v,
        payload_t: t,
        seed,
        axle,
        side,
        found: w.is_some_and(|w| w.flat.is_some()),
        length_mm: w.and_then(|w| w.flat).map(|f| f.length_mm),
        length_u_mm: w.and_then(|w| w.flat).map(|f| f.length_u_mm),
        static_kn: w.map_or(f64::NAN, |w| w.static_n / 1e3),
        peak_kn: w.map_or(f64::NAN, |w| w.peak_n / 1e3),
        true_peak_kn: w.map_or(f64::NAN, |w| {
            truth_peak(&pass.recording, w, Some(spec.cutoff)) / 1e3
        }),
        round_wheels: round.len(),
        round_with_flat: round.iter().filter(|w| w.flat.is_some()).count(),
        round_with_alarm: alarmed.len(),
        round_alarms: alarmed
            .iter()
            .map(|w| {
                format!(
                    "{} {}: peak {:.1} kN / ratio {:.2} / {} impacts",
                    w.axle,
                    w.side.as_str(),
                    w.peak_n / 1e3,
                    w.dynamic_ratio,
                    w.impacts.len()
                )
            })
            .collect::<Vec<_>>()
            .join("; "),
        round_out_of_round: round.iter().filter(|w| w.out_of_round.is_some()).count(),
        round_max_ratio: round
            .iter()
            .map(|w| w.dynamic_ratio)
            .fold(f64::NAN, f64::max),
        round_worst_peak_pct: round
            .iter()
            .map(|w| 100.0 * (w.peak_n / truth_peak(&pass.recording, w, Some(spec.cutoff)) - 1.0))
            .filter(|e| e.is_finite())
            .max_by(|a, b| a.abs().total_cmp(&b.abs()))
            .unwrap_or(f64::NAN),
        estimate_ms,
    })
}

/// Wheel `w`'s true contact force through a chain of `cutoff` (None: none), the largest
/// over the estimate's span, N.
pub fn truth_peak(p: &PassRecording, w: &WheelForceEstimate, cutoff: Option<f64>) -> f64 {
    let Some(truth) = p.truth.as_ref() else {
        return f64::NAN;
    };
    let Some(f) = truth.wheel_forces.as_ref() else {
        return f64::NAN;
    };
    let Some(tw) = f
        .wheels
        .iter()
        .find(|x| x.axle == w.axle && x.side == w.side)
    else {
        return f64::NAN;
    };
    let seen = match cutoff {
        Some(fc) => match Butterworth2::low_pass(fc, f.sample_rate_hz) {
            Some(chain) => chain.apply(&tw.samples_n, FilterStart::SteadyState),
            None => tw.samples_n.clone(),
        },
        None => tw.samples_n.clone(),
    };
    let t_det = (p.train.first_axle_time_ns as f64 - truth.t0_ns as f64) * 1e-9;
    let k = |t: f64| ((t_det + t) * f.sample_rate_hz).round() - tw.first_sample as f64;
    let a = k(w.start_s).max(0.0) as usize;
    let b = k(w.start_s + w.step_s * w.forces_n.len().saturating_sub(1) as f64).max(0.0) as usize;
    seen.get(a..=b.min(seen.len().saturating_sub(1)))
        .map_or(f64::NAN, |s| s.iter().cloned().fold(f64::NAN, f64::max))
}
