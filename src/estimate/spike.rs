//! A wheel's impacts refitted on the track's answers to force pulses (#17).
//!
//! The history of [`super::wheel_force`] explains the strain by each load times its
//! constant-load column, with the lag of the rail's Rayleigh damping undone. That holds
//! while the force changes slowly against the rail's own dynamics; a landing's spike
//! lasts a millisecond, where the rail's inertia takes part of the force and the
//! constant-load columns see less than what struck. Around each peak that stands out,
//! the wheel's knots are fitted again on [`super::pulse`]'s answers: the strain at each
//! point is Σ_j γ_j·h_p(ξ_j, t − t_j), the superposition of the track's answers to the
//! hats of force at the wheel's positions ξ_j, exact for the linear track. Every other
//! load keeps the first fit, whose strain is taken off the rows first, but for the known
//! strikes of a second round ([`RailFit::known`]), which stand in their wheel's first fit's
//! place. The smoothing is again the most that leaves the noise's residual (Morozov's
//! discrepancy principle).

use nalgebra::{DMatrix, DVector};

use super::assembly::{dot, knot_intervals, Columns, PointSignal};
use super::flat::FlatFit;
use super::flat_map::{self, FlatMap};
use super::pulse::PulseTable;
use super::trajectory::AxleTrajectory;
use super::wheel_force::{most_smoothing, WheelForceSpec};
use super::EstimateError;
use crate::model::measurement::{Butterworth2, FilterStart};

/// A spike is refitted from this long before the first fit's peak...
pub const SPIKE_BEFORE_S: f64 = 0.006;
/// ... to this long after it (the flight before a landing, the ringing after).
pub const SPIKE_AFTER_S: f64 = 0.010;
/// Peaks of Q − static above this share of the static load are refitted...
pub const SPIKE_SHARE: f64 = 0.1;
/// ... and this many robust standard deviations (1.4826 × MAD) of the history...
pub const SPIKE_SIGMAS: f64 = 4.0;
/// ... the highest first, at most this many per wheel.
pub const MAX_SPIKES: usize = 4;
/// A flat's fit is moved on at most this many times to the landing it finds.
const RECENTRE: usize = 3;

/// A flat's window on the map takes each pulse answer this far from its point, m, and
/// this long, s. At the wheel-condition site an answer beyond 2 m holds under 0.5 % of
/// the energy of one over its point, and its first 12 ms hold 99.8 % of its own; the
/// campaign's lengths moved by under 0.2 mm against the whole answers (3 m, 25 ms), at a
/// third of the cost. A free refit, with no form to hold it, takes them whole: noise-free,
/// it would follow what the cut leaves out.
pub const WINDOW_REACH_M: f64 = 2.0;
pub const WINDOW_ANSWER_S: f64 = 0.012;
/// The answers whole: as far and as long as the table holds them.
pub(super) const WHOLE: (f64, f64) = (f64::INFINITY, f64::INFINITY);

/// One impact refitted: the wheel's force over the window, as the chain passes it.
#[derive(Debug, Clone, PartialEq)]
pub struct Spike {
    /// The row the window was fitted about.
    pub row: usize,
    /// The window's first sample.
    pub first_sample: usize,
    /// Q / N_f at each sample of the window, through the chain.
    pub seen: Vec<f64>,
    /// The flat the window's impact fits, where the flat map explains it.
    pub flat: Option<super::flat::FlatFit>,
    /// The force on the window's knots, in the first fit's place.
    pub strike: Strike,
}

/// A wheel's force on the fine knots of a refitted window, in place of its first fit's
/// knots there: what a refit of another wheel beside it takes off the rows.
#[derive(Debug, Clone, PartialEq)]
pub struct Strike {
    /// The wheel's axle.
    pub axle: usize,
    /// The first fit's knots it replaces.
    pub given_up: std::ops::RangeInclusive<usize>,
    /// Its first fine knot (knot q at row q·fine), and the force less the static load at
    /// each, in N_f.
    pub qa: usize,
    pub gamma: Vec<f64>,
    /// The pulse answers it was fitted on: reach, m; length, s.
    pub taken: (f64, f64),
}

/// A strike known beside a refit, on its wheel's trajectory.
#[derive(Clone, Copy)]
pub(super) struct Known<'t> {
    pub strike: &'t Strike,
    pub traj: &'t AxleTrajectory,
}

