//! Small dense helpers shared by the solvers: a Givens-rotation least-squares accumulator (so
//! that tall systems are solved without forming normal equations), a pivoted Gaussian
//! elimination for the small damped systems of the refinements, rotation vectors, and
//! statistics. Plain scalar code in a fixed order; transcendental functions through `libm`.

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};

/// Least squares `min ‖A x − b‖` for `N` unknowns, the rows of `A` given one at a time and
/// folded into an upper-triangular `R` (and `Qᵀb`) by Givens rotations.
#[derive(Clone, Debug)]
pub(crate) struct GivensLstSq<const N: usize> {
    r: [[f64; N]; N],
    qtb: [f64; N],
    rows: usize,
}

impl<const N: usize> GivensLstSq<N> {
    pub(crate) fn new() -> Self {
        Self {
            r: [[0.0; N]; N],
            qtb: [0.0; N],
            rows: 0,
        }
    }

    /// Adds the row `a · x = b`.
    pub(crate) fn add_row(&mut self, a: &[f64; N], b: f64) {
        let mut row = *a;
        let mut rhs = b;
        for k in 0..N {
            if row[k] == 0.0 {
                continue;
            }
            let rkk = self.r[k][k];
            let h = libm::hypot(rkk, row[k]);
            let (c, s) = (rkk / h, row[k] / h);
            for j in k..N {
                let (x, y) = (self.r[k][j], row[j]);
                self.r[k][j] = c * x + s * y;
                row[j] = -s * x + c * y;
            }
            let (x, y) = (self.qtb[k], rhs);
            self.qtb[k] = c * x + s * y;
            rhs = -s * x + c * y;
        }
        self.rows += 1;
    }

    /// The triangular factor (row-major): `AᵀA = RᵀR`.
    pub(crate) fn r(&self) -> &[[f64; N]; N] {
        &self.r
    }

    /// Back substitution; `None` when a diagonal entry of `R` is below `1e-12` of the largest
    /// (the columns are numerically dependent).
    pub(crate) fn solve(&self) -> Option<[f64; N]> {
        let rmax = (0..N).fold(0.0_f64, |m, k| m.max(self.r[k][k].abs()));
        if !(rmax > 0.0) {
            return None;
        }
        let mut x = [0.0; N];
        for k in (0..N).rev() {
            let d = self.r[k][k];
            if d.abs() <= 1e-12 * rmax {
                return None;
            }
            let mut s = self.qtb[k];
            for j in k + 1..N {
                s -= self.r[k][j] * x[j];
            }
            x[k] = s / d;
        }
        Some(x)
    }
}

/// Solves the `n×n` row-major system `a x = b` by Gaussian elimination with partial pivoting
/// (ties by index); `None` when a pivot vanishes.
pub(crate) fn solve_dense(a: &[f64], b: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut m = a.to_vec();
    let mut x = b.to_vec();
    for col in 0..n {
        let mut piv = col;
        for row in col + 1..n {
            if m[row * n + col].abs() > m[piv * n + col].abs() {
                piv = row;
            }
        }
        let p = m[piv * n + col];
        if !(p.abs() > 0.0) || !p.is_finite() {
            return None;
        }
        if piv != col {
            for j in 0..n {
                m.swap(col * n + j, piv * n + j);
            }
            x.swap(col, piv);
        }
        for row in col + 1..n {
            let f = m[row * n + col] / m[col * n + col];
            if f == 0.0 {
                continue;
            }
            for j in col..n {
                m[row * n + j] -= f * m[col * n + j];
            }
            x[row] -= f * x[col];
        }
    }
    for col in (0..n).rev() {
        let mut s = x[col];
        for j in col + 1..n {
            s -= m[col * n + j] * x[j];
        }
        x[col] = s / m[col * n + col];
    }
    x.iter().all(|v| v.is_finite()).then_some(x)
}

/// The rotation vector `θ·axis` of a unit quaternion, `θ ∈ [0, π]` (the `w ≥ 0` hemisphere).
pub(crate) fn rotation_vector(q: &UnitQuaternion<f64>) -> Vector3<f64> {
    let q = q.quaternion();
    let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
    let s = libm::sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    if s < 1e-300 {
        return Vector3::zeros();
    }
    let theta = 2.0 * libm::atan2(s, w);
    v * (theta / s)
}

