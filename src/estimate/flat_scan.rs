//! Where along its zone a wheel's flat may have landed (#17): the matched filter of the
//! flat map's impact over the first fit's misfit.
//!
//! A flat strikes once a turn wherever it then faces the rail. A small one at speed does
//! not stand out of the first history, whose smoothing the whole rail's noise sets, but
//! its strain does stand out of what the first fit leaves, r. For a trial impact g (the
//! map's ΔQ of a flat of each of [`SCAN_LENGTHS_M`] at the wheel's speed and static load,
//! on the fine knots of [`super::spike`]) landing at knot k, the least-squares
//! amplitude's gain in χ² is
//!
//!   z(k) = (gₖᵀ·Aᵀr)² / (σ²·‖A·gₖ‖²),
//!
//! with A the track's answers to the wheel's force hats ([`super::pulse`]). Aᵀr, the
//! misfit projected onto each knot's answers, is made once along the zone, so gₖᵀAᵀr is a
//! correlation over the knots. ‖A·gₖ‖², the trial's strain energy, is the sum of each
//! point's, which peaks as the strike passes over the point and falls off near
//! exponentially either side (to half within about 0.15 m); each point's is made where
//! the landing stands a multiple of [`ENERGY_STEP_M`] from it and is monotone cubic in
//! its logarithm between ([`EnergyCurve`]). Against the energy made at every knot, on the
//! demo's flat wagon at 15 m/s (24 wheels, 76,928 landings) that is within 6.6 % (RMS
//! 2.1 %); made every 0.1 m of the travel and linear between, as before, it was within
//! 11.0 % (RMS 4.1 %), the points' peaks cut. Where the larger
//! of the trials' z peaks above [`SCAN_FLOOR`], the map's full fit ([`super::flat`]) is
//! tried, and where one landing is found, at the filter's best peaks a wheel's turn from
//! it too, however faint.
//! Where the first fit has followed part of a strike (a rail whose other flats let the
//! discrepancy principle smooth less), less of it is left to find: on the flat test's
//! train a 30 mm flat's landing had z 4.8. Taking the wheel's own first fit back into r,
//! with a baseline, raised it to 20.6 but gave two of 1008 round wheels a flat of noise
//! (`railwim wheel-campaign --flats 0 --seeds 1,…,7`) and cost three times as much; not kept.

use super::assembly::{blend_dot, dot};
use super::flat::{hat_mean, SEARCH_S, TURN_MAX_M, TURN_MIN_M};
use super::flat_map::FlatMap;
use super::spike::{Answers, RailFit};
use super::trajectory::AxleTrajectory;

/// The trial flats' lengths, m: the shortest flat the station must find (30 mm), and one
/// twice as long. A longer flat's impact is larger and still matches the first at low
/// speed, but at 40 m/s on an empty wagon a 60 mm flat's dip and strike differ in form
/// from a 30 mm one's: its landing's z was 6.9 on the 30 mm trial (under the floor, the
/// flat missed) and 8.2 on its own, where the map's fit there gave Δχ² 20.
pub const SCAN_LENGTHS_M: [f64; 2] = [0.03, 0.06];
/// Each point's share of a trial's strain energy is made where the landing stands a
/// multiple of this from the point, m ([`EnergyCurve`] between). 0.1 m gave 6.4 % at worst
/// (RMS 1.6 %) and 0.2 m 10.1 % (RMS 3.3 %) on the wagon of the module's figure.
pub const ENERGY_STEP_M: f64 = 0.15;
/// A landing is tried where the matched filter's gain in χ² reaches this.
pub const SCAN_FLOOR: f64 = 8.0;
/// A landing's next turn is tried at this many of the filter's peaks there.
pub const TURN_TRIES: usize = 4;
/// At most this many landings are tried per wheel, the strongest first.
pub const MAX_LANDINGS: usize = 4;
/// The scan takes each answer this far from its point, m, and this long, s: they hold
/// 97 % and 99 % of its energy at the wheel-condition site (the rail's bending answer
/// decays within a bay; 1.5 kHz rings out within a few ms).
pub const SCAN_REACH_M: f64 = 1.5;
pub const SCAN_ANSWER_S: f64 = 0.008;
const SCAN_TAKEN: (f64, f64) = (SCAN_REACH_M, SCAN_ANSWER_S);

