//! The fitted parameters of the elementary model: the Table 9 tuning parameters and the
//! local sleepers near the measure points (which of them are fitted, which carry the
//! prior), their log scaling about the configured values and how a state of them is
//! applied to the basis/track model, and the bounds of the measurement chain's cut-off.

use super::problem::{Problem, State};
use super::CalibrationSettings;
use crate::estimate::basis::BasisParams;
use crate::model::track::WeakSleeper;

/// A tuning parameter of the elementary model (Table 9).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Tuning {
    SleeperMass,
    SleeperStiffness,
    SleeperDamping,
    ContactStiffness,
    ContactDamping,
    WheelsetMass,
}

impl Tuning {
    pub const ALL: [Tuning; 6] = [
        Tuning::SleeperMass,
        Tuning::SleeperStiffness,
        Tuning::SleeperDamping,
        Tuning::ContactStiffness,
        Tuning::ContactDamping,
        Tuning::WheelsetMass,
    ];

    /// The configuration key.
    pub fn key(self) -> &'static str {
        match self {
            Tuning::SleeperMass => "basis.track.sleeper_mass",
            Tuning::SleeperStiffness => "basis.track.sleeper_stiffness",
            Tuning::SleeperDamping => "basis.track.sleeper_damping",
            Tuning::ContactStiffness => "basis.fictitious.stiffness",
            Tuning::ContactDamping => "basis.fictitious.damping",
            Tuning::WheelsetMass => "basis.fictitious.wheelset_mass",
        }
    }

    pub fn get(self, p: &BasisParams) -> f64 {
        match self {
            Tuning::SleeperMass => p.track.sleeper_mass,
            Tuning::SleeperStiffness => p.track.sleeper_stiffness,
            Tuning::SleeperDamping => p.track.sleeper_damping,
            Tuning::ContactStiffness => p.fictitious.stiffness,
            Tuning::ContactDamping => p.fictitious.damping,
            Tuning::WheelsetMass => p.fictitious.wheelset_mass,
        }
    }

    pub fn set(self, p: &mut BasisParams, v: f64) {
        match self {
            Tuning::SleeperMass => p.track.sleeper_mass = v,
            Tuning::SleeperStiffness => p.track.sleeper_stiffness = v,
            Tuning::SleeperDamping => p.track.sleeper_damping = v,
            Tuning::ContactStiffness => p.fictitious.stiffness = v,
            Tuning::ContactDamping => p.fictitious.damping = v,
            Tuning::WheelsetMass => p.fictitious.wheelset_mass = v,
        }
    }

    /// K_t sets the static influence line and must come from the data; the others act
    /// through the dynamics and carry the prior.
    fn has_prior(self) -> bool {
        self != Tuning::SleeperStiffness
    }
}

/// One fitted parameter of the elementary model: a Table 9 parameter, or the support
/// stiffness of one sleeper near a measure point (a factor on K_t there: the sleepers
/// under the gauges shape the influence line most, and a real track's differ).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ModelParam {
    Tuning(Tuning),
    /// The support stiffness of the sleeper at this position, m.
    Sleeper(f64),
    /// Its support damping.
    SleeperDamping(f64),
}

impl ModelParam {
    pub fn key(self) -> String {
        match self {
            ModelParam::Tuning(t) => t.key().to_string(),
            ModelParam::Sleeper(x) => format!("basis.track.weak_sleepers[{x:.3}].stiffness_factor"),
            ModelParam::SleeperDamping(x) => {
                format!("basis.track.weak_sleepers[{x:.3}].damping_factor")
            }
        }
    }

    pub(super) fn has_prior(self) -> bool {
        match self {
            ModelParam::Tuning(t) => t.has_prior(),
            ModelParam::Sleeper(_) | ModelParam::SleeperDamping(_) => true,
        }
    }

