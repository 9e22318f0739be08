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
//! misfit where it exceeds the noise, and the map's own ([`MODEL_U_M`]) added. The
//! landings tried are those the matched filter of [`super::flat_scan`] finds. A landing
//! counts where it explains its window by [`LANDING_SIGNIFICANCE`] over no flat; a flat
//! is reported where its strongest landing alone explains [`FLAT_SIGNIFICANCE`], or with
//! the strongest of its length a turn from it [`PAIR_SIGNIFICANCE`] ([`landings_of_a_flat`]),
//! and is not the echo of a far stronger flat of another wheel at the same instant
//! ([`echoes`]).

use nalgebra::{Matrix2, Vector2};
use serde::{Deserialize, Serialize};

use super::assembly::dot;
use super::flat_map::{FlatMap, ImpactShape, AFTER_S, LEAD_S};
use super::spike::{RailFit, Spike, Window};
use super::trajectory::AxleTrajectory;

/// The landing is searched this far either side of the scan's, s.
pub const SEARCH_S: f64 = 0.0015;
/// A length's landing is searched this many of the map's steps either side of its
/// neighbour length's (then walked on), and fully at every this many grid lengths.
const NEAR_STEPS: i64 = 3;
const FULL_EVERY: usize = 4;

/// A flat is reported where its landings together lower χ² by this much against none
/// (5σ)...
pub const FLAT_SIGNIFICANCE: f64 = 25.0;
/// ... each of them by at least this much (3σ)...
pub const LANDING_SIGNIFICANCE: f64 = 9.0;
/// ... and two a turn apart together by this much: each is the best of many places along
/// the zone the noise could have put it (on the campaign's round wheels at 30 m/s a
/// noise pair reached 26.9).
pub const PAIR_SIGNIFICANCE: f64 = 30.0;
/// The strain models agree to this share of a load's strain, taken row by row: the pulse
/// answers of a rolling constant load sum to the bank's elementary function within 0.78 %
/// of its peak (measured in the test
/// `wheel_force::the_pulse_answers_of_a_rolling_load_sum_to_its_elementary_function`).
pub const MODELS_AGREE: f64 = 0.0078;
/// A wheel's turn lies between these, m (wheels of 0.3–0.7 m radius).
pub const TURN_MIN_M: f64 = 1.9;
pub const TURN_MAX_M: f64 = 4.4;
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
    /// Whether the length lay at the grid's longest: the flat may be longer.
    pub at_map_end: bool,
    /// When the contact force peaked, s from the rows' first.
    pub landing_s: f64,
    /// How long the flat faced the rail before it struck, L/V, s.
    pub facing_s: f64,
}

impl FlatFit {
    /// How far from its peak a landing acts on the wheels beside it, s, taken either side
    /// (an echo's own fit may land before the strike as well as after it): the time the
    /// flat faces the rail, L/V (a long flat at low speed strikes more than once in it,
    /// and the fit may take any of those strikes), and the ringing after the strike that
    /// the map's cells keep ([`AFTER_S`]). A wheel's window holds its neighbours' strain,
    /// and the other wheels' first histories, which its fit takes off, do not take a
    /// landing off; the bogie couples them too. Noise-free, the bogie neighbour of a
    /// 60–100 mm flat at 10–30 m/s showed a 15–31 mm flat 10.1–12.7 ms after the flat's
    /// strike, and at 5 m/s behind 100 mm 26 ms after it (`railwim wheel-campaign
    /// --noise-free --flats 0,30,40,60,80,100 --speeds 5,10,15,20,25,30,35,40`); under the
    /// noise, an 80 mm flat's at 10 m/s a 24 mm one 5 ms from it. At 40 m/s the reach of
    /// a 100 mm flat (17.5 ms) is a quarter of a wheel's turn either side.
    pub fn echo_reach_s(&self) -> f64 {
        self.facing_s + AFTER_S
    }
}

/// A flat this many times more significant than a weaker one within its reach makes that
/// one its echo.
pub const ECHO_RATIO: f64 = 10.0;

