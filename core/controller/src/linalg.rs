//! Fixed-size 6×6 kernels of the control cycle, on plain row-major arrays: the LU factorisation
//! behind the manipulability and the undamped velocity solve, and the damped-least-squares
//! solve of [`crate::kinematics::Kinematics`].
//!
//! The factorisation and the damped solve perform exactly the floating-point operations, in
//! exactly the order, of the nalgebra 0.35 routines they replace (`LU::new(..).determinant()`,
//! `S·Sᵀ + λ²·I`, `Cholesky::new`, `Cholesky::solve`, `Sᵀ·y`), so those results are
//! bit-identical to theirs; what they drop is the generic, dynamically-sized view machinery,
//! which cost several times the arithmetic at this size. The unit tests compare both bit for
//! bit. Rust never contracts `a * b + c` into a fused multiply-add, so the order written is the
//! order executed on every target (and `x += p` is nalgebra's `p + x`: IEEE addition commutes).

/// A 6×6 matrix, row-major: `m[row][column]`.
pub(crate) type M6 = [[f64; 6]; 6];

/// An LU factorisation with partial pivoting of a 6×6 matrix, `P a = L U`, computed as
/// nalgebra's `LU::new` does (pivot: the first row of largest magnitude; a zero column is
/// skipped; the multipliers are scaled by the reciprocal of the pivot), so that
/// [`Lu::abs_det`] is bit-identical to `LU::new(a).determinant().abs()`.
#[derive(Clone, Debug)]
pub(crate) struct Lu {
    /// `U` on and above the diagonal, the multipliers of `L` (unit diagonal) below it.
    lu: M6,
    /// The row swapped with row `i` at step `i`.
    piv: [usize; 6],
    /// `1 / U[i][i]`, as used for the multipliers.
    inv_diag: [f64; 6],
    /// A column had no non-zero pivot (the matrix is singular).
    singular: bool,
}

impl Lu {
    pub(crate) fn new(mut a: M6) -> Self {
        let mut piv = [0; 6];
        let mut inv_diag = [0.0; 6];
        let mut singular = false;
        for i in 0..6 {
            let mut p = i;
            let mut max = libm::fabs(a[i][i]);
            for (r, row) in a.iter().enumerate().skip(i + 1) {
                let v = libm::fabs(row[i]);
                if v > max {
                    max = v;
                    p = r;
                }
            }
            piv[i] = p;
            let diag = a[p][i];
            if diag == 0.0 {
                singular = true;
                continue;
            }
            // Columns left of `i` hold multipliers that no later step reads: swapping whole
            // rows is the same as nalgebra's separate swaps (and keeps `L` consistent).
            a.swap(i, p);
            let inv = 1.0 / diag;
            inv_diag[i] = inv;
            let pivot_row = a[i];
            for row in a.iter_mut().skip(i + 1) {
                let coeff = row[i] * inv;
                row[i] = coeff;
                for k in i + 1..6 {
                    row[k] += -pivot_row[k] * coeff;
                }
            }
        }
        Self {
            lu: a,
            piv,
            inv_diag,
            singular,
        }
    }

    /// `|det a|`: the product of `U`'s diagonal from the first row down, sign dropped.
    pub(crate) fn abs_det(&self) -> f64 {
        let mut det = 1.0;
        for (i, row) in self.lu.iter().enumerate() {
            det *= row[i];
        }
        libm::fabs(det)
    }

    /// `x` with `a x = b`; `None` when `a` is singular.
    pub(crate) fn solve(&self, b: &[f64; 6]) -> Option<[f64; 6]> {
        if self.singular {
            return None;
        }
        let mut x = *b;
        for i in 0..6 {
            x.swap(i, self.piv[i]);
        }
        // L y = P b (unit diagonal), then U x = y.
        for i in 0..6 {
            for r in i + 1..6 {
                x[r] -= self.lu[r][i] * x[i];
            }
        }
        for i in (0..6).rev() {
            let mut sum = x[i];
            for k in i + 1..6 {
                sum -= self.lu[i][k] * x[k];
            }
            x[i] = sum * self.inv_diag[i];
        }
        Some(x)
    }
}

