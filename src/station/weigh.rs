//! Weighing one closed pass, the station's pure step from an assembled pass to its
//! result: channel health, the estimate on the healthy points (with the tracked gain
//! drift applied), alarms, and the reference vehicles' drift updates.

use std::time::Instant;

use super::alarms::{Alarm, AlarmConfig};
use super::drift::{self, DriftConfig, DriftUpdate, Sensitivities};
use super::health::channel_faults;
use super::passes::{AssembledPass, PassFlag};
use super::result::{recording_file, PassResult, PassStatus};
use super::wheels::{assess, WheelConditionReport};
use crate::estimate::basis::BasisBank;
use crate::estimate::detector::{weigh_checked_on, DetectorFault};
use crate::estimate::wheel_force::{WheelForceEstimate, WheelForceSpec};
use crate::estimate::{ChannelFit, EstimatorConfig};
use crate::layout::LayoutSection;
use crate::pass::PassRecording;

/// The sections of the station configuration that weighing reads.
#[derive(Debug, Clone, Copy)]
pub struct Weighing<'a> {
    /// The station id, for the result.
    pub station: &'a str,
    pub layout: &'a LayoutSection,
    pub estimator: &'a EstimatorConfig,
    pub alarms: &'a AlarmConfig,
    pub drift: &'a DriftConfig,
    pub wheel_forces: &'a WheelForceSpec,
}

/// A weighed pass: its result, the estimate's time (s), each healthy channel's rows and
/// fit (for the pass's plot), and every wheel's force history at a wheel-condition site.
#[derive(Debug, Clone)]
pub struct Weighed {
    pub result: PassResult,
    pub estimate_s: f64,
    pub fits: Vec<ChannelFit>,
    pub wheel_forces: Vec<WheelForceEstimate>,
}

