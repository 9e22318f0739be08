//! A wheel's out-of-roundness (#17): the dominant line of its force along the tread.
//!
//! A polygonal wheel of order n on a circumference C lifts and drops its load once every
//! C/n of travel (`model::tread`): its force over the points carries a line of that
//! wavelength, at n·V/C Hz. The line is found in two steps:
//!
//! 1. **Where**: the periodogram of the wheel's first history ([`super::wheel_force`])
//!    over the zone, against a slow baseline (1, x, x²: the body's motion, the static
//!    load's drift), at the wavelengths the zone allows: [`MIN_PERIODS`] periods in it at
//!    the longest, down to order [`MAX_ORDER`] of the smallest wheel
//!    ([`super::flat::TURN_MIN_M`]) and four knots a period at the shortest. Where the
//!    line stands out by [`SCREEN_SHARE`] of the static load and [`SCREEN_CONTRAST`] times
//!    the periodogram's median, it is refitted.
//! 2. **How strong**: the line and the baseline are fitted on the strain itself, on the
//!    track's pulse answers ([`super::spike`]), every other load at its first fit. The
//!    history's smoothing lowers a line (by 11 % at 55 Hz under the Table 6 noise); the
//!    pulse answers carry the rail's own dynamics, so the fit does not.
//!
//! A line is kept from [`LINE_SHARE`] of the static load and Δχ² [`LINE_SIGNIFICANCE`]
//! against the baseline alone. A wheel sharing the points with a stronger line of the
//! same wavelength on its rail shows its echo ([`echoes`]). A flat strikes at every order
//! of its turn: a wheel with a flat has no out-of-round line.

use nalgebra::{Matrix5, Vector5};
use serde::{Deserialize, Serialize};

use super::flat::TURN_MIN_M;
use super::spike::{Knots, RailFit, WINDOW_ANSWER_S, WINDOW_REACH_M};
use super::trajectory::AxleTrajectory;

/// The highest order sought on the smallest wheel.
pub const MAX_ORDER: f64 = 20.0;
/// A line's longest wavelength holds this many periods in the zone.
pub const MIN_PERIODS: f64 = 2.0;
/// The periodogram's frequencies, per the zone's resolution (1 / its length).
const OVERSAMPLE: f64 = 4.0;
/// A line's contrast is against the periodogram within this many resolution cells of it.
const LOCAL_CELLS: f64 = 8.0;
/// A line of the history from this share of the static load is refitted on the strain...
pub const SCREEN_SHARE: f64 = 0.015;
/// ... where it stands this many times over the periodogram's median about it (in the
/// sweep's 841 wheels, noise reached 6.4; the test train's polygon 14–20, at 10–40 m/s):
/// a screen that spares the strain fit most noise lines over the share ...
pub const SCREEN_CONTRAST: f64 = 3.0;
/// ... and kept from this share ...
pub const LINE_SHARE: f64 = 0.02;
/// ... and this Δχ² against the baseline alone (2 degrees of freedom, over some hundred
/// wavelengths tried: a noise line reaches 30 once in 10⁵ wheels).
pub const LINE_SIGNIFICANCE: f64 = 30.0;
/// A line is another wheel's echo where that wheel's, of the same wavelength within
/// [`ECHO_WAVELENGTH`], is this many times stronger: the polygon test's bogie neighbour
/// shows 1 kN of its 11.7 kN (12 times), and a real line a fifth of its neighbour's (two
/// wheelsets worn alike) must stand.
pub const ECHO_RATIO: f64 = 8.0;
pub const ECHO_WAVELENGTH: f64 = 0.05;
/// The amplitude's own uncertainty, as a share of it: the pulse answers cut to 2 m and
/// 12 ms lower a line by 1–2 % (taken whole, they give it within +1.3 %).
pub const MODEL_SHARE_U: f64 = 0.02;

/// A wheel's out-of-roundness: the dominant line of its force along the tread.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
pub struct OutOfRound {
    /// The order: lobes around the wheel, on `circumference_m`.
    pub order: u32,
    /// The circumference the order counts on, m: the site's wheel turn (`turn_m`), as a
    /// wheel's own is not measured without a flat.
    pub circumference_m: f64,
    /// The line's wavelength along the tread, m: what is measured.
    pub wavelength_m: f64,
    /// Its frequency at the wheel's speed, Hz.
    pub frequency_hz: f64,
    /// The force's amplitude at that line, N.
    pub amplitude_n: f64,
    /// Its standard uncertainty, N.
    pub amplitude_u_n: f64,
    /// Δχ² of the line against the baseline alone.
    pub significance: f64,
}

