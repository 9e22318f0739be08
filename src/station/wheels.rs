//! The wheel condition of a weighed pass (#17): each wheel's indicators as the pass result
//! carries them (peak force, dynamic ratio, RMS of the dynamic part, impacts and their
//! repeat once a turn), made from the estimator's force histories, and what limits them:
//! a zone shorter than a wheel's turn, a channel clipped at an impact, a weighing that
//! does not explain the signal, a wheel without load.

use std::borrow::Cow;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use crate::estimate::detector::Checked;
use crate::estimate::wheel_force::{WheelForceEstimate, WheelForceSpec};
use crate::estimate::{Flag, PassEstimate};
use crate::pass::{PassRecording, Side};

/// The wheel condition of one pass (`wheel_condition` in the pass result).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct WheelConditionReport {
    /// Track watched for impacts: the healthy points' span and the margin either side, m.
    pub zone_m: f64,
    /// What limits the assessment of the whole pass.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flags: Vec<WheelFlag>,
    pub wheels: Vec<WheelCondition>,
}

/// One wheel's condition.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct WheelCondition {
    /// Axle, from 1 at the front.
    pub axle: usize,
    /// The train's side.
    pub side: Side,
    pub vehicle: Option<usize>,
    /// The quasi-static wheel load (the weighing's), kN.
    pub static_kn: f64,
    /// The largest force over the points, as the site's chain passes it, kN.
    pub peak_kn: f64,
    /// Peak over static.
    pub dynamic_ratio: f64,
    /// RMS of the force less the static load, kN.
    pub dynamic_rms_kn: f64,
    /// The impacts found (peaks 20 % and 5 robust σ over the static load, 0.5 m apart).
    pub impacts: Vec<ImpactSummary>,
    /// Travel from the highest impact to the highest other one a turn away, m: the
    /// wheel's circumference, as a flat strikes once a turn.
    pub repeat_m: Option<f64>,
    /// The flat its impacts fit on the site's flat map, with its uncertainty.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat: Option<crate::estimate::wheel_force::FlatEstimate>,
    /// An out-of-round wheel's dominant line: order, wavelength, frequency and the
    /// force's amplitude there.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_of_round: Option<crate::estimate::out_of_round::OutOfRound>,
    /// What limits this wheel's figures.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub flags: Vec<WheelFlag>,
}

/// One impact.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct ImpactSummary {
    /// The wheel's travel past the first measure point, m.
    pub past_first_point_m: f64,
    pub peak_kn: f64,
}

/// What limits a wheel-condition figure.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "flag", rename_all = "kebab-case")]
pub enum WheelFlag {
    /// The watched zone is shorter than a wheel's turn: a flat may strike outside it and
    /// go unseen.
    ZoneShorterThanTurn { zone_m: f64, turn_m: f64 },
    /// A channel held its extreme value at the wheel's impact: the peak is a lower bound.
    ImpactSaturated { point: String, rail: Side },
    /// The figures cannot be trusted, and why: of the whole pass where the force fit
    /// failed (no wheel figures) or the weighing does not explain the signal; of one wheel
    /// where it carries no load. No flat, no out-of-round line and no alarm is given on
    /// them.
    NotAssessed { reason: String },
}

impl std::fmt::Display for WheelFlag {
    /// The flag in words, for people (the station's pages).
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            WheelFlag::ZoneShorterThanTurn { zone_m, turn_m } => write!(
                f,
                "the watched zone ({zone_m:.2} m) is shorter than a wheel's turn ({turn_m:.2} m): \
                 a flat may strike outside it"
            ),
            WheelFlag::ImpactSaturated { point, rail } => write!(
                f,
                "point {point}, {rail} rail, was clipped at the impact: the peak is a lower bound"
            ),
            WheelFlag::NotAssessed { reason } => write!(f, "not assessed: {reason}"),
        }
    }
}

/// The zone watched for impacts: the span of the points at `points` (m along the track)
/// and `margin` either side, m.
pub fn zone_m(points: &[f64], margin: f64) -> f64 {
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
            (l.min(x), h.max(x))
        });
    (hi - lo).max(0.0) + 2.0 * margin
}