/// Weighs one closed pass: channel health, the estimate on the healthy points, the
/// wheels' condition where the site can show it, alarms.
pub fn weigh_pass(
    config: &Weighing,
    bank: &BasisBank,
    p: &AssembledPass,
    closed_ns: u64,
    tracked: &Sensitivities,
) -> Weighed {
    let faults = channel_faults(p, config.alarms);
    let mut excluded: Vec<String> = faults.iter().map(|f| f.point.clone()).collect();
    excluded.sort();
    excluded.dedup();
    let healthy: Vec<f64> = config
        .layout
        .points
        .iter()
        .filter(|pt| !excluded.contains(&pt.id))
        .map(|pt| pt.position)
        .collect();
    let mut alarms: Vec<Alarm> = faults
        .iter()
        .map(|f| Alarm::SensorFault {
            point: f.point.clone(),
            side: f.side,
            fault: f.fault.clone(),
        })
        .collect();
    let started = Instant::now();
    let mut estimated: Option<PassRecording> = None;
    let mut fits = Vec::new();
    let mut wheels: Option<(Vec<WheelForceEstimate>, WheelConditionReport)> = None;
    let no_signal = p
        .flags
        .iter()
        .any(|f| matches!(f, PassFlag::NoTrainInSignal { .. }));
    // Without an axle message the pass is weighed on the axles in its strain; with one,
    // the message is checked against them (`estimate::detector`).
    let (estimate, not_weighed) = if no_signal {
        (
            None,
            Some("the axle message has no train in the strain signal".to_string()),
        )
    } else if healthy.is_empty() {
        (
            None,
            Some("every measure point has a faulty channel".to_string()),
        )
    } else {
        let mut rec = if excluded.is_empty() {
            std::borrow::Cow::Borrowed(&p.recording)
        } else {
            std::borrow::Cow::Owned(p.recording.at_points(&healthy))
        };
        if config.drift.enabled && config.drift.apply {
            drift::correct(rec.to_mut(), tracked);
        }
        let forces = config.wheel_forces.enabled.then_some(config.wheel_forces);
        match weigh_checked_on(bank, &rec, config.estimator, forces) {
            Ok(mut c) => {
                if config.wheel_forces.enabled {
                    let min = config.estimator.min_wheel_load_n;
                    wheels = Some(assess(&rec, &mut c, config.wheel_forces, min));
                }
                let e = c.estimate;
                fits = c.fits;
                // Kept for the drift step only where there are references to follow.
                if config.drift.enabled && !config.drift.references.is_empty() {
                    estimated = Some(rec.into_owned());
                }
                (Some(e), None)
            }
            Err(e) => (None, Some(e.to_string())),
        }
    };
    let estimate_s = started.elapsed().as_secs_f64();
    if let Some(e) = &estimate {
        alarms.extend(config.alarms.check(e, &[]));
    }
    let (histories, wheel_condition) = match wheels {
        Some((histories, report)) => {
            alarms.extend(config.alarms.check_wheels(&report));
            (histories, Some(report))
        }
        None => (Vec::new(), None),
    };
    // Reference vehicles: the channels' sensitivities followed on a clean fit.
    let mut references = Vec::new();
    let mut updates: Vec<DriftUpdate> = Vec::new();
    if let (Some(e), Some(rec)) = (&estimate, &estimated) {
        if config.drift.enabled && !config.drift.references.is_empty() {
            references = drift::recognise(&rec.train, config.drift);
            if !references.is_empty() && e.flags.is_empty() {
                updates = drift::track(
                    config.estimator,
                    config.drift,
                    bank,
                    rec,
                    &references,
                    tracked,
                );
                for u in &updates {
                    if (u.after - 1.0).abs() > config.drift.alarm_limit {
                        alarms.push(Alarm::GainDrift {
                            point: u.point.clone(),
                            side: u.side,
                            sensitivity: u.after,
                            limit: config.drift.alarm_limit,
                        });
                    }
                }
            }
        }
    }
    if let (None, Some(why)) = (&estimate, &not_weighed) {
        alarms.push(Alarm::NotWeighed {
            reason: why.clone(),
        });
    }
    let status = match &estimate {
        None => PassStatus::NotWeighed,
        Some(e) if e.flags.is_empty() && faults.is_empty() && p.flags.is_empty() => {
            PassStatus::Weighed
        }
        Some(_) => PassStatus::Flagged,
    };
    // A message for another train names that train, not this one.
    let other_train = estimate.as_ref().is_some_and(|e| {
        e.detector_faults
            .iter()
            .any(|f| matches!(f, DetectorFault::OtherTrain { .. }))
    });
    let unnamed = unweighed(config, p, closed_ns, String::new());
    let result = PassResult {
        train_id: unnamed.train_id.clone().filter(|_| !other_train),
        status,
        excluded_points: excluded,
        estimate,
        not_weighed,
        alarms,
        references,
        drift: updates,
        wheel_condition,
        ..unnamed
    };
    Weighed {
        result,
        estimate_s,
        fits,
        wheel_forces: histories,
    }
}

/// The result of a pass that could not be weighed at all.
pub fn unweighed(config: &Weighing, p: &AssembledPass, closed_ns: u64, why: String) -> PassResult {
    PassResult {
        station: config.station.to_string(),
        pass_id: p.recording.pass_id.clone(),
        train_id: p.has_train.then(|| p.recording.train.train_id.clone()),
        direction: p.has_train.then_some(p.recording.train.direction),
        status: PassStatus::NotWeighed,
        trigger: p.trigger,
        first_axle_time_ns: p.has_train.then_some(p.recording.train.first_axle_time_ns),
        window_start_ns: p.window_start_ns,
        window_end_ns: p.window_end_ns,
        closed_ns,
        assembly_flags: p.flags.clone(),
        excluded_points: Vec::new(),
        estimate: None,
        alarms: vec![Alarm::NotWeighed {
            reason: why.clone(),
        }],
        not_weighed: Some(why),
        references: Vec::new(),
        drift: Vec::new(),
        wheel_condition: None,
        recording: Some(recording_file(&p.recording.pass_id)),
    }
}