/// A line of a force history: wavelength, m, and amplitude, in the history's unit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Line {
    pub wavelength_m: f64,
    pub amplitude: f64,
}

/// The baseline and the line's columns at travel `x`: 1, s, s² (s from −1 to 1 over
/// `[x0, x1]`), cos and sin of 2πx/λ.
fn columns(x: f64, (x0, x1): (f64, f64), wavelength: f64) -> [f64; 5] {
    let s = (2.0 * x - x0 - x1) / (x1 - x0).max(f64::MIN_POSITIVE);
    let a = std::f64::consts::TAU * x / wavelength;
    [1.0, s, s * s, a.cos(), a.sin()]
}

/// The amplitude of the line of wavelength `wavelength` in `q` at travel `xs`, fitted
/// with the baseline by least squares (Cholesky of the 5 × 5 normal equations); None
/// where they are singular.
pub fn line_at(xs: &[f64], q: &[f64], wavelength: f64) -> Option<f64> {
    let span = span(xs)?;
    let (mut g, mut r) = (Matrix5::zeros(), Vector5::zeros());
    for (&x, &y) in xs.iter().zip(q) {
        let c = Vector5::from(columns(x, span, wavelength));
        g += c * c.transpose();
        r += c * y;
    }
    let c = g.cholesky()?.solve(&r);
    Some(c[3].hypot(c[4]))
}

fn span(xs: &[f64]) -> Option<(f64, f64)> {
    let (lo, hi) = (xs.first()?.min(*xs.last()?), xs.first()?.max(*xs.last()?));
    (hi > lo).then_some((lo, hi))
}

/// The wavelengths a zone of length `zone_m` allows on knots `step_m` of travel apart:
/// from [`MIN_PERIODS`] periods in it down to order [`MAX_ORDER`] of the smallest wheel,
/// and four knots a period. None where it allows none.
pub fn wavelengths(zone_m: f64, step_m: f64) -> Option<(f64, f64)> {
    let longest = zone_m / MIN_PERIODS;
    let shortest = (TURN_MIN_M / MAX_ORDER).max(4.0 * step_m);
    (longest > shortest).then_some((shortest, longest))
}

/// The strongest line of `q` at travel `xs` between wavelengths `shortest` and `longest`:
/// the periodogram of `q` less its baseline, every [`OVERSAMPLE`]-th of the zone's
/// resolution (the phases stepped by one rotation a knot, not by a sine each), then the
/// line fitted with the baseline at its best and its neighbours, refined between them
/// by a parabola in frequency. With it, its contrast: its amplitude in the periodogram over
/// the periodogram's median.
pub fn dominant_line(
    xs: &[f64],
    q: &[f64],
    (shortest, longest): (f64, f64),
) -> Option<(Line, f64)> {
    let (x0, x1) = span(xs)?;
    let (f_lo, f_hi) = (1.0 / longest, 1.0 / shortest);
    let df = 1.0 / (OVERSAMPLE * (x1 - x0));
    let n = ((f_hi - f_lo) / df).floor() as usize + 1;
    let y = less_baseline(xs, q, (x0, x1))?;
    let phase = |f: f64| -> Vec<(f64, f64)> {
        xs.iter()
            .map(|&x| (std::f64::consts::TAU * f * x).sin_cos())
            .map(|(s, c)| (c, s))
            .collect()
    };
    let (mut z, step) = (phase(f_lo), phase(df));
    let mut power = Vec::with_capacity(n);
    for _ in 0..n {
        let (mut re, mut im) = (0.0, 0.0);
        for ((zc, zs), &v) in z.iter().zip(&y) {
            re += zc * v;
            im += zs * v;
        }
        power.push(re * re + im * im);
        for ((zc, zs), (wc, ws)) in z.iter_mut().zip(&step) {
            (*zc, *zs) = (*zc * wc - *zs * ws, *zc * ws + *zs * wc);
        }
    }
    let best = (0..n).max_by(|&a, &b| power[a].total_cmp(&power[b]))?;
    let contrast = (power[best] / local_median(&power, best).max(f64::MIN_POSITIVE)).sqrt();
    let f_at = |k: f64| f_lo + k * df;
    let k = best as f64;
    let amp = |k: f64| line_at(xs, q, 1.0 / f_at(k));
    let a1 = amp(k)?;
    let f = match (best > 0 && best + 1 < n).then(|| (amp(k - 1.0), amp(k + 1.0))) {
        Some((Some(a0), Some(a2))) => {
            let (p0, p1, p2) = (a0 * a0, a1 * a1, a2 * a2);
            let den = p0 - 2.0 * p1 + p2;
            let shift = if den < 0.0 {
                0.5 * (p0 - p2) / den
            } else {
                0.0
            };
            f_at(k + shift.clamp(-0.5, 0.5))
        }
        _ => f_at(k),
    };
    let line = Line {
        wavelength_m: 1.0 / f,
        amplitude: line_at(xs, q, 1.0 / f)?,
    };
    Some((line, contrast))
}

