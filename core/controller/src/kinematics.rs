//! Forward and inverse kinematics of the UR10 / UR10e arm that carries the injector.
//!
//! The arm is described by standard Denavit–Hartenberg parameters ([`DhParams`]): link `i`
//! contributes `T_i = Rz(θ_i + theta_offset_i) · Tz(d_i) · Tx(a_i) · Rx(α_i)`, and the flange pose
//! is `T^RB_Flange = T_1 ⋯ T_6`. [`Kinematics`] evaluates that chain, the geometric Jacobian of
//! the needle tip, the Yoshikawa manipulability, a damped-least-squares (DLS) velocity solve with
//! adaptive damping, and an iterative DLS inverse kinematics. [`JointLimits`] holds the position,
//! velocity and acceleration limits the motion guards check.
//!
//! Lengths are millimetres and angles radians. Every transcendental function goes through `libm`
//! (directly, or through nalgebra's `libm-force`), so results are bit-identical on the host and on
//! the embedded target. Nothing here allocates; every loop is bounded.
//!
//! Translational and rotational quantities are mixed in one Jacobian, so before measuring
//! conditioning or damping a solve the linear rows are divided by the characteristic length
//! [`CHARACTERISTIC_LENGTH_MM`] (1 m, the order of the UR10's reach). The scaled Jacobian is
//! unitless (metres per radian and radians per radian), so [`Kinematics::manipulability`] can be
//! compared against a fixed threshold.

use core::f64::consts::{FRAC_PI_2, PI};

use foramen_geometry::nalgebra::{Isometry3, Matrix6, Quaternion, Translation3, UnitQuaternion, Vector3, Vector6};
use foramen_geometry::{Flange, Frame, NeedleTip, Pose, RobotBase};
use serde::{Deserialize, Serialize};

use crate::linalg::{self, Lu, M6};

/// Characteristic length (mm) used to balance the Jacobian's linear rows against its angular
/// rows: linear velocities are divided by it, so a 1 m/s tip speed weighs the same as 1 rad/s.
/// One metre is the order of magnitude of the UR10's reach (1300 mm), which keeps the scaled
/// singular values of a typical posture near one.
pub const CHARACTERISTIC_LENGTH_MM: f64 = 1000.0;

/// The largest change of any joint (rad) that one iteration of [`Kinematics::inverse`] may make;
/// longer steps are shortened along their own direction. This keeps the linearisation valid
/// when the seed is far from the solution.
pub const IK_MAX_STEP_RAD: f64 = 0.25;

/// Which Universal Robots arm the kinematics describe.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum RobotModel {
    /// UR10 of the CB3 generation.
    Ur10,
    /// UR10e (e-Series).
    Ur10e,
}

/// Standard Denavit–Hartenberg parameters of a six-joint arm (lengths in mm, angles in rad).
///
/// Link `i` (index `i - 1`) is `T_i = Rz(θ_i + theta_offset[i-1]) · Tz(d[i-1]) · Tx(a[i-1]) ·
/// Rx(alpha[i-1])`; joint `i` rotates about the z axis of frame `i - 1`.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DhParams {
    /// Link offsets `d_i` along the previous z axis (mm).
    pub d: [f64; 6],
    /// Link lengths `a_i` along the new x axis (mm).
    pub a: [f64; 6],
    /// Link twists `α_i` about the new x axis (rad).
    pub alpha: [f64; 6],
    /// Constant offsets added to the joint angles (rad); zero for the nominal UR models.
    pub theta_offset: [f64; 6],
}

impl DhParams {
    /// The nominal (uncalibrated) parameters published by Universal Robots for `model`.
    #[must_use]
    pub const fn nominal(model: RobotModel) -> Self {
        let (d1, a2, a3, d4, d5, d6) = match model {
            RobotModel::Ur10 => (127.3, -612.0, -572.3, 163.941, 115.7, 92.2),
            RobotModel::Ur10e => (180.7, -612.7, -571.55, 174.15, 119.85, 116.55),
        };
        Self {
            d: [d1, 0.0, 0.0, d4, d5, d6],
            a: [0.0, a2, a3, 0.0, 0.0, 0.0],
            alpha: [FRAC_PI_2, 0.0, 0.0, FRAC_PI_2, -FRAC_PI_2, 0.0],
            theta_offset: [0.0; 6],
        }
    }

    /// True when every parameter is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.d
            .iter()
            .chain(self.a.iter())
            .chain(self.alpha.iter())
            .chain(self.theta_offset.iter())
            .all(|v| v.is_finite())
    }
}

/// Joint-space limits: positions (rad), velocities (rad/s) and accelerations (rad/s²), per joint
/// (index 0 is the base joint, index 5 the last wrist joint).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JointLimits {
    /// Lower position limit of each joint (rad).
    pub position_min: [f64; 6],
    /// Upper position limit of each joint (rad).
    pub position_max: [f64; 6],
    /// Largest permitted joint speed magnitude (rad/s).
    pub velocity_max: [f64; 6],
    /// Largest permitted joint acceleration magnitude (rad/s²).
    pub acceleration_max: [f64; 6],
}

/// The acceleration limit (rad/s²) [`JointLimits::mechanical`] uses for every joint. This is our
/// configured value for slow, supervised needle positioning, not a Universal Robots datasheet
/// figure.
pub const DEFAULT_ACCELERATION_MAX: f64 = 2.5;

impl JointLimits {
    /// The mechanical limits of `model`.
    ///
    /// Positions are ±2π for every joint except the elbow (joint 3, index 2), which is limited
    /// to ±π to avoid self-collision, as the ROS `ur_description` does. Speeds are the datasheet
    /// maxima, identical for the UR10 and UR10e: 120 °/s (2π/3 rad/s) for the base and shoulder,
    /// 180 °/s (π rad/s) for the elbow and the three wrist joints. Accelerations are
    /// [`DEFAULT_ACCELERATION_MAX`], our configured value.
    #[must_use]
    pub const fn mechanical(model: RobotModel) -> Self {
        // Both models share the same joint ranges and speed limits.
        match model {
            RobotModel::Ur10 | RobotModel::Ur10e => {}
        }
        let two_pi = 2.0 * PI;
        let slow = 2.0 * PI / 3.0;
        Self {
            position_min: [-two_pi, -two_pi, -PI, -two_pi, -two_pi, -two_pi],
            position_max: [two_pi, two_pi, PI, two_pi, two_pi, two_pi],
            velocity_max: [slow, slow, PI, PI, PI, PI],
            acceleration_max: [DEFAULT_ACCELERATION_MAX; 6],
        }
    }

