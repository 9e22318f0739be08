//! A wheel's impact explained by a flat of the flat map (#17).
//!
//! The free refit of [`super::spike`] follows any impact, at the price of the noise: on
//! 0.2 ms knots a history cannot be both sharp and quiet, and under the Table 6 noise a
//! landing's peak comes out low. A flat's impact has a known form, the map's ΔQ(t; L, V, P)
//! of [`super::flat_map`]: the wheel's force in the window is
//!
//!   Q(t) = N_f·α + c + d·t + ΔQ(t − t₀; L, V, P),
//!
//! with the static load α from the weighing, V and P the wheel's speed and static load,
//! and four unknowns: the flat's length L, the landing's time t₀, and a slow baseline
//! (c, d) for what the wheel's bounce does over the window. On the window's normal
//! equations (the pulse answers of the fine knots) the residual of a trial (L, t₀) is a
//! quadratic form, the baseline eliminated in closed form; L and t₀ are found by search,
//! L's uncertainty from the residual's curvature (Δχ² = 1), widened by the fit's own
//! misfit where it exceeds the noise, and the map's own ([`MODEL_U_M`]) added. A flat is reported where it explains the window
//! by [`FLAT_SIGNIFICANCE`] over no flat at all, and is not the echo of a far stronger
//! flat of another wheel at the same instant ([`echoes`]).

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::flat_map::{FlatMap, ImpactShape, AFTER_S, LEAD_S};
use super::spike::{RailFit, Spike, Window};
use super::trajectory::AxleTrajectory;

/// The landing is searched this far either side of the first history's peak, s.
pub const SEARCH_S: f64 = 0.0015;
/// A flat is reported where it lowers χ² by this much against none (5σ).
pub const FLAT_SIGNIFICANCE: f64 = 25.0;
/// The map's own standard uncertainty on a flat's length, m, added in quadrature to the
/// fit's of a wheel's impacts together: the reference wagon is not the wagon that passed (its bogie, its primary
/// suspension), and the grid is interpolated. On the demo's flat wagon under the Table 6
/// noise the map found 40 and 60 mm flats 1.7–3.8 mm off, beyond their noise's
/// 0.4–2.0 mm (`cargo test --test all wheel_force::on_the_flat_map`).
pub const MODEL_U_M: f64 = 0.002;

/// The flat a window's impact fits.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct FlatFit {
    /// The flat's length, m.
    pub length_m: f64,
    /// Its standard uncertainty from the noise and the fit's misfit, m (the map's own,
    /// [`MODEL_U_M`], common to a wheel's impacts, is not in it).
    pub length_u_m: f64,
    /// Δχ² of the flat against no flat.
    pub significance: f64,
    /// Whether the wheel's speed or load lay outside the map's grid.
    pub outside_map: bool,
    /// When the contact force peaked, s from the rows' first.
    pub landing_s: f64,
}

/// A landing and what echoes it last this long, s (the flat's unloading and the strike's
/// ringing): a wheel's window holds its neighbours' strain, and the other wheels' first
/// histories, which its fit takes off, do not take a landing off. (The bogie neighbour
/// of an 80 mm flat at 10 m/s showed a 24 mm flat 5 ms from it, at 1/450 of its
/// significance: `cargo bench --bench wheels`.)
pub const ECHO_S: f64 = 0.010;
/// ... and a flat this many times more significant makes the weaker one its echo.
pub const ECHO_RATIO: f64 = 10.0;

/// Which wheels' flats only echo a stronger flat of another wheel on the same rail: those
/// whose every landing is within [`ECHO_S`] of a landing [`ECHO_RATIO`] times as
/// significant, of a wheel `near` it then (`near(w, o, t)`: wheels w and o within the
/// pulse answers' reach of each other at time t). `flats[w]` holds wheel w's fitted
/// flats.
pub fn echoes(flats: &[Vec<FlatFit>], near: impl Fn(usize, usize, f64) -> bool) -> Vec<bool> {
    let stronger = |w: usize, f: &FlatFit| {
        flats.iter().enumerate().any(|(o, other)| {
            o != w
                && other.iter().any(|g| {
                    (g.landing_s - f.landing_s).abs() < ECHO_S
                        && g.significance > ECHO_RATIO * f.significance
                        && near(w, o, g.landing_s)
                })
        })
    };
    flats
        .iter()
        .enumerate()
        .map(|(w, own)| !own.is_empty() && own.iter().all(|f| stronger(w, f)))
        .collect()
}

/// One trial's residual and its baseline.
#[derive(Debug, Clone, Copy)]
struct Trial {
    rss: f64,
    t0: f64,
    base: Vector2<f64>,
}

/// What the search works on: a window's normal equations and its knots' geometry.
struct Search<'a> {
    w: &'a Window,
    /// Time of each knot from the window's first, s.
    times: Vec<f64>,
    /// The hat's half-width, s.
    half: f64,
    nf: f64,
    /// N·U and UᵀN·U for the baseline U = [1, t].
    nu: [Vec<f64>; 2],
    unu: Matrix2<f64>,
    ub: Vector2<f64>,
}

