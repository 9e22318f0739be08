//! The problem set up from the reference passes: the measure points in track order, each
//! pass's axle trajectories and known wheel loads per track side, the grid speeds the
//! basis is built at, the fit's block lengths, the layout of the unknowns and the state
//! the fit starts from.

use std::borrow::Cow;

use super::known::KnownTrain;
use super::parameters::model_parameters;
use super::problem::{Index, Problem, Run, State};
use super::{CalibrationError, CalibrationSettings, ReferencePass};
use crate::estimate::assembly::block_len;
use crate::estimate::basis::BasisParams;
use crate::estimate::trajectory::trajectories;
use crate::estimate::EstimatorConfig;
use crate::pass::Direction;

impl<'a> Problem<'a> {
    /// The problem of `passes` on the configured model (`basis`, `estimator`): the
    /// points, the prepared passes, the grid speeds, the fitted parameters and the
    /// index of every unknown.
    pub(super) fn set_up(
        passes: &'a [ReferencePass<'a>],
        basis: &BasisParams,
        estimator: &EstimatorConfig,
        settings: &'a CalibrationSettings,
    ) -> Result<Problem<'a>, CalibrationError> {
        let channels = channels_in_track_order(passes);
        let points: Vec<f64> = channels.iter().map(|c| c.1).collect();
        let (p_lo, p_hi) = (
            points.first().copied().unwrap_or(0.0),
            points.last().copied().unwrap_or(0.0),
        );
        let mut runs = reference_runs(passes, basis, estimator, (p_lo, p_hi))?;
        let (spans, span_of) = needed_speeds(basis, &runs, passes)?;
        set_block_lengths(&mut runs, passes, estimator, (p_lo, p_hi));
        let fit_cutoff = settings.fit_cutoff && estimator.cutoff_hz.is_some();
        let n_ch = 2 * channels.len();
        let model_params = model_parameters(basis, settings, &points, (p_lo, p_hi));
        let scale_u = passes
            .iter()
            .map(|p| p.known.scale_uncertainty)
            .fold(0.0, f64::max);
        // Each channel's zero per pass: an offset, and a slope over the pass unless the
        // estimator holds its zeros constant.
        let zero_terms = if estimator.drift == crate::estimate::Drift::None {
            1
        } else {
            2
        };
        let index = Index::lay_out(
            model_params.len(),
            fit_cutoff,
            n_ch,
            n_ch * zero_terms,
            passes,
            &runs,
            scale_u,
        );
        Ok(Problem {
            passes,
            model_params,
            runs,
            basis0: basis.clone(),
            cutoff0: estimator.cutoff_hz,
            zero_terms,
            points,
            channels,
            spans,
            span_of,
            settings,
            index,
            wheel_u: passes
                .iter()
                .map(|p| p.known.wheel_uncertainty.max(1e-6))
                .collect(),
            scale_u,
        })
    }

    /// Where the fit starts: the configured model and cut-off, unit sensitivities, zero
    /// offsets, the known loads (η and s zero), the message's axle positions.
    pub(super) fn start(&self) -> State {
        let n_ch = 2 * self.channels.len();
        State {
            tuning: vec![0.0; self.model_params.len()],
            cutoff: 0.0,
            gains: vec![0.0; n_ch],
            offsets: vec![vec![0.0; n_ch * self.zero_terms]; self.passes.len()],
            eta: self
                .runs
                .iter()
                .map(|r| vec![[0.0; 2]; r.known.len()])
                .collect(),
            scale: 0.0,
            shift: self
                .runs
                .iter()
                .map(|r| vec![0.0; r.shift_map.iter().max().map_or(0, |m| m + 1)])
                .collect(),
        }
    }

    /// The progress line of the set-up: passes, channels, the basis's grid speeds.
    pub(super) fn summary(&self) -> String {
        let spans: Vec<String> = self
            .spans
            .iter()
            .map(|s| format!("{:.1}–{:.1}", s[0], s[s.len() - 1]))
            .collect();
        format!(
            "{} reference pass(es), {} channels, basis at {} grid speed(s) {} m/s",
            self.passes.len(),
            2 * self.channels.len(),
            self.spans.iter().map(Vec::len).sum::<usize>(),
            spans.join(", ")
        )
    }
}