/// `θ̇ = Sᵀ (S Sᵀ + λ² I)⁻¹ v` by Cholesky, as nalgebra's
/// `(s * s.transpose() + Matrix6::identity() * lambda_sq).cholesky()?.solve(&v)` followed by
/// `s.transpose() * y`. `None` when the Cholesky factorisation fails (a pivot that is zero,
/// negative or NaN).
pub(crate) fn dls(s: &M6, v: &[f64; 6], lambda_sq: f64) -> Option<[f64; 6]> {
    // Lower triangle of A = S Sᵀ + λ² I (the only part the factorisation reads): each entry is
    // the left-to-right sum of products, then the identity term (0 off the diagonal) is added.
    let mut m = [[0.0f64; 6]; 6];
    for r in 0..6 {
        for c in 0..=r {
            let mut acc = s[r][0] * s[c][0];
            for k in 1..6 {
                acc += s[r][k] * s[c][k];
            }
            m[r][c] = acc + if r == c { lambda_sq } else { 0.0 };
        }
    }
    // Cholesky–Crout by columns, in place in the lower triangle.
    for j in 0..6 {
        for k in 0..j {
            let factor = -m[j][k];
            for row in m.iter_mut().skip(j) {
                row[j] += factor * row[k];
            }
        }
        let diag = m[j][j];
        if diag == 0.0 || !(diag >= 0.0) {
            return None;
        }
        let denom = libm::sqrt(diag);
        m[j][j] = denom;
        for row in m.iter_mut().skip(j + 1) {
            row[j] /= denom;
        }
    }
    // L y = v (forward), then Lᵀ x = y (backward).
    let mut y = *v;
    for i in 0..6 {
        let coeff = y[i] / m[i][i];
        y[i] = coeff;
        for r in i + 1..6 {
            y[r] += -coeff * m[r][i];
        }
    }
    for i in (0..6).rev() {
        let mut dot = 0.0;
        for k in i + 1..6 {
            dot += m[k][i] * y[k];
        }
        y[i] = (y[i] - dot) / m[i][i];
    }
    // θ̇ = Sᵀ y.
    let mut qd = [0.0; 6];
    for (c, out) in qd.iter_mut().enumerate() {
        let mut acc = s[0][c] * y[0];
        for k in 1..6 {
            acc += s[k][c] * y[k];
        }
        *out = acc;
    }
    Some(qd)
}

#[cfg(test)]
mod tests {
    use super::{Lu, M6, dls};
    use nalgebra::{Matrix6, Vector6};

    /// A deterministic pseudo-random stream in [-1, 1).
    struct Lcg(u64);
    impl Lcg {
        fn next(&mut self) -> f64 {
            self.0 = self
                .0
                .wrapping_mul(6_364_136_223_846_793_005)
                .wrapping_add(1_442_695_040_888_963_407);
            ((self.0 >> 11) as f64 / (1u64 << 53) as f64) * 2.0 - 1.0
        }
    }

    fn rows(m: &Matrix6<f64>) -> M6 {
        let mut a = [[0.0; 6]; 6];
        for (r, row) in a.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                *x = m[(r, c)];
            }
        }
        a
    }

    fn bits(x: &[f64]) -> [u64; 6] {
        let mut b = [0; 6];
        for (o, v) in b.iter_mut().zip(x) {
            *o = v.to_bits();
        }
        b
    }

    /// Random matrices, some with repeated rows, zero columns or tiny entries (pivoting and the
    /// degenerate paths).
    fn matrices() -> impl Iterator<Item = Matrix6<f64>> {
        let mut rng = Lcg(7);
        (0..4000).map(move |n| {
            let mut m = Matrix6::from_fn(|_, _| rng.next());
            match n % 8 {
                1 => {
                    let row = m.row(2).into_owned();
                    m.set_row(4, &row);
                }
                2 => m.set_column(3, &Vector6::zeros()),
                3 => m *= 1e-160,
                4 => {
                    for r in 0..3 {
                        for c in 0..6 {
                            m[(r, c)] *= 800.0;
                        }
                    }
                }
                5 => m[(0, 0)] = 0.0,
                _ => {}
            }
            m
        })
    }

    #[test]
    fn abs_det_is_bit_identical_to_nalgebra_lu() {
        for m in matrices() {
            let ours = Lu::new(rows(&m)).abs_det();
            let theirs = libm::fabs(m.determinant());
            assert_eq!(ours.to_bits(), theirs.to_bits(), "{m}: {ours} vs {theirs}");
        }
    }

    #[test]
    fn lu_solves_accurately_and_refuses_singular_matrices() {
        let mut rng = Lcg(5);
        for (n, m) in matrices().enumerate() {
            let b = Vector6::from_fn(|_, _| rng.next());
            let lu = Lu::new(rows(&m));
            let x = lu.solve(&[b[0], b[1], b[2], b[3], b[4], b[5]]);
            match n % 8 {
                // Repeated row, zero column: singular (the repeated row only to rounding, so
                // either answer is allowed there).
                1 => {}
                2 => assert!(x.is_none(), "{m}"),
                _ => {
                    let x = Vector6::from(x.expect("regular"));
                    let theirs = m.lu().solve(&b).expect("regular");
                    let scale = theirs.norm().max(1.0);
                    assert!((x - theirs).norm() <= 1e-9 * scale, "{m}: {x} vs {theirs}");
                    let residual = m * x - b;
                    assert!(residual.norm() <= 1e-9 * scale * m.norm().max(1.0), "{m}");
                }
            }
        }
    }

    #[test]
    fn dls_is_bit_identical_to_nalgebra_cholesky() {
        let mut rng = Lcg(11);
        for (n, m) in matrices().enumerate() {
            let v = Vector6::from_fn(|_, _| rng.next() * 3.0);
            let lambda_sq = if n % 3 == 0 { 0.0 } else { rng.next().abs() * 0.0025 };
            let ours = dls(&rows(&m), &[v[0], v[1], v[2], v[3], v[4], v[5]], lambda_sq);
            let a = m * m.transpose() + Matrix6::identity() * lambda_sq;
            let theirs = a.cholesky().map(|c| m.transpose() * c.solve(&v));
            match (ours, theirs) {
                (Some(o), Some(t)) => assert_eq!(bits(&o), bits(t.as_slice()), "{m}"),
                (None, None) => {}
                (o, t) => panic!("{m}: {o:?} vs {t:?}"),
            }
        }
    }
}