/// A wheel's matched filter along its zone.
pub(super) struct Scan {
    /// z at each landing knot, the first at row `first_row`, knots `fine` rows apart.
    z: Vec<f64>,
    first_row: usize,
    fine: usize,
    /// Two landings are tried at least this many knots apart (the landing's search).
    apart: usize,
}

impl Scan {
    /// The rows where z peaks at [`SCAN_FLOOR`] or more, the strongest first, at most
    /// [`MAX_LANDINGS`].
    pub fn landings(&self) -> Vec<usize> {
        self.strongest(|j| self.z[j] >= SCAN_FLOOR, MAX_LANDINGS)
    }

    /// The rows of the [`TURN_TRIES`] highest peaks of z a wheel's turn
    /// ([`TURN_MIN_M`]–[`TURN_MAX_M`] of `travel(row)`) from row `from`, however low:
    /// where a flat that landed at `from` may land again.
    pub fn a_turn_from(&self, from: usize, travel: impl Fn(usize) -> f64) -> Vec<usize> {
        let x = travel(from);
        let turned =
            |j: usize| (TURN_MIN_M..=TURN_MAX_M).contains(&(travel(self.row(j)) - x).abs());
        self.strongest(|j| self.z[j] > 0.0 && turned(j), TURN_TRIES)
    }

    /// The rows of the `most` highest peaks of z where `keep`, at least `apart` apart.
    fn strongest(&self, keep: impl Fn(usize) -> bool, most: usize) -> Vec<usize> {
        let z = &self.z;
        let mut peaks: Vec<usize> = (1..z.len().saturating_sub(1))
            .filter(|&j| z[j] >= z[j - 1] && z[j] >= z[j + 1] && keep(j))
            .collect();
        peaks.sort_by(|&a, &b| z[b].total_cmp(&z[a]));
        let mut taken: Vec<usize> = Vec::new();
        for j in peaks {
            if taken.len() == most {
                break;
            }
            if taken.iter().all(|&t| t.abs_diff(j) >= self.apart) {
                taken.push(j);
            }
        }
        taken.into_iter().map(|j| self.row(j)).collect()
    }

    fn row(&self, j: usize) -> usize {
        self.first_row + j * self.fine
    }
}

