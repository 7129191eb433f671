//! Hand-eye calibration: `AX = XB` from paired absolute poses, by Park–Martin and by
//! Daniilidis' dual quaternions, then a joint Levenberg–Marquardt refinement (`AX = XB` over
//! `X`, or `AX = YB` over `X` and `Y`).
//!
//! # The problem
//!
//! A rigid body carries a "hand" frame `H` that a first system measures in its world `W1`, and an
//! "eye" frame `E` that a second system measures in its world `W2`; `X = T^H_E` (fixed on the
//! body) and `Y = T^{W1}_{W2}` (fixed between the two worlds) are unknown. At each station `i`
//! both are measured, `A_i = T^{W1}_{H,i}` and `B_i = T^{W2}_{E,i}`, and the chain closes:
//!
//! ```text
//! A_i · X = Y · B_i                      (the AX = YB form, absolute poses)
//! A_ij · X = X · B_ij,  A_ij = A_i⁻¹ A_j,  B_ij = B_i⁻¹ B_j     (the AX = XB form, motions)
//! ```
//!
//! The two calibrations of the paper (§II-B) are this with
//!
//! | calibration | `A_i` | `B_i` | `X` | `Y` |
//! | --- | --- | --- | --- | --- |
//! | device frame (robot side) | `Pose<RobotBase, Flange>` (forward kinematics) | `Pose<Tracker, DeviceMarker>` | `Pose<Flange, DeviceMarker>` | `Pose<RobotBase, Tracker>` |
//! | injection device | `Pose<Tracker, DeviceMarker>` | `Pose<Carm, Device>` (PnP on the BBs) | `Pose<DeviceMarker, Device>` | `Pose<Tracker, Carm>` |
//!
//! # Motions ([`MotionPairs`])
//!
//! [`MotionPairs::AllPairs`] (the default) uses every pair `i < j` (`n(n−1)/2` motions; the
//! motions are then not independent, but every station enters symmetrically and no ordering of
//! the stations is assumed); [`MotionPairs::Consecutive`] uses `(i, i+1)` as Gao's
//! `BIGSS::ax_xb` does (notes/xreg.md §5). A motion whose rotation (of `A_ij`) is below
//! [`HandEyeSettings::min_motion_rotation_deg`] carries no axis information and is skipped;
//! fewer than [`MIN_MOTIONS`] usable motions is [`HandEyeError::TinyRotations`].
//!
//! # Degeneracy
//!
//! `X` is determined when the motions rotate about at least two non-parallel axes. The unit
//! rotation axes `â_k` of the usable motions are stacked into a `K×3` matrix; its singular
//! values are `√λ` of `Σ â_k â_kᵀ`. The *spread* is the middle singular value over the largest:
//! 0 when all axes are parallel, 1 for two orthogonal axes. (The smallest singular value would
//! also reject motions whose axes lie in one plane, which do determine `X`, so the middle one is
//! the test.) A spread below [`HandEyeSettings::min_axis_spread`] is
//! [`HandEyeError::SingleAxis`]. A motion whose rotation angle differs between `A_ij` and `B_ij`
//! by more than [`HandEyeSettings::max_angle_mismatch_deg`] violates the screw congruence
//! theorem (the angle is invariant under `X`), which means mis-paired data:
//! [`HandEyeError::AngleMismatch`].
//!
//! # Park–Martin
//!
//! F. C. Park, B. J. Martin, *Robot sensor calibration: solving AX = XB on the Euclidean group*,
//! IEEE T-RA 10(5), 1994, as in notes/xreg.md §5: with `α_k = log R_A`, `β_k = log R_B`
//! (rotation vectors), `R_X` maximises `Σ α_k · (R_X β_k)`: the SVD `Σ α_k β_kᵀ = U S Vᵀ` gives
//! `R_X = U diag(1, 1, det(U Vᵀ)) Vᵀ` (equal to the paper's `(MᵀM)^{-1/2} Mᵀ`, `M = Σ β αᵀ`,
//! wherever that is a rotation). `t_X` is the least-squares solution of the stacked
//! `(R_A − I) t_X = R_X t_B − t_A` (Givens QR, no normal equations).
//!
//! # Daniilidis
//!
//! K. Daniilidis, *Hand-eye calibration using dual quaternions*, IJRR 18(3), 1999. Each motion
//! is a unit dual quaternion `ǎ = a + ε a'` with `a' = ½ t_A a`; `ǎ x̌ = x̌ b̌` gives, for
//! `x̌ = (q, q')` with quaternions ordered `(w, x, y, z)`, the six rows (his eq. 31)
//!
//! ```text
//! [ a − b     [a + b]×     0        0      ] (q )
//! [ a' − b'   [a' + b']×   a − b   [a + b]× ] (q') = 0
//! ```
//!
//! (`a`, `b`, `a'`, `b'` the vector parts). All motions are stacked into `T` (`6K×8`), folded
//! into its `8×8` triangular factor by Givens rotations, and the right singular vectors
//! `v₇ = (u₁, v₁)`, `v₈ = (u₂, v₂)` of the two smallest singular values span the solution
//! `λ₁v₇ + λ₂v₈`; the constraints `qᵀq = 1`, `qᵀq' = 0` give the quadratic
//! `s² u₁ᵀv₁ + s (u₁ᵀv₂ + u₂ᵀv₁) + u₂ᵀv₂ = 0` in `s = λ₁/λ₂` (with the root at infinity,
//! `λ₂ = 0`, when the leading coefficient vanishes). Daniilidis takes the root with the larger
//! `s² u₁ᵀu₁ + 2 s u₁ᵀu₂ + u₂ᵀu₂`; here the scale-invariant form of that choice is used: the
//! root whose unit-`q` solution has the smallest `λ₁² + λ₂²` (= the largest rotation share
//! `‖q‖/‖x̌‖`). On exact data both pick the same root, because the spurious one, `x̌ ∝ (0, q)`,
//! has no rotation part at all. `t_X = 2 q' q̄`.
//!
//! **Sign ambiguity.** `ǎ` and `−ǎ` are the same motion, but the rows above hold only when `a`
//! and `b` are taken with the same sign convention (screw congruence: equal scalar parts). Both
//! are put in the `w ≥ 0` hemisphere. Where that is ill-defined (`|w| < 0.05` on either side,
//! a rotation within ~6° of a half turn, where noise can flip one sign), the motion is held
//! back, `X` is solved from the others, and the motion's `b̌` sign is chosen so that
//! `a · (R_X b) ≥ 0` (vector parts) before the final solve. If fewer than [`MIN_MOTIONS`]
//! motions are unambiguous, the `w ≥ 0` convention is used for all.
//!
//! # Refinement ([`RefineMode`])
//!
//! Levenberg–Marquardt (Marquardt's diagonal scaling) with a central-difference Jacobian over
//! right perturbations `X ← X·exp(δ_X)` (and `Y ← Y·exp(δ_Y)`), `δ = [ω (rad), t (mm)]`. The
//! residual of a motion or pose is the error transform `E` — `E_ij = (X B_ij)⁻¹ A_ij X` for
//! [`RefineMode::AxXb`], `E_i = (Y B_i)⁻¹ A_i X` for [`RefineMode::AxYb`] — as the 6-vector
//! `[s·ω(E), t(E)]`: the rotation vector in rad weighted by
//! [`RefineSettings::rotation_scale_mm`] `= s`, i.e. a rotation error counts as the
//! displacement it causes `s` mm from the frame's origin (default 100 mm, the needle tip's
//! distance from the device frame), plus the translation in mm. It starts from the closed-form
//! estimate with the lower cost and stops when a step is below
//! [`RefineSettings::step_tolerance`] or no damping lowers the cost any more.
//!
//! # Residuals
//!
//! Every estimate reports, per motion, the rotation angle (deg) and translation length (mm) of
//! `E_ij`, and per station those of `E_i` (with `Y` estimated from `X` for the closed forms:
//! the chordal mean of `A_i X B_i⁻¹`), each with RMS and maximum.

