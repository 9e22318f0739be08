//! The zero-drift terms of a point's rows: each channel's zero is a low-order Legendre
//! series P_k(τ), k ≤ 2, over the pass (τ the row's time on [−1, 1]), which the fits
//! carry as unknowns beside the loads. This module owns τ, the polynomials, their sums
//! over rows and columns, and ZᵀZ in closed form.

use super::assembly::{dot, sum};

/// ZᵀZ of a point's `len` rows, terms × terms: the Legendre polynomials' sums in closed
/// form on the uniform grid τ_b = 2b/(len−1) − 1 (Σ1 = N, Στ = Στ³ = 0 by symmetry,
/// Στ² = N(N+1)/(3(N−1)), Στ⁴ from the power sums).
pub(super) fn zero_gram(len: usize, terms: usize) -> Vec<f64> {
    let mut g = vec![0.0; terms * terms];
    if len < 2 {
        // One row or none: P_0 alone is 1 per row, the others are 0 at τ = 0 (P_2: −½).
        for b in 0..len {
            let t = tau(b, len);
            for k in 0..terms {
                for l in 0..terms {
                    g[k * terms + l] += legendre(k, t) * legendre(l, t);
                }
            }
        }
        return g;
    }
    let n = len as f64;
    let m = n - 1.0;
    // Σ_b b^k for b = 0..N−1, and the even moments of τ = 2b/M − 1.
    let s1 = m * n / 2.0;
    let s2 = m * n * (2.0 * m + 1.0) / 6.0;
    let s3 = s1 * s1;
    let s4 = m * n * (2.0 * m + 1.0) * (3.0 * m * m + 3.0 * m - 1.0) / 30.0;
    let (a, a2, a3, a4) = (
        2.0 / m,
        4.0 / (m * m),
        8.0 / (m * m * m),
        16.0 / (m * m * m * m),
    );
    let t2 = a2 * s2 - 2.0 * a * s1 + n;
    let t4 = a4 * s4 - 4.0 * a3 * s3 + 6.0 * a2 * s2 - 4.0 * a * s1 + n;
    // ⟨P_k, P_l⟩: P_0 = 1, P_1 = τ, P_2 = (3τ² − 1)/2; odd products vanish.
    let p2 = 1.5 * t2 - 0.5 * n;
    let p22 = 2.25 * t4 - 1.5 * t2 + 0.25 * n;
    let moment = |k: usize, l: usize| match (k.min(l), k.max(l)) {
        (0, 0) => n,
        (1, 1) => t2,
        (0, 2) => p2,
        (2, 2) => p22,
        _ => 0.0,
    };
    for k in 0..terms {
        for l in 0..terms {
            g[k * terms + l] = moment(k, l);
        }
    }
    g
}

/// τ of row b of `len`: the row's time mapped onto [−1, 1] (the zero-drift terms' axis,
/// in the estimator and the calibration alike).
#[inline]
pub(crate) fn tau(b: usize, len: usize) -> f64 {
    if len > 1 {
        2.0 * b as f64 / (len - 1) as f64 - 1.0
    } else {
        0.0
    }
}

/// The Legendre polynomial P_k(τ), k ≤ 2: the zero-drift columns of a point's rows (well
/// conditioned, and P_0 is the offset).
#[inline]
pub(super) fn legendre(k: usize, t: f64) -> f64 {
    match k {
        0 => 1.0,
        1 => t,
        _ => 1.5 * t * t - 0.5,
    }
}

/// Σ_b P_k(τ_{first+b})·x_b for k = 0, 1, 2 over rows `first..` of a point with `len`
/// rows, in one pass (τ by a product per row, no division; four partial sums per term).
pub(super) fn legendre_sums(x: &[f64], first: usize, len: usize) -> [f64; 3] {
    if len < 2 {
        // τ = 0 on the only row: P_1 = 0, P_2 = −½.
        let s = sum(x);
        return [s, 0.0, -0.5 * s];
    }
    let h = 2.0 / (len - 1) as f64;
    let tau_at = |b: usize| (first + b) as f64 * h - 1.0;
    // Σx, Στx and Στ²x per lane.
    let mut acc = [[0.0f64; 4]; 3];
    let chunks = x.chunks_exact(4);
    let rest = chunks.remainder();
    for (c, v) in chunks.enumerate() {
        for k in 0..4 {
            let t = tau_at(4 * c + k);
            acc[0][k] += v[k];
            acc[1][k] += t * v[k];
            acc[2][k] += t * t * v[k];
        }
    }
    let mut s = acc.map(|a| (a[0] + a[1]) + (a[2] + a[3]));
    for (k, v) in rest.iter().enumerate() {
        let t = tau_at(x.len() - rest.len() + k);
        s[0] += v;
        s[1] += t * v;
        s[2] += t * t * v;
    }
    [s[0], s[1], 1.5 * s[2] - 0.5 * s[0]]
}

/// What a point's fits need of its rows alone, whatever the columns: each rail's
/// [`legendre_sums`] and the rails' products.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RowSums {
    pub left: [f64; 3],
    pub right: [f64; 3],
    /// [left·left, right·right, left·right].
    pub squares: [f64; 3],
}

impl RowSums {
    pub fn of(left: &[f64], right: &[f64]) -> RowSums {
        let len = left.len();
        RowSums {
            left: legendre_sums(left, 0, len),
            right: legendre_sums(right, 0, len),
            squares: [dot(left, left), dot(right, right), dot(left, right)],
        }
    }
}

/// Subtracts a point's fitted zero (Legendre coefficients over its rows) from its rows.
pub fn subtract_zero(rows: &mut [f64], terms: &[f64]) {
    let len = rows.len();
    for (b, r) in rows.iter_mut().enumerate() {
        let t = tau(b, len);
        *r -= terms
            .iter()
            .enumerate()
            .map(|(k, c)| c * legendre(k, t))
            .sum::<f64>();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The one-pass sums are the direct ones, on any rows of a point.
    #[test]
    fn the_legendre_sums_in_one_pass_are_the_direct_sums() {
        for (len, first, n) in [
            (1, 0, 1),
            (2, 0, 2),
            (7, 2, 5),
            (1001, 13, 301),
            (25_000, 0, 25_000),
        ] {
            let x: Vec<f64> = (0..n).map(|b| (0.37 * b as f64).sin() + 0.1).collect();
            let got = legendre_sums(&x, first, len);
            for (k, g) in got.iter().enumerate() {
                let direct: f64 = x
                    .iter()
                    .enumerate()
                    .map(|(b, v)| legendre(k, tau(first + b, len)) * v)
                    .sum();
                assert!(
                    (g - direct).abs() <= 1e-12 * (n as f64),
                    "len {len}, first {first}, P_{k}: {g} vs {direct}"
                );
            }
        }
    }

    /// The closed-form ZᵀZ is the sum over the rows it replaces.
    #[test]
    fn the_zero_terms_gram_in_closed_form_is_the_sum_over_the_rows() {
        for len in [0, 1, 2, 3, 4, 7, 50, 1001, 25_000] {
            let direct = {
                let mut g = [0.0; 9];
                for b in 0..len {
                    let t = tau(b, len);
                    for k in 0..3 {
                        for l in 0..3 {
                            g[k * 3 + l] += legendre(k, t) * legendre(l, t);
                        }
                    }
                }
                g
            };
            let closed = zero_gram(len, 3);
            for (a, b) in direct.iter().zip(&closed) {
                assert!(
                    (a - b).abs() <= 1e-9 * (len as f64).max(1.0),
                    "len {len}: {direct:?} vs {closed:?}"
                );
            }
        }
    }
}