impl RailFit<'_> {
    /// The matched filter of the wheel on `traj` (static load `alpha`, in N_f) for a flat
    /// landing with its peak within rows `zone` (of the first point). None where the zone
    /// is empty or the wheel has no speed.
    pub(super) fn scan(
        &self,
        traj: &AxleTrajectory,
        zone: std::ops::Range<usize>,
        alpha: f64,
        map: &FlatMap,
    ) -> Option<Scan> {
        let (rate, start, fine) = (self.signals[0].rate, self.signals[0].start, self.fine);
        let h = fine as f64 / rate;
        let speed = traj.speed(start + 0.5 * (zone.start + zone.end) as f64 / rate);
        if zone.is_empty() || speed.is_nan() || speed <= 0.0 || self.noise_var <= 0.0 {
            return None;
        }
        // The trials' knots, and the landing knots that every trial's span fits in.
        let trials: Vec<(usize, Vec<f64>)> = SCAN_LENGTHS_M
            .iter()
            .map(|&l| {
                let shape = map.shape(l, speed, alpha * self.nf);
                let lead = (shape.before as f64 / shape.rate / h).ceil() as usize;
                let tail =
                    ((shape.dq.len() - shape.before) as f64 / shape.rate / h).ceil() as usize;
                let g: Vec<f64> = (0..=lead + tail)
                    .map(|j| hat_mean(&shape, (j as f64 - lead as f64) * h, h) / self.nf)
                    .collect();
                (lead, g)
            })
            .collect();
        let lead = trials.iter().map(|t| t.0).max().unwrap_or(0);
        let tail = trials
            .iter()
            .map(|(l, g)| g.len() - 1 - l)
            .max()
            .unwrap_or(0);
        // Landing knots from the shortest lead's first (a trial is scored from its own).
        let least = trials.iter().map(|t| t.0).min().unwrap_or(0);
        let (ka, kb) = ((zone.start / fine).max(least + 1), zone.end / fine);
        if ka >= kb {
            return None;
        }
        let q0 = ka.saturating_sub(lead).max(1);
        let knots = q0..kb + tail + 1;
        // Each knot's offset from each point, m, alike for every trial.
        let offsets: Vec<Vec<f64>> = self
            .signals
            .iter()
            .map(|s| {
                let offset = |q: usize| {
                    self.dir * traj.past(s.position, s.start + (q * self.fine) as f64 / s.rate)
                };
                knots.clone().map(offset).collect()
            })
            .collect();
        // Each trial's landing knots where its strain energy is made, at each point.
        let made: Vec<Vec<Vec<Made>>> = trials
            .iter()
            .map(|(l, g)| {
                let landings = (ka.max(l + q0))..kb;
                offsets
                    .iter()
                    .map(|o| energy_knots(o, q0, landings.clone(), *l, g.len()))
                    .collect()
            })
            .collect();
        let (projected, energy) = self.scan_sums(traj, knots, &trials, &made);
        // Each trial's z, the largest taken at every landing knot.
        let mut z = vec![0.0_f64; kb - ka];
        for (((l, g), made), energy) in trials.iter().zip(&made).zip(&energy) {
            let energies: Vec<EnergyCurve> = made
                .iter()
                .zip(energy)
                .map(|(m, e)| {
                    let made: Vec<(usize, f64)> =
                        m.iter().map(|m| m.knot).zip(e.iter().copied()).collect();
                    EnergyCurve::new(&made)
                })
                .collect();
            // The energy is wanted only where the trial's amplitude is positive.
            let (ks, cs): (Vec<usize>, Vec<f64>) = (ka.max(l + q0)..kb)
                .map(|k| (k, dot(g, &projected[k - l - q0..])))
                .filter(|&(_, c)| c > 0.0)
                .unzip();
            let mut e = vec![0.0; ks.len()];
            for curve in &energies {
                curve.add_at(&ks, &mut e);
            }
            for ((k, c), e) in ks.iter().zip(cs).zip(e) {
                if e > 0.0 {
                    let zk = &mut z[k - ka];
                    *zk = (*zk).max(c * c / (self.noise_var * e));
                }
            }
        }
        Some(Scan {
            z,
            first_row: ka * fine,
            fine,
            apart: ((2.0 * SEARCH_S / h).ceil() as usize).max(1),
        })
    }

    /// Over knots `knots`: the misfit projected onto each knot's answers at every point,
    /// (Aᵀr)_q, summed in the points' order; and for each trial `(lead, g)` and point,
    /// ‖A·g‖², the strain energy there of its knots landing at each of the point's `made`
    /// (the first of them at the landing less the lead). The answers are blended where
    /// used, as the refits blend them, with no buffer of every knot's (1.1 MB a point).
    fn scan_sums(
        &self,
        traj: &AxleTrajectory,
        knots: std::ops::Range<usize>,
        trials: &[(usize, Vec<f64>)],
        made: &[Vec<Vec<Made>>],
    ) -> (Vec<f64>, Vec<Vec<Vec<f64>>>) {
        let (fine, len) = (self.fine, self.rows_of(SCAN_ANSWER_S));
        let q0 = knots.start;
        let mut projected = vec![0.0; knots.len()];
        let mut energy: Vec<Vec<Vec<f64>>> = made
            .iter()
            .map(|t| t.iter().map(|m| vec![0.0; m.len()]).collect())
            .collect();
        let mut strain = Vec::new();
        let last = knots.end.saturating_sub(1);
        for (p, s) in self.signals.iter().enumerate() {
            let answers = self.knot_answers(s, traj, q0..=last, SCAN_TAKEN);
            let r = &self.misfit[p];
            for (j, q) in knots.clone().enumerate() {
                let Some((x, z, w)) = answers[j] else {
                    continue;
                };
                // Knot q's hat starts a knot before it: row (q − 1)·fine.
                let s0 = (q - 1) * fine;
                let rows = r.len().saturating_sub(s0).min(len);
                if rows == 0 {
                    continue;
                }
                // Blended as the refits blend them: (1 − w)·x + w·z.
                projected[j] += blend_dot(&x[..rows], &z[..rows], w, &r[s0..s0 + rows]);
            }
            for (((l, g), made), energy) in trials.iter().zip(made).zip(energy.iter_mut()) {
                for (m, e) in made[p].iter().zip(energy[p].iter_mut()) {
                    if m.unreached {
                        continue;
                    }
                    *e = self.trial_energy(g, &answers[m.knot - l - q0..], &mut strain);
                }
            }
        }
        (projected, energy)
    }
}

