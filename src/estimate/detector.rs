//! The wheel detector's axle message against the strain: what disagrees (a missing or a
//! phantom axle, a wrong speed, a message for another train), and which axle list a pass
//! is weighed on.
//!
//! Both lists are put in time at the middle of the station: the message's axles on their
//! trajectories ([`super::trajectory`]), the strain's as [`super::axles`] found them. They
//! are matched in running order, two axles matching when they reach the middle within
//! `match_tolerance_m` of travel of each other. An axle of the strain that no message axle
//! matches is missing from the message; a message axle that none of the strain's matches
//! is a phantom. Where fewer than half of either list match, the message is for another
//! train. The speed disagrees beyond `speed_tolerance`. The spacings are checked after
//! weighing, by the position refinement ([`super::Flag::DetectorMismatch`]).
//!
//! The fits settle what the peaks alone cannot: a strain peak the message lacks must carry
//! load on the strain's axle list (else it is a side lobe), and a message axle the peaks
//! lack must carry none on the message's (else the filter missed a light axle). A pass
//! whose message still disagrees is weighed on the strain's axles; one whose message
//! agrees, on the message (refined by the strain as always).

use serde::{Deserialize, Serialize};

use super::axles::{detect, weigh_from_strain, DetectedAxles, StrainWeighing};
use super::basis::BasisBank;
use super::fit::{
    estimate_wheel_forces, estimate_with_fits_and_forces, explain_misfits, Weighed, WheelForces,
};
use super::trajectory::{trajectories, Timing};
use super::wheel_force::WheelForceSpec;
use super::{ChannelFit, EstimateError, EstimatorConfig, PassEstimate};
use crate::pass::{PassRecording, TrainMessage};

/// How closely the message must agree with the strain (`[estimator.detector]`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DetectorCheck {
    /// Compare every message with the strain (off: weigh on the message as it is).
    pub enabled: bool,
    /// Two axles match when they reach the middle of the station within this travel, m.
    pub match_tolerance_m: f64,
    /// The message's speed may differ from the strain's by this fraction (where the
    /// wheels' forces are fitted, by their own [`WheelForceSpec::speed_tolerance`] if
    /// that is tighter).
    pub speed_tolerance: f64,
}

impl Default for DetectorCheck {
    fn default() -> Self {
        DetectorCheck {
            enabled: true,
            match_tolerance_m: 0.4,
            speed_tolerance: 0.01,
        }
    }
}

/// One way the axle message disagrees with the strain.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "fault", rename_all = "kebab-case")]
pub enum DetectorFault {
    /// The strain shows an axle the message does not have: its 1-based place in the
    /// strain's list, and its distance behind the strain's first axle, m.
    MissingAxle { axle: usize, distance_m: f64 },
    /// The message has an axle the strain does not show (1-based, in the message).
    PhantomAxle { axle: usize },
    /// The message's speed is off the strain's (both the first axle's, at the middle of the
    /// station).
    WrongSpeed { message_mps: f64, strain_mps: f64 },
    /// Too few axles match: the message is for another train.
    OtherTrain {
        matched: usize,
        message_axles: usize,
        strain_axles: usize,
    },
}

impl std::fmt::Display for DetectorFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DetectorFault::MissingAxle { axle, distance_m } => write!(
                f,
                "the message misses an axle: the strain's axle {axle}, {distance_m:.2} m behind its first"
            ),
            DetectorFault::PhantomAxle { axle } => {
                write!(f, "the message's axle {axle} is not in the strain")
            }
            DetectorFault::WrongSpeed {
                message_mps,
                strain_mps,
            } => write!(
                f,
                "the message's speed {message_mps:.2} m/s is {:+.1} % off the strain's {strain_mps:.2} m/s",
                100.0 * (message_mps / strain_mps - 1.0)
            ),
            DetectorFault::OtherTrain {
                matched,
                message_axles,
                strain_axles,
            } => write!(
                f,
                "the message is for another train: {matched} of its {message_axles} axles match the strain's {strain_axles}"
            ),
        }
    }
}

/// Two axle lists matched in running order.
#[derive(Debug, Clone, PartialEq)]
pub struct Matching {
    pub pairs: usize,
    /// Indices in the first list, and in the second, that match nothing in the other.
    pub only_first: Vec<usize>,
    pub only_second: Vec<usize>,
}

/// Matches `first` and `second` (times, ascending) in order: two entries match when they
/// are within `tol` of each other; of two that do not, the earlier is unmatched.
pub fn match_in_order(first: &[f64], second: &[f64], tol: f64) -> Matching {
    let (mut i, mut j) = (0, 0);
    let mut out = Matching {
        pairs: 0,
        only_first: Vec::new(),
        only_second: Vec::new(),
    };
    while i < first.len() || j < second.len() {
        match (first.get(i), second.get(j)) {
            (Some(a), Some(b)) if (a - b).abs() <= tol => {
                out.pairs += 1;
                i += 1;
                j += 1;
            }
            (Some(a), Some(b)) if a < b => {
                out.only_first.push(i);
                i += 1;
            }
            (Some(_), None) => {
                out.only_first.push(i);
                i += 1;
            }
            _ => {
                out.only_second.push(j);
                j += 1;
            }
        }
    }
    out
}