/// The median of `power` about frequency `k`, within [`LOCAL_CELLS`] of the zone's
/// resolution either side and beyond the line's own (one cell): the history's noise is
/// coloured by its smoothing, so only its neighbourhood tells a line from it.
fn local_median(power: &[f64], k: usize) -> f64 {
    let (own, reach) = (OVERSAMPLE as usize, (LOCAL_CELLS * OVERSAMPLE) as usize);
    let mut near: Vec<f64> = (k.saturating_sub(reach)..(k + reach + 1).min(power.len()))
        .filter(|j| j.abs_diff(k) > own)
        .map(|j| power[j])
        .collect();
    if near.is_empty() {
        return f64::INFINITY;
    }
    near.sort_by(f64::total_cmp);
    near[near.len() / 2]
}

/// `q` less its least-squares baseline (1, s, s²) over `span`.
fn less_baseline(xs: &[f64], q: &[f64], span: (f64, f64)) -> Option<Vec<f64>> {
    let (mut g, mut r) = (nalgebra::Matrix3::zeros(), nalgebra::Vector3::zeros());
    let base = |x: f64| {
        let c = columns(x, span, 1.0);
        nalgebra::Vector3::new(c[0], c[1], c[2])
    };
    for (&x, &y) in xs.iter().zip(q) {
        let c = base(x);
        g += c * c.transpose();
        r += c * y;
    }
    let c = g.cholesky()?.solve(&r);
    Some(
        xs.iter()
            .zip(q)
            .map(|(&x, &y)| y - base(x).dot(&c))
            .collect(),
    )
}

/// The line and its baseline fitted on the strain: amplitude and its standard
/// uncertainty (in N_f), and its Δχ² against the baseline alone.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct StrainLine {
    pub amplitude: f64,
    pub amplitude_u: f64,
    pub significance: f64,
}

