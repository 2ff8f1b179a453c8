//! Solving a symmetric positive definite pentadiagonal system (bandwidth 2), the shape of the
//! rod's implicit bending step: an LDLᵀ factorisation in O(n), then three right-hand sides (the
//! x, y and z velocities) solved against it in O(n) each.

/// A symmetric pentadiagonal matrix: its diagonal and its first two sub-diagonals.
#[derive(Debug, Clone, PartialEq)]
pub struct Pentadiagonal {
    /// `a[i][i]`, n values.
    pub diag: Vec<f64>,
    /// `a[i + 1][i]`, n − 1 values (one more kept as 0 so every row has one).
    pub sub1: Vec<f64>,
    /// `a[i + 2][i]`, n − 2 values (two more kept as 0).
    pub sub2: Vec<f64>,
}

impl Pentadiagonal {
    /// The zero matrix of size `n`.
    pub fn zeros(n: usize) -> Self {
        Self {
            diag: vec![0.0; n],
            sub1: vec![0.0; n],
            sub2: vec![0.0; n],
        }
    }

    /// Its size.
    pub fn len(&self) -> usize {
        self.diag.len()
    }

    /// Whether it is empty.
    pub fn is_empty(&self) -> bool {
        self.diag.is_empty()
    }

    /// Entry (i, j) for |i − j| ≤ 2 (0 beyond the band).
    pub fn get(&self, i: usize, j: usize) -> f64 {
        let (hi, lo) = if i >= j { (i, j) } else { (j, i) };
        match hi - lo {
            0 => self.diag[lo],
            1 => self.sub1[lo],
            2 => self.sub2[lo],
            _ => 0.0,
        }
    }

    /// `y = A·x` (for checks).
    pub fn mul(&self, x: &[f64]) -> Vec<f64> {
        let n = self.len();
        (0..n)
            .map(|i| {
                let lo = i.saturating_sub(2);
                let hi = (i + 2).min(n - 1);
                (lo..=hi).map(|j| self.get(i, j) * x[j]).sum()
            })
            .collect()
    }
}

/// `A = L·D·Lᵀ` of a [`Pentadiagonal`] A, L unit lower triangular with two sub-diagonals.
#[derive(Debug, Clone, Default)]
pub struct Ldlt {
    /// The pivots' reciprocals (a solve multiplies; it never divides).
    d_inv: Vec<f64>,
    d: Vec<f64>,
    l1: Vec<f64>,
    l2: Vec<f64>,
}

/// The matrix was not positive definite (a pivot at or below zero).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct NotPositiveDefinite {
    /// The row whose pivot failed.
    pub row: usize,
}

impl Ldlt {
    /// Factors `a`, reusing this factorisation's storage.
    pub fn factor(&mut self, a: &Pentadiagonal) -> Result<(), NotPositiveDefinite> {
        let n = a.len();
        self.d_inv.resize(n, 0.0);
        self.d.resize(n, 0.0);
        self.l1.resize(n, 0.0);
        self.l2.resize(n, 0.0);
        for i in 0..n {
            let mut d = a.diag[i];
            if i >= 1 {
                d -= self.l1[i - 1] * self.l1[i - 1] * self.d[i - 1];
            }
            if i >= 2 {
                d -= self.l2[i - 2] * self.l2[i - 2] * self.d[i - 2];
            }
            if d <= 0.0 || !d.is_finite() {
                return Err(NotPositiveDefinite { row: i });
            }
            self.d[i] = d;
            self.d_inv[i] = 1.0 / d;
            // L[i+1][i] = (A[i+1][i] − L[i+1][i−1]·D[i−1]·L[i][i−1]) / D[i]
            self.l1[i] = if i + 1 < n {
                let mut s = a.sub1[i];
                if i >= 1 {
                    s -= self.l2[i - 1] * self.d[i - 1] * self.l1[i - 1];
                }
                s / d
            } else {
                0.0
            };
            self.l2[i] = if i + 2 < n { a.sub2[i] / d } else { 0.0 };
        }
        Ok(())
    }

    /// Solves `A·x = b` in place for three right-hand sides at once (the rod's x, y and z: three
    /// independent chains of dependent operations, interleaved so that each hides the others'
    /// latency).
    pub fn solve3(&self, b: &mut [Vec<f64>; 3]) {
        let n = self.d.len();
        let [x, y, z] = b;
        let (x, y, z) = (&mut x[..n], &mut y[..n], &mut z[..n]);
        for i in 1..n {
            let l1 = self.l1[i - 1];
            x[i] -= l1 * x[i - 1];
            y[i] -= l1 * y[i - 1];
            z[i] -= l1 * z[i - 1];
            if i >= 2 {
                let l2 = self.l2[i - 2];
                x[i] -= l2 * x[i - 2];
                y[i] -= l2 * y[i - 2];
                z[i] -= l2 * z[i - 2];
            }
        }
        for i in 0..n {
            let d = self.d_inv[i];
            x[i] *= d;
            y[i] *= d;
            z[i] *= d;
        }
        for i in (0..n.saturating_sub(1)).rev() {
            let l1 = self.l1[i];
            x[i] -= l1 * x[i + 1];
            y[i] -= l1 * y[i + 1];
            z[i] -= l1 * z[i + 1];
            if i + 2 < n {
                let l2 = self.l2[i];
                x[i] -= l2 * x[i + 2];
                y[i] -= l2 * y[i + 2];
                z[i] -= l2 * z[i + 2];
            }
        }
    }