/// The wheel condition of a pass weighed as `c` says (its estimate, the axles it was
/// weighed on, the force fit on them, None where not asked), on the channels of `rec`:
/// each wheel's force history and the report. Nothing is given as a wheel's condition
/// that the weighing does not stand behind: a pass weighed on a message as it is (not
/// checked against the strain) whose weighing bears a wrong message's marks
/// ([`unchecked_and_flagged`]) is not assessed, nor is a wheel lighter than
/// `min_wheel_load_n` (a phantom axle's, whose dynamic ratio is a ratio of noise). A
/// misfit of the weighing that such a wheel's flat had explained is the pass's flag again.
pub fn assess(
    rec: &PassRecording,
    c: &mut Checked,
    spec: &WheelForceSpec,
    min_wheel_load_n: f64,
) -> (Vec<WheelForceEstimate>, WheelConditionReport) {
    let (mut wheels, failed) = match c.wheels.take() {
        Some(Ok(w)) => (w, None),
        Some(Err(e)) => (Vec::new(), Some(e.to_string())),
        None => (Vec::new(), Some("the wheel forces were not fitted".into())),
    };
    let unexplained = unchecked_and_flagged(&c.estimate).filter(|_| !c.verified);
    let light = |w: &WheelForceEstimate| w.static_n < min_wheel_load_n;
    let denied = |w: &WheelForceEstimate| unexplained.is_some() || light(w);
    let flats: Vec<(usize, Side)> = wheels
        .iter()
        .filter(|w| denied(w) && w.flat.is_some())
        .map(|w| (w.axle, w.side))
        .collect();
    restore_misfits(&mut c.estimate, &flats);
    for w in wheels.iter_mut().filter(|w| denied(w)) {
        w.flat = None;
        w.out_of_round = None;
    }
    // The impacts' times and points are the axles' the pass was weighed on.
    let on = if c.train == rec.train {
        Cow::Borrowed(rec)
    } else {
        Cow::Owned(PassRecording {
            train: c.train.clone(),
            ..rec.clone()
        })
    };
    let points: Vec<f64> = rec.channels.iter().map(|c| c.position_m).collect();
    let zone = zone_m(&points, spec.margin_m);
    let mut report = report(&wheels, &c.estimate, &on, zone, spec.turn_m);
    let pass_level = failed.into_iter().chain(unexplained);
    report
        .flags
        .extend(pass_level.map(|reason| WheelFlag::NotAssessed { reason }));
    for (c, w) in report.wheels.iter_mut().zip(&wheels) {
        if light(w) {
            c.flags.push(WheelFlag::NotAssessed {
                reason: format!(
                    "the wheel carries {:.1} kN, under the {:.1} kN of a wheel on the rail \
                     (a phantom axle?)",
                    w.static_n / 1e3,
                    min_wheel_load_n / 1e3
                ),
            });
        }
    }
    (wheels, report)
}

/// Why the wheels' forces of a weighing on an axle message taken as it is may not be
/// theirs: the first of its flags that a wrong message leaves (the signal unexplained, a
/// stretch of it, a loadless axle, an axle the strain puts elsewhere). A wrong speed or
/// axle list is followed by forces that vary: a message 1 % fast, the flat wheel's axle
/// left out, or an axle's time 50 ms late each made round wheels hammer and lost the
/// flat, under a residual of 29 %, below the poor-fit limit.
pub fn unchecked_and_flagged(est: &PassEstimate) -> Option<String> {
    let flag = est.flags.iter().find(|f| {
        matches!(
            f,
            Flag::PoorFit { .. }
                | Flag::LocalMisfit { .. }
                | Flag::ImplausibleLoad { .. }
                | Flag::DetectorMismatch { .. }
        )
    })?;
    Some(format!(
        "the axle message was weighed as it is, unchecked against the strain, and the \
         weighing is flagged ({flag}): the wheels' forces on it may not be theirs"
    ))
}

