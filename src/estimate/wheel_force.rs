//! The dynamic wheel force Q(t) of every wheel while it rolls over the measure points
//! (#17): the constant load of Eqs. 19–20 made a function of time.
//!
//! The static fit gives each wheel its load α_i (in units of N_f) on its own rail's
//! columns c_pi (point p, block row b). What it leaves, r_p(b), is explained by a
//! time-varying part of each load on the same columns:
//!
//!   r_p(b) ≈ Σ_i c_pi(b)·Σ_j β_ij·B_j(b),   Q_i(t) = N_f·(α_i + Σ_j β_ij·B_j(t)),
//!
//! with B_j hat functions on knots every [`WheelForceSpec::knot_spacing_s`], on every
//! sample (the weighing's block means would smear an impact). The columns answer a
//! constant load; a varying one reaches the strain through the lag of the rail's Rayleigh
//! damping (u + β_r·u̇ = K⁻¹f, Eq. 2, the slow pole that delays the strain peak), so the
//! fitted history is the lagged force, and Q = N_f·(α + β + β_r·β̇) the force itself. Between the
//! points a mid-bay gauge hardly sees a wheel, so the fit is regularised by the second
//! differences of each wheel's β (a low-pass of the force history), and a faint ridge
//! pins a wheel's knots where no gauge sees it. The penalty's weight is the largest (by
//! decades from [`WheelForceSpec::smoothing`]) that leaves a residual no larger than the
//! noise's, σ² per row with σ from the rows' first differences (Morozov's discrepancy
//! principle): noise-free, the least; under noise, as much as the noise asks. Ordered knot by knot, the normal
//! matrix is banded (the wheels near the points at one time), and is factored by banded
//! Cholesky. The columns are the static fit's (chain-filtered): for a force that varies
//! slowly against the chain's own response (1.5 kHz at a wheel-condition site) their
//! product with the hats is the filtered product.

use serde::{Deserialize, Serialize};

use super::assembly::{block_columns, dot, knot_intervals, point_signals, Columns, Rail, Segment};
use super::basis::BasisBank;
use super::flat::{TURN_MAX_M, TURN_MIN_M};
use super::out_of_round::{Line, OutOfRound};
use super::pulse::pulse_table;
use super::spike::{Known, RailFit, Spike, Strike};
use super::trajectory::AxleTrajectory;
use super::zero::{legendre_sums, subtract_zero, zero_gram};
use super::EstimateError;
use crate::model::banded::SymBand;
use crate::model::measurement::Butterworth2;
use crate::pass::{PassRecording, Side};

/// How the dynamic wheel forces are fitted.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WheelForceSpec {
    /// Whether the station fits them on every pass (`[wheel_forces]`: a wheel-condition
    /// site, sampled at [`MIN_RATE_HZ`] or more behind [`MIN_CUTOFF_HZ`] or more; the
    /// command line asks with `--wheel-forces`).
    pub enabled: bool,
    /// Time between the force history's knots, s.
    pub knot_spacing_s: f64,
    /// Least weight of the second-difference penalty, relative to the data's mean
    /// diagonal; the noise raises it (by decades, up to 10⁶ times) as far as the
    /// residual stays the noise's (Morozov's discrepancy principle).
    pub smoothing: f64,
    /// The force counts as over the points from this far before the first point to this
    /// far past the last, m.
    pub margin_m: f64,
    /// Time between the knots of an impact's refit on the track's pulse answers
    /// ([`super::spike`]), s.
    pub spike_knot_spacing_s: f64,
    /// Least smoothing of an impact's refit, as `smoothing` (the noise raises it the
    /// same way).
    pub spike_smoothing: f64,
    /// A wheel's turn the watched zone should cover, m (a 0.92 m freight wheel: 2.89 m);
    /// a shorter zone is flagged, as a flat may strike outside it.
    pub turn_m: f64,
    /// Where the forces are fitted, the message's speed may be off the strain's by this
    /// fraction (tightening `[estimator.detector]`'s); beyond it, the strain's axles are
    /// weighed. A load put in the wrong place is followed by a force that varies: on the
    /// wheel-condition site (benchmark, 60 mm flat, 20 m/s, noise-free), a message 1 %
    /// fast and weighed on made six round wheels hammer (dynamic ratio over 1.5); 0.25 %
    /// left only the flat wheel. The strain there gives the speed within 0.001 % (the
    /// demo's flat wagon under the Table 6 noise at 15 and 16 m/s; docs/estimator.md).
    pub speed_tolerance: f64,
}

impl WheelForceSpec {
    /// Rows per knot of an impact's refit at `rate`: its pulse answers' half-width.
    fn spike_rows(&self, rate: f64) -> usize {
        ((self.spike_knot_spacing_s * rate).round() as usize).max(1)
    }
}

impl Default for WheelForceSpec {
    fn default() -> Self {
        WheelForceSpec {
            enabled: false,
            knot_spacing_s: 5e-4,
            smoothing: 0.01,
            margin_m: 0.3,
            spike_knot_spacing_s: 2e-4,
            spike_smoothing: 1e-5,
            turn_m: 2.89,
            speed_tolerance: 0.003,
        }
    }
}

/// The slowest sampling and the narrowest chain on which a wheel's impact can be
/// assessed: an impact lasts a few milliseconds.
pub const MIN_RATE_HZ: f64 = 5000.0;
pub const MIN_CUTOFF_HZ: f64 = 500.0;

/// Whether a chain sampled at `rate` Hz behind a low-pass of `cutoff_hz` (None: none) can
/// show a wheel's impact; if not, why, in words.
pub fn assessable(rate: f64, cutoff_hz: Option<f64>) -> Result<(), String> {
    let narrow = cutoff_hz.filter(|&fc| fc < MIN_CUTOFF_HZ);
    if rate < MIN_RATE_HZ || narrow.is_some() {
        return Err(format!(
            "wheel condition cannot be assessed on a {rate} Hz chain{}: an impact lasts a few \
             milliseconds, which takes sampling at {MIN_RATE_HZ} Hz or more behind a chain of \
             {MIN_CUTOFF_HZ} Hz or more",
            narrow.map_or(String::new(), |fc| format!(" behind a {fc} Hz low-pass"))
        ));
    }
    Ok(())
}

/// Makes the bank's pulse answers a site at `rate` behind `cutoff` will use, so that the
/// first pass does not pay for them.
pub fn prepare(
    bank: &BasisBank,
    rate: f64,
    cutoff: Option<f64>,
    spec: &WheelForceSpec,
) -> Result<(), EstimateError> {
    let fine = spec.spike_rows(rate);
    pulse_table(bank, rate, cutoff, fine).map(|_| ())
}

