//! The normal equations of the station's fit, kept in their sparse shape.
//!
//! The unknowns are the axle coefficients α_i (paper Eq. 19) followed by a few per-channel
//! strain offsets. A basis column is non-zero only while its axle is near a measure point,
//! so two axles couple only when they are within a few metres of each other: the axle
//! block of AᵀWA is banded, with a half-bandwidth `kd` set by the densest group of axles.
//! The offsets couple to every axle of their channel and form a dense border. The matrix
//! is symmetrically scaled to unit diagonal, the band is factored by LDLᵀ in O(n·kd²),
//! and the border by a Schur complement in O(n·kd·m + n·m²): cost is linear in the
//! number of axles. The diagonal of the inverse (for the uncertainties) comes from the
//! Takahashi recurrence on the band, again O(n·kd²); no inverse is ever formed.

// Index loops mirror the recurrences they implement.
#![allow(clippy::needless_range_loop)]

/// A symmetric matrix [B C; Cᵀ D] with B banded (n×n, half-bandwidth kd) and D dense m×m.
#[derive(Debug, Clone)]
pub struct NormalMatrix {
    n: usize,
    kd: usize,
    m: usize,
    /// Row i: B[i][i−kd..=i] (entries before column 0 unused).
    band: Vec<f64>,
    /// C row-major, n×m.
    border: Vec<f64>,
    /// D row-major, m×m.
    corner: Vec<f64>,
}

/// The matrix is singular (or numerically so) at unknown `index`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Singular {
    pub index: usize,
}

impl NormalMatrix {
    pub fn zeros(n: usize, kd: usize, m: usize) -> NormalMatrix {
        let kd = kd.min(n.saturating_sub(1));
        NormalMatrix {
            n,
            kd,
            m,
            band: vec![0.0; n * (kd + 1)],
            border: vec![0.0; n * m],
            corner: vec![0.0; m * m],
        }
    }

    pub fn size(&self) -> usize {
        self.n + self.m
    }

    pub fn kd(&self) -> usize {
        self.kd
    }

    /// Adds `v` to B[i][j] (and B[j][i]); |i − j| must not exceed kd.
    pub fn add_band(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        debug_assert!(i - j <= self.kd);
        self.band[i * (self.kd + 1) + self.kd - (i - j)] += v;
    }

    /// Adds `v` to C[i][c].
    pub fn add_border(&mut self, i: usize, c: usize, v: f64) {
        self.border[i * self.m + c] += v;
    }

    /// Adds `v` to D[c][d] (and D[d][c] when c ≠ d).
    pub fn add_corner(&mut self, c: usize, d: usize, v: f64) {
        self.corner[c * self.m + d] += v;
        if c != d {
            self.corner[d * self.m + c] += v;
        }
    }

    /// The banded block's order n (the unknowns before the border).
    pub fn banded(&self) -> usize {
        self.n
    }

    /// The border's width m.
    pub fn bordered(&self) -> usize {
        self.m
    }

    /// B[i][j]: zero beyond the band.
    pub fn band_at(&self, i: usize, j: usize) -> f64 {
        self.b(i, j)
    }

    /// C[i][c].
    pub fn border_at(&self, i: usize, c: usize) -> f64 {
        self.border[i * self.m + c]
    }

    /// D[c][d].
    pub fn corner_at(&self, c: usize, d: usize) -> f64 {
        self.corner[c * self.m + d]
    }

    fn b(&self, i: usize, j: usize) -> f64 {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if i - j > self.kd {
            0.0
        } else {
            self.band[i * (self.kd + 1) + self.kd - (i - j)]
        }
    }

    /// The diagonal.
    pub fn diagonal(&self) -> Vec<f64> {
        let mut d: Vec<f64> = (0..self.n).map(|i| self.b(i, i)).collect();
        d.extend((0..self.m).map(|c| self.corner[c * self.m + c]));
        d
    }

    /// y = M·x.
    pub fn mul(&self, x: &[f64], y: &mut [f64]) {
        let (n, m, kd) = (self.n, self.m, self.kd);
        y.iter_mut().for_each(|v| *v = 0.0);
        for i in 0..n {
            for j in i.saturating_sub(kd)..=i {
                let v = self.b(i, j);
                y[i] += v * x[j];
                if j != i {
                    y[j] += v * x[i];
                }
            }
            for c in 0..m {
                let v = self.border[i * m + c];
                y[i] += v * x[n + c];
                y[n + c] += v * x[i];
            }
        }
        for c in 0..m {
            for d in 0..m {
                y[n + c] += self.corner[c * m + d] * x[n + d];
            }
        }
    }

