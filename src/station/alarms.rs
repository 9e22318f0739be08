//! Alarms on a weighed pass: overloaded axles and vehicles, unbalanced wheels and
//! bogies, and results the estimator could not vouch for.
//!
//! Thresholds are station configuration with defaults from practice: the axle-load
//! limit of the line category (EN 15528: A 16 t, B 18 t, C 20 t, D 22.5 t, E 25 t), a
//! left/right wheel load ratio of 1.25 on any axle, a front/rear bogie load ratio per
//! vehicle, and a vehicle's maximum mass when the consist gives it. Every alarm carries
//! the measured value, its standard uncertainty where the estimator gives one, and the
//! limit, so that an operator can judge the margin.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::estimate::detector::DetectorFault;
use crate::estimate::{Flag, PassEstimate};
use crate::model::vehicle::GRAVITY;
use crate::pass::Side;

/// Line categories of EN 15528 by their axle-load limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, JsonSchema)]
pub enum LineCategory {
    A,
    B,
    C,
    #[default]
    D,
    E,
}

impl LineCategory {
    /// Permitted axle load, t.
    pub fn axle_limit_t(self) -> f64 {
        match self {
            LineCategory::A => 16.0,
            LineCategory::B => 18.0,
            LineCategory::C => 20.0,
            LineCategory::D => 22.5,
            LineCategory::E => 25.0,
        }
    }
}

/// Alarm thresholds (the `[alarms]` table of the station configuration).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlarmConfig {
    /// Line category of the track the station watches.
    pub line_category: LineCategory,
    /// Axle-load limit overriding the category's, t.
    pub axle_limit_t: Option<f64>,
    /// Largest left/right (or right/left) wheel load ratio on an axle.
    pub max_wheel_ratio: f64,
    /// Largest ratio of a vehicle's heaviest to lightest bogie (or free axle).
    pub max_bogie_ratio: f64,
    /// A channel whose RMS about its mean in the quiet stretch before a pass exceeds
    /// this is noisy, µε.
    pub max_noise_ue: f64,
    /// A channel that holds its extreme value for this many consecutive samples is
    /// saturated.
    pub saturation_samples: usize,
    /// A channel whose peak-to-peak strain during a pass is below this fraction of the
    /// median of the station's channels is dead.
    pub min_signal_ratio: f64,
    /// A wheel's peak force that raises a warning, kN (Trafikverket: 350 kN, stop and
    /// inspect).
    pub wheel_impact_warning_kn: f64,
    /// ... and an alarm, kN (FRA Safety Advisory 2023-04: 90 kips, about 400 kN, the
    /// wheel replaced where it is found).
    pub wheel_impact_alarm_kn: f64,
    /// A wheel's dynamic ratio (peak over static) that raises a warning (2 × static: a
    /// loaded freight wheel of 178 kN at FRA's 80 kips) ...
    pub dynamic_ratio_warning: f64,
    /// ... and an alarm (2.5 × static, above FRA's 90 kips on that wheel).
    pub dynamic_ratio_alarm: f64,
    /// A flat measured this long on the site's flat map raises a warning, mm (two
    /// thirds of the removal limit: plan the wheel's turning) ...
    pub flat_length_warning_mm: f64,
    /// ... and an alarm, mm (Trafikverket's removal limit, 60 mm).
    pub flat_length_alarm_mm: f64,
}

impl Default for AlarmConfig {
    fn default() -> Self {
        AlarmConfig {
            line_category: LineCategory::D,
            axle_limit_t: None,
            max_wheel_ratio: 1.25,
            max_bogie_ratio: 1.5,
            max_noise_ue: 15.0,
            saturation_samples: 20,
            min_signal_ratio: 0.1,
            wheel_impact_warning_kn: 350.0,
            wheel_impact_alarm_kn: 400.0,
            dynamic_ratio_warning: 2.0,
            dynamic_ratio_alarm: 2.5,
            flat_length_warning_mm: 40.0,
            flat_length_alarm_mm: 60.0,
        }
    }
}