/// One wheel's estimated force history.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct WheelForceEstimate {
    /// Axle, from 1 at the front.
    pub axle: usize,
    /// The train's side.
    pub side: Side,
    /// Time of the first knot, s after the first axle passed the detector.
    pub start_s: f64,
    /// Time between knots, s.
    pub step_s: f64,
    /// Q at each knot while the wheel is over the points, N.
    pub forces_n: Vec<f64>,
    /// The static wheel load (the weighing's), N.
    pub static_n: f64,
    /// Largest Q, N.
    pub peak_n: f64,
    /// Peak over static.
    pub dynamic_ratio: f64,
    /// RMS of Q − static, N.
    pub dynamic_rms_n: f64,
    /// The impacts found: peaks of Q standing out of the static load by
    /// [`IMPACT_SHARE`] of it and by [`IMPACT_SIGMAS`] of the history's own spread, at
    /// least [`IMPACT_SPACING_M`] of travel apart.
    pub impacts: Vec<Impact>,
    /// The travel from the highest impact to the highest other one a wheel turn away
    /// (1.9 to 4.4 m: wheels of 0.3–0.7 m radius), m: the wheel's circumference, as a
    /// flat strikes once a turn.
    pub repeat_m: Option<f64>,
    /// The flat its impacts fit on the site's flat map, where it has one and a flat
    /// explains them.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flat: Option<FlatEstimate>,
    /// The dominant line of an out-of-round wheel's force, where one stands out and the
    /// zone holds two of its periods ([`super::out_of_round`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub out_of_round: Option<OutOfRound>,
}

/// A wheel's flat, as the flat map measures it from its impacts.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct FlatEstimate {
    /// The flat's length, mm.
    pub length_mm: f64,
    /// Its standard uncertainty, mm.
    pub length_u_mm: f64,
    /// The impacts it was measured on.
    pub impacts: usize,
    /// Whether the wheel's speed or static load lay outside the map's grid (its nearest
    /// edge was taken).
    pub outside_map: bool,
    /// Whether an impact measured the map's longest flat: the flat is at least
    /// `length_mm` long, the map cannot tell how much longer, and `length_u_mm` is the
    /// fit's at that end only.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub beyond_map: bool,
}

impl FlatEstimate {
    /// The flats of a wheel's refitted impacts, combined by their uncertainties (widened
    /// by their scatter where it exceeds them), with the map's own added.
    fn of(spikes: &[super::spike::Spike]) -> Option<FlatEstimate> {
        let fits: Vec<_> = spikes.iter().filter_map(|s| s.flat).collect();
        if fits.is_empty() {
            return None;
        }
        let w: Vec<f64> = fits
            .iter()
            .map(|f| 1.0 / f.length_u_m.max(1e-6).powi(2))
            .collect();
        let sw: f64 = w.iter().sum();
        let mean = fits
            .iter()
            .zip(&w)
            .map(|(f, w)| w * f.length_m)
            .sum::<f64>()
            / sw;
        let chi2: f64 = fits
            .iter()
            .zip(&w)
            .map(|(f, w)| w * (f.length_m - mean).powi(2))
            .sum();
        let dof = (fits.len() - 1).max(1) as f64;
        let noise_u2 = (chi2 / dof).max(1.0) / sw;
        let u = (noise_u2 + super::flat::MODEL_U_M.powi(2)).sqrt();
        Some(FlatEstimate {
            length_mm: mean * 1e3,
            length_u_mm: u * 1e3,
            impacts: fits.len(),
            outside_map: fits.iter().any(|f| f.outside_map),
            beyond_map: fits.iter().any(|f| f.at_map_end),
        })
    }
}

/// One impact of a wheel on the rail.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct Impact {
    /// Time, s after the first axle passed the detector.
    pub time_s: f64,
    /// Where: the wheel's travel past the first measure point, m.
    pub past_first_point_m: f64,
    /// Q there, N.
    pub peak_n: f64,
}

/// An impact stands out of the static load by this share of it...
pub const IMPACT_SHARE: f64 = 0.2;
/// ... and by this many robust standard deviations (1.4826 × MAD) of Q − static.
pub const IMPACT_SIGMAS: f64 = 5.0;
/// Two impacts are at least this much travel apart (a landing rings for a few ms).
pub const IMPACT_SPACING_M: f64 = 0.5;

/// Fits every wheel's force history on both rails of `pass`, around the weighing's
/// trajectories `traj` and each track rail's wheel loads `loads` (in N_f): on every
/// sample (the weighing's block means would smear an impact), on chain-filtered columns
/// at `cutoff`. `up` tells which wheels run on which rail, `terms` how many zero-drift
/// terms each channel has.
#[allow(clippy::too_many_arguments)]
pub fn wheel_forces(
    bank: &BasisBank,
    pass: &PassRecording,
    traj: &[AxleTrajectory],
    loads: [&[f64]; 2],
    up: bool,
    cutoff: Option<f64>,
    terms: usize,
    spec: &WheelForceSpec,
) -> Result<Vec<WheelForceEstimate>, EstimateError> {
    check(spec)?;
    let signals = point_signals(bank, pass)?;
    let (cols, _) = block_columns(bank, &signals, traj, cutoff, false)?;
    let np = signals.len();
    if np == 0 {
        return Ok(Vec::new());
    }
    let nf = bank.params.fictitious.load;
    let lag = bank.params.track.rayleigh_beta;
    let (start, rate) = (signals[0].start, signals[0].rate);
    let m = ((spec.knot_spacing_s * rate).round() as usize).max(1);
    // The points the wheels reach first and last, and where they are over the points:
    // the signals are in track order, and a train running down meets the last first.
    let (lo_x, hi_x) = (signals[0].position, signals[np - 1].position);
    let (first, last, margin) = if up {
        (lo_x, hi_x, spec.margin_m)
    } else {
        (hi_x, lo_x, -spec.margin_m)
    };
    if let Some(s) = signals.iter().find(|s| s.start != start || s.rate != rate) {
        return Err(EstimateError::MisalignedChannels {
            point: s.point.clone(),
        });
    }
    let map = bank.flats.get();
    let rows: Vec<usize> = signals
        .iter()
        .map(|s| s.left.len().min(s.right.len()))
        .collect();
    let gram = FirstFitGram::new(&cols, &rows, m);
    // The two rails are independent fits: one on each core. Each keeps what its first fit
    // leaves, for the scan of a flat's landings.
    let fit = |r: usize| {
        let rail = [Rail::Left, Rail::Right][r];
        let residual: Vec<Vec<f64>> = (0..np)
            .map(|p| static_residual(signals[p].rail(rail), &cols.segments[p], loads[r], terms))
            .collect();
        let (beta, noise) = fit_rail(&cols, &gram, &residual, m, spec)?;
        let misfit = match map {
            Some(_) => super::spike::misfit(&cols, &residual, &beta, m),
            None => Vec::new(),
        };
        Ok::<_, EstimateError>(FirstFit {
            residual,
            beta,
            noise,
            misfit,
        })
    };
    let (left, right) = rayon::join(|| fit(0), || fit(1));
    let fits = [left?, right?];
    let fine = spec.spike_rows(rate);
    let table = pulse_table(bank, rate, cutoff, fine)?;
    let chain = chain_at(cutoff, rate)?;
    let zone = Zone {
        first,
        last,
        margin,
        start,
        rate,
        m,
        nf,
        lag,
    };
    let rails: Vec<RailFit> = fits
        .iter()
        .map(|f| RailFit {
            signals: &signals,
            cols: &cols,
            residual: &f.residual,
            misfit: &f.misfit,
            beta: &f.beta,
            m,
            noise_var: f.noise,
            table: &table,
            fine,
            chain: chain.as_ref(),
            dir: if up { 1.0 } else { -1.0 },
            nf,
            map: map.as_deref(),
            known: &[],
        })
        .collect();
    // Each wheel's first history over the points, and its impacts refitted.
    let histories: Vec<Vec<WheelHistory>> = (0..2)
        .map(|r| {
            (0..fits[r].beta.len())
                .filter_map(|i| zone.history(i, &fits[r].beta[i], &traj[i], loads[r][i]))
                .collect()
        })
        .collect();
    let refits = refit_wheels(&rails, &histories, traj, spec)?;
    // Track rail r carries the train's left wheels running up, its right ones down.
    let sides = if up {
        [Side::Left, Side::Right]
    } else {
        [Side::Right, Side::Left]
    };
    let ([lh, rh], [lr, rr]) = (two(histories), two(refits));
    let (mut out, right_out) = rayon::join(
        || rail_wheels(&rails[0], &zone, sides[0], lh, lr, traj),
        || rail_wheels(&rails[1], &zone, sides[1], rh, rr, traj),
    );
    out.extend(right_out);
    out.sort_by_key(|w| (w.axle, w.side));
    Ok(out)
}

