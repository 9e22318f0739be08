//! The elementary functions as the measurement chain delivers them: each bank function
//! passed through the chain's Butterworth low-pass (Eq. 11) at the channels' own sample
//! rate, once per speed, on a fine position grid, with its running integral.
//!
//! The chain filters in time, so at a constant speed v the filtered function is a
//! function of position alone: y_v(s) = Σ_n h[n]·ε_v(s − v·n·Δt), whatever the sampling
//! phase, for a signal band-limited below the Nyquist rate. It is computed by running the
//! discrete filter over as many sampling phases as it takes to put its outputs at most
//! one grid spacing apart (a few bank spacings, [`grid_spacing`]; at high rates the
//! filtered samples are thinned to it), and interpolated by cubic Hermite polynomials.
//! A block of samples is the midpoints of its steps, so a block mean of a column is the
//! mean of y over the block's travel, from the running integral, less the midpoint rule's
//! (h²/24)·Δy′ (Euler–Maclaurin); the cost of a pass no longer grows with its sample rate.
//!
//! Speeds: the functions are made on a grid four times finer than the bank's (so that
//! interpolating them linearly in speed, where the filter's reach v·Δt also changes,
//! stays well under the bank's own interpolation error), lazily, and kept in the bank's
//! [`ChainCache`] for the next pass at that rate, cut-off and speed.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

use super::basis::{BasisBank, PointBasis};
use crate::model::measurement::Butterworth2;

/// Fine speeds per bank speed step.
const SUBSTEPS: usize = 4;

/// Most functions a cache keeps (one point at one speed each; about 30 kB at 20 m/s
/// behind a 20 Hz chain, 100 kB at the slowest speeds without one).
const CAPACITY: usize = 512;

/// Relative level below which a filter tail is dropped.
const TAIL_TOLERANCE: f64 = 1e-7;

/// One point's chain function at one speed: y on a uniform position grid from `x0` (see
/// [`grid_spacing`]) as a cubic Hermite interpolant, kept per cell in power form with the
/// running integral at the cell's start (40 bytes a cell, for the fewest operations per
/// lookup: the columns are made of lookups).
#[derive(Debug, Clone)]
pub struct ChainFunction {
    x0: f64,
    dx: f64,
    inv_dx: f64,
    /// Per cell k (from node k to k + 1; the last one runs down to zero): ∫ from x0 to
    /// node k, then the cubic's coefficients a + b·t + c·t² + d·t³ in t = (x − x_k)/dx.
    cells: Vec<[f64; 5]>,
    /// ∫ over the whole function.
    total: f64,
}

impl ChainFunction {
    /// From values on a uniform grid: the slopes by central differences (dx·dy/ds), the
    /// cubic Hermite interpolant's coefficients and integral cell by cell.
    fn from_values(x0: f64, dx: f64, y: &[f64]) -> ChainFunction {
        let at = |i: usize| y.get(i).copied().unwrap_or(0.0);
        let m = |k: usize| 0.5 * (at(k + 1) - if k > 0 { at(k - 1) } else { 0.0 });
        let mut cells = Vec::with_capacity(y.len());
        let mut acc = 0.0;
        for (k, &y0) in y.iter().enumerate() {
            // The last cell runs flat into the zero beyond (slope 0 at its end).
            let m1 = if k + 1 < y.len() { m(k + 1) } else { 0.0 };
            let (m0, y1) = (m(k), at(k + 1));
            let c = 3.0 * (y1 - y0) - 2.0 * m0 - m1;
            let d = 2.0 * (y0 - y1) + m0 + m1;
            cells.push([acc, y0, m0, c, d]);
            // ∫₀¹ of the cubic: the trapezoid, end-corrected.
            acc += dx * (0.5 * (y0 + y1) + (m0 - m1) / 12.0);
        }
        ChainFunction {
            x0,
            dx,
            inv_dx: 1.0 / dx,
            cells,
            total: acc,
        }
    }

    /// Position past the point beyond which the function is zero, m.
    pub fn end(&self) -> f64 {
        self.x0 + self.cells.len() as f64 * self.dx
    }