use foramen_geometry::{Frame, Pose};
use nalgebra::{Isometry3, Matrix3, Quaternion, SMatrix, SymmetricEigen, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::linalg::{GivensLstSq, perturb_right, rotation_angle, rotation_vector, solve_dense};

/// The fewest absolute poses accepted.
pub const MIN_POSES: usize = 3;
/// The fewest usable motions accepted.
pub const MIN_MOTIONS: usize = 2;
/// Below this `|w|` (either side) a motion's quaternion sign is ambiguous (Daniilidis).
const AMBIGUOUS_W: f64 = 0.05;
/// Central-difference step of the refinement's Jacobian (rad, mm).
const JACOBIAN_STEP: f64 = 1e-6;
/// Initial Levenberg–Marquardt damping relative to the diagonal of `JᵀJ`.
const LM_INITIAL_DAMPING: f64 = 1e-3;
/// Damping at which the refinement gives up lowering the cost (converged to rounding).
const LM_MAX_DAMPING: f64 = 1e12;

/// Which pairs of stations make the motions.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum MotionPairs {
    /// `(i, i+1)` for consecutive stations (as Gao's `BIGSS::ax_xb`).
    Consecutive,
    /// Every pair `i < j`.
    AllPairs,
}

/// What the nonlinear refinement optimises.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RefineMode {
    /// No refinement.
    None,
    /// `A_ij X = X B_ij` over `X` (6 parameters).
    AxXb,
    /// `A_i X = Y B_i` over `X` and `Y` (12 parameters), using the absolute poses.
    AxYb,
}

/// Settings of the nonlinear refinement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineSettings {
    /// What is optimised.
    pub mode: RefineMode,
    /// Weight of the rotation residual: mm per rad (finite, > 0).
    pub rotation_scale_mm: f64,
    /// Most Levenberg–Marquardt iterations (≥ 1).
    pub max_iterations: usize,
    /// A step whose largest component is below this (rad, mm) ends the refinement (≥ 0).
    pub step_tolerance: f64,
}

impl Default for RefineSettings {
    /// `AX = YB`, 100 mm/rad, 100 iterations, step tolerance 1e-12.
    fn default() -> Self {
        Self {
            mode: RefineMode::AxYb,
            rotation_scale_mm: 100.0,
            max_iterations: 100,
            step_tolerance: 1e-12,
        }
    }
}

/// Settings of [`calibrate`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HandEyeSettings {
    /// Which station pairs make the motions.
    pub pairs: MotionPairs,
    /// Motions rotating less than this (deg, of `A_ij`) are skipped (finite, ≥ 0).
    pub min_motion_rotation_deg: f64,
    /// Smallest accepted axis spread (middle over largest singular value of the stacked unit
    /// axes, in `[0, 1]`).
    pub min_axis_spread: f64,
    /// Largest accepted difference between the rotation angles of `A_ij` and `B_ij` (deg, > 0).
    pub max_angle_mismatch_deg: f64,
    /// The refinement.
    pub refine: RefineSettings,
}