impl Spike {
    /// The largest of `seen`.
    pub fn peak(&self) -> f64 {
        self.seen.iter().cloned().fold(f64::NEG_INFINITY, f64::max)
    }

    /// The largest of `seen` within `reach` samples of sample `b`.
    pub fn peak_near(&self, b: usize, reach: usize) -> f64 {
        let lo = b.saturating_sub(reach).saturating_sub(self.first_sample);
        let hi = (b + reach + 1).saturating_sub(self.first_sample);
        self.seen[lo.min(self.seen.len())..hi.min(self.seen.len())]
            .iter()
            .cloned()
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// The window's samples.
    pub fn rows(&self) -> std::ops::Range<usize> {
        self.first_sample..self.first_sample + self.seen.len()
    }

    /// Whether sample `b` is in the window.
    pub fn covers(&self, b: usize) -> bool {
        self.rows().contains(&b)
    }
}

/// The normal equations of one wheel's force on the fine knots of a window: N·γ = rhs
/// over `rows` rows of Σy² = `yy`, knot `qa` first (knot q at row q·fine), the force
/// replaced over rows `span`.
pub(super) struct Window {
    pub n: DMatrix<f64>,
    pub rhs: DVector<f64>,
    pub yy: f64,
    pub rows: usize,
    pub qa: usize,
    pub span: std::ops::RangeInclusive<usize>,
    /// The first fit's knots the window's force replaces.
    pub given_up: std::ops::RangeInclusive<usize>,
}

/// A wheel's force on the fine knots of a refit: axle `axle` on `traj`, knots `fine`
/// (knot q at row q·fine) in place of its first-fit knots `given_up`, on pulse answers
/// within `taken` (reach, m; length, s).
pub(super) struct Knots<'t> {
    pub axle: usize,
    pub traj: &'t AxleTrajectory,
    pub fine: std::ops::RangeInclusive<usize>,
    pub given_up: std::ops::RangeInclusive<usize>,
    pub taken: (f64, f64),
}

/// One rail's first fit: what the refit of a spike needs.
#[derive(Clone, Copy)]
pub(super) struct RailFit<'a> {
    pub signals: &'a [PointSignal<'a>],
    pub cols: &'a Columns,
    /// Each point's rows less the static fit.
    pub residual: &'a [Vec<f64>],
    /// ... and less every wheel's first fit ([`misfit`]).
    pub misfit: &'a [Vec<f64>],
    /// Each axle's first knot and knot values (in N_f), None where no point sees it.
    pub beta: &'a [Option<(usize, Vec<f64>)>],
    /// Rows per knot of the first fit.
    pub m: usize,
    /// The noise's variance per row.
    pub noise_var: f64,
    /// The answers to hats of `fine` rows' half-width.
    pub table: &'a PulseTable,
    /// Rows per knot of a refit.
    pub fine: usize,
    /// The site's chain (None: unfiltered).
    pub chain: Option<&'a Butterworth2>,
    /// +1 for a train running up the track, −1 down.
    pub dir: f64,
    /// The fictitious load N_f, N.
    pub nf: f64,
    /// The flat map, where the site has one.
    pub map: Option<&'a FlatMap>,
    /// Other wheels' strikes that stand in their first fit's place (none in the first
    /// round of refits).
    pub known: &'a [Known<'a>],
}