    /// Solves `A·x = b` in place for one right-hand side.
    pub fn solve(&self, b: &mut [f64]) {
        let n = self.d.len();
        for i in 0..n {
            if i >= 1 {
                b[i] -= self.l1[i - 1] * b[i - 1];
            }
            if i >= 2 {
                b[i] -= self.l2[i - 2] * b[i - 2];
            }
        }
        for i in 0..n {
            b[i] *= self.d_inv[i];
        }
        for i in (0..n).rev() {
            if i + 1 < n {
                b[i] -= self.l1[i] * b[i + 1];
            }
            if i + 2 < n {
                b[i] -= self.l2[i] * b[i + 2];
            }
        }
    }
}

/// Solves the symmetric positive definite tridiagonal system with diagonal `diag` and
/// off-diagonal `off` (`off[i]` = a[i][i+1]) for `rhs` in place (Thomas' algorithm);
/// `scratch` holds the eliminated off-diagonal (at least as long as `diag`).
pub fn solve_tridiagonal(diag: &[f64], off: &[f64], rhs: &mut [f64], scratch: &mut [f64]) {
    let n = diag.len();
    if n == 0 {
        return;
    }
    let mut inv = 1.0 / diag[0];
    scratch[0] = if n > 1 { off[0] * inv } else { 0.0 };
    rhs[0] *= inv;
    for i in 1..n {
        inv = 1.0 / (diag[i] - off[i - 1] * scratch[i - 1]);
        scratch[i] = if i + 1 < n { off[i] * inv } else { 0.0 };
        rhs[i] = (rhs[i] - off[i - 1] * rhs[i - 1]) * inv;
    }
    for i in (0..n - 1).rev() {
        rhs[i] -= scratch[i] * rhs[i + 1];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_factorisation_solves_a_random_spd_system_to_rounding() {
        // A = B·Bᵀ + I with B lower bidiagonal-plus-one is pentadiagonal and SPD.
        let n = 37;
        let mut a = Pentadiagonal::zeros(n);
        let v = |k: usize| ((k * 7919 + 13) % 1000) as f64 / 500.0 - 1.0;
        for i in 0..n {
            let row = [v(3 * i), v(3 * i + 1), v(3 * i + 2)]; // B[i][i], B[i][i−1], B[i][i−2]
            let cols: Vec<(usize, f64)> = [
                (i, row[0]),
                (i.wrapping_sub(1), row[1]),
                (i.wrapping_sub(2), row[2]),
            ]
            .into_iter()
            .filter(|(c, _)| *c < n)
            .collect();
            for &(c1, b1) in &cols {
                for &(c2, b2) in &cols {
                    if c1 >= c2 && c1 - c2 <= 2 {
                        match c1 - c2 {
                            0 => a.diag[c2] += b1 * b2,
                            1 => a.sub1[c2] += b1 * b2,
                            _ => a.sub2[c2] += b1 * b2,
                        }
                    }
                }
            }
            a.diag[i] += 1.0;
        }
        let x: Vec<f64> = (0..n).map(|i| v(1000 + i)).collect();
        let mut b = a.mul(&x);
        let mut f = Ldlt::default();
        f.factor(&a).unwrap();
        let mut three = [b.clone(), b.iter().map(|v| 2.0 * v).collect(), vec![0.0; n]];
        f.solve(&mut b);
        let err = x
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-12, "{err}");
        f.solve3(&mut three);
        assert_eq!(three[0], b, "the interleaved solve is the same arithmetic");
        let doubled: Vec<f64> = b.iter().map(|v| 2.0 * v).collect();
        assert!(
            three[1]
                .iter()
                .zip(&doubled)
                .all(|(p, q)| (p - q).abs() < 1e-12)
        );
        assert!(three[2].iter().all(|v| *v == 0.0));
    }

    #[test]
    fn the_tridiagonal_solve_inverts_its_product() {
        let n = 23;
        let diag: Vec<f64> = (0..n).map(|i| 3.0 + (i % 5) as f64 * 0.1).collect();
        let off: Vec<f64> = (0..n - 1).map(|i| -1.0 + (i % 3) as f64 * 0.2).collect();
        let x: Vec<f64> = (0..n).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut b: Vec<f64> = (0..n)
            .map(|i| {
                let mut s = diag[i] * x[i];
                if i > 0 {
                    s += off[i - 1] * x[i - 1];
                }
                if i + 1 < n {
                    s += off[i] * x[i + 1];
                }
                s
            })
            .collect();
        let mut scratch = vec![0.0; n];
        solve_tridiagonal(&diag, &off, &mut b, &mut scratch);
        let err = x
            .iter()
            .zip(&b)
            .map(|(p, q)| (p - q).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-13, "{err}");
    }

    #[test]
    fn an_indefinite_matrix_is_refused() {
        let mut a = Pentadiagonal::zeros(3);
        a.diag = vec![1.0, -1.0, 1.0];
        assert_eq!(
            Ldlt::default().factor(&a),
            Err(NotPositiveDefinite { row: 1 })
        );
    }
}