/// The two rails' items of a list made per rail (`(0..2).map(…)`).
fn two<T: Default>(v: Vec<T>) -> [T; 2] {
    let mut it = v.into_iter();
    [it.next().unwrap_or_default(), it.next().unwrap_or_default()]
}

/// What a rail's first fit leaves: the rows less the static loads, each wheel's first
/// history's knots, the noise variance, and the misfit the scan of a flat's landings
/// reads.
struct FirstFit {
    residual: Vec<Vec<f64>>,
    beta: Vec<Option<(usize, Vec<f64>)>>,
    noise: f64,
    misfit: Vec<Vec<f64>>,
}

/// Every wheel's impacts refitted and its out-of-round line, on both rails (`rails[r]`
/// for the histories `histories[r]`): the wheels are independent, all of them on both
/// cores at once (a flat wheel's refit costs many round ones').
fn refit_wheels(
    rails: &[RailFit],
    histories: &[Vec<WheelHistory>],
    traj: &[AxleTrajectory],
    spec: &WheelForceSpec,
) -> Result<Vec<Vec<Refit>>, EstimateError> {
    use rayon::prelude::*;
    let all: Vec<(usize, &WheelHistory)> = histories
        .iter()
        .enumerate()
        .flat_map(|(r, hs)| hs.iter().map(move |h| (r, h)))
        .collect();
    // Collected in order, the first error in that order taken (rayon's own collect into
    // a Result would return any one of several).
    let refits: Vec<Result<Refit, EstimateError>> = all
        .par_iter()
        .map(|&(r, h)| {
            let (rail, i, first) = (&rails[r], h.axle, h.k0 + h.lo);
            let tr = &traj[i];
            let spikes = rail.spikes(i, tr, first, &h.forces_n, h.inside.clone(), h.alpha, spec)?;
            let line = rail.out_of_round(i, tr, first, &h.forces_n, rail.nf * h.alpha, spec.turn_m);
            Ok((spikes, line))
        })
        .collect();
    let mut refits = refits
        .into_iter()
        .collect::<Result<Vec<_>, _>>()?
        .into_iter();
    Ok(histories
        .iter()
        .map(|hs| refits.by_ref().take(hs.len()).collect())
        .collect())
}

/// One rail's wheels, from their first histories and refits: a flat that echoes another
/// wheel's dropped, the neighbours beside a flat refitted ([`beside_flats`]), each
/// wheel's indicators, and a line that echoes another wheel's dropped.
fn rail_wheels(
    rail: &RailFit,
    zone: &Zone,
    side: Side,
    histories: Vec<WheelHistory>,
    refits: Vec<Refit>,
    traj: &[AxleTrajectory],
) -> Vec<WheelForceEstimate> {
    let (mut spikes, lines): (Vec<_>, Vec<_>) = refits.into_iter().unzip();
    // A flat that only echoes a stronger one of another wheel at the same instant is
    // that wheel's landing seen through its neighbour's window: within the pulse
    // answers' reach of each other at the landing.
    let fits: Vec<Vec<_>> = spikes
        .iter()
        .map(|sp| sp.iter().filter_map(|s| s.flat).collect())
        .collect();
    let near = |a: usize, b: usize, t: f64| {
        let (ia, ib) = (histories[a].axle, histories[b].axle);
        apart(&traj[ia], &traj[ib], zone.start + t) < super::pulse::REACH_M
    };
    let echo = super::flat::echoes(&fits, near);
    beside_flats(rail, &histories, &mut spikes, &echo, traj);
    let mut out = Vec::new();
    for (((h, spikes), line), echo) in histories.into_iter().zip(spikes).zip(lines).zip(echo) {
        let i = h.axle;
        let mut w = h.estimate(side, zone, &spikes, &traj[i], zone.first);
        // A wheel with a flat strikes at every order of its turn: it keeps no line.
        w.flat = if echo {
            None
        } else {
            FlatEstimate::of(&spikes)
        };
        w.out_of_round = if w.flat.is_some() { None } else { line };
        out.push(w);
    }
    drop_echoed_lines(&mut out, zone, traj);
    out
}

