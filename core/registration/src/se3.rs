//! The se(3) parameterisation of pose updates, about an object's rotation centre in
//! camera-aligned axes (xreg's `SE3OptVarsLieAlg` with `CamAlignRefFrameWithCurPose`,
//! `/work/shared/notes/xreg.md` §3).
//!
//! A parameter vector `x = [ω_x, ω_y, ω_z, v_x, v_y, v_z]` (radians, millimetres) is the
//! Lie-algebra element whose exponential is
//!
//! ```text
//! R = exp([ω]×)  (Rodrigues),   t = V(ω) · v,
//! V(ω) = I + (1 − cos θ)/θ² · [ω]× + (θ − sin θ)/θ³ · [ω]×²,   θ = ‖ω‖
//! ```
//!
//! (translation coupled to rotation, as xreg; the small-angle branch uses the Taylor series
//! below θ = 1e-6 so that `x = 0` is exactly the identity). The update is applied about a
//! pivot `c` given in the camera frame with the camera's axes:
//!
//! ```text
//! ΔT(x) = Trans(c) · exp(x) · Trans(−c),      T_new = ΔT(x) · T_initial
//! ```
//!
//! so rotations turn the object about its own centre, and `v_z` is depth along the
//! principal ray (which is why registrations give the z translation a larger σ). Every
//! transcendental function is `libm`, so registrations reproduce bit for bit on every
//! platform (replay re-runs them).

use foramen_geometry::{Frame, Point, Pose};
use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// Below this rotation angle (rad) the series expansions are used.
const SMALL_ANGLE: f64 = 1e-6;

fn hat(w: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -w.z, w.y, w.z, 0.0, -w.x, -w.y, w.x, 0.0)
}

/// `exp` of `x = [ω, v]`: the rotation and translation of the rigid motion.
#[must_use]
pub fn exp(x: &[f64; 6]) -> (UnitQuaternion<f64>, Vector3<f64>) {
    let w = Vector3::new(x[0], x[1], x[2]);
    let v = Vector3::new(x[3], x[4], x[5]);
    let theta = libm::sqrt(w.x * w.x + w.y * w.y + w.z * w.z);
    let k = hat(&w);
    let k2 = k * k;
    let (a, b, c) = if theta < SMALL_ANGLE {
        let t2 = theta * theta;
        // sin θ/θ, (1 − cos θ)/θ², (θ − sin θ)/θ³ by their series.
        (1.0 - t2 / 6.0, 0.5 - t2 / 24.0, 1.0 / 6.0 - t2 / 120.0)
    } else {
        let (s, co) = (libm::sin(theta), libm::cos(theta));
        (
            s / theta,
            (1.0 - co) / (theta * theta),
            (theta - s) / (theta * theta * theta),
        )
    };
    let r = Matrix3::identity() + k * a + k2 * b;
    let vm = Matrix3::identity() + k * b + k2 * c;
    (quaternion_from_matrix(&r), vm * v)
}

/// A unit quaternion from a rotation matrix (Shepperd's method, `libm` square roots only).
#[must_use]
pub fn quaternion_from_matrix(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    let tr = m[(0, 0)] + m[(1, 1)] + m[(2, 2)];
    let q = if tr > 0.0 {
        let s = libm::sqrt(tr + 1.0) * 2.0;
        Quaternion::new(
            0.25 * s,
            (m[(2, 1)] - m[(1, 2)]) / s,
            (m[(0, 2)] - m[(2, 0)]) / s,
            (m[(1, 0)] - m[(0, 1)]) / s,
        )
    } else if m[(0, 0)] > m[(1, 1)] && m[(0, 0)] > m[(2, 2)] {
        let s = libm::sqrt(1.0 + m[(0, 0)] - m[(1, 1)] - m[(2, 2)]) * 2.0;
        Quaternion::new(
            (m[(2, 1)] - m[(1, 2)]) / s,
            0.25 * s,
            (m[(0, 1)] + m[(1, 0)]) / s,
            (m[(0, 2)] + m[(2, 0)]) / s,
        )
    } else if m[(1, 1)] > m[(2, 2)] {
        let s = libm::sqrt(1.0 + m[(1, 1)] - m[(0, 0)] - m[(2, 2)]) * 2.0;
        Quaternion::new(
            (m[(0, 2)] - m[(2, 0)]) / s,
            (m[(0, 1)] + m[(1, 0)]) / s,
            0.25 * s,
            (m[(1, 2)] + m[(2, 1)]) / s,
        )
    } else {
        let s = libm::sqrt(1.0 + m[(2, 2)] - m[(0, 0)] - m[(1, 1)]) * 2.0;
        Quaternion::new(
            (m[(1, 0)] - m[(0, 1)]) / s,
            (m[(0, 2)] + m[(2, 0)]) / s,
            (m[(1, 2)] + m[(2, 1)]) / s,
            0.25 * s,
        )
    };
    UnitQuaternion::new_normalize(q)
}