impl<'a> Search<'a> {
    fn new(w: &'a Window, times: Vec<f64>, half: f64, nf: f64) -> Search<'a> {
        let k = times.len();
        let u: [Vec<f64>; 2] = [vec![1.0; k], times.clone()];
        let nu = [mat_vec(w, &u[0]), mat_vec(w, &u[1])];
        let unu = Matrix2::new(
            dot(&u[0], &nu[0]),
            dot(&u[0], &nu[1]),
            dot(&u[1], &nu[0]),
            dot(&u[1], &nu[1]),
        );
        let b = w.rhs.as_slice();
        let ub = Vector2::new(dot(&u[0], b), dot(&u[1], b));
        Search {
            w,
            times,
            half,
            nf,
            nu,
            unu,
            ub,
        }
    }

    /// The knots of ΔQ landing at `t0` (s from the window's first knot), in N_f: each the
    /// hat-weighted mean of the shape over the knot's hat.
    fn knots(&self, shape: &ImpactShape, t0: f64) -> Vec<f64> {
        let step = 1.0 / shape.rate;
        let n = (self.half / step).round().max(1.0) as i64;
        self.times
            .iter()
            .map(|&t| {
                let (mut s, mut wsum) = (0.0, 0.0);
                for j in -n..=n {
                    let u = j as f64 * step;
                    let wt = 1.0 - (u / self.half).abs();
                    if wt > 0.0 {
                        s += wt * shape.at(t + u - t0);
                        wsum += wt;
                    }
                }
                s / (wsum * self.nf)
            })
            .collect()
    }

    /// The residual of knots `g` with the best baseline.
    fn trial(&self, g: &[f64], t0: f64) -> Trial {
        let b = self.w.rhs.as_slice();
        let ng = mat_vec(self.w, g);
        let r = self.w.yy - 2.0 * dot(g, b) + dot(g, &ng);
        // z = Uᵀ(b − N g)
        let z = Vector2::new(
            self.ub[0] - dot(&self.nu[0], g),
            self.ub[1] - dot(&self.nu[1], g),
        );
        let base = self
            .unu
            .cholesky()
            .map(|c| c.solve(&z))
            .unwrap_or_else(Vector2::zeros);
        Trial {
            rss: r - z.dot(&base),
            t0,
            base,
        }
    }

    /// The best landing time for `shape` within `around` ± [`SEARCH_S`], coarse to fine.
    fn best(&self, shape: &ImpactShape, around: f64) -> Trial {
        let step = 1.0 / shape.rate;
        let n = (SEARCH_S / step).round() as i64;
        let at = |j: i64| {
            let t0 = around + j as f64 * step;
            self.trial(&self.knots(shape, t0), t0)
        };
        let coarse = (-n..=n)
            .step_by(4)
            .map(|j| (j, at(j)))
            .min_by(|a, b| a.1.rss.total_cmp(&b.1.rss))
            .expect("a trial");
        (coarse.0 - 3..=coarse.0 + 3)
            .map(at)
            .min_by(|a, b| a.rss.total_cmp(&b.rss))
            .expect("a trial")
    }
}

fn mat_vec(w: &Window, x: &[f64]) -> Vec<f64> {
    (&w.n * nalgebra::DVector::from_column_slice(x))
        .as_slice()
        .to_vec()
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

impl RailFit<'_> {
    /// Axle `i`'s impact about row `peak` (static load `alpha`, in N_f) fitted by the flat
    /// map: the flat and the window's force through the chain, where a flat explains it.
    pub(super) fn flat(
        &self,
        i: usize,
        traj: &AxleTrajectory,
        peak: usize,
        alpha: f64,
        map: &FlatMap,
    ) -> Option<Spike> {
        let (rate, start) = (self.signals[0].rate, self.signals[0].start);
        let speed = traj.speed(start + peak as f64 / rate);
        if speed.is_nan() || speed <= 0.0 {
            return None;
        }
        let static_n = alpha * self.nf;
        let before = ((map.longest_m() / speed + LEAD_S + SEARCH_S) * rate).ceil() as usize;
        let after = ((AFTER_S + SEARCH_S) * rate).ceil() as usize;
        let w = self.window(i, traj, peak, before, after)?;
        let fine = self.fine as f64;
        let t_knot = |q: usize| q as f64 * fine / rate;
        let first = t_knot(w.qa);
        let times: Vec<f64> = (0..w.n.nrows()).map(|k| t_knot(w.qa + k) - first).collect();
        let search = Search::new(&w, times, fine / rate, self.nf);
        let around = peak as f64 / rate - first;
        let shape = |l: f64| map.shape(l, speed, static_n);
        let none = search.trial(&vec![0.0; search.times.len()], around);
        // The grid's lengths, then the best's neighbourhood by golden section.
        let mut lengths = vec![0.0];
        lengths.extend(map.spec.lengths_mm.iter().map(|mm| mm * 1e-3));
        let trials: Vec<Trial> = lengths
            .iter()
            .map(|&l| search.best(&shape(l), around))
            .collect();
        let k = (0..trials.len())
            .min_by(|&a, &b| trials[a].rss.total_cmp(&trials[b].rss))
            .expect("a length");
        let (lo, hi) = (
            lengths[k.saturating_sub(1)],
            lengths[(k + 1).min(lengths.len() - 1)],
        );
        let at = |l: f64| search.best(&shape(l), around);
        let (mut length, mut best) = golden(lo, hi, at);
        if trials[k].rss < best.rss {
            (length, best) = (lengths[k], trials[k]);
        }
        let sigma2 = self.noise_var.max(f64::MIN_POSITIVE);
        let significance = (none.rss - best.rss) / sigma2;
        if significance < FLAT_SIGNIFICANCE || length <= 0.0 {
            return None;
        }
        // L's uncertainty from the residual's curvature: rss ≈ rss* + ½·rss''·δ², and
        // Δχ² = Δrss/σ² = 1 at δ = √(2σ²/rss''); widened by the misfit. Where the profile
        // is not convex there (the landing's search is discrete), the grid's step.
        let longest = map.longest_m();
        let h = 2e-3_f64
            .min(0.5 * length)
            .min(0.5 * (longest - length).max(1e-4));
        let (rp, rm) = (at(length + h).rss, at(length - h).rss);
        let curv = (rp + rm - 2.0 * best.rss) / (h * h);
        let birge = (best.rss / (w.rows as f64 * sigma2)).max(1.0).sqrt();
        let step = (hi - lo).max(1e-3);
        let length_u_m = match (2.0 * sigma2 / curv).sqrt() * birge {
            u if curv > 0.0 && u.is_finite() => u.min(step),
            _ => step,
        };
        let sh = shape(length);
        let fit = FlatFit {
            length_m: length,
            length_u_m,
            significance,
            // A flat at the grid's longest may be longer: the map cannot tell.
            outside_map: sh.outside || length >= longest - 1e-4,
            landing_s: first + best.t0,
        };
        let (c, d) = (best.base[0], best.base[1]);
        let mut spike = self.seen(w.span.clone(), |b| {
            let t = b as f64 / rate - first;
            alpha + c + d * t + sh.at(t - best.t0) / self.nf
        });
        spike.flat = Some(fit);
        Some(spike)
    }
}

/// The minimum of `f`'s residual over [lo, hi] by golden section: (where, the trial).
fn golden(lo: f64, hi: f64, f: impl Fn(f64) -> Trial) -> (f64, Trial) {
    const R: f64 = 0.618_033_988_749_895;
    let (mut a, mut b) = (lo, hi);
    let (mut x1, mut x2) = (b - R * (b - a), a + R * (b - a));
    let (mut f1, mut f2) = (f(x1), f(x2));
    for _ in 0..14 {
        if f1.rss < f2.rss {
            (b, x2, f2) = (x2, x1, f1);
            x1 = b - R * (b - a);
            f1 = f(x1);
        } else {
            (a, x1, f1) = (x1, x2, f2);
            x2 = a + R * (b - a);
            f2 = f(x2);
        }
    }
    if f1.rss < f2.rss {
        (x1, f1)
    } else {
        (x2, f2)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fit(landing_s: f64, significance: f64) -> FlatFit {
        FlatFit {
            length_m: 0.03,
            length_u_m: 0.001,
            significance,
            outside_map: false,
            landing_s,
        }
    }

    #[test]
    fn a_faint_flat_at_a_strong_one_s_instant_is_its_echo_and_two_real_flats_are_not() {
        // The bogie neighbour of an 80 mm flat: 5 ms off, 1/450 of its significance.
        let strong = vec![fit(6.459, 15617.0), fit(6.170, 13353.0)];
        let echo = vec![fit(6.454, 34.3)];
        let near = |_: usize, _: usize, _: f64| true;
        let flats = [strong.clone(), echo.clone(), vec![]];
        assert_eq!(echoes(&flats, near), [false, true, false]);
        // Far from it (another bogie, beyond the answers' reach), the same flat is its own.
        assert_eq!(echoes(&flats, |_, _, _| false), [false, false, false]);
        // Two flats of like strength at one instant, or a faint one at another: both kept.
        let twin = vec![fit(6.455, 9000.0)];
        assert_eq!(echoes(&[strong.clone(), twin], near), [false, false]);
        let elsewhere = vec![fit(6.3, 34.3)];
        assert_eq!(echoes(&[strong.clone(), elsewhere], near), [false, false]);
        // A wheel with a real landing of its own besides the echo keeps its flat.
        let both = vec![fit(6.454, 34.3), fit(6.31, 40.0)];
        assert_eq!(echoes(&[strong, both], near), [false, false]);
    }
}