impl RailFit<'_> {
    /// The spikes of axle `i` (static load `alpha`, in N_f) in its first history `forces`
    /// (N, knot `first` at index 0) while it is between the first and the last point
    /// (indices `inside`: a peak beyond them is seen by one point's flank only): with a
    /// flat map, its flat's landings; and the peaks of the history that stand out,
    /// refitted freely.
    #[allow(clippy::too_many_arguments)]
    pub fn spikes(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        first: usize,
        forces: &[f64],
        inside: std::ops::Range<usize>,
        alpha: f64,
        spec: &WheelForceSpec,
    ) -> Result<Vec<Spike>, EstimateError> {
        let static_n = self.nf * alpha;
        let (before, after) = self.reach();
        let (lo, hi) = (
            inside.start.max(1),
            inside.end.min(forces.len().saturating_sub(1)),
        );
        if lo >= hi {
            return Ok(Vec::new());
        }
        // Peaks that stand out of the history's own spread as well: a noise window's free
        // refit follows the noise.
        let level =
            (SPIKE_SHARE * static_n).max(SPIKE_SIGMAS * robust_sigma(&forces[lo..hi], static_n));
        let mut peaks: Vec<usize> = (lo..hi)
            .filter(|&k| {
                forces[k] - static_n > level
                    && forces[k] >= forces[k - 1]
                    && forces[k] >= forces[k + 1]
            })
            .collect();
        peaks.sort_by(|&a, &b| forces[b].total_cmp(&forces[a]));
        // With a flat map, the flat's landings the scan finds, where together they show a
        // flat: a small flat's strike is told from the noise by the map, not by its height
        // in the smoothed history.
        let zone = (first + lo) * self.m..(first + hi) * self.m;
        let flats = match self.map {
            Some(map) => self.flats(i, traj, zone, alpha, map),
            None => Vec::new(),
        };
        // The other impacts, refitted freely where no flat's window holds them; the flats
        // last, so that their force stands where windows overlap.
        let mut taken: Vec<usize> = Vec::new();
        let mut out: Vec<Spike> = Vec::new();
        for k in peaks {
            if taken.len() == MAX_SPIKES {
                break;
            }
            let row = (first + k) * self.m;
            if flats.iter().any(|f| f.covers(row))
                || taken
                    .iter()
                    .any(|&t| k.abs_diff(t) <= (before + after) / self.m)
            {
                continue;
            }
            taken.push(k);
            // A refit the pulse answers cannot carry (no point within their reach, no
            // rows) leaves the first fit there.
            if let Ok(Some(refit)) = self.refit(i, traj, row, alpha, spec) {
                out.push(refit);
            }
        }
        // The strongest flat last (`flats` is strongest first).
        out.extend(flats.into_iter().rev());
        Ok(out)
    }

    /// Axle `i`'s flat landings within rows `zone` (static load `alpha`, in N_f) on the
    /// flat map, fitted where the scan finds them and where the strongest's next turn
    /// lands, and kept where together they show a flat.
    fn flats(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        zone: std::ops::Range<usize>,
        alpha: f64,
        map: &FlatMap,
    ) -> Vec<Spike> {
        let Some(scan) = self.scan(traj, zone, alpha, map) else {
            return Vec::new();
        };
        let mut fits: Vec<Spike> = scan
            .landings()
            .into_iter()
            .filter_map(|row| self.flat_near(i, traj, row, alpha, map))
            .collect();
        // A landing within a stronger one's window (its rebound) is that landing's.
        strongest_apart(&mut fits);
        let (start, rate) = (self.signals[0].start, self.signals[0].rate);
        let travel = |t: f64| traj.travel(start + t);
        // A flat strikes once a turn: the strongest landing's next is tried however faint
        // the scan found it, unless a landing of its length a turn away is already fitted.
        let top = fits
            .iter()
            .filter_map(|s| s.flat)
            .max_by(|a, b| a.significance.total_cmp(&b.significance));
        if let Some(top) = top {
            let turned = |f: &FlatFit| super::flat::a_turn_on(&top, f, &top, travel);
            let row = (top.landing_s * rate).round() as usize;
            if !fits.iter().filter_map(|s| s.flat).any(|f| turned(&f)) {
                let next = scan.a_turn_from(row, |r| travel(r as f64 / rate));
                fits.extend(
                    next.into_iter()
                        .filter_map(|r| self.flat_near(i, traj, r, alpha, map)),
                );
                strongest_apart(&mut fits);
            }
        }
        let found: Vec<FlatFit> = fits.iter().filter_map(|s| s.flat).collect();
        let keep = super::flat::landings_of_a_flat(&found, travel);
        fits.into_iter()
            .zip(keep)
            .filter_map(|(s, k)| k.then_some(s))
            .collect()
    }

    /// The map's fit about row `row`, moved on to where its landing is found while that
    /// lies at the edge of the search (a long flat's strike can peak further from where
    /// the scan's short trial matched it), the most significant kept.
    fn flat_near(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        row: usize,
        alpha: f64,
        map: &FlatMap,
    ) -> Option<Spike> {
        let rate = self.signals[0].rate;
        let edge = ((super::flat::SEARCH_S * rate) as usize).saturating_sub(self.fine);
        let mut best = self.flat(i, traj, row, alpha, map)?;
        let mut from = row;
        for _ in 0..RECENTRE {
            let f = best.flat?;
            let at = (f.landing_s * rate).round() as usize;
            if at.abs_diff(from) < edge {
                break;
            }
            match self.flat(i, traj, at, alpha, map) {
                Some(s) if s.flat.is_some_and(|g| g.significance > f.significance) => {
                    (best, from) = (s, at);
                }
                _ => break,
            }
        }
        Some(best)
    }

    /// Rows refitted before and after a peak.
    fn reach(&self) -> (usize, usize) {
        let rate = self.signals[0].rate;
        (
            (SPIKE_BEFORE_S * rate).ceil() as usize,
            (SPIKE_AFTER_S * rate).ceil() as usize,
        )
    }

    /// Axle `i`'s force about row `peak` fitted on the pulse answers, on knots every
    /// `fine` rows, in place of the first fit's knots there.
    pub(super) fn refit(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        alpha: f64,
        spec: &WheelForceSpec,
    ) -> Result<Option<Spike>, EstimateError> {
        let (before, after) = self.reach();
        let Some(w) = self.window(i, traj, peak, (before, after), WHOLE) else {
            return Ok(None);
        };
        let gamma = smoothed(
            &w.n,
            &w.rhs,
            w.yy,
            (w.rows, self.noise_var),
            spec.spike_smoothing,
        )?;
        Ok(Some(self.spike_of(i, peak, alpha, &w, gamma)))
    }

    /// Axle `i`'s force about row `peak` as a line in time over the window (in place of
    /// the first fit's knots there, on the rows less the known strikes): beside a
    /// stronger wheel's strike, where what its fit leaves would pass for this wheel's
    /// own impact in a free refit, and a flat of its own is the map's to find.
    pub(super) fn refit_smooth(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        alpha: f64,
    ) -> Option<Spike> {
        let (before, after) = self.reach();
        let w = self.window(i, traj, peak, (before, after), WHOLE)?;
        let k = w.n.nrows();
        let u = DMatrix::from_fn(k, 2, |r, c| if c == 0 { 1.0 } else { r as f64 / k as f64 });
        let base = (u.transpose() * &w.n * &u)
            .cholesky()?
            .solve(&(u.transpose() * &w.rhs));
        let gamma = (u * base).as_slice().to_vec();
        Some(self.spike_of(i, peak, alpha, &w, gamma))
    }

    /// The spike of axle `i` (static load `alpha`) fitted about row `peak` with force
    /// `gamma` on window `w`'s knots.
    fn spike_of(&self, i: usize, peak: usize, alpha: f64, w: &Window, gamma: Vec<f64>) -> Spike {
        let fine = self.fine;
        let at = |q: usize| q.checked_sub(w.qa).and_then(|k| gamma.get(k)).copied();
        let seen = self.seen(w.span.clone(), |b| {
            let (q, f) = (b / fine, (b % fine) as f64 / fine as f64);
            alpha + (1.0 - f) * at(q).unwrap_or(0.0) + f * at(q + 1).unwrap_or(0.0)
        });
        seen.spike(peak, None, w.strike(i, gamma, WHOLE))
    }

    /// A force over rows `span` (in N_f, by row) as the site's chain passes it.
    pub(super) fn seen(
        &self,
        span: std::ops::RangeInclusive<usize>,
        force: impl Fn(usize) -> f64,
    ) -> Seen {
        let first_sample = *span.start();
        let mut seen: Vec<f64> = span.map(force).collect();
        if let Some(chain) = self.chain {
            chain.apply_in_place(&mut seen, FilterStart::SteadyState);
        }
        Seen { first_sample, seen }
    }

    /// The normal equations of axle `i`'s force from `before` rows before row `peak` to
    /// `after` rows after it on knots every `fine` rows of the pulse answers (`taken`: each
    /// within this reach, m, and cut to this long, s), on the rows less every other
    /// load's first fit (or its known strikes, in its place) and this axle's outside the
    /// window. None where no point's answers reach the window.
    pub(super) fn window(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        (before, after): (usize, usize),
        taken: (f64, f64),
    ) -> Option<Window> {
        let (k0, own) = self.beta[i].as_ref()?;
        let (m, fine) = (self.m, self.fine);
        // The first fit's knots given up, and the fine knots over their hats' span.
        let ja = peak.saturating_sub(before).div_ceil(m).max(*k0).max(1);
        let jb = ((peak + after) / m).min(k0 + own.len() - 1);
        if ja > jb {
            return None;
        }
        let (span_lo, span_hi) = ((ja - 1) * m, (jb + 1) * m);
        let (qa, qb) = ((span_lo / fine).max(1), span_hi.div_ceil(fine));
        let knots = Knots {
            axle: i,
            traj,
            fine: qa..=qb,
            given_up: ja..=jb,
            taken,
        };
        let nq = qb - qa + 1;
        let (mut n, mut rhs) = (DMatrix::zeros(nq, nq), DVector::zeros(nq));
        let (mut yy, mut rows) = (0.0, 0usize);
        let used = self.rows_of(taken.1);
        let mut blended = vec![0.0; nq * used];
        for (p, s) in self.signals.iter().enumerate() {
            let (lo, y) = self.rows_less_fits(p, &knots);
            yy += y.iter().map(|v| v * v).sum::<f64>();
            rows += y.len();
            let span = self.blend_knots(s, traj, qa..=qb, taken, lo + y.len(), &mut blended);
            let answer = |c: usize| &blended[c * used..c * used + span[c].len()];
            for c in 0..nq {
                let rc = span[c].clone();
                if rc.is_empty() {
                    continue;
                }
                rhs[c] += dot(answer(c), &y[rc.start - lo..rc.end - lo]);
                // Knots whose answers overlap this one's: those up to `used` rows before.
                for c2 in c.saturating_sub(used / fine + 1)..=c {
                    let r2 = span[c2].clone();
                    let end = rc.end.min(r2.end);
                    if r2.is_empty() || end <= rc.start {
                        continue;
                    }
                    let k = rc.start - r2.start;
                    n[(c, c2)] += dot(
                        &answer(c)[..end - rc.start],
                        &answer(c2)[k..k + end - rc.start],
                    );
                }
            }
        }
        for a in 0..nq {
            for c in 0..a {
                n[(c, a)] = n[(a, c)];
            }
        }
        if rows == 0 || n.diagonal().iter().all(|&d| d <= 0.0) {
            return None;
        }
        Some(Window {
            n,
            rhs,
            yy,
            rows,
            qa,
            span: span_lo..=span_hi,
            given_up: ja..=jb,
        })
    }

    /// Each of the fine knots `q`'s answer at signal `s` for an axle on `traj` (the pulse
    /// answers taken within `taken`, blended at its speed) over its rows
    /// `[(q − 1)·fine, that + used)` up to row `hi`, written to `blended[c·used..]` for
    /// the knot `q.start() + c`; gives each knot's rows (empty where it has no answer).
    pub(super) fn blend_knots(
        &self,
        s: &PointSignal,
        traj: &AxleTrajectory,
        q: std::ops::RangeInclusive<usize>,
        taken: (f64, f64),
        hi: usize,
        blended: &mut [f64],
    ) -> Vec<std::ops::Range<usize>> {
        let (qa, used) = (*q.start(), self.rows_of(taken.1));
        let answers = self.knot_answers(s, traj, q, taken);
        let mut span = vec![0..0; answers.len()];
        for (c, a) in answers.iter().enumerate() {
            let Some((x, z, w)) = *a else { continue };
            let first = (qa + c - 1) * self.fine;
            let len = hi.saturating_sub(first).min(used);
            for (v, (xk, zk)) in blended[c * used..c * used + len]
                .iter_mut()
                .zip(x.iter().zip(z))
            {
                *v = (1.0 - w) * xk + w * zk;
            }
            span[c] = first..first + len;
        }
        span
    }

    /// The rows of point `p` from the first the fine knots `k.fine` answer (which it
    /// gives) to the last their window covers (some past every knot's reach: their y
    /// still counts), less every other load's first fit (or its known strike, in its
    /// place) and axle `k.axle`'s outside its first-fit knots `k.given_up`.
    fn rows_less_fits(&self, p: usize, k: &Knots) -> (usize, Vec<f64>) {
        let (qa, fine, used) = (*k.fine.start(), self.fine, self.rows_of(k.taken.1));
        let span_hi = (*k.given_up.end() + 1) * self.m;
        let res = &self.residual[p];
        let (lo, hi) = ((qa - 1) * fine, (span_hi + fine + used).min(res.len()));
        let known: Vec<&Known> = self
            .known
            .iter()
            .filter(|s| s.strike.axle != k.axle)
            .collect();
        let mut skips = vec![(k.axle, k.given_up.clone())];
        skips.extend(
            known
                .iter()
                .map(|s| (s.strike.axle, s.strike.given_up.clone())),
        );
        let s = &self.signals[p];
        let strikes: Vec<_> = known
            .iter()
            .map(|c| {
                let q = c.strike.qa..=c.strike.qa + c.strike.gamma.len() - 1;
                let a = self.knot_answers(s, c.traj, q, c.strike.taken);
                (c.strike, a, self.rows_of(c.strike.taken.1))
            })
            .collect();
        let y = (lo..hi.max(lo))
            .map(|b| {
                let of_strikes: f64 = strikes
                    .iter()
                    .map(|(c, a, u)| self.strain_of(&c.gamma, c.qa, a, *u, b))
                    .sum();
                res[b] - self.first_fit(p, b, &skips) - of_strikes
            })
            .collect();
        (lo, y)
    }

    /// Visits every row the fine knots `k.fine` answer, at every point, with what it
    /// holds less every other load's first fit (or its known strike, in its place) and
    /// axle `k.axle`'s outside its first-fit knots `k.given_up` (y), and the answers
    /// there of the knots that reach it: `d[c]` for the knot `k.fine.start() + ca + c`. A
    /// row no knot reaches is visited with no answers (its y still counts).
    pub(super) fn each_row(&self, k: &Knots, mut visit: impl FnMut(f64, usize, &[f64])) {
        let (qa, qb) = (*k.fine.start(), *k.fine.end());
        let fine = self.fine;
        let used = self.rows_of(k.taken.1);
        let mut d = vec![0.0; qb - qa + 1];
        for (p, s) in self.signals.iter().enumerate() {
            let (lo, ys) = self.rows_less_fits(p, k);
            let answers = self.knot_answers(s, k.traj, qa..=qb, k.taken);
            for (b, &y) in (lo..).zip(&ys) {
                let Some((q_lo, q_hi)) = self.reaching(b, used, qa, qb - qa + 1) else {
                    visit(y, 0, &[]);
                    continue;
                };
                let (ca, cb) = (q_lo - qa, q_hi - qa);
                for (c, q) in (ca..=cb).zip(q_lo..) {
                    d[c] = answer_at(answers[c], b - (q - 1) * fine);
                }
                visit(y, ca, &d[ca..=cb]);
            }
        }
    }

    /// The strain at row `b` of a force `gamma` on the knots from `qa`, whose answers at
    /// the point are `a` (each `used` rows long).
    fn strain_of(
        &self,
        gamma: &[f64],
        qa: usize,
        a: &[Option<Answers>],
        used: usize,
        b: usize,
    ) -> f64 {
        let Some((q_lo, q_hi)) = self.reaching(b, used, qa, a.len()) else {
            return 0.0;
        };
        (q_lo..=q_hi)
            .map(|q| gamma[q - qa] * answer_at(a[q - qa], b - (q - 1) * self.fine))
            .sum()
    }

    /// The knots of `count` from `qa` whose hat's answer (`used` rows long) covers row
    /// `b`: those with (q − 1)·fine ≤ b < that + used. None where none does.
    fn reaching(&self, b: usize, used: usize, qa: usize, count: usize) -> Option<(usize, usize)> {
        let fine = self.fine;
        let q_lo = if b + fine >= used {
            ((b + fine - used) / fine + 1).max(qa)
        } else {
            qa
        };
        let q_hi = (b / fine + 1).min(qa + count - 1);
        (q_lo <= q_hi).then_some((q_lo, q_hi))
    }

    /// Each of knots `q`'s answers at point `s` (axle on `traj`), from the force's offset
    /// from the point at the knot's time, within `taken`.
    pub(super) fn knot_answers(
        &self,
        s: &PointSignal,
        traj: &AxleTrajectory,
        q: std::ops::RangeInclusive<usize>,
        taken: (f64, f64),
    ) -> Vec<Option<Answers<'_>>> {
        q.map(|q| self.knot_answer(s, traj, q, taken)).collect()
    }

    /// Knot `q`'s answers at point `s` (axle on `traj`): the pulse answers at the
    /// force's offset from the point at the knot's time, within `taken`.
    pub(super) fn knot_answer(
        &self,
        s: &PointSignal,
        traj: &AxleTrajectory,
        q: usize,
        taken: (f64, f64),
    ) -> Option<Answers<'_>> {
        let t = s.start + (q * self.fine) as f64 / s.rate;
        self.answers(s.bank_point, self.dir * traj.past(s.position, t), taken)
    }

    /// Rows of an answer `secs` long, at most the table's.
    pub(super) fn rows_of(&self, secs: f64) -> usize {
        ((secs * self.signals[0].rate).ceil() as usize).clamp(1, self.table.len)
    }

    /// The answers at bank point `point` to a hat whose force stands `offset` m from it,
    /// within `reach` m and cut to `secs` s: [`PulseTable::answers`].
    pub(super) fn answers(
        &self,
        point: usize,
        offset: f64,
        (reach, secs): (f64, f64),
    ) -> Option<Answers<'_>> {
        if offset.abs() > reach {
            return None;
        }
        let rows = self.rows_of(secs);
        self.table
            .answers(point, offset)
            .map(|(a, b, w)| (&a[..rows], &b[..rows], w))
    }

    /// The first fit's strain at row `b` of point `p`, less each of `skips`' axle's knots
    /// in its range.
    fn first_fit(
        &self,
        p: usize,
        b: usize,
        skips: &[(usize, std::ops::RangeInclusive<usize>)],
    ) -> f64 {
        let (j, f) = (b / self.m, (b % self.m) as f64 / self.m as f64);
        let mut sum = 0.0;
        for (i, seg) in self.cols.segments[p].iter().enumerate() {
            let (Some(seg), Some((k0, beta))) = (seg, &self.beta[i]) else {
                continue;
            };
            if !(seg.first..seg.end()).contains(&b) {
                continue;
            }
            let knot = |jj: usize| -> f64 {
                if skips.iter().any(|(a, w)| *a == i && w.contains(&jj)) {
                    return 0.0;
                }
                jj.checked_sub(*k0)
                    .and_then(|k| beta.get(k))
                    .copied()
                    .unwrap_or(0.0)
            };
            sum += seg.values[b - seg.first] * ((1.0 - f) * knot(j) + f * knot(j + 1));
        }
        sum
    }
}