/// What the message gets wrong against the axles `found` in the strain (empty: it agrees).
pub fn compare(
    msg: &TrainMessage,
    found: &DetectedAxles,
    check: &DetectorCheck,
) -> Result<Vec<DetectorFault>, EstimateError> {
    // A speed no train has: the message's trajectories cannot even be made.
    if !(msg.speed_mps.is_finite() && msg.speed_mps > 0.0) {
        return Ok(vec![DetectorFault::WrongSpeed {
            message_mps: msg.speed_mps,
            strain_mps: found.message.speed_mps,
        }]);
    }
    let x_ref = found.frame.x_ref;
    let zero = found.frame.zero_ns;
    let at = |ns: u64| (ns as i128 - zero as i128) as f64 * 1e-9;
    let strain: Vec<f64> = found.axles.iter().map(|a| a.time_s).collect();
    let traj = trajectories(msg, Timing::PerAxle)?;
    let t_msg = at(msg.first_axle_time_ns);
    let message: Vec<f64> = traj
        .iter()
        .map(|t| t.time_past(x_ref, 0.0).map_or(f64::NAN, |s| t_msg + s))
        .collect();
    let v = found.message.speed_mps.max(f64::MIN_POSITIVE);
    let tol = check.match_tolerance_m / v;
    // Both speeds of the first axle at the middle of the station (a braking train's
    // message speed, at the detector, is not its speed there).
    let vm = traj
        .first()
        .and_then(|t| t.time_past(x_ref, 0.0).map(|s| t.speed(s)))
        .unwrap_or(msg.speed_mps);
    let vs = found.message.speed_mps;
    let wrong_speed = (vm / vs - 1.0).abs() > check.speed_tolerance;
    let enough = |m: &Matching| 2 * m.pairs >= strain.len().max(message.len());
    let mut matching = match_in_order(&strain, &message, tol);
    if wrong_speed && !enough(&matching) {
        // A message whose speed alone is wrong puts each axle further from where it
        // passes the further back it is: its axles at the strain's motion may all match.
        if let Some(&first) = strain.first() {
            let again = match_in_order(&strain, &at_motion(msg, found, first), tol);
            if enough(&again) {
                matching = again;
            }
        }
    }
    let Matching {
        pairs,
        only_first: missing,
        only_second: phantom,
    } = matching;
    if 2 * pairs < strain.len().max(message.len()) {
        return Ok(vec![DetectorFault::OtherTrain {
            matched: pairs,
            message_axles: message.len(),
            strain_axles: strain.len(),
        }]);
    }
    let mut faults: Vec<DetectorFault> = missing
        .into_iter()
        .map(|i| DetectorFault::MissingAxle {
            axle: i + 1,
            distance_m: found.message.axle_distances_m[i],
        })
        .collect();
    faults.extend(
        phantom
            .into_iter()
            .map(|j| DetectorFault::PhantomAxle { axle: j + 1 }),
    );
    if wrong_speed {
        faults.push(DetectorFault::WrongSpeed {
            message_mps: vm,
            strain_mps: vs,
        });
    }
    Ok(faults)
}

/// When the message's axles reach the middle of the station at the strain's motion (its
/// speed and acceleration, `found`), the first at `first` s: the message's distances
/// taken as right and its speed as wrong.
fn at_motion(msg: &TrainMessage, found: &DetectedAxles, first: f64) -> Vec<f64> {
    let (v0, acc) = (found.message.speed_mps, found.acceleration_mps2);
    msg.axle_distances_m
        .iter()
        .map(|&d| {
            let dt = if acc.abs() < 1e-9 {
                d / v0
            } else {
                // d = v0·dt + acc·dt²/2; no root: the train stopped short of it.
                (-v0 + (v0 * v0 + 2.0 * acc * d).sqrt()) / acc
            };
            first + dt
        })
        .collect()
}

/// Weighs a pass on the axle list the evidence supports: the strain's when there is no
/// message or the message disagrees with it (the disagreements in `detector_faults`), else
/// the message's. With the check off, a message is weighed as it is.
pub fn weigh_checked(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
) -> Result<(PassEstimate, Vec<ChannelFit>), EstimateError> {
    weigh_checked_on(bank, pass, config, None).map(|c| (c.estimate, c.fits))
}

/// A pass weighed on the axle list the evidence supports ([`weigh_checked_on`]).
pub struct Checked {
    pub estimate: PassEstimate,
    pub fits: Vec<ChannelFit>,
    /// The axles it was weighed on, as a message: the pass's own, or the strain's.
    pub train: TrainMessage,
    /// Every wheel's force history where asked, on the axles of `train` (None where not
    /// asked).
    pub wheels: Option<WheelForces>,
    /// Whether the axle list stands on the strain: found in it, or a message checked
    /// against it (not a message weighed as it is, the check off or the strain unreadable).
    pub verified: bool,
}

