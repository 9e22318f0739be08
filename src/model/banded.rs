//! Symmetric banded matrices and their Cholesky factorisation.
//!
//! The rail beam's mass, stiffness and damping matrices are banded (half-bandwidth 3 for
//! Hermite elements with two DOFs per node). faer has no banded type, so this module keeps
//! the lower band in a dense row-major strip and factors it with a banded Cholesky, whose
//! cost is O(n·kd²) once per run. Solves are O(n·kd), and a windowed solve restricts the
//! work to the part of the track where a right-hand side and its influence live.

use thiserror::Error;

#[derive(Debug, Error, PartialEq)]
pub enum BandError {
    #[error("matrix is not positive definite (pivot {pivot:e} at row {row})")]
    NotPositiveDefinite { row: usize, pivot: f64 },
}

/// A symmetric n×n matrix with `kd` sub-diagonals, lower band stored row by row.
#[derive(Debug, Clone, PartialEq)]
pub struct SymBand {
    n: usize,
    kd: usize,
    /// `data[i * (kd + 1) + kd - (i - j)]` holds A[i][j] for `i - kd <= j <= i`.
    data: Vec<f64>,
}

impl SymBand {
    pub fn zeros(n: usize, kd: usize) -> Self {
        SymBand {
            n,
            kd,
            data: vec![0.0; n * (kd + 1)],
        }
    }

    pub fn n(&self) -> usize {
        self.n
    }

    pub fn kd(&self) -> usize {
        self.kd
    }

    #[inline]
    fn idx(&self, i: usize, j: usize) -> usize {
        debug_assert!(j <= i && i - j <= self.kd);
        i * (self.kd + 1) + self.kd - (i - j)
    }