    /// The same limits with each position range shrunk by `margin_rad` at both ends. Where the
    /// margin exceeds half of a joint's range, that joint's range collapses to its midpoint. A
    /// negative margin widens the ranges. Velocity and acceleration limits are unchanged.
    #[must_use]
    pub fn with_margin(&self, margin_rad: f64) -> JointLimits {
        let mut out = *self;
        for i in 0..6 {
            let lo = self.position_min[i] + margin_rad;
            let hi = self.position_max[i] - margin_rad;
            if lo <= hi {
                out.position_min[i] = lo;
                out.position_max[i] = hi;
            } else {
                let mid = 0.5 * (self.position_min[i] + self.position_max[i]);
                out.position_min[i] = mid;
                out.position_max[i] = mid;
            }
        }
        out
    }

    /// True when every limit is finite, every position range is non-empty (`min ≤ max`) and every
    /// velocity and acceleration limit is positive.
    #[must_use]
    pub fn is_consistent(&self) -> bool {
        (0..6).all(|i| {
            let lo = self.position_min[i];
            let hi = self.position_max[i];
            let v = self.velocity_max[i];
            let a = self.acceleration_max[i];
            lo.is_finite() && hi.is_finite() && lo <= hi && v.is_finite() && v > 0.0 && a.is_finite() && a > 0.0
        })
    }

    /// The joint closest to a position limit and its distance to that limit (rad): the minimum
    /// over joints of `min(q - position_min, position_max - q)`. The distance is negative when
    /// the joint is outside its range; a non-finite joint value reports `f64::NEG_INFINITY`. On
    /// ties the lowest index is reported.
    #[must_use]
    pub fn position_margin(&self, q: &[f64; 6]) -> (usize, f64) {
        let mut worst = (0, f64::INFINITY);
        for (i, &qi) in q.iter().enumerate() {
            let below = qi - self.position_min[i];
            let above = self.position_max[i] - qi;
            let m = if below.is_nan() || above.is_nan() {
                f64::NEG_INFINITY
            } else {
                below.min(above)
            };
            if m < worst.1 {
                worst = (i, m);
            }
        }
        worst
    }

    /// True when every joint lies within its position range (limits included).
    #[must_use]
    pub fn contains(&self, q: &[f64; 6]) -> bool {
        self.position_margin(q).1 >= 0.0
    }

    /// The first joint whose speed magnitude exceeds its limit (or is not finite), with the
    /// offending joint velocity (rad/s); `None` when every joint is within its limit.
    #[must_use]
    pub fn check_velocity(&self, qd: &[f64; 6]) -> Option<(usize, f64)> {
        qd.iter()
            .enumerate()
            .find(|&(i, &v)| !v.is_finite() || libm::fabs(v) > self.velocity_max[i])
            .map(|(i, &v)| (i, v))
    }

    /// The first joint whose acceleration `(qd_new - qd_old) / dt` exceeds its limit in magnitude
    /// (or is not finite), with that acceleration (rad/s²); `None` when every joint is within its
    /// limit. A `dt` that is not finite and positive cannot bound anything and is reported as
    /// `Some((0, f64::INFINITY))`.
    #[must_use]
    pub fn check_acceleration(&self, qd_new: &[f64; 6], qd_old: &[f64; 6], dt: f64) -> Option<(usize, f64)> {
        if !(dt.is_finite() && dt > 0.0) {
            return Some((0, f64::INFINITY));
        }
        (0..6)
            .map(|i| (i, (qd_new[i] - qd_old[i]) / dt))
            .find(|&(i, acc)| !acc.is_finite() || libm::fabs(acc) > self.acceleration_max[i])
    }

    /// `q` with every joint moved into its position range.
    fn clamp_position(&self, q: &[f64; 6]) -> [f64; 6] {
        let mut out = *q;
        for (i, qi) in out.iter_mut().enumerate() {
            *qi = qi.max(self.position_min[i]).min(self.position_max[i]);
        }
        out
    }
}

/// Parameters of the adaptive damping used by [`Kinematics::dls_solve`].
///
/// The damping factor follows Nakamura & Hanafusa (1986): with `w` the manipulability of the
/// scaled Jacobian and `w0` the threshold, `λ² = 0` when `w ≥ w0` (an exact solve), otherwise
/// `λ² = λ_max² · (1 − (w/w0)²)`, which rises smoothly to `λ_max²` at the singularity.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DlsParams {
    /// Manipulability `w0` (unitless, on the scaled Jacobian) below which damping is applied.
    pub manipulability_threshold: f64,
    /// Damping factor `λ_max` at the singularity (unitless, on the scaled Jacobian).
    pub lambda_max: f64,
}