impl Default for HandEyeSettings {
    /// All pairs, motions of at least 2°, spread ≥ 0.05 (axes ≳ 3° apart), angle mismatch ≤ 5°,
    /// default refinement.
    fn default() -> Self {
        Self {
            pairs: MotionPairs::AllPairs,
            min_motion_rotation_deg: 2.0,
            min_axis_spread: 0.05,
            max_angle_mismatch_deg: 5.0,
            refine: RefineSettings::default(),
        }
    }
}

/// Why a hand-eye calibration could not be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum HandEyeError {
    /// Fewer stations (absolute pose pairs) than the solver needs.
    #[error("{got} pose pairs given, at least {needed} needed")]
    TooFewPoses {
        /// Pose pairs given.
        got: usize,
        /// Pose pairs needed.
        needed: usize,
    },
    /// The two pose lists differ in length.
    #[error("{a_len} A poses but {b_len} B poses")]
    LengthMismatch {
        /// Length of the A list.
        a_len: usize,
        /// Length of the B list.
        b_len: usize,
    },
    /// A pose has a NaN or infinite component.
    #[error("{list} pose {index} has a non-finite component")]
    NonFinite {
        /// Which list (`"A"` or `"B"`).
        list: &'static str,
        /// Index of the first offending pose.
        index: usize,
    },
    /// Too few motions rotate by at least the minimum angle.
    #[error(
        "only {usable} motions rotate by at least {min_deg}° ({needed} needed); the largest rotation is {largest_deg:.4}°"
    )]
    TinyRotations {
        /// Motions at or above the minimum.
        usable: usize,
        /// Motions needed.
        needed: usize,
        /// The largest motion rotation (deg).
        largest_deg: f64,
        /// The minimum ([`HandEyeSettings::min_motion_rotation_deg`]).
        min_deg: f64,
    },
    /// The motions' rotation axes (practically) all point the same way.
    #[error("the motions rotate about (nearly) one axis: axis spread {spread:.3e} < {min_spread}")]
    SingleAxis {
        /// Middle over largest singular value of the stacked unit axes.
        spread: f64,
        /// The minimum ([`HandEyeSettings::min_axis_spread`]).
        min_spread: f64,
    },
    /// A motion's rotation angle differs between the two sides: the data are mis-paired.
    #[error(
        "motion ({first}, {second}) rotates {a_deg:.3}° in A but {b_deg:.3}° in B (more than {max_deg}° apart): mis-paired poses?"
    )]
    AngleMismatch {
        /// First station of the motion.
        first: usize,
        /// Second station of the motion.
        second: usize,
        /// Rotation angle of `A_ij` (deg).
        a_deg: f64,
        /// Rotation angle of `B_ij` (deg).
        b_deg: f64,
        /// The maximum ([`HandEyeSettings::max_angle_mismatch_deg`]).
        max_deg: f64,
    },
    /// A settings value is out of range; the text names it.
    #[error("invalid hand-eye settings: {0}")]
    InvalidSettings(&'static str),
    /// A closed-form solver found no solution; the text says why.
    #[error("{solver}: no solution ({reason})")]
    NoSolution {
        /// The solver.
        solver: &'static str,
        /// Why.
        reason: &'static str,
    },
}

/// Residual statistics of a set of error transforms.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Residuals {
    /// Rotation angle of each error transform (deg).
    pub rotation_deg: Vec<f64>,
    /// Translation length of each error transform (mm).
    pub translation_mm: Vec<f64>,
    /// Summary of the two lists.
    pub summary: ResidualSummary,
}

/// RMS and maximum of rotation and translation residuals.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ResidualSummary {
    /// Number of residuals.
    pub count: usize,
    /// RMS rotation (deg).
    pub rotation_rms_deg: f64,
    /// Largest rotation (deg).
    pub rotation_max_deg: f64,
    /// RMS translation (mm).
    pub translation_rms_mm: f64,
    /// Largest translation (mm).
    pub translation_max_mm: f64,
}

impl Residuals {
    fn of(errors: &[Isometry3<f64>]) -> Self {
        let rotation_deg: Vec<f64> = errors
            .iter()
            .map(|e| rotation_angle(&e.rotation).to_degrees())
            .collect();
        let translation_mm: Vec<f64> = errors.iter().map(|e| e.translation.vector.norm()).collect();
        let r = crate::linalg::stats(&rotation_deg);
        let t = crate::linalg::stats(&translation_mm);
        Self {
            summary: ResidualSummary {
                count: errors.len(),
                rotation_rms_deg: r.rms,
                rotation_max_deg: r.max,
                translation_rms_mm: t.rms,
                translation_max_mm: t.max,
            },
            rotation_deg,
            translation_mm,
        }
    }
}

/// One solver's estimate of `X` and `Y` with its residuals.
#[derive(Clone, Debug, PartialEq)]
pub struct HandEyeEstimate<W1: Frame, H: Frame, W2: Frame, E: Frame> {
    /// `X = T^H_E`.
    pub x: Pose<H, E>,
    /// `Y = T^{W1}_{W2}`.
    pub y: Pose<W1, W2>,
    /// Per-motion residuals of `A_ij X = X B_ij`.
    pub motion_residuals: Residuals,
    /// Per-station residuals of `A_i X = Y B_i`.
    pub pose_residuals: Residuals,
}