/// `log` of a rigid motion: `x = [ω, v]` with `exp(x)` equal to it (θ = ‖ω‖ ∈ [0, π]).
#[must_use]
pub fn log(rotation: &UnitQuaternion<f64>, translation: &Vector3<f64>) -> [f64; 6] {
    let q = rotation.quaternion();
    // Canonical hemisphere: w ≥ 0 gives θ ∈ [0, π].
    let (w, v) = if q.w < 0.0 { (-q.w, -q.imag()) } else { (q.w, q.imag()) };
    let s = libm::sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    let theta = 2.0 * libm::atan2(s, w);
    let omega = if s < 1e-300 { Vector3::zeros() } else { v * (theta / s) };
    let k = hat(&omega);
    // V⁻¹ = I − ½[ω]× + (1/θ² − (1 + cos θ)/(2 θ sin θ)) [ω]×²
    let coef = if theta < SMALL_ANGLE {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        1.0 / (theta * theta) - (1.0 + libm::cos(theta)) / (2.0 * theta * libm::sin(theta))
    };
    let vinv = Matrix3::identity() - k * 0.5 + k * k * coef;
    let u = vinv * translation;
    [omega.x, omega.y, omega.z, u.x, u.y, u.z]
}

/// The update `ΔT(x) = Trans(c) · exp(x) · Trans(−c)` about the pivot `c` (in frame `F`, with
/// `F`'s axes), as a pose of `F` onto itself: `T_new = ΔT(x) · T_old` for any `T_old: Pose<F, _>`.
#[must_use]
pub fn delta_about<F: Frame>(pivot: &Point<F>, x: &[f64; 6]) -> Pose<F, F> {
    let (r, t) = exp(x);
    let c = pivot.coords.coords;
    // Trans(c)·(R, t)·Trans(−c) = (R, c + t − R c)
    Pose::from_parts(c + t - r * c, r)
}

/// The parameters that give `delta` about `pivot` (the inverse of [`delta_about`]).
#[must_use]
pub fn params_about<F: Frame>(pivot: &Point<F>, delta: &Pose<F, F>) -> [f64; 6] {
    let c = pivot.coords.coords;
    let r = delta.rotation();
    // delta = (R, c + t − R c)  ⇒  t = delta.t − c + R c
    let t = delta.translation() - c + r * c;
    log(&r, &t)
}

/// Rotation angle (rad) and translation length (mm) of a rigid motion — the error measures
/// of the paper's study (`δT = T_gt⁻¹ · T_regi` for a pose of an object in the camera).
#[must_use]
pub fn magnitude<A: Frame>(delta: &Pose<A, A>) -> (f64, f64) {
    let q = delta.rotation();
    let (w, v) = (q.w.abs(), q.imag());
    let s = libm::sqrt(v.x * v.x + v.y * v.y + v.z * v.z);
    let angle = 2.0 * libm::atan2(s, w);
    let t = delta.translation();
    (angle, libm::sqrt(t.x * t.x + t.y * t.y + t.z * t.z))
}

/// A rotation about `axis` (unit, not checked) by `angle` rad, through `libm`.
#[must_use]
pub fn axis_angle(axis: &Vector3<f64>, angle: f64) -> UnitQuaternion<f64> {
    let (s, c) = (libm::sin(0.5 * angle), libm::cos(0.5 * angle));
    UnitQuaternion::new_unchecked(Quaternion::new(c, axis.x * s, axis.y * s, axis.z * s))
}

/// Rotation matrix of a unit quaternion (for callers that need the matrix).
#[must_use]
pub fn matrix(q: &UnitQuaternion<f64>) -> Matrix3<f64> {
    Rotation3::from(*q).into_inner()
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::Carm;

    #[test]
    fn zero_is_the_identity() {
        let (r, t) = exp(&[0.0; 6]);
        assert_eq!(r.angle(), 0.0);
        assert_eq!(t, Vector3::zeros());
        let d = delta_about(&Point::<Carm>::new(1.0, 2.0, 700.0), &[0.0; 6]);
        assert_eq!(d.translation(), Vector3::zeros());
    }

    #[test]
    fn log_inverts_exp() {
        for x in [
            [0.1, -0.2, 0.3, 5.0, -3.0, 20.0],
            [1e-9, 0.0, -2e-9, 1.0, 2.0, 3.0],
            [0.0, 3.0, 0.0, -1.0, 0.0, 0.5],
            [-0.7, 0.2, 0.1, 0.0, 0.0, 0.0],
        ] {
            let (r, t) = exp(&x);
            let y = log(&r, &t);
            for i in 0..6 {
                assert!((x[i] - y[i]).abs() < 1e-9, "{x:?} vs {y:?}");
            }
        }
    }

    #[test]
    fn the_pivot_stays_fixed_under_pure_rotation() {
        let c = Point::<Carm>::new(10.0, -20.0, 650.0);
        let d = delta_about(&c, &[0.2, -0.1, 0.3, 0.0, 0.0, 0.0]);
        assert!(d.transform_point(&c).distance(&c) < 1e-9);
        let x = params_about(&c, &d);
        assert!((x[0] - 0.2).abs() < 1e-12 && x[3].abs() < 1e-9);
    }

    #[test]
    fn exp_matches_nalgebra() {
        let x = [0.3, -0.4, 0.5, 1.0, 2.0, 3.0];
        let (r, _) = exp(&x);
        let n = UnitQuaternion::from_scaled_axis(Vector3::new(0.3, -0.4, 0.5));
        assert!(r.angle_to(&n) < 1e-12);
        let m = magnitude(&Pose::<Carm, Carm>::from_parts(Vector3::new(3.0, 4.0, 0.0), n));
        assert!((m.0 - n.angle()).abs() < 1e-12 && (m.1 - 5.0).abs() < 1e-12);
    }
}