/// Drops a line that only echoes a stronger one of its wavelength, on a wheel of the
/// rail within the zone's length of it (both over the points at once).
fn drop_echoed_lines(out: &mut [WheelForceEstimate], zone: &Zone, traj: &[AxleTrajectory]) {
    let lines: Vec<_> = out
        .iter()
        .map(|w| {
            w.out_of_round.map(|o| Line {
                wavelength_m: o.wavelength_m,
                amplitude: o.amplitude_n,
            })
        })
        .collect();
    let zone_m = (zone.last - zone.first).abs() + 2.0 * zone.margin.abs();
    let together = |a: usize, b: usize| {
        apart(&traj[out[a].axle - 1], &traj[out[b].axle - 1], zone.start) < zone_m
    };
    let echoes = super::out_of_round::echoes(&lines, together);
    for (w, echo) in out.iter_mut().zip(echoes) {
        if echo {
            w.out_of_round = None;
        }
    }
}

/// A wheel's refits on a rail: its spikes, and its out-of-round line.
type Refit = (Vec<Spike>, Option<OutOfRound>);

/// A kept flat's landing on a rail: what its neighbours' refits beside it need.
struct Landing {
    /// The wheel's index among the rail's histories.
    wheel: usize,
    strike: Strike,
    /// The landing's time from the rows' first, s; how far it acts either side, s; the
    /// peak over the static load, in N_f.
    at_s: f64,
    reach_s: f64,
    rise: f64,
}

/// Refits the spikes of the rail's wheels that lie beside another wheel's stronger flat
/// landing (their windows within its [`super::flat::FlatFit::echo_reach_s`], the wheels within the
/// pulse answers' reach of each other then), as a line in time with every kept flat's
/// strikes in its wheel's first fit's place ([`RailFit::refit_smooth`]). The first fit smears a strong strike over the
/// wheels that share the points with it, and what the map's form leaves of the strike (a
/// reference wagon's, not this one's) a free refit takes for the neighbour's own: an
/// 80 mm flat's bogie neighbour at 5 m/s peaked at 2.2 × its static load, and 1.07 ×
/// so refitted. A flat dropped as an echo (`echo`) is refitted so too, about its landing;
/// where the line cannot be fitted, the spike stays. A neighbour's own impact within
/// that reach, weaker than the flat's, is not assessed; its own flat's other landings
/// still are.
fn beside_flats(
    rail: &RailFit,
    histories: &[WheelHistory],
    spikes: &mut [Vec<Spike>],
    echo: &[bool],
    traj: &[AxleTrajectory],
) {
    let (start, rate) = (rail.signals[0].start, rail.signals[0].rate);
    let mut landings: Vec<Landing> = spikes
        .iter()
        .enumerate()
        .filter(|(w, _)| !echo[*w])
        .flat_map(|(w, sp)| {
            sp.iter().filter_map(move |s| {
                s.flat.map(|f| Landing {
                    wheel: w,
                    strike: s.strike.clone(),
                    at_s: f.landing_s,
                    reach_s: f.echo_reach_s(),
                    rise: s.peak() - histories[w].alpha,
                })
            })
        })
        .collect();
    if landings.is_empty() {
        return;
    }
    // One strike of a wheel over any of its first fit's knots (each was fitted with the
    // knots beside its own still there): the strongest.
    landings.sort_by(|a, b| b.rise.total_cmp(&a.rise));
    let mut known_ones: Vec<&Landing> = Vec::new();
    for l in &landings {
        let meets = |k: &&Landing| {
            let (a, o) = (&l.strike.given_up, &k.strike.given_up);
            k.wheel == l.wheel && *a.start() <= o.end() + 1 && *o.start() <= a.end() + 1
        };
        if !known_ones.iter().any(meets) {
            known_ones.push(l);
        }
    }
    let known: Vec<Known> = known_ones
        .iter()
        .map(|l| Known {
            strike: &l.strike,
            traj: &traj[histories[l.wheel].axle],
        })
        .collect();
    let informed = RailFit {
        known: &known,
        ..*rail
    };
    for (w, sp) in spikes.iter_mut().enumerate() {
        let (i, alpha) = (histories[w].axle, histories[w].alpha);
        let beside = |s: &Spike| {
            let a = s.rows();
            let at = |l: &Landing| l.at_s * rate;
            (s.flat.is_none() || echo[w])
                && landings.iter().any(|l| {
                    l.wheel != w
                        && (a.start as f64) < at(l) + l.reach_s * rate
                        && at(l) - l.reach_s * rate < a.end as f64
                        && s.peak() - alpha < l.rise
                        && apart(&traj[i], &traj[histories[l.wheel].axle], start + l.at_s)
                            < super::pulse::REACH_M
                })
        };
        if sp.iter().any(beside) {
            *sp = std::mem::take(sp)
                .into_iter()
                .filter_map(|s| {
                    if !beside(&s) {
                        return Some(s);
                    }
                    let row = s
                        .flat
                        .map_or(s.row, |f| (f.landing_s * rate).round() as usize);
                    informed.refit_smooth(i, &traj[i], row, alpha).or(Some(s))
                })
                .collect();
        }
        // Where no spike of the neighbour's holds the landing, its first history still
        // carries the strike's smear (the bogie neighbour of an 80 mm flat at 20 m/s,
        // noise-free: 118.5 kN against a true 99.7 kN at the flat's first strike): a line
        // there too, first, so that the wheel's own spikes stand where they overlap.
        // The line stands where the smear peaks within the strike's reach: at 5 m/s behind
        // a 100 mm flat, 28 ms after the strike (the spike's window reaches 10 ms).
        let lines: Vec<Spike> = landings
            .iter()
            .filter_map(|l| {
                let (at, reach) = (l.at_s * rate, l.reach_s * rate);
                let within = (at - reach).max(0.0) as usize..(at + reach) as usize;
                let (row, _) = histories[w].highest_knot(within, rail.m)?;
                let beside = l.wheel != w
                    && !sp.iter().any(|s| s.covers(row))
                    && apart(&traj[i], &traj[histories[l.wheel].axle], start + l.at_s)
                        < super::pulse::REACH_M;
                beside.then(|| informed.refit_smooth(i, &traj[i], row, alpha))?
            })
            // A smear only adds force: where the line would stand higher than the
            // history it replaces (the noise's, in a short window), the history stays.
            .filter(|line| line.peak() * rail.nf < histories[w].highest_over(line.rows(), rail.m))
            .collect();
        sp.splice(0..0, lines);
    }
}

/// How far apart axles `a` and `b` are at time `t`, m.
fn apart(a: &AxleTrajectory, b: &AxleTrajectory, t: f64) -> f64 {
    // past(0, t) = travel + dir·x_ref: the axle's position along its direction.
    (a.past(0.0, t) - b.past(0.0, t)).abs()
}

/// Where a rail's wheels are over the points, and how their first histories are made.
struct Zone {
    /// The points a wheel reaches first and last, and the margin past them (signed).
    first: f64,
    last: f64,
    margin: f64,
    /// The rows' first time and rate, rows per first-fit knot.
    start: f64,
    rate: f64,
    m: usize,
    /// N_f, and the rail's Rayleigh lag β_r.
    nf: f64,
    lag: f64,
}