    /// Entry (i, j); zero outside the band.
    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if i - j > self.kd {
            0.0
        } else {
            self.data[self.idx(i, j)]
        }
    }

    /// Adds `v` to entry (i, j) (and so to (j, i)). Panics if outside the band: a bug.
    pub fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        assert!(i - j <= self.kd, "entry ({i},{j}) outside band {}", self.kd);
        let k = self.idx(i, j);
        self.data[k] += v;
    }

    /// The principal submatrix of rows and columns `lo..hi`.
    pub fn sub(&self, lo: usize, hi: usize) -> SymBand {
        let hi = hi.min(self.n);
        let w = self.kd + 1;
        let mut out = SymBand::zeros(hi - lo, self.kd);
        for i in lo..hi {
            for j in i.saturating_sub(self.kd).max(lo)..=i {
                out.data[(i - lo) * w + self.kd - (i - j)] = self.data[i * w + self.kd - (i - j)];
            }
        }
        out
    }

    /// `a·self + b·other`, same shape.
    pub fn combine(&self, a: f64, other: &SymBand, b: f64) -> SymBand {
        assert_eq!((self.n, self.kd), (other.n, other.kd));
        SymBand {
            n: self.n,
            kd: self.kd,
            data: self
                .data
                .iter()
                .zip(&other.data)
                .map(|(x, y)| a * x + b * y)
                .collect(),
        }
    }

    /// y = A·x.
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        y.iter_mut().for_each(|v| *v = 0.0);
        self.mul_add(1.0, x, y);
    }

    /// y += s·A·x.
    pub fn mul_add(&self, s: f64, x: &[f64], y: &mut [f64]) {
        let kd = self.kd;
        for i in 0..self.n {
            let row = &self.data[i * (kd + 1)..(i + 1) * (kd + 1)];
            let lo = i.saturating_sub(kd);
            let xi = x[i];
            let mut acc = row[kd] * xi;
            for j in lo..i {
                let a = row[kd - (i - j)];
                acc += a * x[j];
                y[j] += s * a * xi;
            }
            y[i] += s * acc;
        }
    }

    /// Banded Cholesky A = L·Lᵀ, right-looking: each column of L, once its pivot is
    /// known, is taken from the rows below it within the band, each row's run a contiguous
    /// update (no chain of dependent operations as long as the band). Every entry gets
    /// the same operations in the same order as in the row-by-row (left-looking) form:
    /// its products less in the order of their column, then the pivot's division.
    pub fn cholesky(&self) -> Result<BandCholesky, BandError> {
        let (n, kd) = (self.n, self.kd);
        let w = kd + 1;
        let mut l = self.data.clone();
        let mut col = vec![0.0; kd];
        for j in 0..n {
            let pivot = l[j * w + kd];
            if pivot <= 0.0 || !pivot.is_finite() {
                return Err(BandError::NotPositiveDefinite { row: j, pivot });
            }
            let ljj = pivot.sqrt();
            l[j * w + kd] = ljj;
            // Column j below the diagonal, rows j + 1 ..= j + m: entry (i, j) of the strip.
            let m = kd.min(n - 1 - j);
            for (t, c) in col[..m].iter_mut().enumerate() {
                let at = (j + 1 + t) * w + kd - (t + 1);
                l[at] /= ljj;
                *c = l[at];
            }
            // Row i's entries in columns j + 1 ..= i, less L(i, j)·L(k, j).
            for t in 0..m {
                let i = j + 1 + t;
                let lij = col[t];
                let run = &mut l[i * w + kd - t..=i * w + kd];
                for (a, &c) in run.iter_mut().zip(&col[..=t]) {
                    *a -= lij * c;
                }
            }
        }
        let inv_diag: Vec<f64> = (0..n).map(|i| 1.0 / l[i * w + kd]).collect();
        // For kd = 3, rows and columns pre-scaled by the inverse diagonal, so that each
        // step of the substitution recurrences is one fused multiply-add on its chain.
        let (mut fwd, mut bwd) = (Vec::new(), Vec::new());
        if kd == 3 {
            fwd = vec![0.0; 4 * n];
            bwd = vec![0.0; 4 * n];
            for i in 0..n {
                let d = inv_diag[i];
                for k in 0..3 {
                    fwd[4 * i + k] = d * l[i * w + k];
                }
                fwd[4 * i + 3] = d;
                // Column i below the diagonal: L(i+1,i), L(i+2,i), L(i+3,i).
                for m in 1..=3 {
                    if i + m < n {
                        bwd[4 * i + m - 1] = d * l[(i + m) * w + kd - m];
                    }
                }
                bwd[4 * i + 3] = d;
            }
        }
        Ok(BandCholesky {
            n,
            kd,
            l,
            inv_diag,
            fwd,
            bwd,
        })
    }
}

/// A banded matrix stored with full rows (2·kd + 1 entries each) for fast products:
/// every output entry is a gather over its own row, with no scatter.
#[derive(Debug, Clone)]
pub struct FullBand {
    n: usize,
    kd: usize,
    rows: Vec<f64>,
}

impl FullBand {
    pub fn from_sym(a: &SymBand) -> FullBand {
        let (n, kd) = (a.n, a.kd);
        let w = 2 * kd + 1;
        let mut rows = vec![0.0; n * w];
        for i in 0..n {
            for j in i.saturating_sub(kd)..(i + kd + 1).min(n) {
                rows[i * w + kd + j - i] = a.get(i, j);
            }
        }
        FullBand { n, kd, rows }
    }