impl RailFit<'_> {
    /// Axle `i`'s line of wavelength `wavelength` over its first-fit knots `given_up`
    /// (the zone), fitted with the baseline on the pulse answers in place of its first
    /// fit there; None where the answers reach no row or the equations are singular.
    pub(super) fn line(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        given_up: std::ops::RangeInclusive<usize>,
        wavelength: f64,
    ) -> Option<StrainLine> {
        let (m, fine) = (self.m, self.fine);
        let (ja, jb) = (*given_up.start(), *given_up.end());
        let (span_lo, span_hi) = (ja.checked_sub(1)? * m, (jb + 1) * m);
        let (qa, qb) = ((span_lo / fine).max(1), span_hi.div_ceil(fine));
        let (rate, start) = (self.signals[0].rate, self.signals[0].start);
        let time = |row: f64| start + row / rate;
        let travel = (
            traj.travel(time(span_lo as f64)),
            traj.travel(time(span_hi as f64)),
        );
        // Each fine knot's share of the force given up: the first-fit hats' sum, which
        // ramps up over the first given-up knot's outer half-hat, (ja − 1)·m to ja·m, and
        // down over the last's, jb·m to (jb + 1)·m.
        let share = |row: f64| {
            let (lo, hi) = ((ja * m) as f64, (jb * m) as f64);
            let ramp = m as f64;
            ((row - lo + ramp) / ramp)
                .min((hi + ramp - row) / ramp)
                .clamp(0.0, 1.0)
        };
        let g: Vec<[f64; 5]> = (qa..=qb)
            .map(|q| {
                let row = (q * fine) as f64;
                let c = columns(traj.travel(time(row)), travel, wavelength);
                c.map(|v| v * share(row))
            })
            .collect();
        let knots = Knots {
            axle: i,
            traj,
            fine: qa..=qb,
            given_up,
            taken: (WINDOW_REACH_M, WINDOW_ANSWER_S),
        };
        let (mut n, mut rhs) = (Matrix5::zeros(), Vector5::zeros());
        let (mut yy, mut rows) = (0.0, 0usize);
        self.each_row(&knots, |y, ca, d| {
            yy += y * y;
            rows += 1;
            let mut a = Vector5::zeros();
            for (dc, gc) in d.iter().zip(&g[ca..]) {
                if *dc != 0.0 {
                    a += Vector5::from(*gc) * *dc;
                }
            }
            n += a * a.transpose();
            rhs += a * y;
        });
        strain_line(&n, &rhs, (yy, rows), self.noise_var)
    }

    /// Axle `i`'s out-of-roundness from its first history `forces_n` (N, knot `first` at
    /// index 0) under static load `static_n` (N), on trajectory `traj`, its order counted
    /// on a circumference of `turn_m`: None where no line stands out.
    pub(super) fn out_of_round(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        first: usize,
        forces_n: &[f64],
        static_n: f64,
        turn_m: f64,
    ) -> Option<OutOfRound> {
        let (rate, start) = (self.signals[0].rate, self.signals[0].start);
        let time = |k: usize| start + ((first + k) * self.m) as f64 / rate;
        let xs: Vec<f64> = (0..forces_n.len()).map(|k| traj.travel(time(k))).collect();
        let zone_m = (xs.last()? - xs.first()?).abs();
        let allowed = wavelengths(zone_m, zone_m / (xs.len() - 1).max(1) as f64)?;
        let (line, contrast) = dominant_line(&xs, forces_n, allowed)?;
        // Written to refuse a NaN as well.
        if !(line.amplitude >= SCREEN_SHARE * static_n && contrast >= SCREEN_CONTRAST) {
            return None;
        }
        let last = first + forces_n.len() - 1;
        let fit = self.line(i, traj, first..=last, line.wavelength_m)?;
        let amplitude_n = fit.amplitude * self.nf;
        if !(amplitude_n >= LINE_SHARE * static_n && fit.significance >= LINE_SIGNIFICANCE) {
            return None;
        }
        let speed = traj.speed(time(forces_n.len() / 2));
        Some(OutOfRound {
            order: (turn_m / line.wavelength_m).round().max(1.0) as u32,
            circumference_m: turn_m,
            wavelength_m: line.wavelength_m,
            frequency_hz: speed / line.wavelength_m,
            amplitude_n,
            amplitude_u_n: fit.amplitude_u.hypot(MODEL_SHARE_U * fit.amplitude) * self.nf,
            significance: fit.significance,
        })
    }
}

/// The line from the normal equations `n`·c = `rhs` of (1, s, s², cos, sin) over `rows`
/// rows of Σy² = `yy`, under noise of variance `sigma2` per row.
fn strain_line(
    n: &Matrix5<f64>,
    rhs: &Vector5<f64>,
    (yy, rows): (f64, usize),
    sigma2: f64,
) -> Option<StrainLine> {
    let sigma2 = sigma2.max(f64::MIN_POSITIVE);
    let full = n.cholesky()?;
    let c = full.solve(rhs);
    let head = rhs.fixed_rows::<3>(0).into_owned();
    let cb = n
        .fixed_view::<3, 3>(0, 0)
        .into_owned()
        .cholesky()?
        .solve(&head);
    let rss = yy - c.dot(rhs);
    let rss_base = yy - cb.dot(&head);
    let (a, b) = (c[3], c[4]);
    let amplitude = a.hypot(b);
    // The amplitude's variance from the coefficients' covariance σ²·N⁻¹ (columns 3 and 4
    // by solves, not an inverse), widened by the misfit.
    let unit = |k: usize| full.solve(&Vector5::from_fn(|j, _| (j == k) as u8 as f64));
    let (ea, eb) = (unit(3), unit(4));
    let birge = (rss / (rows.max(1) as f64 * sigma2)).max(1.0);
    let var = sigma2 * birge * (a * a * ea[3] + 2.0 * a * b * ea[4] + b * b * eb[4])
        / (amplitude * amplitude).max(f64::MIN_POSITIVE);
    Some(StrainLine {
        amplitude,
        amplitude_u: var.max(0.0).sqrt(),
        significance: (rss_base - rss) / sigma2,
    })
}