/// One wheel's first history while it is over the points.
struct WheelHistory {
    /// The axle's index.
    axle: usize,
    /// Its first knot, and the history's first knot past it.
    k0: usize,
    lo: usize,
    /// Its static load, in N_f.
    alpha: f64,
    /// Q at each knot, N.
    forces_n: Vec<f64>,
    /// The history's indices while the wheel is between the first and the last point.
    inside: std::ops::Range<usize>,
}

impl Zone {
    /// Axle `i`'s history from its first-fit knots `b` on trajectory `tr` under static
    /// load `a` (in N_f); None where it has none over the points.
    fn history(
        &self,
        i: usize,
        b: &Option<(usize, Vec<f64>)>,
        tr: &AxleTrajectory,
        a: f64,
    ) -> Option<WheelHistory> {
        let (k0, beta) = b.as_ref()?;
        let k0 = *k0;
        // A wheel without load (flagged by the weighing) has no dynamic ratio.
        if a.is_nan() || a <= 0.0 {
            return None;
        }
        // The knots at which the wheel is over the points.
        let at = |x: f64| tr.time_past(x, 0.0);
        let (t0, t1) = (at(self.first - self.margin)?, at(self.last + self.margin)?);
        let knot = |t: f64| (t - self.start) * self.rate / self.m as f64;
        // A wheel that left the zone before the first knot it has: none.
        let last_knot = knot(t1).floor();
        if last_knot < k0 as f64 {
            return None;
        }
        let lo = (knot(t0).ceil().max(k0 as f64) as usize).saturating_sub(k0);
        let hi = ((last_knot as usize + 1).saturating_sub(k0)).min(beta.len());
        if lo >= hi {
            return None;
        }
        // The rail answers a force through the lag of its Rayleigh damping,
        // u + β_r·u̇ = K⁻¹f (Eq. 2): what the columns find is the lagged force, which
        // β + β_r·β̇ undoes.
        let h = self.m as f64 / self.rate;
        let rate_of = |k: usize| {
            let (a, b) = (k.saturating_sub(1), (k + 1).min(beta.len() - 1));
            (beta[b] - beta[a]) / ((b - a).max(1) as f64 * h)
        };
        let forces_n: Vec<f64> = (lo..hi)
            .map(|k| self.nf * (a + beta[k] + self.lag * rate_of(k)))
            .collect();
        // The impacts are refitted on the track's pulse answers while the wheel is
        // between the first and the last point.
        let inside = match (at(self.first), at(self.last)) {
            (Some(ta), Some(tb)) => {
                let k = |t: f64| (knot(t).max(0.0) as usize).saturating_sub(k0 + lo);
                k(ta)..k(tb) + 1
            }
            _ => 0..0,
        };
        Some(WheelHistory {
            axle: i,
            k0,
            lo,
            alpha: a,
            forces_n,
            inside,
        })
    }
}

impl WheelHistory {
    /// The history's highest force at its knots within rows `rows` (`m` rows a knot), N;
    /// −∞ where none lies there.
    fn highest_over(&self, rows: std::ops::Range<usize>, m: usize) -> f64 {
        self.highest_knot(rows, m)
            .map_or(f64::NEG_INFINITY, |(_, q)| q)
    }

    /// The row of the history's highest knot within rows `rows`, and its force (N).
    fn highest_knot(&self, rows: std::ops::Range<usize>, m: usize) -> Option<(usize, f64)> {
        let first = self.k0 + self.lo;
        let (a, b) = (rows.start.div_ceil(m), rows.end.div_ceil(m));
        (a.max(first)..b.max(first))
            .filter_map(|k| self.forces_n.get(k - first).map(|&q| (k * m, q)))
            .max_by(|x, y| x.1.total_cmp(&y.1))
    }

    /// The wheel's estimate on `side` from this history with its refitted `spikes` in
    /// place (trajectory `tr`, travel counted past the point at `first`): its peak,
    /// dynamic ratio, RMS and impacts; no flat and no line yet.
    fn estimate(
        self,
        side: Side,
        zone: &Zone,
        spikes: &[Spike],
        tr: &AxleTrajectory,
        first: f64,
    ) -> WheelForceEstimate {
        let WheelHistory {
            axle: i,
            k0,
            lo,
            alpha: a,
            mut forces_n,
            ..
        } = self;
        let (m, nf, start, rate) = (zone.m, zone.nf, zone.start, zone.rate);
        for sp in spikes {
            for (k, q) in forces_n.iter_mut().enumerate() {
                if let Some(v) = ((k0 + lo + k) * m)
                    .checked_sub(sp.first_sample)
                    .and_then(|b| sp.seen.get(b))
                {
                    *q = nf * v;
                }
            }
        }
        let mut w = indicators(
            i + 1,
            side,
            start + ((k0 + lo) * m) as f64 / rate,
            m as f64 / rate,
            forces_n,
            nf * a,
        );
        for sp in spikes {
            w.peak_n = w.peak_n.max(nf * sp.peak());
        }
        w.dynamic_ratio = w.peak_n / w.static_n;
        (w.impacts, w.repeat_m) = impacts(&w, tr, first);
        // An impact in a refitted window peaks where the chain's view of it does, within
        // a knot of it (a window may hold a landing and its rebound).
        for imp in &mut w.impacts {
            let b = ((imp.time_s - start) * rate).round().max(0.0) as usize;
            if let Some(sp) = spikes.iter().find(|sp| sp.covers(b)) {
                imp.peak_n = imp.peak_n.max(nf * sp.peak_near(b, m));
            }
        }
        w
    }
}

/// A wheel's history and what it shows: peak, dynamic ratio, RMS of the dynamic part.
fn indicators(
    axle: usize,
    side: Side,
    start_s: f64,
    step_s: f64,
    forces_n: Vec<f64>,
    static_n: f64,
) -> WheelForceEstimate {
    let peak_n = forces_n.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
    let dynamic_rms_n = (forces_n.iter().map(|q| (q - static_n).powi(2)).sum::<f64>()
        / forces_n.len().max(1) as f64)
        .sqrt();
    WheelForceEstimate {
        axle,
        side,
        start_s,
        step_s,
        forces_n,
        static_n,
        peak_n,
        dynamic_ratio: peak_n / static_n,
        dynamic_rms_n,
        impacts: Vec::new(),
        repeat_m: None,
        flat: None,
        out_of_round: None,
    }
}