    /// Factors the matrix scaled to unit diagonal. A pivot below `1e-11` of its diagonal
    /// (the scaled matrix is singular to working precision) is reported as [`Singular`].
    pub fn factor(&self) -> Result<Factor, Singular> {
        let (n, m, kd) = (self.n, self.m, self.kd);
        let w = kd + 1;
        let diag = self.diagonal();
        if let Some(index) = diag
            .iter()
            .position(|d| d.is_nan() || *d <= 0.0 || !d.is_finite())
        {
            return Err(Singular { index });
        }
        let scale: Vec<f64> = diag.iter().map(|d| 1.0 / d.sqrt()).collect();
        const TINY: f64 = 1e-11;
        // LDLᵀ of the scaled band: l[i*w + kd − (i−j)] = L[i][j], unit diagonal.
        let mut l = vec![0.0; n * w];
        let mut d = vec![0.0; n];
        for i in 0..n {
            let lo = i.saturating_sub(kd);
            for j in lo..=i {
                let mut s = self.b(i, j) * scale[i] * scale[j];
                let klo = lo.max(j.saturating_sub(kd));
                for k in klo..j {
                    s -= l[i * w + kd - (i - k)] * l[j * w + kd - (j - k)] * d[k];
                }
                if j == i {
                    if s.is_nan() || s <= TINY {
                        return Err(Singular { index: i });
                    }
                    d[i] = s;
                } else {
                    l[i * w + kd - (i - j)] = s / d[j];
                }
            }
        }
        let band = BandLdl { n, kd, l, d };
        // Z = B⁻¹·C (scaled), column by column; S = D − Cᵀ·Z.
        let mut z = vec![0.0; n * m];
        let mut col = vec![0.0; n];
        for c in 0..m {
            for i in 0..n {
                col[i] = self.border[i * m + c] * scale[i] * scale[n + c];
            }
            band.solve(&mut col);
            for i in 0..n {
                z[i * m + c] = col[i];
            }
        }
        let mut s = vec![0.0; m * m];
        for c in 0..m {
            for e in 0..m {
                let mut v = self.corner[c * m + e] * scale[n + c] * scale[n + e];
                for i in 0..n {
                    v -= self.border[i * m + c] * scale[i] * scale[n + c] * z[i * m + e];
                }
                s[c * m + e] = v;
            }
        }
        // Dense Cholesky of the Schur complement, lower triangle in place.
        for j in 0..m {
            let mut v = s[j * m + j];
            for k in 0..j {
                v -= s[j * m + k] * s[j * m + k];
            }
            if v.is_nan() || v <= TINY {
                return Err(Singular { index: n + j });
            }
            let r = v.sqrt();
            s[j * m + j] = r;
            for i in j + 1..m {
                let mut u = s[i * m + j];
                for k in 0..j {
                    u -= s[i * m + k] * s[j * m + k];
                }
                s[i * m + j] = u / r;
            }
        }
        Ok(Factor {
            n,
            m,
            scale,
            band,
            z,
            schur: s,
        })
    }
}

#[derive(Debug, Clone)]
struct BandLdl {
    n: usize,
    kd: usize,
    l: Vec<f64>,
    d: Vec<f64>,
}

impl BandLdl {
    fn lij(&self, i: usize, j: usize) -> f64 {
        self.l[i * (self.kd + 1) + self.kd - (i - j)]
    }

    fn solve(&self, x: &mut [f64]) {
        let (n, kd) = (self.n, self.kd);
        for i in 0..n {
            let mut s = x[i];
            for j in i.saturating_sub(kd)..i {
                s -= self.lij(i, j) * x[j];
            }
            x[i] = s;
        }
        for i in 0..n {
            x[i] /= self.d[i];
        }
        for i in (0..n).rev() {
            let mut s = x[i];
            for k in i + 1..(i + kd + 1).min(n) {
                s -= self.lij(k, i) * x[k];
            }
            x[i] = s;
        }
    }