/// Which wheels' flats only echo a stronger flat of another wheel on the same rail: those
/// whose strongest landing is within a landing's [`FlatFit::echo_reach_s`] of it, that
/// landing [`ECHO_RATIO`] times as significant and of a wheel `near` it then (`near(w,
/// o, t)`: wheels w and o within the pulse answers' reach of each other at time t).
/// `flats[w]` holds wheel w's fitted flats.
pub fn echoes(flats: &[Vec<FlatFit>], near: impl Fn(usize, usize, f64) -> bool) -> Vec<bool> {
    let stronger = |w: usize, f: &FlatFit| {
        flats.iter().enumerate().any(|(o, other)| {
            o != w
                && other.iter().any(|g| {
                    (g.landing_s - f.landing_s).abs() < g.echo_reach_s()
                        && g.significance > ECHO_RATIO * f.significance
                        && near(w, o, g.landing_s)
                })
        })
    };
    // A flat stands or falls with its strongest landing (alone, or with its partner a
    // turn away): where that one echoes, so does the flat.
    flats
        .iter()
        .enumerate()
        .map(|(w, own)| {
            own.iter()
                .max_by(|a, b| a.significance.total_cmp(&b.significance))
                .is_some_and(|f| stronger(w, f))
        })
        .collect()
}

/// Which of a wheel's fitted landings `fits` are its flat's (`travel(t)`: the wheel's
/// travel at the landing time t). The strongest, and those of its length (within 3σ) a
/// turn ([`TURN_MIN_M`]–[`TURN_MAX_M`]) from one of them: a flat strikes once a turn with
/// the same length; a rebound, an echo or the noise does not. They are a flat where the
/// strongest alone lowers χ² by [`FLAT_SIGNIFICANCE`], or the strongest and its strongest
/// partner a turn away together by [`PAIR_SIGNIFICANCE`]; otherwise none is.
pub fn landings_of_a_flat(fits: &[FlatFit], travel: impl Fn(f64) -> f64) -> Vec<bool> {
    let mut order: Vec<usize> = (0..fits.len()).collect();
    order.sort_by(|&a, &b| fits[b].significance.total_cmp(&fits[a].significance));
    let Some(&top) = order.first() else {
        return Vec::new();
    };
    let f = &fits[top];
    let agrees = |g: &FlatFit, h: &FlatFit| a_turn_on(f, g, h, &travel);
    let mut kept = vec![false; fits.len()];
    kept[top] = true;
    // The strongest first: each joins where it is a turn from one already in.
    for &k in &order[1..] {
        if (0..fits.len()).any(|m| kept[m] && agrees(&fits[k], &fits[m])) {
            kept[k] = true;
        }
    }
    let partner = order[1..].iter().find(|&&k| kept[k]);
    let shown = f.significance >= FLAT_SIGNIFICANCE
        || partner.is_some_and(|&k| f.significance + fits[k].significance >= PAIR_SIGNIFICANCE);
    if !shown {
        kept.iter_mut().for_each(|x| *x = false);
    }
    kept
}

/// Whether landing `g` lies a turn from landing `h` with the length of the flat's
/// strongest landing `f` (within 3σ): the same flat landing again.
pub fn a_turn_on(f: &FlatFit, g: &FlatFit, h: &FlatFit, travel: impl Fn(f64) -> f64) -> bool {
    let d = (travel(g.landing_s) - travel(h.landing_s)).abs();
    let u = (f.length_u_m.powi(2) + g.length_u_m.powi(2) + MODEL_U_M.powi(2)).sqrt();
    (TURN_MIN_M..=TURN_MAX_M).contains(&d) && (g.length_m - f.length_m).abs() <= 3.0 * u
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
    nf: f64,
    /// N·U and UᵀN·U for the baseline U = [1, t].
    nu: [Vec<f64>; 2],
    unu: Matrix2<f64>,
    ub: Vector2<f64>,
}

impl<'a> Search<'a> {
    fn new(w: &'a Window, times: Vec<f64>, nf: f64) -> Search<'a> {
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
            nf,
            nu,
            unu,
            ub,
        }
    }