/// The result of [`calibrate`]: both closed forms and the refinement.
#[derive(Clone, Debug, PartialEq)]
pub struct HandEyeCalibration<W1: Frame, H: Frame, W2: Frame, E: Frame> {
    /// Park–Martin.
    pub park_martin: HandEyeEstimate<W1, H, W2, E>,
    /// Daniilidis.
    pub daniilidis: HandEyeEstimate<W1, H, W2, E>,
    /// The refinement (absent for [`RefineMode::None`]).
    pub refined: Option<HandEyeEstimate<W1, H, W2, E>>,
    /// Levenberg–Marquardt iterations run.
    pub refine_iterations: usize,
    /// Whether the refinement converged (rather than running out of iterations).
    pub refine_converged: bool,
    /// The station pairs `(i, j)` of the motions used.
    pub motions: Vec<(usize, usize)>,
    /// Motions skipped for rotating less than the minimum.
    pub skipped_motions: usize,
    /// The axis spread of the motions used.
    pub axis_spread: f64,
}

impl<W1: Frame, H: Frame, W2: Frame, E: Frame> HandEyeCalibration<W1, H, W2, E> {
    /// The refined estimate, or Daniilidis' where no refinement ran.
    #[must_use]
    pub fn best(&self) -> &HandEyeEstimate<W1, H, W2, E> {
        self.refined.as_ref().unwrap_or(&self.daniilidis)
    }
}

/// One motion: stations `(i, j)`, `A_ij`, `B_ij`.
#[derive(Clone, Debug)]
struct Motion {
    pair: (usize, usize),
    a: Isometry3<f64>,
    b: Isometry3<f64>,
}

/// Validated input: absolute poses and usable motions.
struct Problem {
    a: Vec<Isometry3<f64>>,
    b: Vec<Isometry3<f64>>,
    motions: Vec<Motion>,
    skipped: usize,
    spread: f64,
}

fn validate_settings(s: &HandEyeSettings) -> Result<(), HandEyeError> {
    if !(s.min_motion_rotation_deg.is_finite() && s.min_motion_rotation_deg >= 0.0) {
        return Err(HandEyeError::InvalidSettings(
            "min_motion_rotation_deg must be finite and ≥ 0",
        ));
    }
    if !(s.min_axis_spread >= 0.0 && s.min_axis_spread <= 1.0) {
        return Err(HandEyeError::InvalidSettings("min_axis_spread must be in [0, 1]"));
    }
    if !(s.max_angle_mismatch_deg > 0.0) {
        return Err(HandEyeError::InvalidSettings("max_angle_mismatch_deg must be > 0"));
    }
    let r = &s.refine;
    if !(r.rotation_scale_mm.is_finite() && r.rotation_scale_mm > 0.0) {
        return Err(HandEyeError::InvalidSettings(
            "refine.rotation_scale_mm must be finite and > 0",
        ));
    }
    if r.max_iterations == 0 {
        return Err(HandEyeError::InvalidSettings("refine.max_iterations must be ≥ 1"));
    }
    if !(r.step_tolerance.is_finite() && r.step_tolerance >= 0.0) {
        return Err(HandEyeError::InvalidSettings(
            "refine.step_tolerance must be finite and ≥ 0",
        ));
    }
    Ok(())
}

impl Problem {
    fn new<W1: Frame, H: Frame, W2: Frame, E: Frame>(
        a: &[Pose<W1, H>],
        b: &[Pose<W2, E>],
        settings: &HandEyeSettings,
    ) -> Result<Self, HandEyeError> {
        validate_settings(settings)?;
        if a.len() != b.len() {
            return Err(HandEyeError::LengthMismatch {
                a_len: a.len(),
                b_len: b.len(),
            });
        }
        if a.len() < MIN_POSES {
            return Err(HandEyeError::TooFewPoses {
                got: a.len(),
                needed: MIN_POSES,
            });
        }
        for (list, finite) in [
            ("A", a.iter().map(Pose::is_finite).collect::<Vec<_>>()),
            ("B", b.iter().map(Pose::is_finite).collect()),
        ] {
            if let Some(index) = finite.iter().position(|f| !f) {
                return Err(HandEyeError::NonFinite { list, index });
            }
        }
        let a: Vec<Isometry3<f64>> = a.iter().map(|p| *p.isometry()).collect();
        let b: Vec<Isometry3<f64>> = b.iter().map(|p| *p.isometry()).collect();
        let n = a.len();
        let pairs: Vec<(usize, usize)> = match settings.pairs {
            MotionPairs::Consecutive => (0..n - 1).map(|i| (i, i + 1)).collect(),
            MotionPairs::AllPairs => (0..n).flat_map(|i| (i + 1..n).map(move |j| (i, j))).collect(),
        };
        let min_rad = settings.min_motion_rotation_deg.to_radians();
        let mut motions = Vec::new();
        let mut largest = 0.0_f64;
        let mut skipped = 0;
        for &(i, j) in &pairs {
            let ma = a[i].inverse() * a[j];
            let mb = b[i].inverse() * b[j];
            let (ta, tb) = (rotation_angle(&ma.rotation), rotation_angle(&mb.rotation));
            largest = largest.max(ta);
            if (ta - tb).abs() > settings.max_angle_mismatch_deg.to_radians() {
                return Err(HandEyeError::AngleMismatch {
                    first: i,
                    second: j,
                    a_deg: ta.to_degrees(),
                    b_deg: tb.to_degrees(),
                    max_deg: settings.max_angle_mismatch_deg,
                });
            }
            if ta < min_rad || ta == 0.0 {
                skipped += 1;
                continue;
            }
            motions.push(Motion {
                pair: (i, j),
                a: ma,
                b: mb,
            });
        }
        if motions.len() < MIN_MOTIONS {
            return Err(HandEyeError::TinyRotations {
                usable: motions.len(),
                needed: MIN_MOTIONS,
                largest_deg: largest.to_degrees(),
                min_deg: settings.min_motion_rotation_deg,
            });
        }
        let spread = axis_spread(&motions);
        if !(spread >= settings.min_axis_spread) || spread == 0.0 {
            return Err(HandEyeError::SingleAxis {
                spread,
                min_spread: settings.min_axis_spread,
            });
        }
        Ok(Self {
            a,
            b,
            motions,
            skipped,
            spread,
        })
    }

