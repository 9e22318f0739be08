//! Watching the solve: a reference that the configured chain cannot have recorded is
//! refused before the fit starts, a parameter held at its bound or moving the same way
//! iteration after iteration is refused early with its likely cause (rather than thirty
//! long iterations and "did not converge"); and each iteration's progress line, with a
//! bar and the time left.

use std::time::Instant;

use super::problem::Banks;
use super::problem::{Problem, State};
use super::CalibrationError;
use crate::estimate::{estimate, EstimatorConfig};

/// A reference that fits this many times better unfiltered than through the configured
/// chain was not recorded through it.
const UNFILTERED_BETTER: f64 = 2.0;

impl Problem<'_> {
    /// Before the fit: each reference weighed on the configured model with the configured
    /// cut-off and without a filter. A reference the unfiltered model explains far better
    /// did not pass through a chain band-limited at that cut-off, and no tuning of the
    /// track will make it: refused at once, naming the cut-off.
    /// `bank` is the configured model's (the fit's start).
    pub(super) fn check_band_limit(
        &self,
        estimator: &EstimatorConfig,
        bank: &Banks,
    ) -> Result<(), CalibrationError> {
        let Some(fc) = estimator.cutoff_hz else {
            return Ok(());
        };
        let fit = |cutoff: Option<f64>, pass, r: usize| {
            let config = EstimatorConfig {
                cutoff_hz: cutoff,
                refine_positions: false,
                ..estimator.clone()
            };
            estimate(bank.of(r), pass, &config).map(|e| e.fit.relative_residual)
        };
        for (r, rp) in self.passes.iter().enumerate() {
            let (Ok(filtered), Ok(unfiltered)) = (fit(Some(fc), rp.pass, r), fit(None, rp.pass, r))
            else {
                continue;
            };
            if unfiltered * UNFILTERED_BETTER < filtered {
                return Err(CalibrationError::NotBandLimited {
                    pass: rp.name.clone(),
                    cutoff_hz: fc,
                    ratio: filtered / unfiltered.max(f64::MIN_POSITIVE),
                });
            }
        }
        Ok(())
    }
}

/// Iterations a parameter may sit at its bound before the fit is refused.
const AT_BOUND_ITERATIONS: usize = 2;

/// Iterations a parameter may keep moving the same way, by more than [`DRIFT_STEP`] of
/// itself each time, before the fit is refused.
const DRIFT_ITERATIONS: usize = 8;
const DRIFT_STEP: f64 = 0.05;

/// One watched unknown: the model parameters, the cut-off and the gains (log values).
struct Watched {
    /// Column in the Jacobian.
    column: usize,
    /// Iterations in a row at the bound, and moving the same way.
    at_bound: usize,
    same_way: usize,
    last_sign: f64,
}

/// The watch over one round of the solve.
pub(super) struct Watch {
    watched: Vec<Watched>,
    started: Instant,
    /// The relative cost change of each accepted iteration.
    changes: Vec<f64>,
}

impl Watch {
    pub(super) fn new(problem: &Problem) -> Watch {
        let ix = &problem.index;
        let columns = (0..problem.n_tuning())
            .chain(ix.cutoff)
            .chain(ix.gain0..ix.gain0 + 2 * problem.channels.len());
        Watch {
            watched: columns
                .map(|column| Watched {
                    column,
                    at_bound: 0,
                    same_way: 0,
                    last_sign: 0.0,
                })
                .collect(),
            started: Instant::now(),
            changes: Vec::new(),
        }
    }

    /// After an accepted step `d` to `st` (iteration `it`): refuses a parameter that sits
    /// at its bound or drifts without settling.
    pub(super) fn after_step(
        &mut self,
        problem: &Problem,
        st: &State,
        d: &[f64],
        change: f64,
        it: usize,
        fresh: bool,
    ) -> Result<(), CalibrationError> {
        self.changes.push(change);
        // The counts are of linearisations: a chord step on the same Jacobian is not a
        // new look at the parameters (the next fresh step sees where it left them).
        if !fresh {
            return Ok(());
        }
        // Every watched unknown that has run away: (column, how, upward).
        let mut away = Vec::new();
        for w in &mut self.watched {
            let (value, lo, hi) = problem.log_value(st, w.column);
            let at_bound = value <= lo + 1e-6 || value >= hi - 1e-6;
            w.at_bound = if at_bound { w.at_bound + 1 } else { 0 };
            let step = d[w.column];
            let sign = step.signum();
            w.same_way = if step.abs() > DRIFT_STEP && sign == w.last_sign {
                w.same_way + 1
            } else {
                0
            };
            w.last_sign = sign;
            if w.at_bound >= AT_BOUND_ITERATIONS {
                away.push((w.column, "at its bound", value >= hi - 1e-6));
            } else if w.same_way >= DRIFT_ITERATIONS {
                away.push((w.column, "drifting without settling", sign > 0.0));
            }
        }
        // The cut-off first (an unfiltered chain takes every other parameter with it),
        // then the gains, then the model parameters.
        let rank = |c: usize| match problem.index.cutoff {
            Some(ci) if ci == c => 0,
            _ if c >= problem.index.gain0 => 1,
            _ => 2,
        };
        away.sort_by_key(|a| rank(a.0));
        let Some(&(column, how, upward)) = away.first() else {
            return Ok(());
        };
        let mut cause = problem.likely_cause(column, upward);
        if away.len() > 1 {
            let others: Vec<String> = away[1..].iter().map(|a| problem.unknown(a.0)).collect();
            cause.push_str(&format!(" (also away: {})", others.join(", ")));
        }
        Err(CalibrationError::RunsAway {
            parameter: problem.unknown(column),
            how: how.into(),
            value: problem.physical_value(st, column),
            iterations: it,
            cause,
        })
    }