/// One alarm.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "alarm", rename_all = "kebab-case")]
pub enum Alarm {
    /// An axle heavier than the line allows.
    AxleOverload {
        axle: usize,
        vehicle: Option<usize>,
        mass_t: f64,
        u_t: f64,
        limit_t: f64,
    },
    /// An axle whose wheels carry unequal loads.
    WheelImbalance {
        axle: usize,
        vehicle: Option<usize>,
        ratio: f64,
        limit: f64,
    },
    /// A vehicle whose bogies carry unequal loads (front/rear imbalance).
    BogieImbalance {
        vehicle: usize,
        ratio: f64,
        limit: f64,
    },
    /// A vehicle heavier than its maximum mass.
    VehicleOverMass {
        vehicle: usize,
        mass_t: f64,
        limit_t: f64,
    },
    /// The estimator flagged the result: its loads are not to be reported as good.
    Unreliable { flag: Flag },
    /// A strain channel is dead, saturated, noisy or missing samples: the pass is
    /// flagged, not reported as good.
    SensorFault {
        point: String,
        side: Side,
        fault: SensorFault,
    },
    /// A channel's sensitivity, followed on reference vehicles, has drifted beyond the
    /// limit: the loads are still corrected for it (with `drift.apply`), but the chain
    /// needs checking and the station recalibrating.
    GainDrift {
        point: String,
        side: Side,
        sensitivity: f64,
        limit: f64,
    },
    /// A train passed but could not be weighed (no usable channel, a message with no
    /// train in the strain, no axle found in the strain of a pass without a message, or
    /// the estimator refused the pass, e.g. on a damaged basis): `reason` says why.
    NotWeighed { reason: String },
    /// The wheel detector's axle message disagrees with the strain (a missing or phantom
    /// axle, a wrong speed, another train's message): the pass was weighed on the strain's
    /// axles; the detector needs checking.
    DetectorFault { fault: DetectorFault },
    /// A wheel struck the rail harder than the level (`[alarms]`
    /// `wheel_impact_warning_kn`, `wheel_impact_alarm_kn`).
    WheelImpact {
        axle: usize,
        side: Side,
        vehicle: Option<usize>,
        peak_kn: f64,
        level: Level,
        limit_kn: f64,
    },
    /// A wheel's peak over its static load beyond the level (`dynamic_ratio_warning`,
    /// `dynamic_ratio_alarm`).
    WheelDynamicRatio {
        axle: usize,
        side: Side,
        vehicle: Option<usize>,
        ratio: f64,
        level: Level,
        limit: f64,
    },
    /// A wheel flat longer than the level (`flat_length_warning_mm`,
    /// `flat_length_alarm_mm`), as the flat map measures it, with its uncertainty.
    WheelFlat {
        axle: usize,
        side: Side,
        vehicle: Option<usize>,
        length_mm: f64,
        length_u_mm: f64,
        /// The flat measured the map's longest: it is at least `length_mm` long.
        #[serde(default, skip_serializing_if = "std::ops::Not::not")]
        beyond_map: bool,
        level: Level,
        limit_mm: f64,
    },
}

/// How urgent a wheel alarm is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "kebab-case")]
pub enum Level {
    /// Inspect the wheel.
    Warning,
    /// Take the wheel out of service.
    Alarm,
}

impl Level {
    /// The level `value` reaches against `warning` and `alarm`, if any.
    pub fn of(value: f64, warning: f64, alarm: f64) -> Option<(Level, f64)> {
        if value > alarm {
            Some((Level::Alarm, alarm))
        } else if value > warning {
            Some((Level::Warning, warning))
        } else {
            None
        }
    }
}

impl std::fmt::Display for Level {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Level::Warning => "warning",
            Level::Alarm => "alarm",
        })
    }
}

/// What is wrong with a channel.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "fault", rename_all = "kebab-case")]
pub enum SensorFault {
    /// Samples missing in the pass window (the channel fell silent, or a gap).
    Missing { missing: usize },
    /// Peak-to-peak strain far below the other channels'.
    Dead {
        peak_to_peak_ue: f64,
        median_ue: f64,
    },
    /// The extreme value held over many consecutive samples.
    Saturated { value_ue: f64, samples: usize },
    /// Too much noise in the quiet stretch before the pass.
    Noisy { rms_ue: f64, limit_ue: f64 },
}

impl std::fmt::Display for SensorFault {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SensorFault::Missing { missing } => write!(f, "missing {missing} samples"),
            SensorFault::Dead {
                peak_to_peak_ue,
                median_ue,
            } => write!(
                f,
                "dead: {peak_to_peak_ue:.1} µε peak to peak against {median_ue:.1} µε on the others"
            ),
            SensorFault::Saturated { value_ue, samples } => {
                write!(f, "saturated at {value_ue:.1} µε for {samples} samples")
            }
            SensorFault::Noisy { rms_ue, limit_ue } => {
                write!(f, "noisy: {rms_ue:.1} µε RMS (limit {limit_ue:.1} µε)")
            }
        }
    }
}