    /// Diagonal of B⁻¹ by the Takahashi recurrence, using only entries within the band:
    /// Σ_ij = δ_ij/d_i − Σ_{k>i} L_ki·Σ_kj for j ≥ i.
    fn inverse_diagonal(&self) -> Vec<f64> {
        let (n, kd) = (self.n, self.kd);
        let w = kd + 1;
        // sigma[i*w + (j − i)] = Σ[i][j] for i ≤ j ≤ i + kd.
        let mut sigma = vec![0.0; n * w];
        let get = |sigma: &[f64], i: usize, j: usize| {
            let (i, j) = if i <= j { (i, j) } else { (j, i) };
            sigma[i * w + (j - i)]
        };
        for i in (0..n).rev() {
            let hi = (i + kd + 1).min(n);
            for j in (i + 1..hi).rev() {
                let mut s = 0.0;
                for k in i + 1..hi {
                    s -= self.lij(k, i) * get(&sigma, k, j);
                }
                sigma[i * w + (j - i)] = s;
            }
            let mut s = 1.0 / self.d[i];
            for k in i + 1..hi {
                s -= self.lij(k, i) * sigma[i * w + (k - i)];
            }
            sigma[i * w] = s;
        }
        (0..n).map(|i| sigma[i * w]).collect()
    }
}

/// The factored normal matrix.
#[derive(Debug, Clone)]
pub struct Factor {
    n: usize,
    m: usize,
    scale: Vec<f64>,
    band: BandLdl,
    z: Vec<f64>,
    /// Lower Cholesky factor of the Schur complement, m×m.
    schur: Vec<f64>,
}

impl Factor {
    /// Solves M·x = r in place.
    pub fn solve(&self, r: &mut [f64]) {
        let (n, m) = (self.n, self.m);
        for (v, s) in r.iter_mut().zip(&self.scale) {
            *v *= s;
        }
        let (r1, r2) = r.split_at_mut(n);
        // y = B⁻¹ r1; S x2 = r2 − Zᵀ r1 ... with Zᵀr1 = Cᵀ B⁻¹ r1 = Zᵀ·r1 (B symmetric).
        let mut y = r1.to_vec();
        self.band.solve(&mut y);
        for c in 0..m {
            let mut v = r2[c];
            for i in 0..n {
                v -= self.z[i * m + c] * r1[i];
            }
            r2[c] = v;
        }
        self.schur_solve(r2);
        // x1 = y − Z·x2.
        for i in 0..n {
            let mut v = y[i];
            for c in 0..m {
                v -= self.z[i * m + c] * r2[c];
            }
            r1[i] = v;
        }
        for (v, s) in r.iter_mut().zip(&self.scale) {
            *v *= s;
        }
    }

    fn schur_solve(&self, x: &mut [f64]) {
        let (m, s) = (self.m, &self.schur);
        for i in 0..m {
            let mut v = x[i];
            for k in 0..i {
                v -= s[i * m + k] * x[k];
            }
            x[i] = v / s[i * m + i];
        }
        for i in (0..m).rev() {
            let mut v = x[i];
            for k in i + 1..m {
                v -= s[k * m + i] * x[k];
            }
            x[i] = v / s[i * m + i];
        }
    }

    /// Diagonal of M⁻¹: Takahashi on the band plus the border's correction
    /// Z·S⁻¹·Zᵀ, then S⁻¹ for the offsets.
    pub fn inverse_diagonal(&self) -> Vec<f64> {
        let m = self.m;
        let mut out = self.band.inverse_diagonal();
        // S⁻¹ columns.
        let mut sinv = vec![0.0; m * m];
        for c in 0..m {
            let mut e = vec![0.0; m];
            e[c] = 1.0;
            self.schur_solve(&mut e);
            for d in 0..m {
                sinv[d * m + c] = e[d];
            }
        }
        for (i, o) in out.iter_mut().enumerate() {
            let zi = &self.z[i * m..(i + 1) * m];
            let mut v = 0.0;
            for c in 0..m {
                for d in 0..m {
                    v += zi[c] * sinv[c * m + d] * zi[d];
                }
            }
            *o += v;
        }
        out.extend((0..m).map(|c| sinv[c * m + c]));
        for (i, o) in out.iter_mut().enumerate() {
            *o *= self.scale[i] * self.scale[i];
        }
        out
    }