    /// The progress line of iteration `it`: cost, largest step, a bar and the time left,
    /// the iterations still to come guessed from how fast the cost change falls.
    pub(super) fn line(&self, it: usize, cost: f64, step: f64, max_it: usize, tol: f64) -> String {
        let elapsed = self.started.elapsed().as_secs_f64();
        let per_iteration = elapsed / it.max(1) as f64;
        let left = self.iterations_left(tol).min(max_it.saturating_sub(it));
        let done = it as f64 / (it + left).max(1) as f64;
        let width = 20;
        let filled = ((done * width as f64).round() as usize).min(width);
        format!(
            "  iteration {it}: cost {cost:.6e}, largest step {step:.2e} [{}{}] {:.0} %, \
             {elapsed:.0} s, about {:.0} s left",
            "#".repeat(filled),
            " ".repeat(width - filled),
            100.0 * done,
            per_iteration * left as f64,
        )
    }

    /// Iterations until the cost change falls below `tol`, if it keeps falling at the
    /// rate of the last two (at least one).
    fn iterations_left(&self, tol: f64) -> usize {
        let n = self.changes.len();
        let Some(&last) = self.changes.last() else {
            return 1;
        };
        if last < tol {
            return 1;
        }
        let ratio = if n >= 2 && self.changes[n - 2] > 0.0 {
            (last / self.changes[n - 2]).clamp(0.05, 0.9)
        } else {
            0.5
        };
        ((tol / last).ln() / ratio.ln()).ceil().max(1.0) as usize
    }
}

impl Problem<'_> {
    /// Unknown `column`'s log value and bounds (model parameters, cut-off, gains).
    fn log_value(&self, st: &State, column: usize) -> (f64, f64, f64) {
        let ix = &self.index;
        if column < self.n_tuning() {
            let lb = self.settings.bound_factor.ln();
            return (st.tuning[column], -lb, lb);
        }
        if ix.cutoff == Some(column) {
            let (lo, hi) = self.cutoff_bounds();
            return (st.cutoff, lo, hi);
        }
        let gb = self.settings.gain_bound_factor.ln();
        (st.gains[column - ix.gain0], -gb, gb)
    }

    /// Unknown `column`'s value in its own units.
    fn physical_value(&self, st: &State, column: usize) -> f64 {
        let (params, cutoff) = self.params(st);
        if column < self.n_tuning() {
            return self.model_params[column].value(&params);
        }
        if self.index.cutoff == Some(column) {
            return cutoff.unwrap_or(0.0);
        }
        st.gains[column - self.index.gain0].exp()
    }

    /// What most likely sends unknown `column` up (or down) and away.
    fn likely_cause(&self, column: usize, upward: bool) -> String {
        if self.index.cutoff == Some(column) {
            let f0 = self.cutoff0.unwrap_or(0.0);
            return if upward {
                format!(
                    "the measurement chain does not look band-limited at {f0} Hz: were the \
                     reference passes recorded through the station's filter? Set \
                     estimator.cutoff_hz to the chain's cut-off, or leave it out for an \
                     unfiltered chain"
                )
            } else {
                format!(
                    "the measurement chain looks band-limited well below {f0} Hz: check the \
                     amplifiers' filter against estimator.cutoff_hz"
                )
            };
        }
        if column >= self.index.gain0 {
            return "the channel reads far from its configured gain: check its calibration \
                    (gain, zero) and wiring, and the known loads"
                .into();
        }
        format!(
            "the reference passes cannot be explained with {} within a factor {} of its \
             configured value: check [basis.track], the known loads and the axle messages",
            self.model_params[column].key(),
            self.settings.bound_factor
        )
    }
}