/// Points: every channel's point, in track order, as (point id, position).
fn channels_in_track_order(passes: &[ReferencePass]) -> Vec<(String, f64)> {
    let mut channels: Vec<(String, f64)> = Vec::new();
    for rp in passes {
        for c in &rp.pass.channels {
            if !channels.iter().any(|(id, _)| *id == c.point) {
                channels.push((c.point.clone(), c.position_m));
            }
        }
    }
    channels.sort_by(|a, b| a.1.total_cmp(&b.1));
    channels
}

/// Every reference pass prepared for the fit: its axle count checked against its known
/// loads, its axle trajectories over the span from `before` the first point `p_lo` to
/// `after` the last `p_hi`, its known loads per track side (block length 1 until
/// [`set_block_lengths`]).
fn reference_runs(
    passes: &[ReferencePass],
    basis: &BasisParams,
    estimator: &EstimatorConfig,
    (p_lo, p_hi): (f64, f64),
) -> Result<Vec<Run>, CalibrationError> {
    let mut runs = Vec::with_capacity(passes.len());
    for rp in passes {
        let msg = &rp.pass.train;
        if msg.axle_count() != rp.known.axles.len() {
            return Err(CalibrationError::AxleCount {
                pass: rp.name.clone(),
                recorded: msg.axle_count(),
                known: rp.known.axles.len(),
            });
        }
        // With the reference's geometry known, its distances replace the message's and
        // the train moves as one (one position unknown); else each axle has its own.
        let (msg_used, shift_map) = match &rp.known.axle_distances_m {
            Some(d) => {
                let mut m = msg.clone();
                m.axle_distances_m = d.clone();
                m.axle_times_ns = None;
                m.axle_speeds_mps = None;
                (Cow::Owned(m), vec![0; d.len()])
            }
            None => (Cow::Borrowed(msg), (0..msg.axle_count()).collect()),
        };
        let traj =
            trajectories(&msg_used, estimator.timing).map_err(|source| CalibrationError::Pass {
                pass: rp.name.clone(),
                source,
            })?;
        let span = (p_lo - basis.before, p_hi + basis.after);
        let known = known_by_track_side(rp.known, msg.direction);
        runs.push(Run {
            traj,
            shift_map,
            span,
            q: 1,
            known,
        });
    }
    Ok(runs)
}

/// The known wheel loads [axle][track side: 0 left, 1 right], N.
fn known_by_track_side(known: &KnownTrain, direction: Direction) -> Vec<[f64; 2]> {
    known
        .axles
        .iter()
        .map(|a| {
            let (l, r) = (a.left_kn * 1e3, a.right_kn * 1e3);
            // Track sides: a train running down has its left wheels on the right rail.
            match direction {
                Direction::Up => [l, r],
                Direction::Down => [r, l],
            }
        })
        .collect()
}

/// The runs of consecutive grid speeds the passes need (each at least two; passes whose
/// runs overlap share one), and each pass's run. Passes at 12 and 25 m/s need 12–13 and
/// 25–26 m/s, not every grid speed between.
#[allow(clippy::type_complexity)]
fn needed_speeds(
    basis: &BasisParams,
    runs: &[Run],
    passes: &[ReferencePass],
) -> Result<(Vec<Vec<f64>>, Vec<usize>), CalibrationError> {
    let grid = basis.speed_grid();
    let mut ranges = Vec::with_capacity(runs.len());
    for (run, rp) in runs.iter().zip(passes) {
        ranges.push(grid_range(&grid, run, rp)?);
    }
    // Merge overlapping ranges, in order of their first speed.
    let mut order: Vec<usize> = (0..ranges.len()).collect();
    order.sort_by_key(|&r| ranges[r]);
    let mut merged: Vec<(usize, usize)> = Vec::new();
    let mut span_of = vec![0; ranges.len()];
    for r in order {
        let (i0, i1) = ranges[r];
        match merged.last_mut() {
            Some(last) if i0 <= last.1 => last.1 = last.1.max(i1),
            _ => merged.push((i0, i1)),
        }
        span_of[r] = merged.len() - 1;
    }
    let spans = merged
        .iter()
        .map(|&(i0, i1)| grid[i0..=i1].to_vec())
        .collect();
    Ok((spans, span_of))
}