    /// `Y` as the chordal mean of `A_i X B_i⁻¹`.
    fn y_from_x(&self, x: &Isometry3<f64>) -> Isometry3<f64> {
        let ys: Vec<Isometry3<f64>> = self.a.iter().zip(&self.b).map(|(a, b)| a * x * b.inverse()).collect();
        let q0 = ys[0].rotation.into_inner();
        let mut qsum = Quaternion::new(0.0, 0.0, 0.0, 0.0);
        let mut tsum = Vector3::zeros();
        for y in &ys {
            let q = y.rotation.into_inner();
            qsum += if q.dot(&q0) < 0.0 { -q } else { q };
            tsum += y.translation.vector;
        }
        Isometry3::from_parts(
            Translation3::from(tsum / ys.len() as f64),
            UnitQuaternion::new_normalize(qsum),
        )
    }

    fn estimate<W1: Frame, H: Frame, W2: Frame, E: Frame>(
        &self,
        x: Isometry3<f64>,
        y: Isometry3<f64>,
    ) -> HandEyeEstimate<W1, H, W2, E> {
        HandEyeEstimate {
            x: Pose::from_isometry(x),
            y: Pose::from_isometry(y),
            motion_residuals: Residuals::of(&self.motion_errors(&x)),
            pose_residuals: Residuals::of(&self.pose_errors(&x, &y)),
        }
    }

    fn motion_errors(&self, x: &Isometry3<f64>) -> Vec<Isometry3<f64>> {
        self.motions.iter().map(|m| (x * m.b).inverse() * (m.a * x)).collect()
    }

    fn pose_errors(&self, x: &Isometry3<f64>, y: &Isometry3<f64>) -> Vec<Isometry3<f64>> {
        self.a
            .iter()
            .zip(&self.b)
            .map(|(a, b)| (y * b).inverse() * (a * x))
            .collect()
    }
}

/// Middle over largest singular value of the stacked unit rotation axes of `A_ij`.
fn axis_spread(motions: &[Motion]) -> f64 {
    let mut s = Matrix3::zeros();
    for m in motions {
        let w = rotation_vector(&m.a.rotation);
        let n = w.norm();
        if n > 0.0 {
            let u = w / n;
            s += u * u.transpose();
        }
    }
    let mut e: Vec<f64> = SymmetricEigen::new(s).eigenvalues.iter().map(|v| v.max(0.0)).collect();
    e.sort_by(f64::total_cmp);
    if !(e[2] > 0.0) {
        return 0.0;
    }
    libm::sqrt(e[1] / e[2])
}

/// Park–Martin on the problem's motions.
fn park_martin_x(p: &Problem) -> Result<Isometry3<f64>, HandEyeError> {
    let mut n = Matrix3::zeros();
    for m in &p.motions {
        n += rotation_vector(&m.a.rotation) * rotation_vector(&m.b.rotation).transpose();
    }
    let svd = n.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Err(HandEyeError::NoSolution {
            solver: "Park–Martin",
            reason: "SVD failed",
        });
    };
    let d = (u * vt).determinant();
    let r = u * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, d.signum())) * vt;
    let rx = UnitQuaternion::from_matrix_eps(&r, 1e-15, 100, UnitQuaternion::identity());
    let t = translation_lstsq(p, &rx).ok_or(HandEyeError::NoSolution {
        solver: "Park–Martin",
        reason: "the translation system is rank deficient",
    })?;
    Ok(Isometry3::from_parts(Translation3::from(t), rx))
}

/// Least squares `(R_A − I) t = R_X t_B − t_A` over the motions.
fn translation_lstsq(p: &Problem, rx: &UnitQuaternion<f64>) -> Option<Vector3<f64>> {
    let mut ls = GivensLstSq::<3>::new();
    for m in &p.motions {
        let ra = m.a.rotation.to_rotation_matrix().into_inner() - Matrix3::identity();
        let rhs = rx * m.b.translation.vector - m.a.translation.vector;
        for r in 0..3 {
            ls.add_row(&[ra[(r, 0)], ra[(r, 1)], ra[(r, 2)]], rhs[r]);
        }
    }
    ls.solve().map(|x| Vector3::new(x[0], x[1], x[2]))
}

/// The unit dual quaternion `(q, ½ t q)` of a motion, `q` with `w ≥ 0` (or negated).
fn dual_quaternion(iso: &Isometry3<f64>, flip: bool) -> (Quaternion<f64>, Quaternion<f64>) {
    let mut q = iso.rotation.into_inner();
    if q.w < 0.0 {
        q = -q;
    }
    if flip {
        q = -q;
    }
    let t = iso.translation.vector;
    let tq = Quaternion::new(0.0, t.x, t.y, t.z);
    (q, tq * q * 0.5)
}

fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Daniilidis' solve over the given motions with the given `b̌` sign flips.
fn daniilidis_solve(motions: &[&Motion], flips: &[bool], unit_mm: f64) -> Result<Isometry3<f64>, &'static str> {
    let mut ls = GivensLstSq::<8>::new();
    let scaled = |iso: &Isometry3<f64>| {
        Isometry3::from_parts(Translation3::from(iso.translation.vector / unit_mm), iso.rotation)
    };
    for (m, &flip) in motions.iter().zip(flips) {
        let (a, ad) = dual_quaternion(&scaled(&m.a), false);
        let (b, bd) = dual_quaternion(&scaled(&m.b), flip);
        let (av, adv, bv, bdv) = (a.imag(), ad.imag(), b.imag(), bd.imag());
        let d = av - bv;
        let s = skew(&(av + bv));
        let dd = adv - bdv;
        let sd = skew(&(adv + bdv));
        for r in 0..3 {
            let mut row = [0.0; 8];
            row[0] = d[r];
            for c in 0..3 {
                row[1 + c] = s[(r, c)];
            }
            ls.add_row(&row, 0.0);
            let mut row = [0.0; 8];
            row[0] = dd[r];
            for c in 0..3 {
                row[1 + c] = sd[(r, c)];
            }
            row[4] = d[r];
            for c in 0..3 {
                row[5 + c] = s[(r, c)];
            }
            ls.add_row(&row, 0.0);
        }
    }
    let r = SMatrix::<f64, 8, 8>::from_fn(|i, j| ls.r()[i][j]);
    let svd = r.svd(false, true);
    let vt = svd.v_t.ok_or("SVD failed")?;
    // Singular values are sorted descending: rows 6 and 7 of Vᵀ span the null space.
    let v7: [f64; 8] = core::array::from_fn(|k| vt[(6, k)]);
    let v8: [f64; 8] = core::array::from_fn(|k| vt[(7, k)]);
    let dot = |x: &[f64], y: &[f64]| x.iter().zip(y).map(|(p, q)| p * q).sum::<f64>();
    let (u1, w1) = (&v7[..4], &v7[4..]);
    let (u2, w2) = (&v8[..4], &v8[4..]);
    let qa = dot(u1, w1);
    let qb = dot(u1, w2) + dot(u2, w1);
    let qc = dot(u2, w2);
    let norm2 = |s: f64| s * s * dot(u1, u1) + 2.0 * s * dot(u1, u2) + dot(u2, u2);
    // Candidate (λ1, λ2) pairs from the roots of qa s² + qb s + qc = 0 (s = λ1/λ2), plus the
    // root at infinity (λ2 = 0) when qa vanishes.
    let mut candidates: Vec<(f64, f64)> = Vec::new();
    let scale = qa.abs().max(qb.abs()).max(qc.abs());
    if !(scale > 0.0) {
        return Err("the null space is degenerate");
    }
    if qa.abs() > 1e-12 * scale {
        let disc = qb * qb - 4.0 * qa * qc;
        let sq = libm::sqrt(disc.max(0.0));
        // Numerically stable roots.
        let qq = -0.5 * (qb + if qb >= 0.0 { sq } else { -sq });
        let mut roots = Vec::new();
        if qq != 0.0 {
            roots.push(qq / qa);
            roots.push(qc / qq);
        } else {
            roots.push(0.0);
        }
        for s in roots {
            let n2 = norm2(s);
            if n2 > 0.0 {
                let l2 = 1.0 / libm::sqrt(n2);
                candidates.push((s * l2, l2));
            }
        }
    } else {
        // qa ≈ 0: one finite root s = −qc/qb and one at infinity (λ2 = 0).
        if qb.abs() > 0.0 {
            let s = -qc / qb;
            let n2 = norm2(s);
            if n2 > 0.0 {
                let l2 = 1.0 / libm::sqrt(n2);
                candidates.push((s * l2, l2));
            }
        }
        let n1 = dot(u1, u1);
        if n1 > 0.0 {
            candidates.push((1.0 / libm::sqrt(n1), 0.0));
        }
    }
    // Daniilidis: the root with the larger `s² u1ᵀu1 + 2s u1ᵀu2 + u2ᵀu2`, i.e. the smaller λ2
    // for unit q; equivalently the candidate whose unnormalised q is largest. With λ already
    // normalised, pick the one whose λ has the smallest norm.
    let best = candidates
        .iter()
        .filter(|(l1, l2)| l1.is_finite() && l2.is_finite())
        .min_by(|p, q| (p.0 * p.0 + p.1 * p.1).total_cmp(&(q.0 * q.0 + q.1 * q.1)))
        .ok_or("no real root")?;
    let (l1, l2) = *best;
    let x: [f64; 8] = core::array::from_fn(|k| l1 * v7[k] + l2 * v8[k]);
    let q = Quaternion::new(x[0], x[1], x[2], x[3]);
    let qd = Quaternion::new(x[4], x[5], x[6], x[7]);
    let qn = q.norm();
    if !(qn > 0.0) || !qn.is_finite() {
        return Err("the rotation part vanished");
    }
    let (q, qd) = (q / qn, qd / qn);
    let t = (qd * q.conjugate()) * (2.0 * unit_mm);
    let rot = UnitQuaternion::new_normalize(q);
    Ok(Isometry3::from_parts(Translation3::from(t.imag()), rot))
}