/// [`weigh_checked`], with the axle list the pass was weighed on, and with `forces`, the
/// wheels' force histories on that list (the pass's own message, or the strain's axles).
pub fn weigh_checked_on(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    forces: Option<&WheelForceSpec>,
) -> Result<Checked, EstimateError> {
    super::fit::validate(config)?;
    let on_pass = |verified: bool| {
        move |(estimate, fits, wheels): Weighed| Checked {
            estimate,
            fits,
            train: pass.train.clone(),
            wheels,
            verified,
        }
    };
    let own = || estimate_with_fits_and_forces(bank, pass, config, forces);
    if pass.train.axle_distances_m.is_empty() {
        return weigh_on_strain(bank, pass, config, forces);
    }
    if !config.detector.enabled {
        return own().map(on_pass(false));
    }
    // The detection and the weighing on the message at once, sharing the cores: where
    // the message agrees with the strain (nearly every pass), its weighing stands. Where
    // it does not, that weighing (and its wheels' forces) was made for nothing.
    let (found, weighed) = rayon::join(
        || detect(bank, pass, config.cutoff_hz, &config.detection),
        own,
    );
    // A strain the detection cannot read (a quiet or short window): the message stands.
    let Ok(found) = found else {
        return weighed.map(on_pass(false));
    };
    // The wheels' forces follow a wrong speed as a force that varies: their tolerance.
    let mut check = config.detector.clone();
    if let Some(f) = forces {
        check.speed_tolerance = check.speed_tolerance.min(f.speed_tolerance);
    }
    if compare(&pass.train, &found, &check)?.is_empty() {
        return weighed.map(on_pass(true));
    }
    // Peaks the message does not have may be side lobes of heavy axles: the fit on the
    // strain's axles, which drops the loadless, has the last word.
    let weighing = StrainWeighing::pruned(bank, pass, config, found)?;
    let mut faults = compare(&pass.train, &weighing.found, &check)?;
    // A message axle the strain's peaks lack may be a light axle the filter missed: the
    // fit on the message has the last word, and an axle that carries load is no phantom.
    let weighed = if faults
        .iter()
        .any(|f| matches!(f, DetectorFault::PhantomAxle { .. }))
    {
        let weighed = weighed?;
        faults.retain(|f| match f {
            DetectorFault::PhantomAxle { axle } => weighed
                .0
                .axles
                .get(axle - 1)
                .is_none_or(|a| a.wheel_load_n < config.min_wheel_load_n),
            _ => true,
        });
        Ok(weighed)
    } else {
        weighed
    };
    if faults.is_empty() {
        return weighed.map(on_pass(true));
    }
    let (mut estimate, fits, found) = weighing.finish(bank, pass)?;
    estimate.detector_faults = faults;
    Ok(on_strain_axles(
        bank,
        pass,
        config,
        forces,
        (estimate, fits, found),
    ))
}

/// A pass weighed on the axles in its strain alone, whatever its message says (a pass
/// without one is weighed so), and with `forces`, the wheels' force histories on them.
pub fn weigh_on_strain(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    forces: Option<&WheelForceSpec>,
) -> Result<Checked, EstimateError> {
    let weighed = weigh_from_strain(bank, pass, config)?;
    Ok(on_strain_axles(bank, pass, config, forces, weighed))
}

/// A pass weighed on the strain's axles (`weighed`: its estimate, fits and the axles),
/// with `forces`, the wheels' force histories on them too.
fn on_strain_axles(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    forces: Option<&WheelForceSpec>,
    (mut estimate, fits, found): (PassEstimate, Vec<ChannelFit>, DetectedAxles),
) -> Checked {
    let wheels = forces.map(|f| on_the_strain(bank, pass, config, f, &found, &mut estimate));
    Checked {
        estimate,
        fits,
        train: found.message,
        wheels,
        verified: true,
    }
}

/// Every wheel's force history on the strain's axles `found` (the pass weighed on them
/// as its message, on every sample: the strain's weighing keeps no such columns), and a
/// flat's strike in `estimate`'s local misfit told as on a message
/// ([`super::fit::explain_misfits`]).
fn on_the_strain(
    bank: &BasisBank,
    pass: &PassRecording,
    config: &EstimatorConfig,
    spec: &WheelForceSpec,
    found: &DetectedAxles,
    estimate: &mut PassEstimate,
) -> WheelForces {
    let on = PassRecording {
        train: found.message.clone(),
        ..pass.clone()
    };
    let (_, wheels) = estimate_wheel_forces(bank, &on, config, spec)?;
    let signals = super::assembly::point_signals(bank, &on)?;
    let up = on.train.direction == crate::pass::Direction::Up;
    explain_misfits(estimate, &wheels, &signals, up);
    Ok(wheels)
}