/// A hat's answers at a point: the two offsets' answers either side and the weight of
/// the second ([`PulseTable::answers`]).
pub(super) type Answers<'t> = (&'t [f64], &'t [f64], f64);

/// Row `k` of answers `a` (0 where the hat's force is out of reach).
fn answer_at(a: Option<Answers>, k: usize) -> f64 {
    a.map_or(0.0, |(x, z, w)| (1.0 - w) * x[k] + w * z[k])
}

/// A force through the chain over a window: a spike once its fit is named.
pub(super) struct Seen {
    first_sample: usize,
    seen: Vec<f64>,
}

impl Seen {
    /// The spike fitted about row `row`, with its flat and its strike.
    pub(super) fn spike(self, row: usize, flat: Option<FlatFit>, strike: Strike) -> Spike {
        Spike {
            row,
            first_sample: self.first_sample,
            seen: self.seen,
            flat,
            strike,
        }
    }
}

impl Window {
    /// Axle `i`'s strike of force `gamma` on this window's knots, fitted on `taken`.
    pub(super) fn strike(&self, i: usize, gamma: Vec<f64>, taken: (f64, f64)) -> Strike {
        Strike {
            axle: i,
            given_up: self.given_up.clone(),
            qa: self.qa,
            gamma,
            taken,
        }
    }
}