/// Daniilidis with the sign handling described in the module docs.
fn daniilidis_x(p: &Problem, unit_mm: f64) -> Result<Isometry3<f64>, HandEyeError> {
    let err = |reason| HandEyeError::NoSolution {
        solver: "Daniilidis",
        reason,
    };
    let ambiguous: Vec<bool> = p
        .motions
        .iter()
        .map(|m| m.a.rotation.w.abs() < AMBIGUOUS_W || m.b.rotation.w.abs() < AMBIGUOUS_W)
        .collect();
    let all: Vec<&Motion> = p.motions.iter().collect();
    let clear: Vec<&Motion> = p
        .motions
        .iter()
        .zip(&ambiguous)
        .filter(|(_, a)| !**a)
        .map(|(m, _)| m)
        .collect();
    if !ambiguous.iter().any(|a| *a) || clear.len() < MIN_MOTIONS {
        return daniilidis_solve(&all, &vec![false; all.len()], unit_mm).map_err(err);
    }
    let first = daniilidis_solve(&clear, &vec![false; clear.len()], unit_mm).map_err(err)?;
    let flips: Vec<bool> = p
        .motions
        .iter()
        .zip(&ambiguous)
        .map(|(m, &amb)| {
            if !amb {
                return false;
            }
            let (a, _) = dual_quaternion(&m.a, false);
            let (b, _) = dual_quaternion(&m.b, false);
            let rb = first.rotation * b.imag();
            a.imag().dot(&rb) < 0.0
        })
        .collect();
    daniilidis_solve(&all, &flips, unit_mm).map_err(err)
}

/// The refinement's stacked residual vector.
fn residual_vector(p: &Problem, mode: RefineMode, scale: f64, x: &Isometry3<f64>, y: &Isometry3<f64>) -> Vec<f64> {
    let errors = match mode {
        RefineMode::AxYb => p.pose_errors(x, y),
        _ => p.motion_errors(x),
    };
    let mut r = Vec::with_capacity(errors.len() * 6);
    for e in &errors {
        let w = rotation_vector(&e.rotation);
        let t = e.translation.vector;
        r.extend_from_slice(&[scale * w.x, scale * w.y, scale * w.z, t.x, t.y, t.z]);
    }
    r
}

fn apply(x: &Isometry3<f64>, y: &Isometry3<f64>, d: &[f64]) -> (Isometry3<f64>, Isometry3<f64>) {
    let xn = perturb_right(x, &d[..6]);
    let yn = if d.len() == 12 { perturb_right(y, &d[6..]) } else { *y };
    (xn, yn)
}

/// Levenberg–Marquardt over `X` (and `Y`); returns the result, the iterations and convergence.
fn refine(
    p: &Problem,
    settings: &RefineSettings,
    x0: Isometry3<f64>,
    y0: Isometry3<f64>,
) -> (Isometry3<f64>, Isometry3<f64>, usize, bool) {
    let np = if settings.mode == RefineMode::AxYb { 12 } else { 6 };
    let scale = settings.rotation_scale_mm;
    let cost_of = |r: &[f64]| r.iter().map(|v| v * v).sum::<f64>();
    let (mut x, mut y) = (x0, y0);
    let mut r = residual_vector(p, settings.mode, scale, &x, &y);
    let mut cost = cost_of(&r);
    let mut lambda = LM_INITIAL_DAMPING;
    let mut iterations = 0;
    let mut converged = false;
    while iterations < settings.max_iterations {
        iterations += 1;
        let m = r.len();
        // Central-difference Jacobian, column by column.
        let mut jac = vec![0.0; m * np];
        for k in 0..np {
            let mut d = vec![0.0; np];
            d[k] = JACOBIAN_STEP;
            let (xp, yp) = apply(&x, &y, &d);
            d[k] = -JACOBIAN_STEP;
            let (xm, ym) = apply(&x, &y, &d);
            let rp = residual_vector(p, settings.mode, scale, &xp, &yp);
            let rm = residual_vector(p, settings.mode, scale, &xm, &ym);
            for i in 0..m {
                jac[i * np + k] = (rp[i] - rm[i]) / (2.0 * JACOBIAN_STEP);
            }
        }
        let mut jtj = vec![0.0; np * np];
        let mut jtr = vec![0.0; np];
        for i in 0..m {
            let row = &jac[i * np..(i + 1) * np];
            for a in 0..np {
                jtr[a] -= row[a] * r[i];
                for b in 0..np {
                    jtj[a * np + b] += row[a] * row[b];
                }
            }
        }
        let mut accepted = false;
        while lambda <= LM_MAX_DAMPING {
            let mut h = jtj.clone();
            for a in 0..np {
                h[a * np + a] += lambda * jtj[a * np + a].max(1e-12);
            }
            let Some(step) = solve_dense(&h, &jtr, np) else {
                lambda *= 10.0;
                continue;
            };
            let (xn, yn) = apply(&x, &y, &step);
            let rn = residual_vector(p, settings.mode, scale, &xn, &yn);
            let cn = cost_of(&rn);
            if cn < cost {
                x = xn;
                y = yn;
                r = rn;
                cost = cn;
                lambda = (lambda / 10.0).max(1e-12);
                accepted = true;
                let largest = step.iter().fold(0.0_f64, |a, s| a.max(s.abs()));
                if largest < settings.step_tolerance {
                    converged = true;
                }
                break;
            }
            lambda *= 10.0;
        }
        if !accepted {
            // No damping lowers the cost: a minimum to rounding.
            converged = true;
        }
        if converged {
            break;
        }
    }
    (x, y, iterations, converged)
}