    /// (y, ∫ from the start to `rel` of y, dy/ds) at `rel` metres past the point, on the
    /// cubic Hermite interpolant of the grid (its error is of fourth order in the
    /// spacing, where a linear one's would be of second), by Horner's rule.
    #[inline(always)]
    pub fn at(&self, rel: f64) -> Point {
        let u = (rel - self.x0) * self.inv_dx;
        // Before the start, or NaN: nothing.
        if u.is_nan() || u < 0.0 {
            return Point::default();
        }
        let k = u as usize;
        let Some(&[c0, a, b, c, d]) = self.cells.get(k) else {
            return Point {
                value: 0.0,
                integral: self.total,
                slope: 0.0,
            };
        };
        let t = u - k as f64;
        Point {
            value: a + t * (b + t * (c + t * d)),
            integral: c0 + self.dx * t * (a + t * (0.5 * b + t * (c * (1.0 / 3.0) + 0.25 * t * d))),
            slope: (b + t * (2.0 * c + 3.0 * t * d)) * self.inv_dx,
        }
    }
}

/// `a` and `b` (one point's functions at two speeds) blended with weight `w` on `b`.
#[inline]
pub fn blend_at(a: &ChainFunction, b: &ChainFunction, w: f64, rel: f64) -> Point {
    let p = a.at(rel);
    if w == 0.0 {
        return p;
    }
    let q = b.at(rel);
    Point {
        value: p.value + w * (q.value - p.value),
        integral: p.integral + w * (q.integral - p.integral),
        slope: p.slope + w * (q.slope - p.slope),
    }
}

/// A chain function's value, running integral and slope at one position.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Point {
    pub value: f64,
    pub integral: f64,
    pub slope: f64,
}

/// One point's chain function at one speed, shared.
pub type ChainEntry = Arc<ChainFunction>;

/// (rate bits, cut-off bits, point, fine speed index).
type Key = (u64, u64, usize, usize);

/// The chain functions made so far for a bank, by (rate, cut-off, fine speed index); at
/// most [`CAPACITY`] entries, the least recently used dropped first. Clones start empty.
#[derive(Debug, Default)]
pub struct ChainCache {
    entries: Mutex<HashMap<Key, (u64, ChainEntry)>>,
    clock: AtomicU64,
}

impl ChainCache {
    /// Drops every entry (the next pass makes its own again).
    pub fn clear(&self) {
        if let Ok(mut m) = self.entries.lock() {
            m.clear();
        }
    }
}

impl Clone for ChainCache {
    fn clone(&self) -> Self {
        ChainCache::default()
    }
}

impl PartialEq for ChainCache {
    /// A cache is derived data: it never makes two banks differ.
    fn eq(&self, _: &Self) -> bool {
        true
    }
}

/// The chain functions of a bank at one sample rate and cut-off (None: no filter).
pub struct Chain<'a> {
    bank: &'a BasisBank,
    rate: f64,
    cutoff: Option<f64>,
    filter: Option<Butterworth2>,
    /// Fine speed grid: lowest speed, step, number.
    lo: f64,
    step: f64,
    inv_step: f64,
    count: usize,
    /// Entries already fetched by this user, by point and fine index.
    held: HashMap<(usize, usize), ChainEntry>,
}