/// `fits` (flat fits), strongest first, less those whose landing lies within a stronger
/// one's window ([`flat_map::AFTER_S`] and the landing's search).
fn strongest_apart(fits: &mut Vec<Spike>) {
    let reach = flat_map::AFTER_S + super::flat::SEARCH_S;
    let sig = |s: &Spike| s.flat.map_or(0.0, |f| f.significance);
    let at = |s: &Spike| s.flat.map_or(f64::NAN, |f| f.landing_s);
    fits.sort_by(|a, b| sig(b).total_cmp(&sig(a)));
    let mut kept: Vec<Spike> = Vec::new();
    for f in fits.drain(..) {
        if kept.iter().all(|k| (at(k) - at(&f)).abs() > reach) {
            kept.push(f);
        }
    }
    *fits = kept;
}

/// Each point's rows `residual` less every wheel's first fit (`beta`, knots every `m`
/// rows, on the columns `cols`): what no wheel's smooth force explains.
pub(super) fn misfit(
    cols: &Columns,
    residual: &[Vec<f64>],
    beta: &[Option<(usize, Vec<f64>)>],
    m: usize,
) -> Vec<Vec<f64>> {
    residual
        .iter()
        .zip(&cols.segments)
        .map(|(res, segments)| {
            let mut r = res.clone();
            for (seg, b) in segments.iter().zip(beta) {
                let (Some(seg), Some((k0, beta))) = (seg, b) else {
                    continue;
                };
                let knot = |j: usize| j.checked_sub(*k0).and_then(|k| beta.get(k)).copied();
                // A knot interval's rows at once, between knots j and j + 1.
                for (j, rows) in knot_intervals(seg.first..seg.end().min(r.len()), m) {
                    let (a, c) = (knot(j).unwrap_or(0.0), knot(j + 1).unwrap_or(0.0));
                    let values = &seg.values[rows.start - seg.first..rows.end - seg.first];
                    // Row b's share of knot j + 1, (b − j·m) / m.
                    for ((b, x), v) in rows.clone().zip(&mut r[rows]).zip(values) {
                        let f = (b - j * m) as f64 / m as f64;
                        *x -= v * ((1.0 - f) * a + f * c);
                    }
                }
            }
            r
        })
        .collect()
}