impl Default for DlsParams {
    /// `w0 = 0.02`, `λ_max = 0.05`.
    ///
    /// With `L = 1 m` the scaled manipulability of the UR10 (and, within 1 %, the UR10e) is
    /// `|sin θ3 · sin θ5 · a2 · a3 · r|`, where `a2 · a3 ≈ 0.35 m²` and
    /// `r = a2 cos θ2 + a3 cos(θ2+θ3) + d5 sin(θ2+θ3+θ4)` is the distance (m) of the wrist from
    /// the base axis; it peaks at about 0.35. Ordinary working postures sit around 0.05–0.3.
    /// `w0 = 0.02` (about 6 % of the peak) is reached only close to a singularity: with the other
    /// factors typical (`r ≈ 0.6 m`, `sin θ3 ≈ 0.9`) it means `|sin θ5| ≈ 0.1`, i.e. the wrist
    /// within about 6° of alignment; with the elbow and wrist at their best it means the wrist
    /// within about 6 cm of the base axis. So the solve is exact wherever the procedure normally
    /// works and damping only engages on the way into a singularity.
    ///
    /// `λ_max = 0.05` is small against the scaled singular values of ordinary postures (about
    /// 0.15–2.2), so tracking is barely disturbed just below the threshold, yet it bounds the
    /// joint-rate response to `|θ̇| ≤ |v_scaled| / (2 λ_max) = 10 · |v_scaled|`: a 100 mm/s tip
    /// command can never ask for more than about 1 rad/s, even exactly at a singularity.
    fn default() -> Self {
        Self {
            manipulability_threshold: 0.02,
            lambda_max: 0.05,
        }
    }
}

/// The kinematic model of the arm: its DH parameters and the functions evaluated on them.
///
/// The sines and cosines of the constant link twists α (and of their halves) are computed once
/// at construction (they are a pure function of the DH parameters, so serialising only the DH
/// parameters loses nothing).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(from = "DhParams", into = "DhParams")]
pub struct Kinematics {
    dh: DhParams,
    /// `(sin α/2, cos α/2)` per link.
    alpha_half: [(f64, f64); 6],
    /// `(sin α, cos α)` per link.
    alpha_sc: [(f64, f64); 6],
}

impl From<DhParams> for Kinematics {
    fn from(dh: DhParams) -> Self {
        Kinematics::new(dh)
    }
}

impl From<Kinematics> for DhParams {
    fn from(k: Kinematics) -> Self {
        k.dh
    }
}

/// The error between two poses of the same frame in the robot base, as a twist (the motion that
/// takes `current` to `target` in unit time): rows 0..3 are `target − current` positions (mm),
/// rows 3..6 the rotation vector (rad) of `R_target · R_currentᵀ`, both in the base frame.
#[must_use]
pub fn pose_error<F: Frame>(target: &Pose<RobotBase, F>, current: &Pose<RobotBase, F>) -> Vector6<f64> {
    let dp = target.translation() - current.translation();
    let dr = (target.rotation() * current.rotation().inverse()).scaled_axis();
    Vector6::new(dp.x, dp.y, dp.z, dr.x, dr.y, dr.z)
}

/// The transform of one standard DH link, `Rz(θ) · Tz(d) · Tx(a) · Rx(α)`.
fn dh_link(theta: f64, d: f64, a: f64, (sa, ca): (f64, f64)) -> Isometry3<f64> {
    // `sincos` is bit-identical to separate `sin` and `cos` calls, with one argument reduction.
    let (sh, ch) = libm::sincos(0.5 * theta);
    // Double-angle identities: two transcendental calls per link instead of four.
    let (st, ct) = (2.0 * sh * ch, (ch - sh) * (ch + sh));
    // Rz(θ)·Rx(α) as a quaternion: (cos θ/2, 0, 0, sin θ/2) ⊗ (cos α/2, sin α/2, 0, 0).
    let rotation = UnitQuaternion::new_unchecked(Quaternion::new(ch * ca, ch * sa, sh * sa, sh * ca));
    Isometry3::from_parts(Translation3::new(a * ct, a * st, d), rotation)
}

/// The dimensionally balanced Jacobian of one posture (linear rows divided by
/// [`CHARACTERISTIC_LENGTH_MM`]) with its manipulability, computed once and shared by the
/// singularity guard and the velocity solve of a control cycle.
/// [`Kinematics::manipulability`] and [`Kinematics::dls_solve`] are this type's methods on a
/// fresh value.
#[derive(Clone, Debug)]
pub struct BalancedJacobian {
    /// The scaled Jacobian, row-major.
    s: M6,
    /// Its LU factors (none when the Jacobian is not finite).
    lu: Option<Lu>,
    /// `|det s|`, or NaN when the Jacobian is not finite.
    w: f64,
}

impl BalancedJacobian {
    /// Balances the raw Jacobian `j` of [`Kinematics::jacobian`] and takes its determinant.
    #[must_use]
    pub fn new(j: &Matrix6<f64>) -> Self {
        let mut s = [[0.0; 6]; 6];
        let mut finite = true;
        for (r, row) in s.iter_mut().enumerate() {
            for (c, x) in row.iter_mut().enumerate() {
                let v = j[(r, c)];
                finite &= v.is_finite();
                *x = if r < 3 { v / CHARACTERISTIC_LENGTH_MM } else { v };
            }
        }
        let lu = finite.then(|| Lu::new(s));
        let w = lu.as_ref().map_or(f64::NAN, Lu::abs_det);
        Self { s, lu, w }
    }

    /// Yoshikawa's manipulability of the balanced Jacobian (see
    /// [`Kinematics::manipulability`]); NaN when the Jacobian is not finite.
    #[must_use]
    pub fn manipulability(&self) -> f64 {
        self.w
    }

    /// The damped-least-squares joint rates for `twist` (see [`Kinematics::dls_solve`]).
    #[must_use]
    pub fn dls_solve(&self, twist: &Vector6<f64>, params: &DlsParams) -> Option<Vector6<f64>> {
        let Some(lu) = &self.lu else { return None };
        if self.w.is_nan() || !twist.iter().all(|v| v.is_finite()) {
            return None;
        }
        let w = self.w;
        let w0 = params.manipulability_threshold;
        let lambda_sq = if w >= w0 {
            0.0
        } else {
            let r = w / w0;
            params.lambda_max * params.lambda_max * (1.0 - r * r)
        };
        if !lambda_sq.is_finite() {
            return None;
        }
        let mut v = [twist[0], twist[1], twist[2], twist[3], twist[4], twist[5]];
        for x in v.iter_mut().take(3) {
            *x /= CHARACTERISTIC_LENGTH_MM;
        }
        // Undamped, the solve is `s⁻¹ v` from the LU factors the manipulability came from
        // (conditioned as `s`, where the normal equations would square its condition number);
        // damped, Cholesky of `s sᵀ + λ² I`.
        let qd = if lambda_sq == 0.0 {
            lu.solve(&v)?
        } else {
            linalg::dls(&self.s, &v, lambda_sq)?
        };
        qd.iter().all(|c| c.is_finite()).then(|| Vector6::from(qd))
    }
}