    /// 2-norm condition number of the column-scaled design matrix, sqrt(λmax/λmin) of
    /// the unit-diagonal normal matrix: both extremes by Lanczos, λmax on the matrix and
    /// 1/λmin on its inverse (the factor's solves).
    pub fn condition_number(&self, matrix: &NormalMatrix) -> f64 {
        let size = self.n + self.m;
        let scaled_mul = |x: &[f64], y: &mut [f64]| {
            let xs: Vec<f64> = x.iter().zip(&self.scale).map(|(a, s)| a * s).collect();
            matrix.mul(&xs, y);
            for (v, s) in y.iter_mut().zip(&self.scale) {
                *v *= s;
            }
        };
        let scaled_solve = |x: &[f64], y: &mut [f64]| {
            for ((v, a), s) in y.iter_mut().zip(x).zip(&self.scale) {
                *v = a / s;
            }
            self.solve(y);
            for (v, s) in y.iter_mut().zip(&self.scale) {
                *v /= s;
            }
        };
        let lmax = largest_eigenvalue(size, scaled_mul);
        let inv_min = largest_eigenvalue(size, scaled_solve);
        (lmax * inv_min).sqrt()
    }
}

/// Most Lanczos steps of [`largest_eigenvalue`]: where a long train's spectrum ends in
/// a dense cluster (134 axles), the largest Ritz value is then within 4·10⁻⁴ of the
/// eigenvalue, and the condition number within 3·10⁻⁴; a short train's settles to 10⁻¹⁰
/// before.
const LANCZOS_STEPS: usize = 24;

/// Lanczos steps between two looks at the largest Ritz value.
const LANCZOS_LOOK: usize = 4;

/// The largest eigenvalue of the symmetric positive operator `apply` on `size` unknowns:
/// Lanczos with full reorthogonalisation from a fixed start (so the same bits every
/// time), until the largest Ritz value moves by under 10⁻¹⁰ of itself between looks.
fn largest_eigenvalue(size: usize, mut apply: impl FnMut(&[f64], &mut [f64])) -> f64 {
    if size == 0 {
        return 0.0;
    }
    let norm = |x: &[f64]| x.iter().map(|v| v * v).sum::<f64>().sqrt();
    let mut v: Vec<f64> = (0..size)
        .map(|k| 1.0 + 0.37 * ((k * 7919) % 13) as f64)
        .collect();
    let n0 = norm(&v);
    v.iter_mut().for_each(|a| *a /= n0);
    let mut basis: Vec<Vec<f64>> = Vec::new();
    let (mut alpha, mut beta) = (Vec::new(), Vec::new());
    let mut w = vec![0.0; size];
    let mut ritz = 0.0;
    let steps = size.min(LANCZOS_STEPS);
    for step in 1..=steps {
        apply(&v, &mut w);
        let a: f64 = w.iter().zip(&v).map(|(p, q)| p * q).sum();
        basis.push(std::mem::take(&mut v));
        // Against every earlier vector (the three-term recurrence included).
        for q in &basis {
            let c: f64 = w.iter().zip(q).map(|(p, r)| p * r).sum();
            w.iter_mut().zip(q).for_each(|(p, r)| *p -= c * r);
        }
        alpha.push(a);
        let b = norm(&w);
        // An invariant subspace (b ≈ 0) holds the extreme exactly.
        let exhausted = step == steps || b <= 1e-13 * a.abs();
        if step % LANCZOS_LOOK == 0 || exhausted {
            let next = tridiagonal_largest(&alpha, &beta);
            let settled = (next - ritz).abs() <= 1e-10 * next.abs();
            ritz = next;
            if settled || exhausted {
                break;
            }
        }
        beta.push(b);
        v = w.iter().map(|p| p / b).collect();
    }
    ritz
}