impl Alarm {
    /// The axle (1-based) an overload or a wheel imbalance is about.
    pub fn axle(&self) -> Option<usize> {
        match self {
            Alarm::AxleOverload { axle, .. } | Alarm::WheelImbalance { axle, .. } => Some(*axle),
            _ => None,
        }
    }

    /// The wheel a wheel-condition alarm names (axle, side).
    pub fn wheel(&self) -> Option<(usize, Side)> {
        match self {
            Alarm::WheelImpact { axle, side, .. }
            | Alarm::WheelDynamicRatio { axle, side, .. }
            | Alarm::WheelFlat { axle, side, .. } => Some((*axle, *side)),
            _ => None,
        }
    }
}

/// Where an alarm's vehicle is, in words (empty when unknown).
fn in_vehicle(vehicle: &Option<usize>) -> String {
    vehicle
        .map(|v| format!(" (vehicle {v})"))
        .unwrap_or_default()
}

impl std::fmt::Display for Alarm {
    /// The alarm in words, for people (the logs and the station's pages).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Alarm::AxleOverload {
                axle,
                vehicle,
                mass_t,
                u_t,
                limit_t,
            } => write!(
                f,
                "axle {axle}{} overloaded: {mass_t:.2} ± {u_t:.2} t, limit {limit_t:.1} t",
                in_vehicle(vehicle)
            ),
            Alarm::WheelImbalance {
                axle,
                vehicle,
                ratio,
                limit,
            } => write!(
                f,
                "axle {axle}{}: wheel loads unbalanced {ratio:.2} : 1 (limit {limit:.2})",
                in_vehicle(vehicle)
            ),
            Alarm::BogieImbalance {
                vehicle,
                ratio,
                limit,
            } => write!(
                f,
                "vehicle {vehicle}: bogie loads unbalanced {ratio:.2} : 1 (limit {limit:.2})"
            ),
            Alarm::VehicleOverMass {
                vehicle,
                mass_t,
                limit_t,
            } => write!(
                f,
                "vehicle {vehicle} over its mass: {mass_t:.1} t, limit {limit_t:.1} t"
            ),
            Alarm::Unreliable { flag } => write!(f, "unreliable result: {flag}"),
            Alarm::SensorFault { point, side, fault } => {
                write!(f, "sensor fault at {point} {side}: {fault}")
            }
            Alarm::GainDrift {
                point,
                side,
                sensitivity,
                limit,
            } => write!(
                f,
                "gain drift at {point} {side}: sensitivity {sensitivity:.4} (limit ±{:.1} %)",
                100.0 * limit
            ),
            Alarm::NotWeighed { reason } => write!(f, "not weighed: {reason}"),
            Alarm::DetectorFault { fault } => write!(f, "wheel detector fault: {fault}"),
            Alarm::WheelImpact {
                axle,
                side,
                vehicle,
                peak_kn,
                level,
                limit_kn,
            } => write!(
                f,
                "{level}: axle {axle} {side}{} strikes {peak_kn:.0} kN (limit {limit_kn:.0} kN)",
                in_vehicle(vehicle)
            ),
            Alarm::WheelDynamicRatio {
                axle,
                side,
                vehicle,
                ratio,
                level,
                limit,
            } => write!(
                f,
                "{level}: axle {axle} {side}{} peaks at {ratio:.2} × its static load (limit {limit:.2})",
                in_vehicle(vehicle)
            ),
            Alarm::WheelFlat {
                axle,
                side,
                vehicle,
                length_mm,
                length_u_mm,
                beyond_map,
                level,
                limit_mm,
            } => {
                let length = if *beyond_map {
                    format!("at least {length_mm:.0} mm (the flat map's longest)")
                } else {
                    format!("{length_mm:.0} ± {length_u_mm:.0} mm")
                };
                write!(
                    f,
                    "{level}: axle {axle} {side}{} has a flat of {length} (limit {limit_mm:.0} mm)",
                    in_vehicle(vehicle)
                )
            }
        }
    }
}