/// The robust standard deviation (1.4826 × MAD) of `forces` about `centre`.
pub(super) fn robust_sigma(forces: &[f64], centre: f64) -> f64 {
    let mut dev: Vec<f64> = forces.iter().map(|q| (q - centre).abs()).collect();
    dev.sort_by(f64::total_cmp);
    1.4826 * dev.get(dev.len() / 2).copied().unwrap_or(0.0)
}

/// The knot values of the normal equations `n`·γ = `rhs` (data Σy² = `yy` over `rows`
/// rows of noise variance `noise_var`) under the most second-difference smoothing whose
/// residual stays the noise's (Morozov), at least `least` (relative to the mean
/// diagonal), by bisection over decades.
fn smoothed(
    n: &DMatrix<f64>,
    rhs: &DVector<f64>,
    yy: f64,
    (rows, noise_var): (usize, f64),
    least: f64,
) -> Result<Vec<f64>, EstimateError> {
    let target = rows as f64 * noise_var;
    let k = n.nrows();
    let mean_diag = n.diagonal().sum() / k.max(1) as f64;
    let mut pen = DMatrix::<f64>::identity(k, k) * 1e-6;
    for j in 1..k.saturating_sub(1) {
        let w = [(j - 1, 1.0), (j, -2.0), (j + 1, 1.0)];
        for &(a, wa) in &w {
            for &(b, wb) in &w {
                pen[(a, b)] += wa * wb;
            }
        }
    }
    let solve = |weight: f64| -> Result<(Vec<f64>, f64), EstimateError> {
        let m = n + &pen * (weight * mean_diag);
        let chol = m.cholesky().ok_or_else(|| EstimateError::RankDeficient {
            what: "a wheel's impact on the pulse answers".into(),
        })?;
        let g = chol.solve(rhs);
        let rss = yy - 2.0 * g.dot(rhs) + g.dot(&(n * &g));
        Ok((g.as_slice().to_vec(), rss))
    };
    // Where the model itself leaves more than the noise (the other loads' first fit, the
    // force's travel within a hat), the smoothing may add what the noise alone would
    // have: the knots' count times σ² over the least-smoothed residual.
    most_smoothing(least, |rss| target.max(rss + k as f64 * noise_var), solve)
}