    /// The knots of ΔQ landing at `t0` (s from the window's first knot), in N_f: each the
    /// hat-weighted mean of the shape over the knot's hat.
    fn knots(&self, shape: &Hatted, t0: f64) -> Vec<f64> {
        self.times
            .iter()
            .map(|&t| shape.0.at(t - t0) / self.nf)
            .collect()
    }

    /// The trial of `shape` landing at `t0`.
    fn landing_at(&self, shape: &Hatted, t0: f64) -> Trial {
        self.trial(&self.knots(shape, t0), t0)
    }

    /// The residual of knots `g` with the best baseline, over the knots where g is not
    /// zero (an impact's span, a part of the window's).
    fn trial(&self, g: &[f64], t0: f64) -> Trial {
        let a = g.iter().position(|&v| v != 0.0).unwrap_or(0);
        let e = g.iter().rposition(|&v| v != 0.0).map_or(a, |k| k + 1);
        let gs = &g[a..e];
        let b = &self.w.rhs.as_slice()[a..e];
        // gᵀN·g, N symmetric: each of its columns' part against g.
        let n = &self.w.n;
        let gng: f64 = (a..e)
            .zip(gs)
            .map(|(c, &gc)| gc * dot(&n.column(c).as_slice()[a..e], gs))
            .sum();
        let r = self.w.yy - 2.0 * dot(gs, b) + gng;
        // z = Uᵀ(b − N g)
        let z = Vector2::new(
            self.ub[0] - dot(&self.nu[0][a..e], gs),
            self.ub[1] - dot(&self.nu[1][a..e], gs),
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

    /// The best landing time for `shape` near `from`, within `around` ± [`SEARCH_S`]: the
    /// least of the steps within [`NEAR_STEPS`] of it, walked on while the edge is least.
    fn near(&self, shape: &Hatted, from: f64, around: f64) -> Trial {
        let step = 1.0 / shape.0.rate;
        let n = (SEARCH_S / step).round() as i64;
        let at = |j: i64| self.landing_at(shape, around + j as f64 * step);
        let j0 = (((from - around) / step).round() as i64).clamp(-n, n);
        let (mut lo, mut hi) = ((j0 - NEAR_STEPS).max(-n), (j0 + NEAR_STEPS).min(n));
        let mut tried: Vec<(i64, Trial)> = (lo..=hi).map(|j| (j, at(j))).collect();
        loop {
            let (j, _) = *tried
                .iter()
                .min_by(|a, b| a.1.rss.total_cmp(&b.1.rss))
                .expect("a trial");
            if j == lo && lo > -n {
                lo -= 1;
                tried.push((lo, at(lo)));
            } else if j == hi && hi < n {
                hi += 1;
                tried.push((hi, at(hi)));
            } else {
                let best = tried.iter().find(|t| t.0 == j).expect("the least");
                return best.1;
            }
        }
    }

    /// The best landing time for `shape` within `around` ± [`SEARCH_S`], coarse to fine.
    fn best(&self, shape: &Hatted, around: f64) -> Trial {
        let step = 1.0 / shape.0.rate;
        let n = (SEARCH_S / step).round() as i64;
        let at = |j: i64| self.landing_at(shape, around + j as f64 * step);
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

/// An impact's shape meaned under a knot's hat at every sample: `Hatted(h).at(t)` is
/// [`hat_mean`] at t, at one interpolation instead of one a sample under the hat. Both
/// are linear between the samples, so they agree everywhere but within a hat of the
/// shape's ends, where [`ImpactShape::at`] steps to 0 (by at most a hat's weight times
/// the end sample); on the map's own grid, as the knots of a 10 kHz site fall, exactly.
struct Hatted(ImpactShape);

impl Hatted {
    /// `shape` under hats of half-width `half` s, over its samples and the hat's reach
    /// beyond them.
    ///
    /// On the samples themselves, [`hat_mean`]'s sum is a convolution with the hat's
    /// weights, made here once rather than by an interpolation for every tap. Where a tap
    /// falls exactly on the shape's first or last sample, the convolution decides in
    /// whole samples which side it is on; `hat_mean` decides by a float position that
    /// can fall a rounding short.
    fn new(shape: &ImpactShape, half: f64) -> Hatted {
        let step = 1.0 / shape.rate;
        let (weights, wsum) = hat_weights(step, half);
        let n = weights.len() / 2;
        let before = shape.before + n;
        // ImpactShape::at is 0 from the last sample on.
        let src = &shape.dq[..shape.dq.len().saturating_sub(1)];
        let dq = (0..shape.dq.len() + 2 * n)
            .map(|k| {
                // Output k is centred on sample k − n: tap j (of 0..=2n) reads sample
                // k − 2n + j, for those within the shape.
                let (j0, j1) = (
                    (2 * n).saturating_sub(k),
                    (src.len() + 2 * n).saturating_sub(k),
                );
                let s: f64 = (j0..j1.min(2 * n + 1))
                    .map(|j| weights[j] * src[k + j - 2 * n])
                    .sum();
                s / wsum
            })
            .collect();
        Hatted(ImpactShape {
            rate: shape.rate,
            before,
            dq,
            outside: shape.outside,
        })
    }
}

/// The mean of `shape` (N) under a hat of half-width `half` s centred `t` s from its peak.
pub(super) fn hat_mean(shape: &ImpactShape, t: f64, half: f64) -> f64 {
    let step = 1.0 / shape.rate;
    let (weights, wsum) = hat_weights(step, half);
    let n = (weights.len() / 2) as f64;
    let s: f64 = weights
        .iter()
        .enumerate()
        .map(|(j, wt)| wt * shape.at(t + (j as f64 - n) * step))
        .sum();
    s / wsum
}

/// The hat's weights (half-width `half` s) at the samples `step` s apart under it, from
/// −n to n steps (those past its feet 0), and their sum.
fn hat_weights(step: f64, half: f64) -> (Vec<f64>, f64) {
    let n = (half / step).round().max(1.0) as i64;
    let weights: Vec<f64> = (-n..=n)
        .map(|j| (1.0 - (j as f64 * step / half).abs()).max(0.0))
        .collect();
    let wsum = weights.iter().sum();
    (weights, wsum)
}

fn mat_vec(w: &Window, x: &[f64]) -> Vec<f64> {
    (&w.n * nalgebra::DVector::from_column_slice(x))
        .as_slice()
        .to_vec()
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
        let taken = (super::spike::WINDOW_REACH_M, super::spike::WINDOW_ANSWER_S);
        let w = self.window(i, traj, peak, (before, after), taken)?;
        let fine = self.fine as f64;
        let t_knot = |q: usize| q as f64 * fine / rate;
        let first = t_knot(w.qa);
        let times: Vec<f64> = (0..w.n.nrows()).map(|k| t_knot(w.qa + k) - first).collect();
        let search = Search::new(&w, times, self.nf);
        let around = peak as f64 / rate - first;
        let shape = |l: f64| map.shape(l, speed, static_n);
        let hatted = |l: f64| Hatted::new(&shape(l), fine / rate);
        let none = search.trial(&vec![0.0; search.times.len()], around);
        // The grid's lengths, then the best's neighbourhood by golden section.
        let mut lengths = vec![0.0];
        lengths.extend(map.spec.lengths_mm.iter().map(|mm| mm * 1e-3));
        // The landing hardly moves with the length (the shapes are aligned at their
        // peaks): searched fully at every few lengths, near the last one's between.
        let mut trials: Vec<Trial> = Vec::with_capacity(lengths.len());
        for (k, &l) in lengths.iter().enumerate() {
            let t = match trials.last() {
                // Not from no flat's: every landing fits it alike.
                Some(last) if k % FULL_EVERY != 0 && k > 1 => {
                    search.near(&hatted(l), last.t0, around)
                }
                _ => search.best(&hatted(l), around),
            };
            trials.push(t);
        }
        let k = (0..trials.len())
            .min_by(|&a, &b| trials[a].rss.total_cmp(&trials[b].rss))
            .expect("a length");
        let (lo, hi) = (
            lengths[k.saturating_sub(1)],
            lengths[(k + 1).min(lengths.len() - 1)],
        );
        let from = trials[k].t0;
        let at = |l: f64| search.near(&hatted(l), from, around);
        let (mut length, mut best) = golden(lo, hi, at);
        if trials[k].rss < best.rss {
            (length, best) = (lengths[k], trials[k]);
        }
        let sigma2 = self.noise_var.max(f64::MIN_POSITIVE);
        let significance = (none.rss - best.rss) / sigma2;
        // The strain the flat explains must exceed what the strain models' own
        // disagreement can leave: on a noise-free pass that misfit is all there is, and a
        // few mm of flat that take a part of it are no flat. (UᵀN·U's first entry is the
        // strain energy of a unit constant force on the window's knots.)
        let floor = MODELS_AGREE.powi(2) * alpha * alpha * search.unu[(0, 0)];
        // Too faint for the noise, within the models' misfit, or shorter than the grid's
        // shortest (below what the map resolves): no flat.
        if significance < LANDING_SIGNIFICANCE
            || none.rss - best.rss < floor
            || length <= 0.0
            || length < map.shortest_m()
        {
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
            outside_map: sh.outside,
            // A flat at the grid's longest may be longer: the map cannot tell.
            at_map_end: length >= longest - 1e-4,
            landing_s: first + best.t0,
            facing_s: length / speed,
        };
        let (c, d) = (best.base[0], best.base[1]);
        let seen = self.seen(w.span.clone(), |b| {
            let t = b as f64 / rate - first;
            alpha + c + d * t + sh.period_mean(t - best.t0, 1.0 / rate) / self.nf
        });
        // The same force on the window's knots, as the trial fitted it; its strain beside
        // it is taken on the whole answers (the points beyond the fit's cut see it too).
        let gamma = search
            .knots(&Hatted::new(&sh, fine / rate), best.t0)
            .iter()
            .zip(&search.times)
            .map(|(g, t)| g + c + d * t)
            .collect();
        Some(seen.spike(peak, Some(fit), w.strike(i, gamma, super::spike::WHOLE)))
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
            at_map_end: false,
            landing_s,
            facing_s: 0.0015,
        }
    }

    fn landing(landing_s: f64, significance: f64, length_mm: f64) -> FlatFit {
        FlatFit {
            length_m: length_mm * 1e-3,
            length_u_m: 0.002,
            ..fit(landing_s, significance)
        }
    }

    #[test]
    fn a_shape_hatted_once_is_its_hat_mean_at_every_sample() {
        // A strike's form: a dip, then a peak, at 20 kHz, under hats of 0.2 ms (4 taps a
        // side) and of 0.23 ms (the site's knots off the map's grid).
        let dq: Vec<f64> = (0..200)
            .map(|k| {
                let t = (k as f64 - 60.0) / 20.0;
                5e4 * (-t * t).exp() - 2e4 * (-(t + 2.0).powi(2)).exp() + 3e3
            })
            .collect();
        let shape = ImpactShape {
            rate: 20_000.0,
            before: 60,
            dq,
            outside: false,
        };
        for half in [2e-4, 2.3e-4] {
            let h = Hatted::new(&shape, half);
            let n = h.0.before - shape.before;
            let worst = (0..h.0.dq.len())
                .map(|k| {
                    let t = (k as f64 - h.0.before as f64) / shape.rate;
                    (h.0.dq[k] - hat_mean(&shape, t, half)).abs()
                })
                .fold(0.0, f64::max);
            assert_eq!(h.0.dq.len(), shape.dq.len() + 2 * n);
            assert!(worst < 1e-9, "half {half}: {worst} N");
        }
    }

    #[test]
    fn two_faint_landings_a_turn_apart_of_one_length_are_a_flat_and_noise_is_not() {
        // At 20 m/s: 0.1445 s is a 2.89 m turn of a 0.46 m wheel.
        let travel = |t: f64| 20.0 * t;
        let (a, b) = (landing(2.0, 16.5, 30.0), landing(2.1445, 14.0, 32.0));
        assert_eq!(landings_of_a_flat(&[a, b], travel), [true, true]);
        // Either alone is not enough, nor the two 1 m apart, nor of lengths 20 mm apart.
        assert_eq!(landings_of_a_flat(&[a], travel), [false]);
        let near = landing(2.05, 14.0, 32.0);
        assert_eq!(landings_of_a_flat(&[a, near], travel), [false, false]);
        let longer = landing(2.1445, 14.0, 52.0);
        assert_eq!(landings_of_a_flat(&[a, longer], travel), [false, false]);
        // Together short of the pair's threshold: none.
        let faint = landing(2.1445, 12.0, 30.0);
        assert_eq!(landings_of_a_flat(&[a, faint], travel), [false, false]);
        // A landing of 5σ alone is a flat. Its rebound 0.2 m on, however strong, and a
        // faint fit 1 m off are not its landings; a third a turn from its partner is.
        let strong = landing(2.0, 4000.0, 60.0);
        let rebound = landing(2.01, 1500.0, 45.0);
        let next = landing(2.1445, 3000.0, 61.0);
        let third = landing(2.289, 2500.0, 59.0);
        let faint_near = landing(2.05, 12.0, 60.0);
        assert_eq!(
            landings_of_a_flat(&[rebound, strong, faint_near, third, next], travel),
            [false, true, false, true, true]
        );
        assert_eq!(
            landings_of_a_flat(&[strong, rebound], travel),
            [true, false]
        );
        assert!(landings_of_a_flat(&[], travel).is_empty());
    }

    #[test]
    fn a_faint_flat_at_a_strong_one_s_instant_is_its_echo_and_two_real_flats_are_not() {
        // The bogie neighbour of an 80 mm flat: 5 ms off, 1/450 of its significance.
        let strong = vec![fit(6.459, 15617.0), fit(6.170, 13353.0)];
        let echo = vec![fit(6.454, 34.3)];
        let near = |_: usize, _: usize, _: f64| true;
        let flats = [strong.clone(), echo.clone(), vec![]];
        assert_eq!(echoes(&flats, near), [false, true, false]);
        // The strike acts for its flat's L/V and the map's ringing after it (here 1.5 ms
        // and 15 ms): a landing 12 ms on echoes it, one 20 ms on does not.
        let late = vec![fit(6.471, 34.3)];
        assert_eq!(echoes(&[strong.clone(), late], near), [false, true]);
        let later = vec![fit(6.479, 34.3)];
        assert_eq!(
            echoes(&[strong.clone(), later.clone()], near),
            [false, false]
        );
        // Before the strike as well: 12 ms before it is in reach.
        let early = vec![fit(6.447, 34.3)];
        assert_eq!(echoes(&[strong.clone(), early], near), [false, true]);
        // A long flat at low speed faces the rail for long: 100 mm at 5 m/s reaches
        // 20 + 15 ms, and the neighbour's strike 26 ms after it is its echo.
        let slow = |f: FlatFit| FlatFit {
            facing_s: 0.02,
            ..f
        };
        let long: Vec<FlatFit> = strong.iter().copied().map(slow).collect();
        let after = vec![fit(6.485, 34.3)];
        assert_eq!(echoes(&[long, after.clone()], near), [false, true]);
        assert_eq!(echoes(&[strong.clone(), after], near), [false, false]);
        // Far from it (another bogie, beyond the answers' reach), the same flat is its own.
        assert_eq!(echoes(&flats, |_, _, _| false), [false, false, false]);
        // Two flats of like strength at one instant, or a faint one at another: both kept.
        let twin = vec![fit(6.455, 9000.0)];
        assert_eq!(echoes(&[strong.clone(), twin], near), [false, false]);
        let elsewhere = vec![fit(6.3, 34.3)];
        assert_eq!(echoes(&[strong.clone(), elsewhere], near), [false, false]);
        // A wheel whose strongest landing is its own keeps its flat; one whose strongest
        // echoes loses it, whatever fainter landing it has elsewhere.
        let both = vec![fit(6.454, 34.3), fit(6.31, 40.0)];
        assert_eq!(echoes(&[strong.clone(), both], near), [false, false]);
        let partnered = vec![fit(6.454, 34.3), fit(6.31, 12.0)];
        assert_eq!(echoes(&[strong, partnered], near), [false, true]);
    }
}