/// The weighing's misfits that the flats of `wheels` explained, made its flag again
/// (the worst of them and any flag there already) where those flats are not given.
fn restore_misfits(est: &mut PassEstimate, wheels: &[(usize, Side)]) {
    let (back, kept): (Vec<_>, Vec<_>) = std::mem::take(&mut est.impact_misfits)
        .into_iter()
        .partition(|m| wheels.contains(&(m.axle, m.side)));
    est.impact_misfits = kept;
    let ratio = |f: &Flag| match f {
        Flag::LocalMisfit { ratio, .. } => Some(*ratio),
        _ => None,
    };
    for m in back {
        let Some(flag) = est.misfits.iter().find(|f| {
            matches!(f, Flag::LocalMisfit { point, time_s, .. }
                if *point == m.point && *time_s == m.time_s)
        }) else {
            continue;
        };
        match est.flags.iter().position(|f| ratio(f).is_some()) {
            Some(k) if ratio(&est.flags[k]) >= ratio(flag) => {}
            Some(k) => est.flags[k] = flag.clone(),
            None => est.flags.push(flag.clone()),
        }
    }
}

impl WheelConditionReport {
    /// Whether the pass's wheel figures stand (no pass-level [`WheelFlag::NotAssessed`]).
    pub fn assessed(&self) -> bool {
        !self.flags.iter().any(WheelFlag::not_assessed)
    }
}

impl WheelCondition {
    /// Whether this wheel's figures stand, on their own (see also
    /// [`WheelConditionReport::assessed`]).
    pub fn assessed(&self) -> bool {
        !self.flags.iter().any(WheelFlag::not_assessed)
    }
}

impl WheelFlag {
    fn not_assessed(&self) -> bool {
        matches!(self, WheelFlag::NotAssessed { .. })
    }
}

/// Samples in a row at a channel's extreme value that make a clipped impact (the health
/// check's `saturation_samples` flags a channel held far longer).
pub const CLIPPED_SAMPLES: usize = 3;

/// The report of a pass: `wheels` from the estimator, vehicles from `est`, the zone of
/// length `zone_m` against a turn of `turn_m`, and each impact checked for clipping in
/// the channels of `rec` at the points a wheel stands over.
fn report(
    wheels: &[WheelForceEstimate],
    est: &PassEstimate,
    rec: &PassRecording,
    zone_m: f64,
    turn_m: f64,
) -> WheelConditionReport {
    let mut flags = Vec::new();
    if zone_m < turn_m {
        flags.push(WheelFlag::ZoneShorterThanTurn { zone_m, turn_m });
    }
    let wheels = wheels
        .iter()
        .map(|w| WheelCondition {
            axle: w.axle,
            side: w.side,
            vehicle: est.axles.get(w.axle - 1).and_then(|a| a.vehicle),
            static_kn: w.static_n / 1e3,
            peak_kn: w.peak_n / 1e3,
            dynamic_ratio: w.dynamic_ratio,
            dynamic_rms_kn: w.dynamic_rms_n / 1e3,
            impacts: w
                .impacts
                .iter()
                .map(|i| ImpactSummary {
                    past_first_point_m: i.past_first_point_m,
                    peak_kn: i.peak_n / 1e3,
                })
                .collect(),
            repeat_m: w.repeat_m,
            flat: w.flat,
            out_of_round: w.out_of_round,
            flags: clipped(w, rec),
        })
        .collect();
    WheelConditionReport {
        zone_m,
        flags,
        wheels,
    }
}