impl RailFit<'_> {
    /// Σ s², the strain energy at a point of trial `g` on the knots whose answers are
    /// `answers` (its first knot's the first), `strain` a buffer.
    fn trial_energy(&self, g: &[f64], answers: &[Option<Answers>], strain: &mut Vec<f64>) -> f64 {
        let fine = self.fine;
        strain.clear();
        strain.resize((g.len() + 1) * fine + self.rows_of(SCAN_ANSWER_S), 0.0);
        for (j, (&gj, answer)) in g.iter().zip(answers).enumerate() {
            // The map's shapes start with knots of nought before the strike's dip.
            let (Some((x, z, w)), false) = (answer, gj == 0.0) else {
                continue;
            };
            for (s, (x, z)) in strain[j * fine..].iter_mut().zip(x.iter().zip(z.iter())) {
                *s += gj * ((1.0 - w) * x + w * z);
            }
        }
        dot(strain, strain)
    }
}

/// A landing knot where a trial's strain energy at a point is made, or where it is known
/// to be nought (none of the trial's knots reaches the point).
#[derive(Debug, Clone, Copy)]
struct Made {
    knot: usize,
    unreached: bool,
}

/// The landing knots among `landings` at which a trial of `span` knots, its landing the
/// `lead`-th, has its strain energy made at a point, `offset[q − q0]` knot q's offset
/// from it: the knot nearest each multiple of [`ENERGY_STEP_M`] of the landing's offset,
/// the first and last whose trial reaches it ([`SCAN_REACH_M`]), and beyond those, the
/// knots whose trial no longer does.
fn energy_knots(
    offset: &[f64],
    q0: usize,
    landings: std::ops::Range<usize>,
    lead: usize,
    span: usize,
) -> Vec<Made> {
    // The knots that reach the point, a run (the offset moves one way).
    let Some(a) = offset.iter().position(|o| o.abs() <= SCAN_REACH_M) else {
        return Vec::new();
    };
    let b = a + offset[a..]
        .iter()
        .take_while(|o| o.abs() <= SCAN_REACH_M)
        .count()
        - 1;
    let (qa, qb) = (q0 + a, q0 + b);
    // Landings whose trial (knots landing − lead to landing − lead + span − 1) meets them.
    let lo = landings.start.max((qa + lead + 1).saturating_sub(span));
    let hi = (landings.end.saturating_sub(1)).min(qb + lead);
    if lo > hi {
        return Vec::new();
    }
    let mut out: Vec<Made> = Vec::new();
    let made = |knot| Made {
        knot,
        unreached: false,
    };
    if lo > landings.start {
        out.push(Made {
            knot: lo - 1,
            unreached: true,
        });
    }
    out.push(made(lo));
    // The knot nearest each multiple of the step (the offsets move one way).
    let mut best: Option<(i64, usize, f64)> = None;
    for k in lo + 1..hi {
        let o = offset[k - q0] / ENERGY_STEP_M;
        let (m, d) = (o.round() as i64, (o - o.round()).abs());
        match best {
            Some((bm, _, bd)) if bm == m => {
                if d < bd {
                    best = Some((m, k, d));
                }
            }
            _ => {
                if let Some((_, bk, _)) = best {
                    out.push(made(bk));
                }
                best = Some((m, k, d));
            }
        }
    }
    if let Some((_, bk, _)) = best {
        out.push(made(bk));
    }
    if hi > lo {
        out.push(made(hi));
    }
    if hi + 1 < landings.end {
        out.push(Made {
            knot: hi + 1,
            unreached: true,
        });
    }
    out
}