/// Solves `A_i X = Y B_i` for the paired stations `a[i]`, `b[i]`: both closed forms on the
/// motions, then the refinement of [`HandEyeSettings::refine`].
///
/// # Errors
///
/// Any [`HandEyeError`]: mismatched or short lists, a non-finite pose, motions that rotate too
/// little or about one axis, mis-paired motions, invalid settings, or a solver failure.
pub fn calibrate<W1: Frame, H: Frame, W2: Frame, E: Frame>(
    a: &[Pose<W1, H>],
    b: &[Pose<W2, E>],
    settings: &HandEyeSettings,
) -> Result<HandEyeCalibration<W1, H, W2, E>, HandEyeError> {
    let p = Problem::new(a, b, settings)?;
    let xp = park_martin_x(&p)?;
    let xd = daniilidis_x(&p, settings.refine.rotation_scale_mm)?;
    let park_martin = p.estimate(xp, p.y_from_x(&xp));
    let daniilidis = p.estimate(xd, p.y_from_x(&xd));
    let (mut refined, mut refine_iterations, mut refine_converged) = (None, 0, false);
    if settings.refine.mode != RefineMode::None {
        let scale = settings.refine.rotation_scale_mm;
        let cost = |x: &Isometry3<f64>| {
            let y = p.y_from_x(x);
            residual_vector(&p, settings.refine.mode, scale, x, &y)
                .iter()
                .map(|v| v * v)
                .sum::<f64>()
        };
        let start = if cost(&xp) < cost(&xd) { xp } else { xd };
        let (x, y, it, conv) = refine(&p, &settings.refine, start, p.y_from_x(&start));
        // Without Y in the parameters, Y is re-estimated from the refined X.
        let y = if settings.refine.mode == RefineMode::AxYb {
            y
        } else {
            p.y_from_x(&x)
        };
        refined = Some(p.estimate(x, y));
        refine_iterations = it;
        refine_converged = conv;
    }
    Ok(HandEyeCalibration {
        park_martin,
        daniilidis,
        refined,
        refine_iterations,
        refine_converged,
        motions: p.motions.iter().map(|m| m.pair).collect(),
        skipped_motions: p.skipped,
        axis_spread: p.spread,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::{DeviceMarker, Flange, RobotBase, Tracker};
    use nalgebra::Unit;

    fn rot(axis: Vector3<f64>, deg: f64) -> UnitQuaternion<f64> {
        UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians())
    }

    /// Stations where motion (0, 1) turns 179.99° in A but, with a 0.02° error on B about the
    /// same axis, 180.01° in B: the `w ≥ 0` convention then gives the two sides opposite signs.
    fn straddling() -> (Isometry3<f64>, Problem) {
        let x = Isometry3::from_parts(
            Translation3::new(40.0, -70.0, 25.0),
            rot(Vector3::new(0.3, -0.5, 1.0), 63.0),
        );
        let y = Isometry3::from_parts(
            Translation3::new(900.0, 300.0, -1500.0),
            rot(Vector3::new(1.0, 0.2, 0.1), 140.0),
        );
        let u = Vector3::new(0.2, 1.0, -0.3);
        let a_rots = [
            (Vector3::x(), 0.0),
            (u, 179.99),
            (Vector3::z(), 50.0),
            (Vector3::new(1.0, 1.0, 0.0), -40.0),
            (Vector3::new(0.0, 1.0, 1.0), 30.0),
            (Vector3::new(1.0, -1.0, 2.0), 25.0),
        ];
        let a: Vec<Pose<RobotBase, Flange>> = a_rots
            .iter()
            .enumerate()
            .map(|(i, (axis, deg))| {
                Pose::from_parts(Vector3::new(25.0 * i as f64, 10.0, -9.0 * i as f64), rot(*axis, *deg))
            })
            .collect();
        let b: Vec<Pose<Tracker, DeviceMarker>> = a
            .iter()
            .enumerate()
            .map(|(i, ai)| {
                let exact = y.inverse() * ai.isometry() * x;
                let err = if i == 1 {
                    rot(x.rotation.inverse() * u, 0.02)
                } else {
                    UnitQuaternion::identity()
                };
                Pose::from_isometry(exact * Isometry3::from_parts(Translation3::identity(), err))
            })
            .collect();
        let p = Problem::new(&a, &b, &HandEyeSettings::default()).unwrap();
        (x, p)
    }

    #[test]
    fn a_motion_straddling_a_half_turn_is_sign_corrected() {
        let (x, p) = straddling();
        let m = p.motions.iter().find(|m| m.pair == (0, 1)).unwrap();
        let (a, _) = dual_quaternion(&m.a, false);
        let (b, _) = dual_quaternion(&m.b, false);
        // The premise: with w ≥ 0 on both sides, the vector parts disagree.
        assert!(a.imag().dot(&(x.rotation * b.imag())) < 0.0);
        let all: Vec<&Motion> = p.motions.iter().collect();
        let naive = daniilidis_solve(&all, &vec![false; all.len()], 100.0).unwrap();
        let fixed = daniilidis_x(&p, 100.0).unwrap();
        let err = |e: &Isometry3<f64>| rotation_angle(&(e.rotation.inverse() * x.rotation)).to_degrees();
        // Measured (`cargo test -p foramen-calibration --lib straddling`): naive 16.9°,
        // corrected 0.0025° (the 0.02° error on one station).
        assert!(err(&fixed) < 0.02, "corrected {}", err(&fixed));
        assert!(
            err(&naive) > 10.0 * err(&fixed),
            "naive {} corrected {}",
            err(&naive),
            err(&fixed)
        );
    }
}