    /// out = −(a·x + b·y) on the rows in `rows` (other rows of `out` are untouched), for
    /// two matrices of the same shape.
    pub fn neg_mul2(
        a: &FullBand,
        x: &[f64],
        b: &FullBand,
        y: &[f64],
        out: &mut [f64],
        rows: std::ops::Range<usize>,
    ) {
        assert_eq!((a.n, a.kd), (b.n, b.kd));
        let (n, kd) = (a.n, a.kd);
        let w = 2 * kd + 1;
        assert!(x.len() >= n && y.len() >= n && out.len() >= n);
        let (lo, hi) = (rows.start, rows.end.min(n));
        let edge = |i: usize| -> f64 {
            let mut s = 0.0;
            for j in i.saturating_sub(kd)..(i + kd + 1).min(n) {
                let k = i * w + kd + j - i;
                s += a.rows[k] * x[j] + b.rows[k] * y[j];
            }
            -s
        };
        // Interior rows (a full window of neighbours on both sides).
        let (ilo, ihi) = (lo.max(kd), hi.min(n.saturating_sub(kd)));
        for i in (lo..hi).filter(|&i| i < ilo || i >= ihi) {
            out[i] = edge(i);
        }
        if ilo >= ihi {
            return;
        }
        if kd == 3 {
            interior_neg_mul2::<7>(a, x, b, y, out, ilo, ihi);
        } else {
            for i in ilo..ihi {
                let ra = &a.rows[i * w..i * w + w];
                let rb = &b.rows[i * w..i * w + w];
                let xs = &x[i - kd..i + kd + 1];
                let ys = &y[i - kd..i + kd + 1];
                let mut s = 0.0;
                for k in 0..w {
                    s += ra[k] * xs[k] + rb[k] * ys[k];
                }
                out[i] = -s;
            }
        }
    }
}

/// Interior rows of [`FullBand::neg_mul2`] with the row width known at compile time.
fn interior_neg_mul2<const W: usize>(
    a: &FullBand,
    x: &[f64],
    b: &FullBand,
    y: &[f64],
    out: &mut [f64],
    lo: usize,
    hi: usize,
) {
    let kd = W / 2;
    let rows_a = a.rows[lo * W..hi * W].chunks_exact(W);
    let rows_b = b.rows[lo * W..hi * W].chunks_exact(W);
    let xs = x[lo - kd..hi + kd].windows(W);
    let ys = y[lo - kd..hi + kd].windows(W);
    for ((((o, ra), rb), xw), yw) in out[lo..hi]
        .iter_mut()
        .zip(rows_a)
        .zip(rows_b)
        .zip(xs)
        .zip(ys)
    {
        let (Ok(ra), Ok(rb), Ok(xw), Ok(yw)) = (
            <&[f64; W]>::try_from(ra),
            <&[f64; W]>::try_from(rb),
            <&[f64; W]>::try_from(xw),
            <&[f64; W]>::try_from(yw),
        ) else {
            unreachable!("chunks and windows have width W")
        };
        let mut s = 0.0;
        for k in 0..W {
            s += ra[k] * xw[k] + rb[k] * yw[k];
        }
        *o = -s;
    }
}

/// The Cholesky factor of a [`SymBand`].
#[derive(Debug, Clone)]
pub struct BandCholesky {
    n: usize,
    kd: usize,
    l: Vec<f64>,
    inv_diag: Vec<f64>,
    /// kd = 3 only: row i = [L(i,i−3), L(i,i−2), L(i,i−1), 1] / L(i,i).
    fwd: Vec<f64>,
    /// kd = 3 only: [L(i+1,i), L(i+2,i), L(i+3,i), 1] / L(i,i).
    bwd: Vec<f64>,
}

impl BandCholesky {
    pub fn n(&self) -> usize {
        self.n
    }

    /// Solves A·x = b in place.
    pub fn solve_in_place(&self, b: &mut [f64]) {
        self.solve_window(b, 0, 0, self.n);
    }