/// The channels clipped at a wheel's impacts: of the rail the wheel runs on, at the
/// point nearest it, from 1 ms before the impact to [`STRIKE_STRAIN_S`] after it (the
/// strike's strain peaks after its force: on the demo's flat wagon 2.3 ms after, right
/// over m8).
fn clipped(w: &WheelForceEstimate, rec: &PassRecording) -> Vec<WheelFlag> {
    let mut out: Vec<WheelFlag> = Vec::new();
    let t0 = rec.train.first_axle_time_ns as i128;
    // The point the wheel meets first, and which way it runs from there.
    let positions = rec.channels.iter().map(|c| c.position_m);
    let (rail, first, dir) = if rec.train.direction == crate::pass::Direction::Up {
        (w.side, positions.fold(f64::INFINITY, f64::min), 1.0)
    } else {
        (
            w.side.opposite(),
            positions.fold(f64::NEG_INFINITY, f64::max),
            -1.0,
        )
    };
    for imp in &w.impacts {
        let at = first + dir * imp.past_first_point_m;
        let Some(ch) = rec
            .channels
            .iter()
            .filter(|c| c.side == rail)
            .min_by(|a, b| {
                (a.position_m - at)
                    .abs()
                    .total_cmp(&(b.position_m - at).abs())
            })
        else {
            continue;
        };
        let t = t0 + (imp.time_s * 1e9) as i128 - ch.start_ns as i128;
        let k = (t as f64 * 1e-9 * ch.sample_rate_hz).round();
        let before = (1e-3 * ch.sample_rate_hz).ceil() as usize;
        let after = (STRIKE_STRAIN_S * ch.sample_rate_hz).ceil() as usize;
        if k < 0.0 {
            continue;
        }
        let k = k as usize;
        let n = ch.samples.len();
        let window = &ch.samples[k.saturating_sub(before).min(n)..(k + after + 1).min(n)];
        if held_at_extreme(window, &ch.samples) {
            let flag = WheelFlag::ImpactSaturated {
                point: ch.point.clone(),
                rail,
            };
            if !out.contains(&flag) {
                out.push(flag);
            }
        }
    }
    out
}

/// Whether `window` holds its channel's largest or smallest value for
/// [`CLIPPED_SAMPLES`] samples in a row, entered and left within it by steps of at least
/// [`STEEP_COUNTS`] of the channel's resolution (its smallest non-zero step): a clipped
/// impact arrives many counts per sample, where a quantised chain's smooth maximum creeps
/// to its top a count at a time and may rest there, and a quiet baseline rests at its
/// minimum.
fn held_at_extreme(window: &[f64], all: &[f64]) -> bool {
    let (lo, hi) = all
        .iter()
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let count = all
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .filter(|d| *d > 0.0)
        .fold(f64::INFINITY, f64::min);
    let steep = |d: f64| d >= STEEP_COUNTS * count;
    [lo, hi].iter().any(|&x| {
        let mut k = 0;
        while k < window.len() {
            if window[k] != x {
                k += 1;
                continue;
            }
            let start = k;
            while k < window.len() && window[k] == x {
                k += 1;
            }
            let enter = start.checked_sub(1).map(|j| (x - window[j]).abs());
            let leave = window.get(k).map(|v| (x - v).abs());
            if k - start >= CLIPPED_SAMPLES && enter.is_some_and(steep) && leave.is_some_and(steep)
            {
                return true;
            }
        }
        false
    })
}

/// A clipped run's entry and exit steps are at least this many of the channel's counts.
pub const STEEP_COUNTS: f64 = 5.0;
/// A strike's strain is looked at for clipping this long after its force, s: the pulse
/// answers' length at the wheel-condition site ([`crate::estimate::flat_scan::SCAN_ANSWER_S`],
/// 99 % of their energy).
pub const STRIKE_STRAIN_S: f64 = crate::estimate::flat_scan::SCAN_ANSWER_S;

#[cfg(test)]
mod tests {
    use super::*;

    /// A quantised chain (0.06 µε a count) over a smooth 300 µε peak, and an impact
    /// clipped at the amplifier's range on it.
    fn quantised(clip: Option<f64>) -> Vec<f64> {
        (0..4000)
            .map(|k| {
                let t = (k as f64 - 2000.0) * 1e-4;
                let mut v = 300.0 * (-(t / 0.025).powi(2)).exp();
                if clip.is_some() {
                    v += 400.0 * (-((t - 0.001) / 0.0005).powi(2)).exp();
                }
                let v = clip.map_or(v, |c| v.min(c));
                (v / 0.06).round() * 0.06
            })
            .collect()
    }

    #[test]
    fn a_clipped_impact_is_flagged_and_a_quantised_smooth_peak_is_not() {
        let smooth = quantised(None);
        assert!(!held_at_extreme(&smooth[1980..2020], &smooth));
        let clipped = quantised(Some(500.0));
        assert!(held_at_extreme(&clipped[1990..2030], &clipped));
        // Away from the clipped impact, nothing.
        assert!(!held_at_extreme(&clipped[100..140], &clipped));
    }
}
