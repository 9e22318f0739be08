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
//! correlation over the knots. ‖A·gₖ‖², the trial's strain energy, changes slowly with
//! where the wheel is and is made every [`ENERGY_STEP_M`] of its travel. Where the larger
//! of the trials' z peaks above [`SCAN_FLOOR`], the map's full fit ([`super::flat`]) is
//! tried, and where one landing is found, at the filter's best peaks a wheel's turn from
//! it too, however faint.
//! Where the first fit has followed part of a strike (a rail whose other flats let the
//! discrepancy principle smooth less), less of it is left to find: on the flat test's
//! train a 30 mm flat's landing had z 4.8. Taking the wheel's own first fit back into r,
//! with a baseline, raised it to 20.6 but gave two of 1008 round wheels a flat of noise
//! (`railwim wheel-campaign --flats 0 --seeds 1,…,7`) and cost three times as much; not kept.

use super::flat::{hat_mean, SEARCH_S, TURN_MAX_M, TURN_MIN_M};
use super::flat_map::FlatMap;
use super::spike::RailFit;
use super::trajectory::AxleTrajectory;

/// The trial flats' lengths, m: the shortest flat the station must find (30 mm), and one
/// twice as long. A longer flat's impact is larger and still matches the first at low
/// speed, but at 40 m/s on an empty wagon a 60 mm flat's dip and strike differ in form
/// from a 30 mm one's: its landing's z was 6.9 on the 30 mm trial (under the floor, the
/// flat missed) and 8.2 on its own, where the map's fit there gave Δχ² 20.
pub const SCAN_LENGTHS_M: [f64; 2] = [0.03, 0.06];
/// The trial's strain energy is made this often along the wheel's travel, m (the points
/// stand 0.6 m apart at a wheel-condition site, and the energy follows them by a factor
/// of 2), linear between.
pub const ENERGY_STEP_M: f64 = 0.1;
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
        let step = ((ENERGY_STEP_M / (speed * h)).round() as usize).max(1);
        // Each trial's landing knots where its strain energy is made.
        let made: Vec<Vec<usize>> = trials
            .iter()
            .map(|(l, _)| {
                (ka..kb)
                    .step_by(step)
                    .chain(std::iter::once(kb - 1))
                    .filter(|&k| k >= l + q0)
                    .collect()
            })
            .collect();
        let (projected, energy) = self.scan_sums(traj, q0..kb + tail + 1, &trials, &made);
        // Each trial's z, the largest taken at every landing knot.
        let mut z = vec![0.0_f64; kb - ka];
        for (((l, g), made), energy) in trials.iter().zip(&made).zip(&energy) {
            let energies: Vec<(usize, [f64; 1])> =
                made.iter().zip(energy).map(|(&k, &e)| (k, [e])).collect();
            for (k, zk) in (ka..kb).zip(z.iter_mut()) {
                if k < l + q0 {
                    continue;
                }
                let c: f64 = g
                    .iter()
                    .zip(&projected[k - l - q0..])
                    .map(|(a, b)| a * b)
                    .sum();
                let [e] = interpolated(&energies, k);
                if c > 0.0 && e > 0.0 {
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
    /// (Aᵀr)_q; and for each trial `(lead, g)`, ‖A·g‖², the strain energy at every point
    /// of its knots landing at each of `made` (the first of them at the landing less the
    /// lead). Each point's answers are blended once for all of them, the sums taken in the
    /// points' order.
    fn scan_sums(
        &self,
        traj: &AxleTrajectory,
        knots: std::ops::Range<usize>,
        trials: &[(usize, Vec<f64>)],
        made: &[Vec<usize>],
    ) -> (Vec<f64>, Vec<Vec<f64>>) {
        let (fine, len) = (self.fine, self.rows_of(SCAN_ANSWER_S));
        let q0 = knots.start;
        let mut projected = vec![0.0; knots.len()];
        let mut energy: Vec<Vec<f64>> = made.iter().map(|m| vec![0.0; m.len()]).collect();
        let longest = trials.iter().map(|(_, g)| g.len()).max().unwrap_or(0);
        let mut strain = vec![0.0; (longest + 1) * fine + len];
        let mut blended = vec![0.0; knots.len() * len];
        let last = knots.end.saturating_sub(1);
        for (p, s) in self.signals.iter().enumerate() {
            let span = self.blend_knots(s, traj, q0..=last, SCAN_TAKEN, usize::MAX, &mut blended);
            let reached: Vec<bool> = span.iter().map(|r| !r.is_empty()).collect();
            for (j, q) in knots.clone().enumerate() {
                if !reached[j] {
                    continue;
                }
                // Knot q's hat starts a knot before it: row (q − 1)·fine.
                let r = &self.misfit[p];
                let s0 = (q - 1) * fine;
                let rows = r.len().saturating_sub(s0).min(len);
                if rows == 0 {
                    continue;
                }
                projected[j] += blended[j * len..j * len + rows]
                    .iter()
                    .zip(&r[s0..s0 + rows])
                    .map(|(x, y)| x * y)
                    .sum::<f64>();
            }
            for (((l, g), made), energy) in trials.iter().zip(made).zip(energy.iter_mut()) {
                for (&k, e) in made.iter().zip(energy.iter_mut()) {
                    let first = k - l - q0;
                    let strain = &mut strain[..(g.len() + 1) * fine + len];
                    strain.iter_mut().for_each(|x| *x = 0.0);
                    for (j, gj) in g.iter().enumerate() {
                        if !reached[first + j] {
                            continue;
                        }
                        let answer = &blended[(first + j) * len..(first + j + 1) * len];
                        for (x, a) in strain[j * fine..].iter_mut().zip(answer) {
                            *x += gj * a;
                        }
                    }
                    *e += strain.iter().map(|x| x * x).sum::<f64>();
                }
            }
        }
        (projected, energy)
    }
}

/// `f` at `k`, linear between the made values `made` (increasing in k).
fn interpolated<const N: usize>(made: &[(usize, [f64; N])], k: usize) -> [f64; N] {
    let j = made.partition_point(|&(x, _)| x <= k);
    match (made.get(j.wrapping_sub(1)), made.get(j)) {
        (Some(&(xa, a)), Some(&(xb, b))) if xb > xa => {
            let w = (k - xa) as f64 / (xb - xa) as f64;
            std::array::from_fn(|m| a[m] + (b[m] - a[m]) * w)
        }
        (Some(&(_, a)), _) => a,
        (None, Some(&(_, b))) => b,
        (None, None) => [0.0; N],
    }
}

#[cfg(test)]
mod tests {
    use super::interpolated;

    #[test]
    fn energies_are_linear_between_the_made_values_and_flat_beyond() {
        let made = [(10, [1.0]), (20, [3.0]), (25, [3.0])];
        assert_eq!(interpolated(&made, 15), [2.0]);
        assert_eq!(interpolated(&made, 10), [1.0]);
        assert_eq!(interpolated(&made, 5), [1.0]);
        assert_eq!(interpolated(&made, 30), [3.0]);
        assert_eq!(interpolated::<1>(&[], 3), [0.0]);
    }
}