    /// Solves A·x = b in place for a right-hand side that is zero before `first`, and keeps
    /// only the part of the solution in `lo..hi` (entries outside are left meaningless).
    ///
    /// The forward substitution starts at `first` (exact, since b is zero before it) and
    /// stops at `hi`; the backward one runs from `hi` down to `lo`. Dropping the forward
    /// solution beyond `hi` is the only approximation; the influence of a load on the rail
    /// decays exponentially with distance, so a window a few decay lengths wide past the
    /// support of b is exact to rounding.
    pub fn solve_window(&self, b: &mut [f64], first: usize, lo: usize, hi: usize) {
        let hi = hi.min(self.n);
        if self.kd == 3 && hi >= first + 3 && hi >= lo + 3 {
            return self.solve_window_kd3(b, first, lo, hi);
        }
        let (kd, w) = (self.kd, self.kd + 1);
        let l = &self.l;
        let d = &self.inv_diag;
        let hi = hi.min(self.n);
        // Forward: L·y = b, by columns: y[j] once its row's products are in, then taken
        // from the rows below it (the same operations in the same order as row by row,
        // without a chain as long as the band).
        for j in first..hi {
            let yj = b[j] * d[j];
            b[j] = yj;
            for i in j + 1..(j + 1 + kd).min(hi) {
                b[i] -= l[i * w + kd - (i - j)] * yj;
            }
        }
        // Backward: Lᵀ·x = y, column i of Lᵀ below the diagonal is row entries of L.
        for i in (lo..hi).rev() {
            let mut s = b[i];
            let top = (i + 1 + kd).min(hi);
            for k in (i + 1)..top {
                s -= l[k * w + kd - (k - i)] * b[k];
            }
            b[i] = s * d[i];
        }
    }