/// A point's strain energy along a trial's landing knots, from its values where made:
/// monotone cubic (Fritsch–Butland slopes) in its logarithm between them, as it falls off near
/// exponentially either side of its peak; linear to nought where the trial no longer
/// reaches the point; nought beyond.
struct EnergyCurve {
    /// Made knots, their energies, ln e (None where e is nought) and its slopes there.
    knots: Vec<f64>,
    energy: Vec<f64>,
    ln: Vec<Option<f64>>,
    slope: Vec<f64>,
}

impl EnergyCurve {
    fn new(made: &[(usize, f64)]) -> EnergyCurve {
        let knots: Vec<f64> = made.iter().map(|m| m.0 as f64).collect();
        let energy: Vec<f64> = made.iter().map(|m| m.1).collect();
        let n = knots.len();
        let ln: Vec<Option<f64>> = energy.iter().map(|&e| (e > 0.0).then(|| e.ln())).collect();
        // The secants of ln e, None where either end is nought.
        let secant: Vec<Option<f64>> = (0..n.saturating_sub(1))
            .map(|i| Some((ln[i + 1]? - ln[i]?) / (knots[i + 1] - knots[i])))
            .collect();
        let slope = (0..n)
            .map(|i| {
                let before = i.checked_sub(1).and_then(|j| secant[j]);
                let after = secant.get(i).copied().flatten();
                match (before, after) {
                    _ if ln[i].is_none() => f64::NAN,
                    (Some(a), Some(b)) if a * b <= 0.0 => 0.0,
                    (Some(a), Some(b)) => {
                        // Weighted harmonic mean of the secants (Fritsch–Butland).
                        let (h0, h1) = (knots[i] - knots[i - 1], knots[i + 1] - knots[i]);
                        let (w1, w2) = (2.0 * h1 + h0, h1 + 2.0 * h0);
                        (w1 + w2) / (w1 / a + w2 / b)
                    }
                    (Some(a), None) | (None, Some(a)) => a,
                    (None, None) => 0.0,
                }
            })
            .collect();
        EnergyCurve {
            knots,
            energy,
            ln,
            slope,
        }
    }

    /// The energy at landing knot `k`.
    #[cfg(test)]
    fn at(&self, k: usize) -> f64 {
        let x = k as f64;
        self.in_segment(self.knots.partition_point(|&q| q <= x), x)
    }

    /// Adds the energy at each of the ascending landing knots `ks` to `sums`, walking the
    /// made knots once.
    fn add_at(&self, ks: &[usize], sums: &mut [f64]) {
        let mut j = 0;
        for (&k, sum) in ks.iter().zip(sums) {
            let x = k as f64;
            while j < self.knots.len() && self.knots[j] <= x {
                j += 1;
            }
            *sum += self.in_segment(j, x);
        }
    }