/// A wheel's impacts (on trajectory `tr`, travel counted past the point at `first`), and
/// their repeat distance when they repeat once a turn.
fn impacts(w: &WheelForceEstimate, tr: &AxleTrajectory, first: f64) -> (Vec<Impact>, Option<f64>) {
    let dynamic: Vec<f64> = w.forces_n.iter().map(|q| q - w.static_n).collect();
    let sigma = super::spike::robust_sigma(&w.forces_n, w.static_n);
    let level = (IMPACT_SHARE * w.static_n).max(IMPACT_SIGMAS * sigma);
    let time = |k: usize| w.start_s + k as f64 * w.step_s;
    // Local maxima over the level, the highest kept where two are closer than the spacing.
    let mut found: Vec<Impact> = Vec::new();
    for k in 1..dynamic.len().saturating_sub(1) {
        let d = dynamic[k];
        if d < level || d < dynamic[k - 1] || d < dynamic[k + 1] {
            continue;
        }
        let here = Impact {
            time_s: time(k),
            past_first_point_m: tr.past(first, time(k)),
            peak_n: w.forces_n[k],
        };
        match found.last_mut() {
            Some(last) if here.past_first_point_m - last.past_first_point_m < IMPACT_SPACING_M => {
                if here.peak_n > last.peak_n {
                    *last = here;
                }
            }
            _ => found.push(here),
        }
    }
    let turn = repeat(&found);
    (found, turn)
}

/// The travel from the highest impact to the highest other one a wheel turn away (1.9 to
/// 4.4 m: wheels of 0.3–0.7 m), when there is one: a flat strikes once a turn, and the
/// smaller hammer blows between (the wheel's rebound after a landing) are not its turns.
fn repeat(found: &[Impact]) -> Option<f64> {
    let top = found.iter().max_by(|a, b| a.peak_n.total_cmp(&b.peak_n))?;
    found
        .iter()
        .map(|o| (o, (o.past_first_point_m - top.past_first_point_m).abs()))
        .filter(|(_, d)| (TURN_MIN_M..=TURN_MAX_M).contains(d))
        .max_by(|a, b| a.0.peak_n.total_cmp(&b.0.peak_n))
        .map(|(_, d)| d)
}

/// One channel's samples less its static fit: the loads `alpha` on the point's columns,
/// and the channel's zero (`terms` Legendre terms over its rows) fitted to what is left.
fn static_residual(
    y: &[f64],
    segments: &[Option<Segment>],
    alpha: &[f64],
    terms: usize,
) -> Vec<f64> {
    let mut r = y.to_vec();
    for (seg, a) in segments.iter().zip(alpha) {
        if let Some(seg) = seg {
            for (x, c) in r[seg.first..seg.end()].iter_mut().zip(&seg.values) {
                *x -= a * c;
            }
        }
    }
    let t = terms.min(3);
    if t == 0 || r.is_empty() {
        return r;
    }
    // The zero's normal equations from the module that owns them: ZᵀZ in closed form,
    // Zᵀr by the one-pass sums.
    let n = r.len();
    let gram = nalgebra::DMatrix::from_row_slice(t, t, &zero_gram(n, t));
    let sums = legendre_sums(&r, 0, n);
    let Some(chol) = gram.cholesky() else {
        return r;
    };
    let z = chol.solve(&nalgebra::DVector::from_column_slice(&sums[..t]));
    subtract_zero(&mut r, z.as_slice());
    r
}

/// Decades of smoothing the discrepancy principle tries above `smoothing`.
const SMOOTHING_DECADES: i32 = 6;

/// The solution under the largest penalty weight, by decades from `least` up to
/// [`SMOOTHING_DECADES`] above, whose residual (the second of what `solve` gives) stays
/// within the target; `target` is told the least-smoothed residual. The residual grows
/// with the weight, so the decade is found by bisection.
pub(super) fn most_smoothing<T>(
    least: f64,
    target: impl Fn(f64) -> f64,
    solve: impl Fn(f64) -> Result<(T, f64), EstimateError>,
) -> Result<T, EstimateError> {
    let best = solve(least)?;
    let target = target(best.1);
    bisect_decades(least, target, Some(best.0), solve)
}

/// [`most_smoothing`] for a target that does not hang on the least-smoothed residual:
/// that fit is made only where no decade above it stays within the target (under noise,
/// one factorisation of four saved).
pub(super) fn most_smoothing_within<T>(
    least: f64,
    target: f64,
    solve: impl Fn(f64) -> Result<(T, f64), EstimateError>,
) -> Result<T, EstimateError> {
    bisect_decades(least, target, None, solve)
}

/// The bisection of [`most_smoothing`] over decades 1 to [`SMOOTHING_DECADES`], `best` the
/// least-smoothed solution where already made (made at the end where no decade is within).
fn bisect_decades<T>(
    least: f64,
    target: f64,
    mut best: Option<T>,
    solve: impl Fn(f64) -> Result<(T, f64), EstimateError>,
) -> Result<T, EstimateError> {
    let weight = |d: i32| least * 10f64.powi(d);
    let (mut lo, mut hi) = (0, SMOOTHING_DECADES + 1);
    while hi - lo > 1 {
        let mid = (lo + hi) / 2;
        let trial = solve(weight(mid))?;
        if trial.1 > target {
            hi = mid;
        } else {
            (lo, best) = (mid, Some(trial.0));
        }
    }
    match best {
        Some(b) => Ok(b),
        None => Ok(solve(weight(0))?.0),
    }
}

/// The site's chain at `rate` (None: unfiltered).
pub(super) fn chain_at(
    cutoff: Option<f64>,
    rate: f64,
) -> Result<Option<Butterworth2>, EstimateError> {
    cutoff
        .map(|fc| {
            Butterworth2::low_pass(fc, rate).ok_or(EstimateError::Setting {
                field: "cutoff_hz",
                value: fc,
                why: "must lie between 0 and half the sample rate",
            })
        })
        .transpose()
}
/// The residual the smoothing may leave, over the noise's expected rows × σ².
const DISCREPANCY: f64 = 1.0;

/// The settings' own bounds: positive, finite, knots no coarser than [`MAX_KNOT_S`] (a
/// coarser history cannot show an impact, and an impact's refit over its knots would
/// grow without bound), an impact's knots no coarser than the history's.
pub fn check(spec: &WheelForceSpec) -> Result<(), EstimateError> {
    check_positive(spec)?;
    for (field, value) in [
        ("knot_spacing_s", spec.knot_spacing_s),
        ("spike_knot_spacing_s", spec.spike_knot_spacing_s),
    ] {
        if value > MAX_KNOT_S {
            return Err(EstimateError::Setting {
                field,
                value,
                why: "must be at most 5 ms: a coarser history cannot show an impact",
            });
        }
    }
    if spec.spike_knot_spacing_s > spec.knot_spacing_s {
        return Err(EstimateError::Setting {
            field: "spike_knot_spacing_s",
            value: spec.spike_knot_spacing_s,
            why: "must be at most knot_spacing_s",
        });
    }
    Ok(())
}