    /// [`BandCholesky::solve_window`] for half-bandwidth 3 (the Hermite rail), with the
    /// recurrences unrolled.
    fn solve_window_kd3(&self, b: &mut [f64], first: usize, lo: usize, hi: usize) {
        // Forward: y[i] = (b[i] − Σ L(i,i−k)·y[i−k]) / L(i,i), with y = 0 before `first`.
        let (mut y1, mut y2, mut y3) = (0.0, 0.0, 0.0); // y[i−1], y[i−2], y[i−3]
        for (bi, r) in b[first..hi]
            .iter_mut()
            .zip(self.fwd[4 * first..4 * hi].chunks_exact(4))
        {
            let yi = r[3] * *bi - r[0] * y3 - r[1] * y2 - r[2] * y1;
            *bi = yi;
            y3 = y2;
            y2 = y1;
            y1 = yi;
        }
        // Backward: x[i] = (y[i] − Σ L(i+k,i)·x[i+k]) / L(i,i), with x = 0 from `hi` on.
        let (mut x1, mut x2, mut x3) = (0.0, 0.0, 0.0); // x[i+1], x[i+2], x[i+3]
        for (bi, c) in b[lo..hi]
            .iter_mut()
            .zip(self.bwd[4 * lo..4 * hi].chunks_exact(4))
            .rev()
        {
            let xi = c[3] * *bi - c[0] * x1 - c[1] * x2 - c[2] * x3;
            *bi = xi;
            x3 = x2;
            x2 = x1;
            x1 = xi;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn test_matrix(n: usize, kd: usize) -> SymBand {
        let mut a = SymBand::zeros(n, kd);
        for i in 0..n {
            a.add(i, i, 4.0 + (i % 3) as f64);
            for d in 1..=kd {
                if i + d < n {
                    a.add(i + d, i, -1.0 / (d as f64 + 0.5));
                }
            }
        }
        a
    }

    #[test]
    fn cholesky_solves_against_residual() {
        let a = test_matrix(50, 3);
        let f = a.cholesky().unwrap();
        let b: Vec<f64> = (0..50).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut x = b.clone();
        f.solve_in_place(&mut x);
        let mut r = vec![0.0; 50];
        a.mul(&x, &mut r);
        for (ri, bi) in r.iter().zip(&b) {
            assert!((ri - bi).abs() < 1e-12, "{ri} vs {bi}");
        }
    }

    #[test]
    fn a_wide_band_is_factored_and_solved() {
        // kd = 11, the wheel-force history's band (the rail's is 3): its factor solves,
        // on a matrix positive definite by its diagonal.
        let (n, kd) = (60, 11);
        let mut a = test_matrix(n, kd);
        for i in 0..n {
            a.add(i, i, 2.0);
        }
        let f = a.cholesky().unwrap();
        let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut x = b.clone();
        f.solve_in_place(&mut x);
        let mut r = vec![0.0; n];
        a.mul(&x, &mut r);
        for (ri, bi) in r.iter().zip(&b) {
            assert!((ri - bi).abs() < 1e-12, "{ri} vs {bi}");
        }
    }

    #[test]
    fn windowed_solve_matches_full_solve_near_the_load() {
        // The rail's band, and a wide one (its own loops: dot products and column updates),
        // whose influence reaches further: a window as many bands wide.
        let n = 400;
        for (kd, (lo, hi)) in [(3, (120, 280)), (11, (40, 360))] {
            let mut a = test_matrix(n, kd);
            for i in 0..n {
                a.add(i, i, 2.0 * (kd / 4) as f64);
            }
            let f = a.cholesky().unwrap();
            let mut full = vec![0.0; n];
            full[200] = 1.0;
            let mut win = full.clone();
            f.solve_in_place(&mut full);
            f.solve_window(&mut win, 200, lo, hi);
            for i in 150..250 {
                assert!((full[i] - win[i]).abs() < 1e-14, "kd {kd}, row {i}");
            }
        }
    }

    /// The row-by-row (left-looking) factor and row-form forward solve that the
    /// right-looking factor and the solve by columns replace.
    fn left_looking(a: &SymBand, b: &mut [f64]) -> Vec<f64> {
        let (n, kd, w) = (a.n, a.kd, a.kd + 1);
        let mut l = a.data.clone();
        for i in 0..n {
            let lo = i.saturating_sub(kd);
            for j in lo..=i {
                let mut s = l[i * w + kd - (i - j)];
                for k in lo.max(j.saturating_sub(kd))..j {
                    s -= l[i * w + kd - (i - k)] * l[j * w + kd - (j - k)];
                }
                l[i * w + kd - (i - j)] = if i == j { s.sqrt() } else { s / l[j * w + kd] };
            }
        }
        for i in 0..n {
            let mut s = b[i];
            for j in i.saturating_sub(kd)..i {
                s -= l[i * w + kd - (i - j)] * b[j];
            }
            b[i] = s * (1.0 / l[i * w + kd]);
        }
        l
    }

    #[test]
    fn the_factor_and_the_forward_solve_are_bit_for_bit_the_row_by_row_ones() {
        for (n, kd) in [(1, 0), (5, 3), (60, 11), (7, 9), (40, 24)] {
            let mut a = test_matrix(n, kd);
            for i in 0..n {
                a.add(i, i, 1.0 + kd as f64);
            }
            let f = a.cholesky().unwrap();
            let b: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
            let mut want = b.clone();
            let l = left_looking(&a, &mut want);
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&f.l), bits(&l), "n {n}, kd {kd}: the factor");
            // The forward half alone: a window whose backward half is empty (lo = hi).
            // (lo = hi also keeps kd = 3 off its unrolled solve.)
            let mut got = b.clone();
            f.solve_window(&mut got, 0, n, n);
            assert_eq!(bits(&got), bits(&want), "n {n}, kd {kd}: the forward solve");
        }
        assert!(SymBand::zeros(0, 2).cholesky().is_ok());
    }

    #[test]
    fn a_pivot_made_negative_by_the_updates_is_reported_with_its_value() {
        // [[1, 2], [2, 1]]: the second pivot 1 − 2² = −3.
        let mut a = SymBand::zeros(2, 1);
        a.add(0, 0, 1.0);
        a.add(1, 0, 2.0);
        a.add(1, 1, 1.0);
        assert_eq!(
            a.cholesky().unwrap_err(),
            BandError::NotPositiveDefinite {
                row: 1,
                pivot: -3.0
            }
        );
    }

    #[test]
    fn indefinite_matrix_is_reported() {
        let mut a = SymBand::zeros(3, 1);
        a.add(0, 0, 1.0);
        a.add(1, 1, -1.0);
        a.add(2, 2, 1.0);
        assert!(matches!(
            a.cholesky(),
            Err(BandError::NotPositiveDefinite { row: 1, .. })
        ));
    }
}