impl Kinematics {
    /// A model from explicit (e.g. calibrated) DH parameters.
    #[must_use]
    pub fn new(dh: DhParams) -> Self {
        let mut alpha_half = [(0.0, 1.0); 6];
        let mut alpha_sc = [(0.0, 1.0); 6];
        for ((h, f), a) in alpha_half.iter_mut().zip(alpha_sc.iter_mut()).zip(dh.alpha) {
            *h = libm::sincos(0.5 * a);
            *f = libm::sincos(a);
        }
        Self {
            dh,
            alpha_half,
            alpha_sc,
        }
    }

    /// The nominal model of `model`.
    #[must_use]
    pub fn nominal(model: RobotModel) -> Self {
        Self::new(DhParams::nominal(model))
    }

    /// The DH parameters of this model.
    #[must_use]
    pub const fn dh(&self) -> &DhParams {
        &self.dh
    }

    /// The pose of the flange in the robot base at joint angles `q` (rad).
    #[must_use]
    pub fn forward(&self, q: &[f64; 6]) -> Pose<RobotBase, Flange> {
        Pose::from_isometry(self.forward_all(q)[6])
    }

    /// The pose of the needle tip in the robot base at `q`, given the calibrated tool transform
    /// `T^Flange_Tip`.
    #[must_use]
    pub fn tool_pose(&self, q: &[f64; 6], tool: &Pose<Flange, NeedleTip>) -> Pose<RobotBase, NeedleTip> {
        self.forward(q) * *tool
    }

    /// The DH frames at `q`, all in the robot base: element 0 is the base itself (identity) and
    /// element `i` is frame `i`, after joint `i`'s link transform; element 6 is the flange.
    /// Joint `i + 1` rotates about the z axis of element `i`.
    #[must_use]
    pub fn forward_all(&self, q: &[f64; 6]) -> [Isometry3<f64>; 7] {
        let dh = &self.dh;
        let mut frames = [Isometry3::identity(); 7];
        for i in 0..6 {
            let link = dh_link(q[i] + dh.theta_offset[i], dh.d[i], dh.a[i], self.alpha_half[i]);
            let mut next = frames[i] * link;
            // One Newton step back to unit norm (the drift of a product of unit quaternions is
            // a few ulp, so this is exact to rounding, without a square root and a division on
            // the chain from one link to the next).
            next.rotation.renormalize_fast();
            frames[i + 1] = next;
        }
        frames
    }

