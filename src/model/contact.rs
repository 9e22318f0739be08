//! The wheel–rail contact-force system of one integration step.
//!
//! After the rail and the vehicles are eliminated, the unknowns are the contact forces P,
//! one per wheel (Eqs. 8–9): (I + HᵀB⁻¹G + S·Y)·P = b. Wheels interact through the rail
//! only within a few decay lengths and through their own vehicle, so in train order the
//! matrix is banded. It is stored as a band and solved by Gaussian elimination without
//! pivoting: the matrix is the identity plus a flexibility whose diagonal dominates in
//! practice (the convective term makes it slightly non-symmetric), and a pivot check
//! turns a vanishing pivot into an error. Loss of contact is a unilateral constraint
//! handled by an active set.

/// A square banded matrix, `bw` sub- and super-diagonals, for the contact forces.
#[derive(Debug, Clone)]
pub struct ContactSystem {
    n: usize,
    bw: usize,
    /// Row-major band, `2·bw + 1` entries a row: entry (i, j) at `i·w + bw + j − i`.
    a: Vec<f64>,
    work: Vec<f64>,
    rhs: Vec<f64>,
}

impl ContactSystem {
    pub fn new(n: usize, bw: usize) -> ContactSystem {
        let bw = bw.min(n.saturating_sub(1));
        let w = 2 * bw + 1;
        ContactSystem {
            n,
            bw,
            a: vec![0.0; n * w],
            work: vec![0.0; n * w],
            rhs: vec![0.0; n],
        }
    }

    /// Columns of row `i` inside the band.
    pub fn row_range(&self, i: usize) -> std::ops::Range<usize> {
        i.saturating_sub(self.bw)..(i + self.bw + 1).min(self.n)
    }

    pub fn clear(&mut self) {
        self.a.iter_mut().for_each(|x| *x = 0.0);
    }

    /// Sets entry (i, j), which must lie in the band.
    pub fn set(&mut self, i: usize, j: usize, v: f64) {
        let w = 2 * self.bw + 1;
        self.a[i * w + self.bw + j - i] = v;
    }

    pub fn get(&self, i: usize, j: usize) -> f64 {
        let w = 2 * self.bw + 1;
        if j + self.bw < i || j > i + self.bw {
            0.0
        } else {
            self.a[i * w + self.bw + j - i]
        }
    }

    /// Row i of the stored matrix times p.
    pub fn row_dot(&self, i: usize, p: &[f64]) -> f64 {
        self.row_range(i).map(|j| self.get(i, j) * p[j]).sum()
    }

    /// Solves (I + diag(active)·A)·P = active ∘ b: rows of inactive wheels become P = 0.
    /// Returns None on a vanishing pivot.
    pub fn solve(&mut self, active: &[bool], b: &[f64], p: &mut [f64]) -> Option<()> {
        let (n, bw) = (self.n, self.bw);
        let w = 2 * bw + 1;
        for i in 0..n {
            let row = &mut self.work[i * w..(i + 1) * w];
            if active[i] {
                row.copy_from_slice(&self.a[i * w..(i + 1) * w]);
                self.rhs[i] = b[i];
            } else {
                row.iter_mut().for_each(|x| *x = 0.0);
                self.rhs[i] = 0.0;
            }
            row[bw] += 1.0;
        }
        let m = &mut self.work;
        for k in 0..n {
            let piv = m[k * w + bw];
            let scale: f64 = m[k * w..(k + 1) * w].iter().map(|x| x.abs()).sum();
            if piv.is_nan() || piv.abs() <= 1e-12 * scale {
                return None;
            }
            for i in k + 1..(k + bw + 1).min(n) {
                let f = m[i * w + bw + k - i] / piv;
                if f == 0.0 {
                    continue;
                }
                for j in k..(k + bw + 1).min(n) {
                    m[i * w + bw + j - i] -= f * m[k * w + bw + j - k];
                }
                self.rhs[i] -= f * self.rhs[k];
            }
        }
        for i in (0..n).rev() {
            let mut s = self.rhs[i];
            for j in i + 1..(i + bw + 1).min(n) {
                s -= m[i * w + bw + j - i] * p[j];
            }
            p[i] = s / m[i * w + bw];
        }
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn banded_solve_matches_dense_and_respects_inactive_rows() {
        let n = 9;
        let mut sys = ContactSystem::new(n, 2);
        let mut dense = nalgebra::DMatrix::<f64>::identity(n, n);
        for i in 0..n {
            for j in sys.row_range(i) {
                let v = if i == j {
                    1.5
                } else {
                    0.2 / (1.0 + (i + 2 * j) as f64)
                };
                sys.set(i, j, v);
                dense[(i, j)] += v;
            }
        }
        let b: Vec<f64> = (0..n).map(|i| (i as f64).cos()).collect();
        let mut p = vec![0.0; n];
        sys.solve(&vec![true; n], &b, &mut p).unwrap();
        let x = dense
            .lu()
            .solve(&nalgebra::DVector::from_vec(b.clone()))
            .unwrap();
        for i in 0..n {
            assert!((p[i] - x[i]).abs() < 1e-12);
        }
        let mut active = vec![true; n];
        active[4] = false;
        sys.solve(&active, &b, &mut p).unwrap();
        assert_eq!(p[4], 0.0);
        for i in (0..n).filter(|&i| i != 4) {
            let lhs = p[i] + sys.row_dot(i, &p);
            assert!((lhs - b[i]).abs() < 1e-12);
        }
    }
}