impl<'a> Chain<'a> {
    /// `None` when the cut-off is not below half the rate.
    pub fn new(bank: &'a BasisBank, rate: f64, cutoff: Option<f64>) -> Option<Chain<'a>> {
        let filter = match cutoff {
            Some(fc) => Some(Butterworth2::low_pass(fc, rate)?),
            None => None,
        };
        let (lo, hi) = bank.speed_range();
        let coarse = bank.speeds.len();
        let count = if coarse > 1 {
            (coarse - 1) * SUBSTEPS + 1
        } else {
            1
        };
        let step = if count > 1 {
            (hi - lo) / (count - 1) as f64
        } else {
            0.0
        };
        Some(Chain {
            bank,
            rate,
            cutoff,
            filter,
            lo,
            step,
            inv_step: if step > 0.0 { 1.0 / step } else { 0.0 },
            count,
            held: HashMap::new(),
        })
    }

    /// The two fine speeds bracketing `speed` (clamped to the bank) and the weight of the
    /// upper one.
    pub fn bracket(&self, speed: f64) -> (usize, usize, f64) {
        if self.count == 1 {
            return (0, 0, 0.0);
        }
        let s = ((speed - self.lo) * self.inv_step).clamp(0.0, (self.count - 1) as f64);
        let j = (s as usize).min(self.count - 2);
        (j, j + 1, s - j as f64)
    }

    /// The fine speed indices whose functions a pass between speeds `lo` and `hi` uses.
    pub fn span(&self, lo: f64, hi: f64) -> std::ops::RangeInclusive<usize> {
        let (a, _, _) = self.bracket(lo.min(hi));
        let (_, b, _) = self.bracket(lo.max(hi));
        a..=b
    }

    /// The function of bank point `point` at fine speed index `j`, made if no one has
    /// made it yet.
    pub fn entry(&mut self, point: usize, j: usize) -> ChainEntry {
        if let Some(e) = self.held.get(&(point, j)) {
            return e.clone();
        }
        let key = (
            self.rate.to_bits(),
            self.cutoff.map(f64::to_bits).unwrap_or(u64::MAX),
            point,
            j,
        );
        let cache = &self.bank.chain;
        let stamp = cache.clock.fetch_add(1, Ordering::Relaxed);
        let found = cache.entries.lock().ok().and_then(|mut m| {
            m.get_mut(&key).map(|(s, e)| {
                *s = stamp;
                e.clone()
            })
        });
        let e = found.unwrap_or_else(|| {
            let e = Arc::new(self.make(point, self.lo + j as f64 * self.step));
            if let Ok(mut m) = cache.entries.lock() {
                if m.len() >= CAPACITY {
                    if let Some(old) = m.iter().min_by_key(|(_, (s, _))| *s).map(|(k, _)| *k) {
                        m.remove(&old);
                    }
                }
                m.insert(key, (stamp, e.clone()));
            }
            e
        });
        self.held.insert((point, j), e.clone());
        e
    }

    /// Bank point `point`'s function at speed `v`.
    fn make(&self, point: usize, v: f64) -> ChainFunction {
        let basis = self.bank.at_point(point);
        let fc = self.cutoff.unwrap_or(0.0);
        chain_function(&basis, self.bank, v, self.rate, fc, self.filter)
    }
}

/// y_v at one point: the bank function at speed `v`, sampled at `rate` over as many
/// phases as put the outputs at most one [`grid_spacing`] apart, each phase filtered from
/// a zero state at −before (where the function has died away), the filter's tail kept
/// down to [`TAIL_TOLERANCE`] of the peak.
fn chain_function(
    basis: &PointBasis,
    bank: &BasisBank,
    v: f64,
    rate: f64,
    cutoff: f64,
    filter: Option<Butterworth2>,
) -> ChainFunction {
    let (before, after) = (bank.params.before, bank.params.after);
    let spacing = grid_spacing(bank.params.spacing, v, filter.map(|_| cutoff));
    let dt = 1.0 / rate;
    let travel = v * dt;
    // Phases per sample (fast) or samples per output (slow).
    let (phases, keep) = if travel > spacing {
        ((travel / spacing).ceil() as usize, 1)
    } else {
        (1, ((spacing / travel).floor() as usize).max(1))
    };
    let tail = filter.as_ref().map(tail_samples).unwrap_or(0);
    let per_phase = ((before + after) / travel).ceil() as usize + 1 + tail;
    let mut y = vec![0.0; per_phase * phases / keep + 1];
    let mut x = vec![0.0; per_phase];
    for p in 0..phases {
        let rel0 = -before + travel * p as f64 / phases as f64;
        basis.fill_constant_speed(v, rel0, travel, &mut x);
        if let Some(f) = &filter {
            f.apply_in_place(&mut x, crate::model::measurement::FilterStart::Zero);
        }
        for (n, xn) in x.iter().enumerate() {
            if n % keep == 0 {
                if let Some(slot) = y.get_mut((n * phases + p) / keep) {
                    *slot = *xn;
                }
            }
        }
    }
    y.truncate(per_phase * phases / keep);
    // The filter's tail ends where the function stays below TAIL_TOLERANCE of its peak
    // (2 nodes kept beyond, for the last cell's slopes): rows past it would add nothing.
    let peak = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let last = y
        .iter()
        .rposition(|v| v.abs() > TAIL_TOLERANCE * peak)
        .map_or(0, |k| k + 3);
    y.truncate(last);
    let dx = travel * keep as f64 / phases as f64;
    ChainFunction::from_values(-before, dx, &y)
}

/// The spacing of a chain function's grid, m: the bank's without a filter; with one, a
/// tenth of the distance run in one period of the cut-off, between one and four bank
/// spacings (the filtered function is smooth on that scale, and its cubic interpolant's
/// error falls with the fourth power of the spacing).
fn grid_spacing(bank_spacing: f64, v: f64, cutoff: Option<f64>) -> f64 {
    match cutoff {
        Some(fc) if fc > 0.0 => (v / (10.0 * fc)).clamp(bank_spacing, 4.0 * bank_spacing),
        _ => bank_spacing,
    }
}

/// Samples after which the filter's impulse response has decayed below
/// [`TAIL_TOLERANCE`] (the poles of a 2nd-order low-pass have radius √a₂).
fn tail_samples(f: &Butterworth2) -> usize {
    let r = f.a[2].abs().sqrt();
    if !(r > 0.0 && r < 1.0) {
        return 0;
    }
    // A double pole decays like k·rᵏ; a few extra samples cover the factor k.
    ((TAIL_TOLERANCE.ln() / r.ln()) * 1.2).ceil() as usize + 8
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::measurement::FilterStart;

    /// A bank with one point whose function is a smooth bump, at two speeds.
    fn bump_bank() -> BasisBank {
        let params = crate::estimate::basis::BasisParams {
            speed_min: 10.0,
            speed_max: 11.0,
            speeds: 2,
            ..Default::default()
        };
        let len = ((params.before + params.after) / params.spacing).round() as usize + 1;
        let strain = (0..2)
            .flat_map(|s| {
                let params = &params;
                (0..len).map(move |k| {
                    let x = -params.before + k as f64 * params.spacing;
                    (1.0 + 0.1 * s as f64) * (-(x / 0.4).powi(2)).exp()
                })
            })
            .collect();
        BasisBank::from_parts(params, vec![60.0], vec![10.0, 11.0], len, strain)
    }

    #[test]
    fn the_chain_function_is_the_filtered_signal_at_every_sampling_phase() {
        let bank = bump_bank();
        let (rate, fc, v) = (1000.0, 20.0, 10.25);
        let mut chain = Chain::new(&bank, rate, Some(fc)).unwrap();
        let (j, _, w) = chain.bracket(v);
        assert_eq!(w, 0.0, "10.25 m/s is a fine grid speed");
        let f = &chain.entry(0, j);
        let basis = bank.at_point(0);
        let filter = Butterworth2::low_pass(fc, rate).unwrap();
        for phase in [0.0, 0.3, 0.77] {
            // The chain's own output: the signal sampled at this phase, then filtered.
            let rel0 = -6.0 + phase * v / rate;
            let mut x = vec![0.0; 2000];
            basis.fill_constant_speed(v, rel0, v / rate, &mut x);
            filter.apply_in_place(&mut x, FilterStart::Zero);
            let peak = x.iter().cloned().fold(0.0, f64::max);
            let worst = x
                .iter()
                .enumerate()
                .map(|(k, y)| (f.at(rel0 + k as f64 * v / rate).value - y).abs())
                .fold(0.0, f64::max);
            // (6e-6 of the peak: the cubic interpolant between phases.)
            assert!(worst < 2e-5 * peak, "phase {phase}: {worst} of {peak}");
        }
    }

    #[test]
    fn the_running_integral_is_the_area_under_the_function() {
        let bank = bump_bank();
        let mut chain = Chain::new(&bank, 1000.0, None).unwrap();
        let f = &chain.entry(0, 0);
        // ∫ exp(−(x/0.4)²) dx = 0.4·√π, the bump unfiltered at 10 m/s.
        let area = f.at(f.end() + 1.0).integral;
        let exact = 0.4 * std::f64::consts::PI.sqrt();
        assert!((area - exact).abs() < 1e-6 * exact, "{area} vs {exact}");
        // Half of it lies before the peak, where the slope is zero; at 0.2 m the slope
        // is −2x/0.16·exp(−x²/0.16).
        assert!((f.at(0.0).integral - 0.5 * exact).abs() < 1e-5 * exact);
        assert!(f.at(0.0).slope.abs() < 1e-9);
        let slope = -0.4 / 0.16 * (-0.25f64).exp();
        // (Central differences on 5 mm: 1.3e-4 of it.)
        assert!(
            (f.at(0.2).slope - slope).abs() < 3e-4 * slope.abs(),
            "{}",
            f.at(0.2).slope
        );
        // A low-pass keeps the area (unit DC gain): the tail is kept down to 1e-7.
        let mut filtered = Chain::new(&bank, 1000.0, Some(20.0)).unwrap();
        let g = &filtered.entry(0, 0);
        let area = g.at(g.end() + 1.0).integral;
        assert!((area - exact).abs() < 1e-5 * exact, "{area} vs {exact}");
    }

    #[test]
    fn entries_are_kept_and_made_once() {
        let bank = bump_bank();
        let a = Chain::new(&bank, 1000.0, Some(20.0)).unwrap().entry(0, 2);
        let b = Chain::new(&bank, 1000.0, Some(20.0)).unwrap().entry(0, 2);
        assert!(Arc::ptr_eq(&a, &b));
        let c = Chain::new(&bank, 2000.0, Some(20.0)).unwrap().entry(0, 2);
        assert!(!Arc::ptr_eq(&a, &c), "another rate is another entry");
    }
}