    /// The value in `base` scaled by e^u: the parameter's value, or the sleeper's
    /// stiffness factor (composed with any weak sleeper `base` already has there).
    pub(super) fn apply(self, base: &BasisParams, p: &mut BasisParams, u: f64) {
        match self {
            ModelParam::Tuning(t) => t.set(p, t.get(base) * u.exp()),
            ModelParam::Sleeper(x) | ModelParam::SleeperDamping(x) => {
                let l = p.track.sleeper_spacing;
                let grid = (x / l).round();
                let w = match p
                    .track
                    .weak_sleepers
                    .iter()
                    .position(|w| (w.position / l).round() == grid)
                {
                    Some(i) => &mut p.track.weak_sleepers[i],
                    None => {
                        p.track.weak_sleepers.push(WeakSleeper {
                            position: x,
                            stiffness_factor: 1.0,
                            damping_factor: 1.0,
                        });
                        p.track.weak_sleepers.last_mut().expect("just pushed")
                    }
                };
                if matches!(self, ModelParam::Sleeper(_)) {
                    w.stiffness_factor *= u.exp();
                } else {
                    w.damping_factor *= u.exp();
                }
            }
        }
    }

    /// The reported value: the parameter, or the sleeper's total stiffness factor.
    pub(super) fn value(self, p: &BasisParams) -> f64 {
        match self {
            ModelParam::Tuning(t) => t.get(p),
            ModelParam::Sleeper(x) => p.track.sleeper_factors(x).0,
            ModelParam::SleeperDamping(x) => p.track.sleeper_factors(x).1,
        }
    }
}

/// The fitted model parameters: the Table 9 parameters, then the support stiffness (and
/// with `local_damping` the damping) of every sleeper within `local_sleepers_m` of a
/// measure point; `(p_lo, p_hi)` the first and last measure points, m.
pub(super) fn model_parameters(
    basis: &BasisParams,
    settings: &CalibrationSettings,
    points: &[f64],
    (p_lo, p_hi): (f64, f64),
) -> Vec<ModelParam> {
    // The Table 9 parameters, then the sleepers near the points.
    let mut model_params: Vec<ModelParam> =
        Tuning::ALL.iter().map(|&t| ModelParam::Tuning(t)).collect();
    if settings.local_sleepers_m > 0.0 {
        let l = basis.track.sleeper_spacing;
        let (a, b) = (
            ((p_lo - settings.local_sleepers_m) / l).ceil() as i64,
            ((p_hi + settings.local_sleepers_m) / l).floor() as i64,
        );
        for g in a..=b {
            let x = g as f64 * l;
            if points
                .iter()
                .any(|p| (p - x).abs() <= settings.local_sleepers_m + 1e-9)
            {
                model_params.push(ModelParam::Sleeper(x));
                if settings.local_damping {
                    model_params.push(ModelParam::SleeperDamping(x));
                }
            }
        }
    }
    model_params
}

impl Problem<'_> {
    /// The basis parameters and cut-off of a state: each model parameter and f_n scaled
    /// by e^u about its configured value.
    pub(super) fn params(&self, st: &State) -> (BasisParams, Option<f64>) {
        let mut p = self.basis0.clone();
        for (j, m) in self.model_params.iter().enumerate() {
            m.apply(&self.basis0, &mut p, st.tuning[j]);
        }
        (p, self.cutoff0.map(|f| f * st.cutoff.exp()))
    }

    /// ln bounds of f_n / f_n,0: 0.5 Hz to 0.45 × the slowest channel's rate.
    pub(super) fn cutoff_bounds(&self) -> (f64, f64) {
        let f0 = self.cutoff0.unwrap_or(1.0);
        let rate = self
            .passes
            .iter()
            .flat_map(|p| p.pass.channels.iter().map(|c| c.sample_rate_hz))
            .fold(f64::INFINITY, f64::min);
        ((0.5 / f0).ln().min(0.0), (0.45 * rate / f0).ln().max(0.0))
    }
}