impl AlarmConfig {
    /// The wheel alarms of a pass's wheel condition: peak force, dynamic ratio and flat
    /// length, each at its warning or alarm level; none on a pass or a wheel not
    /// assessed.
    pub fn check_wheels(
        &self,
        report: &crate::station::wheels::WheelConditionReport,
    ) -> Vec<Alarm> {
        let mut out = Vec::new();
        if !report.assessed() {
            return out;
        }
        for w in report.wheels.iter().filter(|w| w.assessed()) {
            let at = (w.axle, w.side, w.vehicle);
            let peak = Level::of(
                w.peak_kn,
                self.wheel_impact_warning_kn,
                self.wheel_impact_alarm_kn,
            );
            if let Some((level, limit_kn)) = peak {
                out.push(Alarm::WheelImpact {
                    axle: at.0,
                    side: at.1,
                    vehicle: at.2,
                    peak_kn: w.peak_kn,
                    level,
                    limit_kn,
                });
            }
            let ratio = Level::of(
                w.dynamic_ratio,
                self.dynamic_ratio_warning,
                self.dynamic_ratio_alarm,
            );
            if let Some((level, limit)) = ratio {
                out.push(Alarm::WheelDynamicRatio {
                    axle: at.0,
                    side: at.1,
                    vehicle: at.2,
                    ratio: w.dynamic_ratio,
                    level,
                    limit,
                });
            }
            // A flat beyond the map's longest is longer than any level the map can tell.
            let flat = w.flat.and_then(|f| {
                Level::of(
                    if f.beyond_map {
                        f64::INFINITY
                    } else {
                        f.length_mm
                    },
                    self.flat_length_warning_mm,
                    self.flat_length_alarm_mm,
                )
                .map(|l| (f, l))
            });
            if let Some((f, (level, limit_mm))) = flat {
                out.push(Alarm::WheelFlat {
                    axle: at.0,
                    side: at.1,
                    vehicle: at.2,
                    length_mm: f.length_mm,
                    length_u_mm: f.length_u_mm,
                    beyond_map: f.beyond_map,
                    level,
                    limit_mm,
                });
            }
        }
        out
    }

    /// The axle-load limit in force, t.
    pub fn axle_limit(&self) -> f64 {
        self.axle_limit_t
            .unwrap_or_else(|| self.line_category.axle_limit_t())
    }

    /// Checks a pass. `vehicle_max_mass_t` gives each vehicle's maximum mass in running
    /// order when the consist is known (missing or None entries are not checked).
    pub fn check(&self, est: &PassEstimate, vehicle_max_mass_t: &[Option<f64>]) -> Vec<Alarm> {
        let mut out: Vec<Alarm> = est
            .flags
            .iter()
            .map(|f| Alarm::Unreliable { flag: f.clone() })
            .collect();
        out.extend(
            est.detector_faults
                .iter()
                .map(|f| Alarm::DetectorFault { fault: f.clone() }),
        );
        let limit = self.axle_limit();
        for a in &est.axles {
            if a.axle_mass_t > limit {
                out.push(Alarm::AxleOverload {
                    axle: a.axle,
                    vehicle: a.vehicle,
                    mass_t: a.axle_mass_t,
                    u_t: 2.0 * a.wheel_load_u_n / GRAVITY / 1000.0,
                    limit_t: limit,
                });
            }
            let (l, r) = (a.left_n, a.right_n);
            if l > 0.0 && r > 0.0 {
                let ratio = l.max(r) / l.min(r);
                if ratio > self.max_wheel_ratio {
                    out.push(Alarm::WheelImbalance {
                        axle: a.axle,
                        vehicle: a.vehicle,
                        ratio,
                        limit: self.max_wheel_ratio,
                    });
                }
            }
        }
        for v in &est.vehicles {
            let loads = &v.bogie_loads_kn;
            let (hi, lo) = loads
                .iter()
                .fold((f64::NEG_INFINITY, f64::INFINITY), |(h, l), &x| {
                    (h.max(x), l.min(x))
                });
            if loads.len() >= 2 && lo > 0.0 && hi / lo > self.max_bogie_ratio {
                out.push(Alarm::BogieImbalance {
                    vehicle: v.vehicle,
                    ratio: hi / lo,
                    limit: self.max_bogie_ratio,
                });
            }
            if let Some(Some(max)) = vehicle_max_mass_t.get(v.vehicle - 1) {
                if v.mass_t > *max {
                    out.push(Alarm::VehicleOverMass {
                        vehicle: v.vehicle,
                        mass_t: v.mass_t,
                        limit_t: *max,
                    });
                }
            }
        }
        out
    }
}