    /// The energy at `x`, with `j` the first made knot past it.
    fn in_segment(&self, j: usize, x: f64) -> f64 {
        if j == 0 {
            return 0.0;
        }
        let i = j - 1;
        if self.knots[i] == x {
            return self.energy[i];
        }
        if j == self.knots.len() {
            return 0.0;
        }
        let h = self.knots[j] - self.knots[i];
        let t = (x - self.knots[i]) / h;
        let (Some(la), Some(lb)) = (self.ln[i], self.ln[j]) else {
            let (ea, eb) = (self.energy[i], self.energy[j]);
            return ea + (eb - ea) * t;
        };
        let (t2, t3) = (t * t, t * t * t);
        let y = (2.0 * t3 - 3.0 * t2 + 1.0) * la
            + (t3 - 2.0 * t2 + t) * h * self.slope[i]
            + (3.0 * t2 - 2.0 * t3) * lb
            + (t3 - t2) * h * self.slope[j];
        y.exp()
    }
}

#[cfg(test)]
mod tests {
    use super::EnergyCurve;

    #[test]
    fn an_energy_falling_off_exponentially_is_followed_exactly() {
        // Made every 7 knots on a flank: ln e is linear, its secants all alike, and the
        // monotone cubic keeps it so.
        let e = |k: usize| 3.0 * (-(k as f64) / 9.0).exp();
        let made: Vec<(usize, f64)> = (5..=75).step_by(7).map(|k| (k, e(k))).collect();
        let curve = EnergyCurve::new(&made);
        for k in 5..=75 {
            let (got, want) = (curve.at(k), e(k));
            assert!(
                (got / want - 1.0).abs() < 1e-12,
                "knot {k}: {got} against {want}"
            );
        }
    }

    #[test]
    fn a_peak_s_top_is_followed_closer_than_by_a_straight_line() {
        // ln e quadratic at the top and linear beyond (the measured shape of a point's
        // energy): the cubic in ln e is within 2.1 % where a straight line between the
        // made values errs by 13.1 %.
        let ln = |k: usize| {
            let x = (k as f64 - 50.0) / 20.0;
            if x.abs() < 1.0 {
                -x * x
            } else {
                1.0 - 2.0 * x.abs()
            }
        };
        let made: Vec<(usize, f64)> = (0..=100).step_by(10).map(|k| (k, ln(k).exp())).collect();
        let curve = EnergyCurve::new(&made);
        let (mut ours, mut line) = (0.0_f64, 0.0_f64);
        for k in 0..=100 {
            let want = ln(k).exp();
            ours = ours.max((curve.at(k) / want - 1.0).abs());
            let (a, b) = (made[k / 10], made[(k / 10 + 1).min(10)]);
            let straight = if b.0 > a.0 {
                a.1 + (b.1 - a.1) * (k - a.0) as f64 / (b.0 - a.0) as f64
            } else {
                a.1
            };
            line = line.max((straight / want - 1.0).abs());
        }
        assert!(
            ours < 0.05 && line > 0.1,
            "cubic in ln e {ours}, straight line {line}"
        );
    }

    #[test]
    fn an_energy_goes_linearly_to_nought_where_the_trial_leaves_the_point_and_stays_so() {
        let curve = EnergyCurve::new(&[(10, 0.0), (20, 4.0), (30, 2.0), (40, 0.0)]);
        assert_eq!(curve.at(15), 2.0);
        assert_eq!(curve.at(35), 1.0);
        assert_eq!(curve.at(20), 4.0);
        for k in [0, 9, 10, 40, 41, 100] {
            assert_eq!(curve.at(k), 0.0, "knot {k}");
        }
        // Between two positive values: within them (monotone), never a negative or NaN.
        for k in 20..=30 {
            let e = curve.at(k);
            assert!((2.0..=4.0).contains(&e), "knot {k}: {e}");
        }
        assert_eq!(EnergyCurve::new(&[]).at(3), 0.0);
        assert_eq!(EnergyCurve::new(&[(3, 5.0)]).at(3), 5.0);
    }
}