/// The grid indices of the speeds one pass needs (at least two).
fn grid_range(
    grid: &[f64],
    run: &Run,
    rp: &ReferencePass,
) -> Result<(usize, usize), CalibrationError> {
    let (min, max) = (grid[0], grid[grid.len() - 1]);
    let (mut lo, mut hi) = (f64::INFINITY, 0.0f64);
    for (i, tr) in run.traj.iter().enumerate() {
        for x in [run.span.0, run.span.1] {
            let t = tr.time_past(x, 0.0).unwrap_or(tr.t_ref);
            let v = tr.speed(t);
            if !(v >= min - 1e-9 && v <= max + 1e-9) {
                return Err(CalibrationError::SpeedOutsideBank {
                    pass: rp.name.clone(),
                    axle: i + 1,
                    speed: v,
                    min,
                    max,
                });
            }
            lo = lo.min(v);
            hi = hi.max(v);
        }
    }
    let i0 = grid.iter().rposition(|&g| g <= lo + 1e-9).unwrap_or(0);
    let i1 = grid
        .iter()
        .position(|&g| g >= hi - 1e-9)
        .unwrap_or(grid.len() - 1);
    let i1 = i1.max(i0);
    if i1 == i0 && grid.len() > 1 {
        // Two grid speeds keep the bank's interpolation as the station does it.
        return Ok(if i0 + 1 < grid.len() {
            (i0, i0 + 1)
        } else {
            (i0 - 1, i0)
        });
    }
    Ok((i0, i1))
}

/// Block length as the estimator chooses it, from the fastest axle (its speed at the
/// middle of the points).
fn set_block_lengths(
    runs: &mut [Run],
    passes: &[ReferencePass],
    estimator: &EstimatorConfig,
    (p_lo, p_hi): (f64, f64),
) {
    for (run, rp) in runs.iter_mut().zip(passes) {
        let rate = rp
            .pass
            .channels
            .iter()
            .map(|c| c.sample_rate_hz)
            .fold(f64::INFINITY, f64::min);
        let v_max = run
            .traj
            .iter()
            .map(|tr| {
                let t = tr.time_past(0.5 * (p_lo + p_hi), 0.0).unwrap_or(tr.t_ref);
                tr.speed(t)
            })
            .fold(0.0, f64::max);
        run.q = block_len(estimator.block_travel_m, rate, v_max);
    }
}

impl Index {
    /// The unknowns' columns in order: the model parameters, the cut-off (when fitted),
    /// the gains, each pass's zeros (every channel's offset, then every channel's slope),
    /// each pass's loads (axle, side), each pass's
    /// positions, the common scale (when its uncertainty is not zero).
    fn lay_out(
        n_model: usize,
        fit_cutoff: bool,
        n_ch: usize,
        n_zero: usize,
        passes: &[ReferencePass],
        runs: &[Run],
        scale_u: f64,
    ) -> Index {
        let mut n = n_model;
        let cutoff = fit_cutoff.then(|| {
            n += 1;
            n - 1
        });
        let gain0 = n;
        n += n_ch;
        let mut offset0 = Vec::new();
        for _ in passes {
            offset0.push(n);
            n += n_zero;
        }
        let mut load0 = Vec::new();
        for rp in passes {
            load0.push(n);
            n += 2 * rp.known.axles.len();
        }
        let mut shift0 = Vec::new();
        for run in runs {
            shift0.push(n);
            n += run.shift_map.iter().max().map_or(0, |m| m + 1);
        }
        let scale = (scale_u > 0.0).then(|| {
            n += 1;
            n - 1
        });
        Index {
            cutoff,
            gain0,
            offset0,
            load0,
            shift0,
            scale,
            n,
        }
    }
}