/// The rotation angle (rad, in `[0, π]`) of a unit quaternion.
pub(crate) fn rotation_angle(q: &UnitQuaternion<f64>) -> f64 {
    let q = q.quaternion();
    let v = q.imag();
    let s = libm::sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    2.0 * libm::atan2(s, q.w.abs())
}

/// The unit quaternion of the rotation vector `w` (Rodrigues, through `libm`).
pub(crate) fn quaternion_from_rotation_vector(w: &Vector3<f64>) -> UnitQuaternion<f64> {
    let theta = libm::sqrt(w.x * w.x + w.y * w.y + w.z * w.z);
    if theta < 1e-300 {
        return UnitQuaternion::identity();
    }
    let (s, c) = (libm::sin(0.5 * theta), libm::cos(0.5 * theta));
    let a = w * (s / theta);
    UnitQuaternion::new_normalize(Quaternion::new(c, a.x, a.y, a.z))
}

/// `iso · exp(δ)` with `δ = [ω, t]`: the rotation vector `ω` (rad) and translation `t` (mm) of
/// a right (body-frame) perturbation.
pub(crate) fn perturb_right(iso: &Isometry3<f64>, d: &[f64]) -> Isometry3<f64> {
    let w = Vector3::new(d[0], d[1], d[2]);
    let t = Vector3::new(d[3], d[4], d[5]);
    iso * Isometry3::from_parts(Translation3::from(t), quaternion_from_rotation_vector(&w))
}

/// Mean, sample standard deviation (`n − 1`; 0 for fewer than two values), RMS and maximum.
#[derive(Copy, Clone, Debug, PartialEq, Default)]
pub(crate) struct Stats {
    pub mean: f64,
    pub std: f64,
    pub rms: f64,
    pub max: f64,
}

pub(crate) fn stats(values: &[f64]) -> Stats {
    if values.is_empty() {
        return Stats::default();
    }
    let n = values.len() as f64;
    let mean = values.iter().sum::<f64>() / n;
    let var = if values.len() > 1 {
        values.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    let rms = libm::sqrt(values.iter().map(|v| v * v).sum::<f64>() / n);
    let max = values.iter().fold(0.0_f64, |m, v| m.max(*v));
    Stats {
        mean,
        std: libm::sqrt(var),
        rms,
        max,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn givens_matches_an_exact_overdetermined_solution() {
        let mut ls = GivensLstSq::<2>::new();
        for (a, b) in [
            ([1.0, 0.0], 1.0),
            ([0.0, 1.0], -2.0),
            ([1.0, 1.0], -1.0),
            ([2.0, -1.0], 4.0),
        ] {
            ls.add_row(&a, b);
        }
        let x = ls.solve().unwrap();
        assert!((x[0] - 1.0).abs() < 1e-14 && (x[1] + 2.0).abs() < 1e-14, "{x:?}");
    }

    #[test]
    fn givens_reports_dependent_columns() {
        let mut ls = GivensLstSq::<2>::new();
        ls.add_row(&[1.0, 2.0], 1.0);
        ls.add_row(&[2.0, 4.0], 2.0);
        assert!(ls.solve().is_none());
    }

    #[test]
    fn dense_solve_pivots() {
        let x = solve_dense(&[0.0, 1.0, 1.0, 0.0], &[2.0, 3.0], 2).unwrap();
        assert_eq!(x, vec![3.0, 2.0]);
        assert!(solve_dense(&[1.0, 2.0, 2.0, 4.0], &[1.0, 2.0], 2).is_none());
    }

    #[test]
    fn rotation_vector_round_trips() {
        let w = Vector3::new(0.3, -1.2, 0.7);
        let q = quaternion_from_rotation_vector(&w);
        assert!((rotation_vector(&q) - w).norm() < 1e-14);
        assert!((rotation_angle(&q) - w.norm()).abs() < 1e-14);
    }
}