/// The coarsest knots of a force history, s.
pub const MAX_KNOT_S: f64 = 0.005;

fn check_positive(spec: &WheelForceSpec) -> Result<(), EstimateError> {
    for (field, value) in [
        ("knot_spacing_s", spec.knot_spacing_s),
        ("smoothing", spec.smoothing),
        ("margin_m", spec.margin_m),
        ("spike_knot_spacing_s", spec.spike_knot_spacing_s),
        ("spike_smoothing", spec.spike_smoothing),
        ("turn_m", spec.turn_m),
        ("speed_tolerance", spec.speed_tolerance),
    ] {
        if !(value.is_finite() && value >= 0.0) || (field != "margin_m" && value == 0.0) {
            return Err(EstimateError::Setting {
                field,
                value,
                why: "must be a finite number, positive (the margin may be 0)",
            });
        }
    }
    Ok(())
}

/// A knot is fitted where the axle's column reaches this share of its largest value.
const FELT: f64 = 0.01;

/// The unknowns: each axle's knots (first knot, count) and the index of (axle, knot)
/// in knot-major order.
struct Knots {
    range: Vec<Option<(usize, usize)>>,
    index: Vec<Vec<usize>>,
    count: usize,
    kd: usize,
}

impl Knots {
    /// The knots (every `m` rows) where each axle's columns are felt: over the rows at
    /// which one of them reaches [`FELT`] of the axle's largest (the elementary functions
    /// run 6 m either side of a point; a force far out of a gauge's reach is not
    /// measured, and fitting it would only widen the band).
    fn new(cols: &Columns, m: usize) -> Knots {
        let n = cols.n_axles;
        let mut range = vec![None; n];
        for (i, r) in range.iter_mut().enumerate() {
            let segs = || cols.segments.iter().filter_map(|p| p[i].as_ref());
            let peak = segs()
                .flat_map(|s| s.values.iter())
                .fold(0.0f64, |m, v| m.max(v.abs()));
            let (lo, hi) = segs().fold((usize::MAX, 0), |(lo, hi), s| {
                let felt = |v: &f64| v.abs() >= FELT * peak;
                match (
                    s.values.iter().position(felt),
                    s.values.iter().rposition(felt),
                ) {
                    (Some(a), Some(b)) => (lo.min(s.first + a), hi.max(s.first + b + 1)),
                    _ => (lo, hi),
                }
            });
            if lo < hi && peak > 0.0 {
                *r = Some((lo / m, (hi - 1) / m + 2 - lo / m));
            }
        }
        let last = range
            .iter()
            .flatten()
            .map(|(k, c)| k + c)
            .max()
            .unwrap_or(0);
        let mut index: Vec<Vec<usize>> = vec![Vec::new(); n];
        let mut count = 0;
        for j in 0..last {
            for (i, r) in range.iter().enumerate() {
                if let Some((k, c)) = *r {
                    if (k..k + c).contains(&j) {
                        index[i].push(count);
                        count += 1;
                    }
                }
            }
        }
        // Coupled unknowns are at most two knots apart (the penalty's reach).
        let mut kd: usize = 0;
        for (i, r) in range.iter().enumerate() {
            let Some((k, _)) = *r else { continue };
            for (a, &u) in index[i].iter().enumerate() {
                let j = k + a;
                for (i2, r2) in range.iter().enumerate() {
                    let Some((k2, c2)) = *r2 else { continue };
                    for j2 in j.saturating_sub(2)..=j + 2 {
                        if (k2..k2 + c2).contains(&j2) {
                            kd = kd.max(u.abs_diff(index[i2][j2 - k2]));
                        }
                    }
                }
            }
        }
        Knots {
            range,
            index,
            count,
            kd,
        }
    }

    /// The unknown of axle `i` at knot `j`, if it has one.
    fn at(&self, i: usize, j: usize) -> Option<usize> {
        let (k, c) = self.range[i]?;
        (k..k + c).contains(&j).then(|| self.index[i][j - k])
    }
}

/// β of every axle on one rail (None for an axle no point sees), with its first knot.
type History = Vec<Option<(usize, Vec<f64>)>>;

/// What the first fits of both rails share: the knots, and the normal matrix of the
/// columns on them (the columns are the same on both rails; only the rows differ).
struct FirstFitGram {
    knots: Knots,
    a: SymBand,
}

impl FirstFitGram {
    /// Each axle's force linear between its knots every `m` rows (row b between knots
    /// b / m and b / m + 1), seen through its columns: the points' halves summed on the
    /// two cores, the halves then added (a fixed split: the same sum every time). Point
    /// p has `rows[p]` rows.
    fn new(cols: &Columns, rows: &[usize], m: usize) -> FirstFitGram {
        let knots = Knots::new(cols, m);
        let np = rows.len();
        let (a, b) = rayon::join(
            || gram(cols, &knots, m, &rows[..np / 2], 0),
            || gram(cols, &knots, m, &rows[np / 2..], np / 2),
        );
        FirstFitGram {
            a: a.combine(1.0, &b, 1.0),
            knots,
        }
    }
}

/// The knots' weights at each row of an interval: (1 − f, f), f = (b mod m) / m.
fn knot_weights(m: usize) -> Vec<(f64, f64)> {
    (0..m)
        .map(|k| {
            let f = k as f64 / m as f64;
            (1.0 - f, f)
        })
        .collect()
}

/// The axles' segments at point `p`, each with its axle's index.
fn point_segments(cols: &Columns, p: usize) -> Vec<(usize, &Segment)> {
    cols.segments[p]
        .iter()
        .enumerate()
        .filter_map(|(i, s)| s.as_ref().map(|s| (i, s)))
        .collect()
}