/// The largest eigenvalue of the symmetric tridiagonal matrix with diagonal `a` and
/// off-diagonal `b` (b.len() = a.len() − 1 or fewer), by bisection on Sturm counts.
fn tridiagonal_largest(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len();
    let off = |i: usize| b.get(i).map_or(0.0, |v: &f64| v.abs());
    // Gershgorin bounds.
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for i in 0..n {
        let r = off(i) + if i > 0 { off(i - 1) } else { 0.0 };
        lo = lo.min(a[i] - r);
        hi = hi.max(a[i] + r);
    }
    // Eigenvalues below x: the negative pivots of T − xI.
    let below = |x: f64| {
        let mut count = 0;
        let mut d = 1.0;
        for i in 0..n {
            let b2 = if i > 0 { off(i - 1).powi(2) } else { 0.0 };
            d = a[i] - x - if i > 0 { b2 / d } else { 0.0 };
            if d == 0.0 {
                d = f64::MIN_POSITIVE;
            }
            if d < 0.0 {
                count += 1;
            }
        }
        count
    };
    for _ in 0..200 {
        let mid = 0.5 * (lo + hi);
        if mid <= lo || mid >= hi {
            break;
        }
        if below(mid) == n {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    hi
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A random-ish SPD matrix with the bordered-band pattern, and its dense copy.
    fn sample(n: usize, kd: usize, m: usize) -> (NormalMatrix, DMatrix<f64>) {
        let size = n + m;
        // G has columns with banded support plus dense border columns: M = GᵀG.
        let rows = 3 * size;
        let mut g = DMatrix::<f64>::zeros(rows, size);
        let mut seed = 12345u64;
        let mut rnd = || {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        for j in 0..n {
            // Column j lives on rows 3j .. 3(j + kd) + 3 so that only |i − j| ≤ kd overlap.
            for r in 3 * j..(3 * (j + kd) + 3).min(rows) {
                g[(r, j)] = rnd() * (1.0 + j as f64);
            }
        }
        for c in 0..m {
            for r in 0..rows {
                g[(r, n + c)] = 1.0 + 0.1 * rnd();
            }
        }
        let dense = g.transpose() * &g;
        let mut mat = NormalMatrix::zeros(n, kd, m);
        for i in 0..n {
            for j in i.saturating_sub(kd)..=i {
                mat.add_band(i, j, dense[(i, j)]);
            }
            for c in 0..m {
                mat.add_border(i, c, dense[(i, n + c)]);
            }
        }
        for c in 0..m {
            for d in 0..=c {
                mat.add_corner(c, d, dense[(n + c, n + d)]);
            }
        }
        (mat, dense)
    }

    #[test]
    fn bordered_band_matches_dense_algebra() {
        for (n, kd, m) in [(12, 2, 3), (30, 4, 9), (5, 0, 0), (8, 7, 1), (200, 5, 18)] {
            let (mat, dense) = sample(n, kd, m);
            let f = mat.factor().expect("SPD");
            let rhs: Vec<f64> = (0..n + m).map(|k| (k as f64 * 0.7).sin()).collect();
            let mut x = rhs.clone();
            f.solve(&mut x);
            let expect = dense
                .clone()
                .cholesky()
                .expect("SPD")
                .solve(&DVector::from_vec(rhs));
            let inv = dense.clone().try_inverse().expect("invertible");
            for k in 0..n + m {
                assert!(
                    (x[k] - expect[k]).abs() <= 1e-9 * expect.amax(),
                    "{n} {kd} {m}: x[{k}]"
                );
            }
            for (k, d) in f.inverse_diagonal().iter().enumerate() {
                assert!(
                    (d - inv[(k, k)]).abs() <= 1e-9 * inv[(k, k)].abs(),
                    "diag {k}"
                );
            }
            // Condition number of the unit-diagonal scaling.
            let s = DMatrix::from_diagonal(&dense.diagonal().map(|v| 1.0 / v.sqrt()));
            let e = (&s * &dense * &s).symmetric_eigenvalues();
            let exact = (e.max() / e.min()).sqrt();
            let est = f.condition_number(&mat);
            // Lanczos reaches 3·10⁻¹² here (the full space on the small cases).
            assert!(
                (est - exact).abs() <= 1e-11 * exact,
                "cond {est} vs {exact}"
            );
        }
    }

    #[test]
    fn a_repeated_column_is_singular() {
        let mut mat = NormalMatrix::zeros(3, 1, 0);
        for (i, j, v) in [(0, 0, 1.0), (1, 1, 1.0), (1, 0, 1.0), (2, 2, 1.0)] {
            mat.add_band(i, j, v);
        }
        assert_eq!(mat.factor().unwrap_err(), Singular { index: 1 });
    }
}