    /// The geometric Jacobian of the needle tip (origin of [`NeedleTip`]) at `q`, expressed in
    /// the robot base frame.
    ///
    /// Rows 0..3 map joint rates to the tip's linear velocity (mm/s per rad/s), rows 3..6 to the
    /// tool's angular velocity (rad/s per rad/s). Column `i` is `[z_i × (p_tip − p_i); z_i]`,
    /// with `z_i`, `p_i` the axis and origin of joint `i + 1` (frame `i` of
    /// [`Kinematics::forward_all`]).
    ///
    /// This runs every control cycle, so the DH chain is composed here with rotation matrices,
    /// whose columns are the axes the Jacobian needs: with `x, y, z` the axes of frame `i` and
    /// `u = cos θ x + sin θ y`, `v = cos θ y − sin θ x`, frame `i + 1` has axes
    /// `u, cos α v + sin α z, cos α z − sin α v` and origin `p + a u + d z` (about half the
    /// arithmetic of composing quaternion isometries, and no renormalisation). It agrees with
    /// [`Kinematics::forward_all`] to rounding.
    #[must_use]
    pub fn jacobian(&self, q: &[f64; 6], tool: &Pose<Flange, NeedleTip>) -> Matrix6<f64> {
        let dh = &self.dh;
        let (mut x, mut y, mut z) = (Vector3::x(), Vector3::y(), Vector3::z());
        let mut p = Vector3::zeros();
        let mut axes = [Vector3::zeros(); 6];
        let mut origins = [Vector3::zeros(); 6];
        for i in 0..6 {
            axes[i] = z;
            origins[i] = p;
            let (st, ct) = libm::sincos(q[i] + dh.theta_offset[i]);
            let (sa, ca) = self.alpha_sc[i];
            let u = x * ct + y * st;
            let v = y * ct - x * st;
            p += u * dh.a[i] + z * dh.d[i];
            x = u;
            y = v * ca + z * sa;
            z = z * ca - v * sa;
        }
        let t = tool.isometry().translation.vector;
        let tip = p + x * t.x + y * t.y + z * t.z;
        let mut j = Matrix6::zeros();
        for i in 0..6 {
            let lin = axes[i].cross(&(tip - origins[i]));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&axes[i]);
        }
        j
    }

    /// The geometric Jacobian of point `p` (base coordinates, mm) from precomputed DH frames.
    fn jacobian_from_frames(frames: &[Isometry3<f64>; 7], p: &Vector3<f64>) -> Matrix6<f64> {
        let mut j = Matrix6::zeros();
        for (i, frame) in frames.iter().take(6).enumerate() {
            let z = frame.rotation * Vector3::z();
            let lin = z.cross(&(p - frame.translation.vector));
            j.fixed_view_mut::<3, 1>(0, i).copy_from(&lin);
            j.fixed_view_mut::<3, 1>(3, i).copy_from(&z);
        }
        j
    }

    /// Yoshikawa's manipulability `w = sqrt(|det(J Jᵀ)|)` of the dimensionally balanced Jacobian
    /// (linear rows of `j` divided by [`CHARACTERISTIC_LENGTH_MM`]), so `w` is unitless. `j` is the
    /// raw Jacobian as returned by [`Kinematics::jacobian`].
    ///
    /// For the square 6×6 Jacobian this equals `|det J|`, which is what is computed (it avoids
    /// squaring the condition number). `w` is zero at a singularity and does not depend on the
    /// tool offset. A non-finite Jacobian gives NaN.
    #[must_use]
    pub fn manipulability(j: &Matrix6<f64>) -> f64 {
        BalancedJacobian::new(j).manipulability()
    }

    /// Damped-least-squares joint rates for a desired tool twist: `θ̇ = Jᵀ (J Jᵀ + λ² I)⁻¹ v`,
    /// evaluated on the dimensionally balanced Jacobian (linear rows of `j` and of `twist`
    /// divided by [`CHARACTERISTIC_LENGTH_MM`]), with the adaptive damping of [`DlsParams`].
    ///
    /// `j` is the raw Jacobian of [`Kinematics::jacobian`]; `twist` is `[v (mm/s); ω (rad/s)]` in
    /// the base frame; the result is in rad/s. Away from singularities (`w ≥ w0`) this is the
    /// exact inverse `J⁻¹ v`, and is computed as such (by LU with partial pivoting, the same
    /// factorisation that gives `w`); below `w0`, by Cholesky of `J Jᵀ + λ² I`. Returns `None`
    /// when an input or the result is not finite, or when the system cannot be factorised
    /// (singular with no damping).
    #[must_use]
    pub fn dls_solve(j: &Matrix6<f64>, twist: &Vector6<f64>, params: &DlsParams) -> Option<Vector6<f64>> {
        BalancedJacobian::new(j).dls_solve(twist, params)
    }

    /// Inverse kinematics by iterated damped least squares from `seed`.
    ///
    /// Each iteration computes the flange pose error twist ([`pose_error`]), solves
    /// [`Kinematics::dls_solve`] with the default [`DlsParams`] for a joint step, shortens the
    /// step so no joint moves more than [`IK_MAX_STEP_RAD`], and clamps the result into `limits`.
    /// It stops as soon as the position error is at most `tol_mm` and the rotation error at most
    /// `tol_rad`. At most `max_iter` steps are taken; the result is deterministic and nothing is
    /// allocated.
    ///
    /// Returns `None` when the inputs are not finite, the tolerances not satisfied within
    /// `max_iter` steps, a solve fails, or the solution lies outside `limits`.
    #[must_use]
    pub fn inverse(
        &self,
        target: &Pose<RobotBase, Flange>,
        seed: &[f64; 6],
        limits: &JointLimits,
        max_iter: usize,
        tol_mm: f64,
        tol_rad: f64,
    ) -> Option<[f64; 6]> {
        if !target.is_finite() || !seed.iter().all(|v| v.is_finite()) || tol_mm.is_nan() || tol_rad.is_nan() {
            return None;
        }
        let params = DlsParams::default();
        let mut q = limits.clamp_position(seed);
        for iter in 0..=max_iter {
            let frames = self.forward_all(&q);
            let current = Pose::<RobotBase, Flange>::from_isometry(frames[6]);
            let e = pose_error(target, &current);
            let lin = e.fixed_rows::<3>(0).norm();
            let ang = e.fixed_rows::<3>(3).norm();
            if lin <= tol_mm && ang <= tol_rad {
                return limits.contains(&q).then_some(q);
            }
            if iter == max_iter {
                break;
            }
            let j = Self::jacobian_from_frames(&frames, &frames[6].translation.vector);
            let dq = Self::dls_solve(&j, &e, &params)?;
            let largest = dq.iter().fold(0.0_f64, |m, v| m.max(libm::fabs(*v)));
            let scale = if largest > IK_MAX_STEP_RAD {
                IK_MAX_STEP_RAD / largest
            } else {
                1.0
            };
            for (qi, dqi) in q.iter_mut().zip(dq.iter()) {
                *qi += scale * dqi;
            }
            q = limits.clamp_position(&q);
        }
        None
    }
}

#[cfg(test)]
mod tests {
    use super::{CHARACTERISTIC_LENGTH_MM, DhParams, DlsParams, JointLimits, Kinematics, RobotModel, pose_error};
    use core::f64::consts::{FRAC_PI_2, PI};
    use foramen_geometry::nalgebra::{Matrix6, UnitQuaternion, Vector3, Vector6};
    use foramen_geometry::{Flange, NeedleTip, Pose, RobotBase};

    /// Deterministic, well-spread test configurations (none singular).
    const CONFIGS: [[f64; 6]; 5] = [
        [0.3, -1.2, 1.4, -1.8, -1.5, 0.2],
        [-0.7, -2.0, 2.1, -0.5, 1.1, -2.3],
        [1.9, -0.6, -1.3, 2.4, 0.7, 1.0],
        [-2.5, -1.0, 0.9, -2.9, -0.4, 3.0],
        [0.05, -1.57, 1.2, -1.2, 1.57, 0.0],
    ];

    fn needle_tool() -> Pose<Flange, NeedleTip> {
        // A needle 180 mm out from the flange, slightly off-axis and tilted.
        Pose::from_parts(
            Vector3::new(12.0, -7.5, 180.0),
            UnitQuaternion::from_euler_angles(0.2, -0.35, 0.6),
        )
    }

    fn add_to_joint(q: &[f64; 6], i: usize, h: f64) -> [f64; 6] {
        let mut out = *q;
        out[i] += h;
        out
    }