/// Of the lines of a rail's wheels (wavelength, amplitude), those that echo another's:
/// one of the same wavelength within [`ECHO_WAVELENGTH`], [`ECHO_RATIO`] times stronger,
/// on a wheel that shares the points with it (`together`).
pub fn echoes(lines: &[Option<Line>], together: impl Fn(usize, usize) -> bool) -> Vec<bool> {
    (0..lines.len())
        .map(|a| {
            let Some(la) = lines[a] else { return false };
            (0..lines.len()).any(|b| {
                lines[b].is_some_and(|lb| {
                    b != a
                        && together(a, b)
                        && lb.amplitude >= ECHO_RATIO * la.amplitude
                        && (lb.wavelength_m / la.wavelength_m - 1.0).abs() < ECHO_WAVELENGTH
                })
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand_chacha::rand_core::{RngCore, SeedableRng};

    /// A history over 5.4 m every 10 mm: a baseline, a line, and noise of `noise`.
    fn history(line: Option<(f64, f64)>, noise: f64, seed: u64) -> (Vec<f64>, Vec<f64>) {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut uniform = move || (rng.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        let xs: Vec<f64> = (0..540).map(|k| k as f64 * 0.01).collect();
        let q = xs
            .iter()
            .map(|&x| {
                let base = 98e3 + 400.0 * x - 30.0 * x * x;
                let l = line.map_or(0.0, |(lam, a)| {
                    a * (std::f64::consts::TAU * x / lam + 0.7).cos()
                });
                base + l + noise * (uniform() - 0.5) * 12f64.sqrt()
            })
            .collect();
        (xs, q)
    }

    #[test]
    fn the_dominant_line_of_a_history_is_its_wavelength_and_amplitude() {
        let allowed = wavelengths(5.39, 0.01).expect("the zone allows lines");
        for (lam, a) in [(0.3613, 11e3), (1.445, 3e3), (0.15, 2e3)] {
            let (xs, q) = history(Some((lam, a)), 500.0, 1);
            let (l, contrast) = dominant_line(&xs, &q, allowed).expect("a line");
            assert!(contrast > 10.0, "{l:?}: contrast {contrast}");
            assert!(
                (l.wavelength_m / lam - 1.0).abs() < 0.01,
                "{l:?} against {lam}"
            );
            assert!((l.amplitude / a - 1.0).abs() < 0.05, "{l:?} against {a}");
        }
        // Noise alone: a line of about its own size, far under the screen.
        let (xs, q) = history(None, 500.0, 2);
        let (l, contrast) = dominant_line(&xs, &q, allowed).expect("a line");
        assert!(l.amplitude < 200.0, "{l:?}");
        assert!(contrast < SCREEN_CONTRAST, "{l:?}: contrast {contrast}");
        assert!(l.amplitude < SCREEN_SHARE * 98e3);
    }

    #[test]
    fn a_zone_allows_lines_from_two_periods_to_the_smallest_wheel_s_twentieth_order() {
        let (short, long) = wavelengths(5.4, 0.01).unwrap();
        assert!((long - 2.7).abs() < 1e-12 && (short - TURN_MIN_M / 20.0).abs() < 1e-12);
        // Knots 50 mm apart: four a period.
        assert_eq!(wavelengths(5.4, 0.05).unwrap().0, 0.2);
        assert!(wavelengths(0.15, 0.01).is_none());
    }

    #[test]
    fn a_weak_line_beside_a_strong_one_of_its_wavelength_is_its_echo() {
        let line = |lam: f64, a: f64| {
            Some(Line {
                wavelength_m: lam,
                amplitude: a,
            })
        };
        let lines = [
            line(0.361, 11e3),
            line(0.358, 900.0),
            line(0.9, 900.0),
            None,
        ];
        assert_eq!(echoes(&lines, |_, _| true), [false, true, false, false]);
        // Apart, each is its own.
        assert_eq!(echoes(&lines, |_, _| false), [false; 4]);
    }

    #[test]
    fn the_strain_line_s_significance_and_uncertainty_follow_its_normal_equations() {
        // Orthonormal columns over 100 rows: c = rhs, rss drops by the line's c².
        let n = Matrix5::identity();
        let rhs = Vector5::new(0.0, 0.0, 0.0, 3.0, 4.0);
        let l = strain_line(&n, &rhs, (100.0, 100), 1.0).unwrap();
        assert!((l.amplitude - 5.0).abs() < 1e-12);
        assert!((l.significance - 25.0).abs() < 1e-12);
        // σ² N⁻¹ = 1 along the amplitude's direction.
        assert!((l.amplitude_u - 1.0).abs() < 1e-12);
    }
}