/// The normal matrix of the first fit over the points from `first` on, `rows` each,
/// summed a knot interval at a time: within one, each pair of axles adds its columns'
/// products under the three products of the two knots' weights.
fn gram(cols: &Columns, knots: &Knots, m: usize, rows: &[usize], first: usize) -> SymBand {
    let mut a = SymBand::zeros(knots.count, knots.kd);
    let w = knot_weights(m);
    for (p, &len) in (first..).zip(rows) {
        let segs = point_segments(cols, p);
        let rows = |s: &Segment| s.first.min(len)..s.end().min(len);
        for (k, &(i, si)) in segs.iter().enumerate() {
            for &(i2, s2) in &segs[..=k] {
                let (r1, r2) = (rows(si), rows(s2));
                let (lo, hi) = (r1.start.max(r2.start), r1.end.min(r2.end));
                for (j, rows) in knot_intervals(lo..hi, m) {
                    let mut sum = [0.0; 3];
                    // Row b's weights are w[b − j·m] (an interval's rows are within one).
                    for (b, &(w0, w1)) in rows.clone().zip(&w[rows.start - j * m..]) {
                        let c = si.values[b - si.first] * s2.values[b - s2.first];
                        sum[0] += w0 * w0 * c;
                        sum[1] += w0 * w1 * c;
                        sum[2] += w1 * w1 * c;
                    }
                    let at = |axle: usize, e: usize| knots.at(axle, j + e);
                    let mut add = |u: Option<usize>, v: Option<usize>, x: f64| {
                        if let (Some(u), Some(v)) = (u, v) {
                            a.add(u, v, x);
                        }
                    };
                    add(at(i, 0), at(i2, 0), sum[0]);
                    add(at(i, 1), at(i2, 0), sum[1]);
                    if i != i2 {
                        add(at(i, 0), at(i2, 1), sum[1]);
                    }
                    add(at(i, 1), at(i2, 1), sum[2]);
                }
            }
        }
    }
    a
}

/// The first fit's right-hand side on one rail: each knot's columns against the rows
/// `residual` under its weights.
fn projection(cols: &Columns, residual: &[Vec<f64>], knots: &Knots, m: usize) -> Vec<f64> {
    let mut rhs = vec![0.0; knots.count];
    let w = knot_weights(m);
    for (p, res) in residual.iter().enumerate() {
        for (i, s) in point_segments(cols, p) {
            let rows = s.first.min(res.len())..s.end().min(res.len());
            // A knot interval's rows at once: each is shared by knots j and j + 1.
            for (j, rows) in knot_intervals(rows, m) {
                let mut sum = [0.0; 2];
                for (b, &(w0, w1)) in rows.clone().zip(&w[rows.start - j * m..]) {
                    let x = s.values[b - s.first] * res[b];
                    sum[0] += w0 * x;
                    sum[1] += w1 * x;
                }
                if let Some(u) = knots.at(i, j) {
                    rhs[u] += sum[0];
                }
                if let Some(u) = knots.at(i, j + 1) {
                    rhs[u] += sum[1];
                }
            }
        }
    }
    rhs
}

/// β of every axle on one rail, and the noise's variance per row.
fn fit_rail(
    cols: &Columns,
    gram: &FirstFitGram,
    residual: &[Vec<f64>],
    m: usize,
    spec: &WheelForceSpec,
) -> Result<(History, f64), EstimateError> {
    let (knots, a) = (&gram.knots, &gram.a);
    let rhs = projection(cols, residual, knots, m);
    let yy: f64 = residual.iter().flatten().map(|y| y * y).sum();
    let rows: usize = residual.iter().map(Vec::len).sum();
    // White noise per row, from first differences (the strain's own signal is smooth at
    // the sample rate): Var(Δr) = 2σ².
    let (dsum, dn) = residual.iter().fold((0.0, 0usize), |(s, n), r| {
        let d: f64 = r.windows(2).map(|w| (w[1] - w[0]).powi(2)).sum();
        (s + d, n + r.len().saturating_sub(1))
    });
    let noise_var = 0.5 * dsum / dn.max(1) as f64;
    let mean_diag = (0..knots.count).map(|u| a.get(u, u)).sum::<f64>() / knots.count.max(1) as f64;
    let ridge = 1e-6;
    // The penalty: a faint ridge, and each wheel's second differences (its weight is
    // positive, so the ridge always pins the knots no row reaches).
    let mut pen = SymBand::zeros(knots.count, knots.kd);
    for (i, r) in knots.range.iter().enumerate() {
        let Some((k, c)) = *r else { continue };
        for u in 0..c {
            pen.add(knots.index[i][u], knots.index[i][u], ridge);
        }
        for j in k + 1..k + c.saturating_sub(1) {
            let d = [(j - 1, 1.0), (j, -2.0), (j + 1, 1.0)];
            for &(j1, w1) in &d {
                for &(j2, w2) in &d {
                    let (u, v) = (knots.index[i][j1 - k], knots.index[i][j2 - k]);
                    if u >= v {
                        pen.add(u, v, w1 * w2);
                    }
                }
            }
        }
    }
    let solve = |weight: f64| -> Result<(Vec<f64>, f64), EstimateError> {
        let m = a.combine(1.0, &pen, weight * mean_diag);
        let factor = m.cholesky().map_err(|e| EstimateError::RankDeficient {
            what: format!("the wheel-force history ({e})"),
        })?;
        let mut beta = rhs.clone();
        factor.solve_in_place(&mut beta);
        // The residual's sum of squares, from the data's normal matrix.
        let mut nb = vec![0.0; beta.len()];
        a.mul(&beta, &mut nb);
        let rss = yy - 2.0 * dot(&beta, &rhs) + dot(&beta, &nb);
        Ok((beta, rss))
    };
    // Morozov's discrepancy principle: the most smoothing whose residual is still the
    // noise's (rows × σ², σ from the rows' first differences), at least `smoothing`. The
    // residual grows with the weight, so the decade is found by bisection.
    let target = rows as f64 * noise_var * DISCREPANCY;
    let rhs = most_smoothing_within(spec.smoothing, target, solve)?;
    let history = knots
        .range
        .iter()
        .enumerate()
        .map(|(i, r)| r.map(|(k, _)| (k, knots.index[i].iter().map(|&u| rhs[u]).collect())))
        .collect();
    Ok((history, noise_var))
}

#[cfg(test)]
mod tests {
    use super::{most_smoothing, most_smoothing_within, SMOOTHING_DECADES};
    use std::cell::Cell;

    #[test]
    fn the_smoothing_is_the_same_decade_with_one_fit_fewer_where_the_target_is_fixed() {
        // A residual that grows with the weight: the target admits decades 0..=d.
        for d in 0..=SMOOTHING_DECADES {
            let least = 0.01;
            let target = least * 10f64.powi(d) * 1.5;
            let (with, within) = (Cell::new(0), Cell::new(0));
            let fit = |made: &Cell<usize>, w: f64| {
                made.set(made.get() + 1);
                Ok(((w / least).log10().round() as i32, w))
            };
            let a = most_smoothing(least, |_| target, |w| fit(&with, w)).unwrap();
            let b = most_smoothing_within(least, target, |w| fit(&within, w)).unwrap();
            assert_eq!((a, b), (d, d), "target admitting decade {d}");
            // Bisection over decades 1..=6 takes three fits; the least-smoothed one is
            // made as well only where the answer is it.
            let fewer = if d == 0 { 0 } else { 1 };
            assert_eq!(within.get() + fewer, with.get(), "decade {d}");
        }
    }
}