    #[test]
    fn ur10_zero_configuration_flange() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let pose = k.forward(&[0.0; 6]);
        let p = pose.translation();
        assert!((p.x - (-1184.3)).abs() < 1e-9, "x = {}", p.x);
        assert!((p.y - (-256.141)).abs() < 1e-9, "y = {}", p.y);
        assert!((p.z - 11.6).abs() < 1e-9, "z = {}", p.z);
        // The twists sum to +π/2 about x.
        let expected = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), FRAC_PI_2);
        assert!(pose.rotation().angle_to(&expected) < 1e-12);
    }

    #[test]
    fn ur10e_zero_configuration_flange() {
        let k = Kinematics::nominal(RobotModel::Ur10e);
        let p = k.forward(&[0.0; 6]).translation();
        assert!((p.x - (-612.7 - 571.55)).abs() < 1e-9);
        assert!((p.y - (-174.15 - 116.55)).abs() < 1e-9);
        assert!((p.z - (180.7 - 119.85)).abs() < 1e-9);
    }

    #[test]
    fn theta_offset_shifts_joint_angles() {
        let mut dh = DhParams::nominal(RobotModel::Ur10);
        dh.theta_offset = [0.1, -0.2, 0.3, -0.4, 0.5, -0.6];
        let shifted = Kinematics::new(dh);
        let plain = Kinematics::nominal(RobotModel::Ur10);
        let q = CONFIGS[0];
        let mut q_plus = q;
        for (qi, off) in q_plus.iter_mut().zip(dh.theta_offset.iter()) {
            *qi += off;
        }
        let (dp, dr) = shifted.forward(&q).difference(&plain.forward(&q_plus));
        assert!(dp < 1e-9 && dr < 1e-12);
        assert_eq!(shifted.dh(), &dh);
    }

    #[test]
    fn forward_all_is_consistent_with_forward() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        for q in &CONFIGS {
            let frames = k.forward_all(q);
            assert_eq!(frames[0], foramen_geometry::nalgebra::Isometry3::identity());
            assert_eq!(frames[6], *k.forward(q).isometry());
            for f in &frames {
                assert!((f.rotation.quaternion().norm() - 1.0).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn tool_pose_composes_forward_and_tool() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let tool = needle_tool();
        let q = CONFIGS[1];
        let tip = k.tool_pose(&q, &tool);
        let expected = k.forward(&q).isometry() * tool.isometry();
        assert_eq!(tip.isometry(), &expected);
    }

    #[test]
    fn jacobian_matches_central_finite_differences() {
        let h = 1e-6;
        let tool = needle_tool();
        for model in [RobotModel::Ur10, RobotModel::Ur10e] {
            let k = Kinematics::nominal(model);
            // Include a singular configuration: the geometric Jacobian is still the derivative.
            let singular = [0.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0];
            for q in CONFIGS.iter().chain(core::iter::once(&singular)) {
                let j = k.jacobian(q, &tool);
                for i in 0..6 {
                    let plus = k.tool_pose(&add_to_joint(q, i, h), &tool);
                    let minus = k.tool_pose(&add_to_joint(q, i, -h), &tool);
                    let lin_fd = (plus.translation() - minus.translation()) / (2.0 * h);
                    let ang_fd = (plus.rotation() * minus.rotation().inverse()).scaled_axis() / (2.0 * h);
                    let lin = j.fixed_view::<3, 1>(0, i).into_owned();
                    let ang = j.fixed_view::<3, 1>(3, i).into_owned();
                    let lin_err = (lin - lin_fd).norm();
                    let ang_err = (ang - ang_fd).norm();
                    assert!(
                        lin_err <= 1e-5 * lin.norm().max(1.0),
                        "{model:?} q={q:?} col {i}: linear error {lin_err}"
                    );
                    assert!(ang_err <= 1e-5, "{model:?} q={q:?} col {i}: angular error {ang_err}");
                }
            }
        }
    }

    #[test]
    fn jacobian_agrees_with_the_quaternion_frames() {
        let tool = needle_tool();
        for model in [RobotModel::Ur10, RobotModel::Ur10e] {
            let mut dh = DhParams::nominal(model);
            dh.theta_offset = [0.01, -0.02, 0.003, 0.0, -0.015, 0.02];
            dh.alpha[1] = 0.004;
            for k in [Kinematics::nominal(model), Kinematics::new(dh)] {
                for q in &CONFIGS {
                    let frames = k.forward_all(q);
                    let tip = (frames[6] * tool.isometry()).translation.vector;
                    let reference = Kinematics::jacobian_from_frames(&frames, &tip);
                    let j = k.jacobian(q, &tool);
                    assert!((j - reference).norm() <= 1e-12 * reference.norm(), "{model:?} q={q:?}");
                }
            }
        }
    }

    #[test]
    fn flange_jacobian_with_identity_tool_matches_forward() {
        // With an identity tool the linear rows describe the flange origin.
        let k = Kinematics::nominal(RobotModel::Ur10);
        let q = CONFIGS[2];
        let j = k.jacobian(&q, &Pose::identity_between());
        let h = 1e-6;
        let plus = k.forward(&add_to_joint(&q, 0, h)).translation();
        let minus = k.forward(&add_to_joint(&q, 0, -h)).translation();
        let fd = (plus - minus) / (2.0 * h);
        assert!((j.fixed_view::<3, 1>(0, 0).into_owned() - fd).norm() < 1e-5 * fd.norm());
    }

    #[test]
    fn manipulability_is_unitless_tool_invariant_and_zero_at_singularities() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let tool = needle_tool();
        for q in &CONFIGS {
            let w_flange = Kinematics::manipulability(&k.jacobian(q, &Pose::identity_between()));
            let w_tool = Kinematics::manipulability(&k.jacobian(q, &tool));
            assert!(w_flange > 0.02, "q={q:?}: w = {w_flange}");
            assert!((w_flange - w_tool).abs() < 1e-9 * w_flange);
            // Equal to sqrt(det(J Jᵀ)) of the scaled Jacobian.
            let mut s = k.jacobian(q, &tool);
            for r in 0..3 {
                for c in 0..6 {
                    s[(r, c)] /= CHARACTERISTIC_LENGTH_MM;
                }
            }
            let yoshikawa = libm::sqrt(libm::fabs((s * s.transpose()).determinant()));
            assert!((yoshikawa - w_tool).abs() < 1e-9 * w_tool);
        }
        let elbow_straight = [0.3, -1.2, 0.0, -1.8, -1.5, 0.2];
        let wrist_aligned = [0.3, -1.2, 1.4, -1.8, 0.0, 0.2];
        for q in [elbow_straight, wrist_aligned] {
            let w = Kinematics::manipulability(&k.jacobian(&q, &tool));
            assert!(w < 1e-12, "q={q:?}: w = {w}");
        }
        let mut bad = Matrix6::identity();
        bad[(2, 3)] = f64::NAN;
        assert!(Kinematics::manipulability(&bad).is_nan());
    }

    #[test]
    fn dls_is_exact_when_well_conditioned() {
        let tool = needle_tool();
        let params = DlsParams::default();
        let v = Vector6::new(25.0, -40.0, 10.0, 0.05, -0.02, 0.1);
        for model in [RobotModel::Ur10, RobotModel::Ur10e] {
            let k = Kinematics::nominal(model);
            for q in &CONFIGS {
                let j = k.jacobian(q, &tool);
                let qd = Kinematics::dls_solve(&j, &v, &params).expect("solvable");
                let back = j * qd;
                assert!((back - v).norm() < 1e-9 * v.norm(), "{model:?} q={q:?}: {back:?}");
            }
        }
    }

    #[test]
    fn dls_is_finite_and_bounded_at_singularities() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let tool = needle_tool();
        let params = DlsParams::default();
        let singular = [
            [0.0, -FRAC_PI_2, 0.0, -FRAC_PI_2, 0.0, 0.0],
            [0.3, -1.2, 0.0, -1.8, -1.5, 0.2],
            [0.3, -1.2, 1.4, -1.8, 0.0, 0.2],
        ];
        let v = Vector6::new(100.0, -50.0, 30.0, 0.1, 0.2, -0.1);
        let mut v_scaled = v;
        for r in 0..3 {
            v_scaled[r] /= CHARACTERISTIC_LENGTH_MM;
        }
        // σ / (σ² + λ²) ≤ 1 / (2λ) for every singular value σ.
        let bound = v_scaled.norm() / (2.0 * params.lambda_max);
        for q in &singular {
            let j = k.jacobian(q, &tool);
            let qd = Kinematics::dls_solve(&j, &v, &params).expect("damped solve succeeds");
            assert!(qd.iter().all(|c| c.is_finite()));
            assert!(
                qd.norm() <= bound * (1.0 + 1e-9),
                "q={q:?}: |qd| = {} > {bound}",
                qd.norm()
            );
        }
        // Without damping the exactly singular system has no solution.
        let undamped = DlsParams {
            manipulability_threshold: 0.0,
            lambda_max: 0.0,
        };
        let j = k.jacobian(&singular[0], &tool);
        let qd = Kinematics::dls_solve(&j, &v, &undamped);
        assert!(qd.is_none() || qd.is_some_and(|x| x.iter().all(|c| c.is_finite())));
    }

    #[test]
    fn dls_rejects_non_finite_inputs() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let j = k.jacobian(&CONFIGS[0], &needle_tool());
        let params = DlsParams::default();
        let mut v = Vector6::new(1.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        v[4] = f64::INFINITY;
        assert!(Kinematics::dls_solve(&j, &v, &params).is_none());
        let mut bad = j;
        bad[(0, 0)] = f64::NAN;
        assert!(Kinematics::dls_solve(&bad, &Vector6::zeros(), &params).is_none());
    }

    #[test]
    fn pose_error_is_the_twist_to_the_target() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let a = k.forward(&CONFIGS[0]);
        assert!(pose_error(&a, &a).norm() < 1e-15);
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1);
        let b: Pose<RobotBase, Flange> =
            Pose::from_parts(a.translation() + Vector3::new(1.0, 2.0, 3.0), rot * a.rotation());
        let e = pose_error(&b, &a);
        assert!((e - Vector6::new(1.0, 2.0, 3.0, 0.0, 0.0, 0.1)).norm() < 1e-12);
    }

    #[test]
    fn inverse_recovers_a_perturbed_seed() {
        let limits = JointLimits::mechanical(RobotModel::Ur10);
        let perturbation = [0.1, -0.1, 0.08, -0.12, 0.1, -0.09];
        for model in [RobotModel::Ur10, RobotModel::Ur10e] {
            let k = Kinematics::nominal(model);
            for q in &CONFIGS {
                let target = k.forward(q);
                let mut seed = *q;
                for (s, p) in seed.iter_mut().zip(perturbation.iter()) {
                    *s += p;
                }
                let sol = k.inverse(&target, &seed, &limits, 100, 1e-6, 1e-9).expect("converges");
                let (dp, dr) = k.forward(&sol).difference(&target);
                assert!(dp <= 1e-6 && dr <= 1e-9, "{model:?} q={q:?}: {dp} mm, {dr} rad");
                assert!(limits.contains(&sol));
                // A small perturbation stays in the same IK branch.
                for (a, b) in sol.iter().zip(q.iter()) {
                    assert!((a - b).abs() < 1e-6, "{sol:?} vs {q:?}");
                }
                // Deterministic.
                assert_eq!(Some(sol), k.inverse(&target, &seed, &limits, 100, 1e-6, 1e-9));
            }
        }
    }

    #[test]
    fn inverse_fails_cleanly() {
        let k = Kinematics::nominal(RobotModel::Ur10);
        let limits = JointLimits::mechanical(RobotModel::Ur10);
        let q = CONFIGS[0];
        let target = k.forward(&q);
        // Out of reach (3 m from the base).
        let far: Pose<RobotBase, Flange> = Pose::from_parts(Vector3::new(3000.0, 0.0, 0.0), target.rotation());
        assert!(k.inverse(&far, &q, &limits, 200, 1e-3, 1e-6).is_none());
        // Not enough iterations.
        let seed = [q[0] + 0.3, q[1] - 0.3, q[2] + 0.3, q[3], q[4], q[5]];
        assert!(k.inverse(&target, &seed, &limits, 1, 1e-6, 1e-9).is_none());
        // The only nearby solution violates a limit: elbow restricted below its value.
        let mut tight = limits;
        tight.position_max[2] = q[2] - 0.2;
        assert!(k.inverse(&target, &q, &tight, 100, 1e-6, 1e-9).is_none());
        // Non-finite inputs.
        let mut nan_seed = q;
        nan_seed[3] = f64::NAN;
        assert!(k.inverse(&target, &nan_seed, &limits, 100, 1e-6, 1e-9).is_none());
        // Zero iterations: succeeds only when the seed already satisfies the tolerance.
        assert_eq!(k.inverse(&target, &q, &limits, 0, 1e-6, 1e-9), Some(q));
    }

    #[test]
    fn mechanical_limits_values() {
        for model in [RobotModel::Ur10, RobotModel::Ur10e] {
            let l = JointLimits::mechanical(model);
            assert!(l.is_consistent());
            assert_eq!(l.position_max[2], PI);
            assert_eq!(l.position_min[2], -PI);
            assert_eq!(l.position_max[0], 2.0 * PI);
            assert!((l.velocity_max[0] - 2.0944).abs() < 1e-4);
            assert!((l.velocity_max[1] - 2.0944).abs() < 1e-4);
            assert_eq!(l.velocity_max[2..], [PI; 4]);
            assert_eq!(l.acceleration_max, [2.5; 6]);
        }
    }

    #[test]
    fn with_margin_shrinks_and_collapses() {
        let l = JointLimits::mechanical(RobotModel::Ur10);
        let m = l.with_margin(0.1);
        for i in 0..6 {
            assert!((m.position_min[i] - (l.position_min[i] + 0.1)).abs() < 1e-15);
            assert!((m.position_max[i] - (l.position_max[i] - 0.1)).abs() < 1e-15);
        }
        assert_eq!(m.velocity_max, l.velocity_max);
        assert_eq!(m.acceleration_max, l.acceleration_max);
        // A margin beyond half the elbow range collapses it to its midpoint only.
        let c = l.with_margin(4.0);
        assert_eq!((c.position_min[2], c.position_max[2]), (0.0, 0.0));
        assert!((c.position_max[0] - (2.0 * PI - 4.0)).abs() < 1e-15);
        assert!(c.is_consistent());
    }

    #[test]
    fn position_margin_reports_the_closest_joint() {
        let l = JointLimits::mechanical(RobotModel::Ur10);
        let (i, m) = l.position_margin(&[0.0; 6]);
        assert_eq!((i, m), (2, PI)); // the elbow has the narrowest range
        let q = [0.0, -6.0, 0.5, 0.0, 0.0, 0.0];
        let (i, m) = l.position_margin(&q);
        assert_eq!(i, 1);
        assert!((m - (2.0 * PI - 6.0)).abs() < 1e-15);
        assert!(l.contains(&q));
        let outside = [0.0, 0.0, 3.3, 0.0, 0.0, 0.0];
        let (i, m) = l.position_margin(&outside);
        assert_eq!(i, 2);
        assert!((m - (PI - 3.3)).abs() < 1e-15 && m < 0.0);
        assert!(!l.contains(&outside));
        let nan = [0.0, 0.0, 0.0, 0.0, f64::NAN, 0.0];
        assert_eq!(l.position_margin(&nan), (4, f64::NEG_INFINITY));
        assert!(!l.contains(&nan));
    }

    #[test]
    fn velocity_and_acceleration_checks() {
        let l = JointLimits::mechanical(RobotModel::Ur10);
        assert_eq!(l.check_velocity(&[2.0, -2.0, 3.0, -3.0, 3.1, -3.1]), None);
        assert_eq!(l.check_velocity(&[0.0, -2.2, 3.5, 0.0, 0.0, 0.0]), Some((1, -2.2)));
        assert_eq!(l.check_velocity(&[0.0, 0.0, 0.0, 0.0, 0.0, PI]), None); // limit itself is allowed
        let inf = l.check_velocity(&[0.0, 0.0, 0.0, f64::INFINITY, 0.0, 0.0]);
        assert_eq!(inf, Some((3, f64::INFINITY)));
        let nan = l.check_velocity(&[0.0, 0.0, f64::NAN, 0.0, 0.0, 0.0]);
        assert!(matches!(nan, Some((2, v)) if v.is_nan()));

        let old = [0.0; 6];
        assert_eq!(l.check_acceleration(&[0.02; 6], &old, 0.01), None); // 2 rad/s²
        let acc = l.check_acceleration(&[0.0, 0.0, 0.0, 0.0, -0.03, 0.0], &old, 0.01);
        assert!(matches!(acc, Some((4, a)) if (a + 3.0).abs() < 1e-12));
        assert_eq!(l.check_acceleration(&old, &old, 0.0), Some((0, f64::INFINITY)));
        assert_eq!(l.check_acceleration(&old, &old, f64::NAN), Some((0, f64::INFINITY)));
    }

    #[test]
    fn serde_round_trips() {
        let dh = DhParams::nominal(RobotModel::Ur10e);
        let bytes = postcard::to_allocvec(&dh).unwrap();
        assert_eq!(postcard::from_bytes::<DhParams>(&bytes).unwrap(), dh);
        let limits = JointLimits::mechanical(RobotModel::Ur10).with_margin(0.05);
        let bytes = postcard::to_allocvec(&limits).unwrap();
        assert_eq!(postcard::from_bytes::<JointLimits>(&bytes).unwrap(), limits);
        let bytes = postcard::to_allocvec(&RobotModel::Ur10e).unwrap();
        assert_eq!(postcard::from_bytes::<RobotModel>(&bytes).unwrap(), RobotModel::Ur10e);
        let params = DlsParams::default();
        let bytes = postcard::to_allocvec(&params).unwrap();
        assert_eq!(postcard::from_bytes::<DlsParams>(&bytes).unwrap(), params);
        let k = Kinematics::nominal(RobotModel::Ur10);
        let bytes = postcard::to_allocvec(&k).unwrap();
        assert_eq!(postcard::from_bytes::<Kinematics>(&bytes).unwrap(), k);
    }
}
