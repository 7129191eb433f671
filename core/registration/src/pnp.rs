//! Perspective-n-point for C-arm images: EPnP, Levenberg–Marquardt refinement of the
//! reprojection error, seeded RANSAC, and the paired-point 3D/3D rigid fit.
//!
//! Given `n ≥ 4` points `p_i` of an object frame `F` (BBs, landmarks, fiducials, in mm) and the
//! pixels `(u_i, v_i)` where they appear in an image of a [`CarmGeometry`], these functions find
//! the pose `T = Pose<Carm, F>` with `project(T · p_i) ≈ (u_i, v_i)`:
//!
//! * [`epnp`]: the closed-form EPnP estimate alone;
//! * [`refine_pose`]: Levenberg–Marquardt on the reprojection error from a given pose;
//! * [`solve_pnp`]: EPnP followed by the refinement, every correspondence trusted;
//! * [`solve_pnp_ransac`]: seeded RANSAC over small EPnP samples, then a refit on the inliers;
//! * [`rigid_fit`]: the least-squares rigid transform between paired 3D point sets (Horn's
//!   quaternion method, which cannot return a reflection), which EPnP uses internally and the
//!   C-arm calibration needs on its own.
//!
//! This replaces xreg's `PnPPOSITAndReprojCMAES` (notes/xreg.md §5: POSIT, then CMA-ES on the
//! summed squared reprojection error) with EPnP + a Gauss–Newton-type refinement, which is
//! closed-form, deterministic and converges to machine precision on exact data; xreg's POSIT
//! reference-point bug has no counterpart here. Its `RANSACPnP` (50 proposals, 40 px inlier
//! threshold, ≥ 4 inliers) corresponds to [`solve_pnp_ransac`].
//!
//! # Why this is written here instead of taken from a crate
//!
//! The registration needs bit-identical results for a seed, `f64` end to end, the C-arm camera
//! model with typed frames, and errors that say what is wrong with the input. The pure-Rust
//! crates that exist (checked December 2026) do not give that: `sqpnp` 0.4 computes in `f64` but
//! returns its rotation and translation as `f32` `glam` types (too coarse for a 1e-9 mm
//! round trip) and pulls in nalgebra 0.34 and glam next to the workspace's nalgebra 0.35;
//! rust-cv's `lambda-twist` (P3P) and `cv-pinhole` build on `cv-core` 0.15 (2020, nalgebra 0.21)
//! and are not maintained; `arrsac` 0.11 is a generic adaptive consensus driver over the
//! `sample-consensus` traits with no PnP estimator, and its adaptive scheme is more than
//! a few dozen BBs need. `opencv` is excluded because it needs the C++ libraries. EPnP, the
//! refinement, a plain RANSAC and Horn's fit are written here from the papers cited below.
//! nalgebra's dynamic matrices need its `alloc` feature, which the workspace does not enable,
//! so the small dense algebra (Jacobi eigensolver, Householder least squares) is ours too.
//!
//! # Camera model
//!
//! The [`CarmGeometry`] pinhole (see `foramen_imaging::camera`): the source is the origin of
//! [`Carm`], +z runs through the detector, and a point `X = (x, y, z)` of `Carm` with `z > 0`
//! appears at `u = cu + f·x/z`, `v = cv + f·y/z` with `f = sdd_mm / pixel_mm` (pixels). The
//! solvers work on normalised image coordinates `((u − cu)/f, (v − cv)/f)` and report every
//! residual in pixels.
//!
//! # EPnP
//!
//! After V. Lepetit, F. Moreno-Noguer, P. Fua, *EPnP: An Accurate O(n) Solution to the PnP
//! Problem*, IJCV 81:155–166 (2009):
//!
//! 1. **Control points** from a PCA of the 3D points: `c_0` is the centroid and
//!    `c_j = c_0 + √λ_j · e_j` along the principal axes (`λ_j` the eigenvalues of the
//!    covariance). Each point is `p_i = Σ_j α_ij c_j` with `Σ_j α_ij = 1`; the `α_ij` are
//!    closed-form because the axes are orthonormal.
//! 2. **Planar and non-planar.** With `ρ = √(λ_min/λ_max)`: `ρ ≥ 0.05` uses four control
//!    points (12 unknowns), `ρ ≤ 1e-8` uses three in the plane of the points (9 unknowns), and in
//!    between both are solved and the one with the smaller reprojection error is kept.
//!    `√(λ_max)` below `1e-9·(1 + ‖c_0‖)` is [`Degeneracy::Coincident`] and
//!    `√(λ_mid/λ_max) < 1e-6` is [`Degeneracy::Collinear`]; pixels all within 1e-6 px of each
//!    other are [`Degeneracy::Pixels`].
//! 3. **Null space.** Each correspondence gives two rows of `M x = 0` in the camera control
//!    points `x`; the right null vectors `v_k` of `M` are the eigenvectors of the smallest
//!    eigenvalues of `MᵀM` (cyclic Jacobi, which keeps the small eigenvalues accurate).
//! 4. **Betas.** The camera control points are `Σ_k β_k v_k`; the `β` follow from the
//!    control-point distances, which the rigid motion preserves: `L b = ρ_dist`, with `b` the
//!    products `β_k β_l`. As in the paper, `N = 1` (closed form), `N = 2` (`β11, β12, β22`),
//!    `N = 3` (`β11, β12, β22, β13, β23`; in the planar case `β11, β12, β13`) and the `N = 4`
//!    approximation (`β11, β12, β13, β14`) are solved by least squares, each refined by
//!    Gauss–Newton on the distance residuals over its `N` betas and, separately, over all of
//!    them (as the authors' code does). In the non-planar case `N = 4` is also solved exactly by
//!    the paper's relinearisation (§3.3), without which four-point problems, whose null space
//!    is four-dimensional, fail about two times in three. The sign is chosen so that the
//!    points lie in front of the source, the pose follows from the 3D/3D fit ([`rigid_fit`]'s
//!    method) of the world points onto the camera points, and the candidate with the smallest
//!    reprojection error wins (the pinhole formula is applied whatever the sign of `z`, so the
//!    ranking is by fit alone); if that candidate puts a point behind the source the result is
//!    [`PnpError::BehindSource`].
//!
//! # Refinement
//!
//! Levenberg–Marquardt (Marquardt's diagonal scaling) on the sum of squared pixel residuals,
//! with the analytic Jacobian. The pose is parametrised about the centroid `c̄` of the points
//! used: `X_i = R (p_i − c̄) + t_c`, updated as `R ← exp([ω]ₓ) R`, `t_c ← t_c + δt`, so the
//! rotation pivots on the object and rotation and translation stay decoupled. A step is taken
//! only if it lowers the cost and keeps every point in front of the source. The iteration stops
//! when an accepted step is below [`RefineSettings::step_tolerance`] (rotation in rad;
//! translation relative to `1 + ‖t_c‖` mm), when no damping lowers the cost any more (a minimum
//! to machine precision; both count as converged), or after
//! [`RefineSettings::max_iterations`] (not converged).
//!
//! **Planar ambiguity.** A small, nearly planar target has a second pose that explains the
//! image almost as well: the plane tilted the other way about the line of sight (exactly
//! equivalent under weak perspective). [`solve_pnp`] and the RANSAC refit therefore refine both
//! the EPnP estimate and its flip `R' = (I − 2ddᵀ) R (I − 2nnᵀ)` (`d` the line of sight to the
//! centroid, `n` the points' least-variance axis, centroid kept) and keep the lower cost, the
//! start's result on ties up to rounding. This is done for every point set (it costs one more
//! refinement). With noise the flip can genuinely win: this then is
//! the least-squares answer, and the pose of such a target is only as good as the data allows.
//! [`refine_pose`] refines only from the pose it is given.
//!
//! # RANSAC
//!
//! Each iteration draws [`RansacSettings::sample_size`] distinct correspondences (a partial
//! Fisher–Yates shuffle driven by `StdRng::seed_from_u64(seed)`), solves EPnP on them and
//! polishes the hypothesis with a few refinement steps on the sample. A hypothesis is scored by
//! the truncated quadratic (MSAC) `Σ min(e_i², τ²)` over all points, `e_i` the pixel error and
//! `τ` the inlier threshold; its inliers are the points with `e_i ≤ τ`. Only hypotheses with at
//! least [`RansacSettings::min_inliers`] inliers count. After each new best hypothesis the
//! iteration budget shrinks to the standard `⌈ln(1 − confidence)/ln(1 − wˢ)⌉` (`w` the inlier
//! ratio, `s` the sample size). The best hypothesis is then refit on its inliers (the
//! hypothesis refined, and EPnP on the inliers refined on both branches; the lowest cost
//! wins), the inliers are
//! reclassified under the new pose, and this repeats until the set no longer changes (at most
//! [`MAX_REFIT_ROUNDS`] times).
//!
//! # Determinism
//!
//! Plain scalar code in a fixed order: no hash maps, no threads, no BLAS. Every
//! transcendental function goes through `libm` (nalgebra's `libm-force` for its own), the only
//! randomness is the seeded `StdRng`, and ties are broken by index. The same input and seed
//! give bit-identical results.

use foramen_geometry::{Carm, Frame, Point, Pose};
use foramen_imaging::CarmGeometry;
use nalgebra::{Matrix3, Matrix6, Quaternion, Rotation3, UnitQuaternion, Vector3, Vector6};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// The fewest correspondences any PnP solver here accepts.
pub const MIN_POINTS: usize = 4;

/// The fewest point pairs [`rigid_fit`] accepts.
pub const MIN_RIGID_POINTS: usize = 3;

/// How often [`solve_pnp_ransac`] refits on the inliers and reclassifies at most.
pub const MAX_REFIT_ROUNDS: usize = 10;

/// Refinement iterations spent on each RANSAC hypothesis (on its own sample).
pub const HYPOTHESIS_REFINE_ITERATIONS: usize = 10;

/// Below this `√(λ_min/λ_max)` the points are treated as exactly planar (three control points).
const PLANAR_RATIO: f64 = 1e-8;
/// Below this `√(λ_min/λ_max)` both the planar and the non-planar EPnP are tried.
const NEAR_PLANAR_RATIO: f64 = 0.05;
/// Below this `√(λ_mid/λ_max)` the points are collinear.
const COLLINEAR_RATIO: f64 = 1e-6;
/// Below this `√λ_max / (1 + ‖centroid‖)` the points are coincident.
const COINCIDENT_RATIO: f64 = 1e-9;
/// Pixels all within this distance (px) of the first one count as coincident.
const COINCIDENT_PIXELS_PX: f64 = 1e-6;
/// Gauss–Newton iterations on the EPnP betas.
const BETA_GN_ITERATIONS: usize = 10;
/// Initial Levenberg–Marquardt damping (relative to the diagonal of `JᵀJ`).
const LM_INITIAL_DAMPING: f64 = 1e-3;
/// Damping above which no step can lower the cost any more: the refinement has converged.
const LM_MAX_DAMPING: f64 = 1e16;

/// Why a point set does not determine a pose.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Degeneracy {
    /// All points (practically) coincide.
    Coincident,
    /// All points (practically) lie on one straight line, so the rotation about it is free.
    Collinear,
    /// The pixels (practically) coincide, or admit no finite pose at all.
    Pixels,
}

impl core::fmt::Display for Degeneracy {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Self::Coincident => "the points coincide",
            Self::Collinear => "the points are collinear",
            Self::Pixels => "the pixels coincide or admit no finite pose",
        })
    }
}

/// Why a PnP problem could not be solved.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PnpError {
    /// Fewer correspondences than the solver needs.
    #[error("{got} correspondences given, at least {needed} needed")]
    TooFewPoints {
        /// Correspondences given.
        got: usize,
        /// Correspondences needed.
        needed: usize,
    },
    /// The 3D points and the pixels are not the same number.
    #[error("{points} 3D points but {pixels} pixels")]
    LengthMismatch {
        /// Number of 3D points.
        points: usize,
        /// Number of pixels.
        pixels: usize,
    },
    /// A 3D point or its pixel has a NaN or infinite coordinate.
    #[error("correspondence {index} has a non-finite 3D point or pixel")]
    NonFinite {
        /// Index of the first offending correspondence.
        index: usize,
    },
    /// The 3D points do not determine a pose (they coincide or are collinear).
    #[error("degenerate 3D point configuration: {0}")]
    Degenerate(Degeneracy),
    /// A point lies at or behind the X-ray source (`z ≤ 0` in `Carm`) under the pose.
    #[error("point {index} lies at or behind the X-ray source")]
    BehindSource {
        /// Index of the first such point.
        index: usize,
    },
    /// RANSAC found no hypothesis with at least the required number of inliers.
    #[error("no consensus after {iterations} RANSAC iterations: best had {best_inliers} inliers, {needed} needed")]
    NoConsensus {
        /// Most inliers any hypothesis had.
        best_inliers: usize,
        /// Inliers required ([`RansacSettings::min_inliers`]).
        needed: usize,
        /// Iterations run.
        iterations: usize,
    },
    /// The camera geometry has a non-finite value or a non-positive pixel pitch or SDD.
    #[error("invalid camera geometry (pixel pitch and SDD must be finite and > 0)")]
    InvalidCamera,
    /// A settings value is out of range; the text names it.
    #[error("invalid settings: {0}")]
    InvalidSettings(&'static str),
}

/// Why a paired-point rigid fit could not be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum RigidFitError {
    /// Fewer than [`MIN_RIGID_POINTS`] point pairs.
    #[error("{got} point pairs given, at least {needed} needed")]
    TooFewPoints {
        /// Pairs given.
        got: usize,
        /// Pairs needed.
        needed: usize,
    },
    /// The two point lists differ in length.
    #[error("{source_len} source points but {target_len} target points")]
    LengthMismatch {
        /// Number of source points.
        source_len: usize,
        /// Number of target points.
        target_len: usize,
    },
    /// A source or target point has a NaN or infinite coordinate.
    #[error("point pair {index} has a non-finite coordinate")]
    NonFinite {
        /// Index of the first offending pair.
        index: usize,
    },
    /// The source points do not determine a rotation (they coincide or are collinear).
    #[error("degenerate source point configuration: {0}")]
    Degenerate(Degeneracy),
}

/// Settings of the Levenberg–Marquardt refinement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RefineSettings {
    /// Most iterations (each solves one damped 6×6 system, accepted or not), ≥ 1.
    pub max_iterations: usize,
    /// Convergence: an accepted step with rotation below this (rad) and translation below
    /// this times `1 + ‖t_c‖` (mm) ends the refinement (finite, ≥ 0).
    pub step_tolerance: f64,
}

impl Default for RefineSettings {
    /// 100 iterations, step tolerance 1e-12.
    fn default() -> Self {
        Self {
            max_iterations: 100,
            step_tolerance: 1e-12,
        }
    }
}

/// Settings of [`solve_pnp_ransac`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RansacSettings {
    /// Seed of the `StdRng` that draws the samples; the same seed gives a bit-identical result.
    pub seed: u64,
    /// Correspondences per hypothesis, ≥ 4 (4–6 recommended: 5 is exact for EPnP on noise-free
    /// data and keeps the chance of an outlier-free sample high).
    pub sample_size: usize,
    /// A point is an inlier when its reprojection error is at most this (pixels, finite, > 0).
    /// xreg uses 40 px; the default 10 px is 20σ of a 0.5 px BB detection.
    pub inlier_threshold_px: f64,
    /// Most hypotheses drawn, ≥ 1.
    pub max_iterations: usize,
    /// Probability of having drawn at least one outlier-free sample at which the search stops
    /// early, in `(0, 1]`; 1 always runs `max_iterations`.
    pub confidence: f64,
    /// Fewest inliers a hypothesis needs to count, ≥ 4 and ≥ `sample_size`.
    pub min_inliers: usize,
    /// The refinement used for the final refit (hypotheses use
    /// [`HYPOTHESIS_REFINE_ITERATIONS`] iterations of it).
    pub refine: RefineSettings,
}

impl RansacSettings {
    /// Defaults with the given seed: samples of 5, 10 px threshold, at most 500 iterations,
    /// confidence 0.999, at least 6 inliers (one more than a sample, so that every consensus is
    /// confirmed by a point the hypothesis was not fitted to), default refinement.
    #[must_use]
    pub fn with_seed(seed: u64) -> Self {
        Self {
            seed,
            sample_size: 5,
            inlier_threshold_px: 10.0,
            max_iterations: 500,
            confidence: 0.999,
            min_inliers: 6,
            refine: RefineSettings::default(),
        }
    }
}

/// A solved PnP problem.
#[derive(Clone, Debug, PartialEq)]
pub struct PnpResult<F: Frame> {
    /// The object's pose in the C-arm frame: `p_carm = pose · p_object`.
    pub pose: Pose<Carm, F>,
    /// Reprojection error of every correspondence (pixels, Euclidean; `+∞` for a point at or
    /// behind the source), inliers and outliers alike.
    pub residuals_px: Vec<f64>,
    /// Root mean square of the inliers' residuals (pixels).
    pub rms_px: f64,
    /// The consensus set: all `true` outside RANSAC; in RANSAC the correspondences within the
    /// inlier threshold under the final pose (which is fitted to exactly these once the refit
    /// has settled).
    pub inliers: Vec<bool>,
    /// Number of `true` entries in `inliers`.
    pub num_inliers: usize,
    /// RANSAC hypotheses drawn (0 outside RANSAC).
    pub ransac_iterations: usize,
    /// Iterations of the final Levenberg–Marquardt refinement.
    pub refine_iterations: usize,
    /// Whether the final refinement met its convergence test (rather than running out of
    /// iterations).
    pub converged: bool,
    /// The RANSAC seed (`None` outside RANSAC).
    pub seed: Option<u64>,
}

/// A paired-point rigid fit.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidFit<To: Frame, From: Frame> {
    /// The least-squares rigid transform: `target_i ≈ pose · source_i`.
    pub pose: Pose<To, From>,
    /// `‖pose · source_i − target_i‖` per pair (mm).
    pub residuals_mm: Vec<f64>,
    /// Root mean square of the residuals (mm).
    pub rms_mm: f64,
    /// True when the unconstrained optimum was a reflection and the guard turned it into the
    /// best proper rotation, at a cost in fit (a sign of mirrored or mislabelled points); a
    /// planar set, where the flip costs nothing, is not flagged.
    pub reflection_corrected: bool,
}

// ---------------------------------------------------------------------------------------------
// Public entry points
// ---------------------------------------------------------------------------------------------

/// The EPnP estimate of the pose alone (no refinement); see the module documentation.
///
/// # Errors
/// [`PnpError::LengthMismatch`], [`PnpError::NonFinite`], [`PnpError::TooFewPoints`] (fewer
/// than [`MIN_POINTS`]), [`PnpError::InvalidCamera`], [`PnpError::Degenerate`], and
/// [`PnpError::BehindSource`] when the best solution puts a point at or behind the source.
pub fn epnp<F: Frame>(
    camera: &CarmGeometry,
    points: &[Point<F>],
    pixels: &[[f64; 2]],
) -> Result<Pose<Carm, F>, PnpError> {
    let problem = Problem::new(camera, points, pixels)?;
    let all: Vec<usize> = (0..problem.len()).collect();
    Ok(problem.epnp(&all)?.to_pose())
}

/// Levenberg–Marquardt refinement of the reprojection error over every correspondence,
/// starting from `initial`.
///
/// # Errors
/// [`PnpError::LengthMismatch`], [`PnpError::NonFinite`], [`PnpError::TooFewPoints`],
/// [`PnpError::InvalidCamera`], [`PnpError::InvalidSettings`], and [`PnpError::BehindSource`]
/// when `initial` puts a point at or behind the source.
pub fn refine_pose<F: Frame>(
    camera: &CarmGeometry,
    points: &[Point<F>],
    pixels: &[[f64; 2]],
    initial: &Pose<Carm, F>,
    settings: &RefineSettings,
) -> Result<PnpResult<F>, PnpError> {
    validate_refine(settings)?;
    let problem = Problem::new(camera, points, pixels)?;
    if !initial.is_finite() {
        return Err(PnpError::InvalidSettings("initial pose is not finite"));
    }
    let all: Vec<usize> = (0..problem.len()).collect();
    let start = RigidMotion::from_pose(initial);
    let lm = problem.refine(&start, &all, settings.max_iterations, settings.step_tolerance)?;
    Ok(problem.result(&lm, &all, 0, None))
}

/// EPnP followed by the Levenberg–Marquardt refinement, trusting every correspondence.
///
/// # Errors
/// As [`epnp`], plus [`PnpError::InvalidSettings`].
pub fn solve_pnp<F: Frame>(
    camera: &CarmGeometry,
    points: &[Point<F>],
    pixels: &[[f64; 2]],
    settings: &RefineSettings,
) -> Result<PnpResult<F>, PnpError> {
    validate_refine(settings)?;
    let problem = Problem::new(camera, points, pixels)?;
    let all: Vec<usize> = (0..problem.len()).collect();
    let start = problem.epnp(&all)?;
    let lm = problem.refine_both_branches(&start, &all, settings.max_iterations, settings.step_tolerance)?;
    Ok(problem.result(&lm, &all, 0, None))
}

/// Seeded RANSAC over EPnP samples, then a refit on the inliers and the refinement; see the
/// module documentation. The result's `inliers` flag the consensus set under the final pose
/// and `residuals_px` covers the outliers too.
///
/// # Errors
/// [`PnpError::LengthMismatch`], [`PnpError::NonFinite`], [`PnpError::InvalidCamera`],
/// [`PnpError::InvalidSettings`], [`PnpError::TooFewPoints`] (fewer than
/// `max(sample_size, min_inliers)`), and [`PnpError::NoConsensus`].
pub fn solve_pnp_ransac<F: Frame>(
    camera: &CarmGeometry,
    points: &[Point<F>],
    pixels: &[[f64; 2]],
    settings: &RansacSettings,
) -> Result<PnpResult<F>, PnpError> {
    validate_ransac(settings)?;
    let problem = Problem::new(camera, points, pixels)?;
    let n = problem.len();
    let needed = settings.sample_size.max(settings.min_inliers);
    if n < needed {
        return Err(PnpError::TooFewPoints { got: n, needed });
    }
    let tau = settings.inlier_threshold_px;
    let tau2 = tau * tau;
    let mut rng = StdRng::seed_from_u64(settings.seed);
    let mut perm: Vec<usize> = (0..n).collect();
    let mut best: Option<(f64, RigidMotion)> = None;
    let mut best_count = 0usize;
    let mut budget = settings.max_iterations;
    let mut iterations = 0usize;
    while iterations < budget {
        iterations += 1;
        // Partial Fisher–Yates: the first `sample_size` entries of `perm` become the sample.
        for i in 0..settings.sample_size {
            let j = rng.random_range(i..n);
            perm.swap(i, j);
        }
        let mut sample = perm[..settings.sample_size].to_vec();
        sample.sort_unstable();
        let Ok(guess) = problem.epnp(&sample) else {
            continue;
        };
        let hypothesis = match problem.refine(&guess, &sample, HYPOTHESIS_REFINE_ITERATIONS, 0.0) {
            Ok(lm) => lm.motion,
            Err(_) => continue,
        };
        let errors = problem.errors(&hypothesis);
        let count = errors.iter().filter(|&&e| e <= tau).count();
        best_count = best_count.max(count);
        if count < settings.min_inliers {
            continue;
        }
        let score: f64 = errors.iter().map(|&e| if e <= tau { e * e } else { tau2 }).sum();
        if best.as_ref().is_none_or(|(s, _)| score < *s) {
            best = Some((score, hypothesis));
            budget = adaptive_budget(count, n, settings, iterations);
        }
    }
    let Some((_, hypothesis)) = best else {
        return Err(PnpError::NoConsensus {
            best_inliers: best_count,
            needed: settings.min_inliers,
            iterations,
        });
    };

    let classify = |m: &RigidMotion| -> Vec<usize> {
        let e = problem.errors(m);
        (0..n).filter(|&i| e[i] <= tau).collect()
    };
    let rs = &settings.refine;
    let mut set = classify(&hypothesis);
    let mut current = hypothesis;
    let mut fit: Option<LmOutcome> = None;
    for _ in 0..MAX_REFIT_ROUNDS {
        let from_hypothesis = problem
            .refine(&current, &set, rs.max_iterations, rs.step_tolerance)
            .ok();
        let from_epnp = problem.epnp(&set).ok().and_then(|g| {
            problem
                .refine_both_branches(&g, &set, rs.max_iterations, rs.step_tolerance)
                .ok()
        });
        let round = match (from_hypothesis, from_epnp) {
            (Some(a), Some(b)) => Some(if b.cost < a.cost { b } else { a }),
            (a, b) => a.or(b),
        };
        let Some(round) = round else { break };
        current = round.motion;
        fit = Some(round);
        let next = classify(&current);
        if next.len() < settings.min_inliers || next == set {
            break;
        }
        set = next;
    }
    let Some(fit) = fit else {
        return Err(PnpError::NoConsensus {
            best_inliers: best_count,
            needed: settings.min_inliers,
            iterations,
        });
    };
    let final_set = classify(&fit.motion);
    let final_set = if final_set.len() >= settings.min_inliers {
        final_set
    } else {
        set
    };
    Ok(problem.result(&fit, &final_set, iterations, Some(settings.seed)))
}

/// Reprojection error (pixels) of each correspondence under `pose`; `+∞` for a point at or
/// behind the source. Lengths are not checked: the shorter list decides.
#[must_use]
pub fn reprojection_errors<F: Frame>(
    camera: &CarmGeometry,
    pose: &Pose<Carm, F>,
    points: &[Point<F>],
    pixels: &[[f64; 2]],
) -> Vec<f64> {
    points
        .iter()
        .zip(pixels)
        .map(|(p, px)| match camera.project(&pose.transform_point(p)) {
            Some(q) => libm::hypot(q[0] - px[0], q[1] - px[1]),
            None => f64::INFINITY,
        })
        .collect()
}

/// The least-squares rigid transform `T` minimising `Σ ‖T · source_i − target_i‖²`, by Horn's
/// closed-form unit-quaternion method: always a proper rotation, i.e. the same optimum as
/// Kabsch's SVD with the reflection guard. Planar point sets (and three points) are fine.
///
/// # Errors
/// [`RigidFitError::LengthMismatch`], [`RigidFitError::NonFinite`],
/// [`RigidFitError::TooFewPoints`] (fewer than [`MIN_RIGID_POINTS`]) and
/// [`RigidFitError::Degenerate`] when the source points coincide or are collinear.
pub fn rigid_fit<To: Frame, From: Frame>(
    source: &[Point<From>],
    target: &[Point<To>],
) -> Result<RigidFit<To, From>, RigidFitError> {
    if source.len() != target.len() {
        return Err(RigidFitError::LengthMismatch {
            source_len: source.len(),
            target_len: target.len(),
        });
    }
    if let Some(index) = (0..source.len()).find(|&i| !source[i].is_finite() || !target[i].is_finite()) {
        return Err(RigidFitError::NonFinite { index });
    }
    if source.len() < MIN_RIGID_POINTS {
        return Err(RigidFitError::TooFewPoints {
            got: source.len(),
            needed: MIN_RIGID_POINTS,
        });
    }
    let src: Vec<Vector3<f64>> = source.iter().map(|p| p.coords.coords).collect();
    let dst: Vec<Vector3<f64>> = target.iter().map(|p| p.coords.coords).collect();
    let all: Vec<usize> = (0..src.len()).collect();
    let pca = Pca::of(&src, &all);
    pca.check().map_err(RigidFitError::Degenerate)?;
    let (motion, reflection_corrected) = horn(&src, &dst, &all);
    let pose: Pose<To, From> = motion.to_pose();
    let residuals_mm: Vec<f64> = src
        .iter()
        .zip(&dst)
        .map(|(s, d)| (motion.apply(s) - d).norm())
        .collect();
    let rms_mm = rms(residuals_mm.iter().copied());
    Ok(RigidFit {
        pose,
        residuals_mm,
        rms_mm,
        reflection_corrected,
    })
}

// ---------------------------------------------------------------------------------------------
// Validation
// ---------------------------------------------------------------------------------------------

fn validate_refine(s: &RefineSettings) -> Result<(), PnpError> {
    if s.max_iterations == 0 {
        return Err(PnpError::InvalidSettings("refine.max_iterations must be >= 1"));
    }
    if !(s.step_tolerance.is_finite() && s.step_tolerance >= 0.0) {
        return Err(PnpError::InvalidSettings(
            "refine.step_tolerance must be finite and >= 0",
        ));
    }
    Ok(())
}

fn validate_ransac(s: &RansacSettings) -> Result<(), PnpError> {
    validate_refine(&s.refine)?;
    if s.sample_size < MIN_POINTS {
        return Err(PnpError::InvalidSettings("sample_size must be >= 4"));
    }
    if !(s.inlier_threshold_px.is_finite() && s.inlier_threshold_px > 0.0) {
        return Err(PnpError::InvalidSettings("inlier_threshold_px must be finite and > 0"));
    }
    if s.max_iterations == 0 {
        return Err(PnpError::InvalidSettings("max_iterations must be >= 1"));
    }
    if !(s.confidence > 0.0 && s.confidence <= 1.0) {
        return Err(PnpError::InvalidSettings("confidence must be in (0, 1]"));
    }
    if s.min_inliers < MIN_POINTS || s.min_inliers < s.sample_size {
        return Err(PnpError::InvalidSettings("min_inliers must be >= 4 and >= sample_size"));
    }
    Ok(())
}

/// The RANSAC iteration budget after a new best hypothesis with `count` of `n` inliers.
fn adaptive_budget(count: usize, n: usize, s: &RansacSettings, iterations: usize) -> usize {
    if s.confidence >= 1.0 {
        return s.max_iterations;
    }
    let w = count as f64 / n as f64;
    let mut ws = 1.0;
    for _ in 0..s.sample_size {
        ws *= w;
    }
    if ws >= 1.0 {
        return iterations;
    }
    let needed = libm::ceil(libm::log(1.0 - s.confidence) / libm::log(1.0 - ws));
    if !(needed.is_finite()) || needed >= s.max_iterations as f64 {
        return s.max_iterations;
    }
    (needed.max(0.0) as usize).clamp(iterations, s.max_iterations)
}

// ---------------------------------------------------------------------------------------------
// Internal representation
// ---------------------------------------------------------------------------------------------

/// `x ↦ R x + t`, world (object) to camera.
#[derive(Copy, Clone, Debug, PartialEq)]
struct RigidMotion {
    rotation: UnitQuaternion<f64>,
    translation: Vector3<f64>,
}

impl RigidMotion {
    fn from_pose<To: Frame, From: Frame>(p: &Pose<To, From>) -> Self {
        Self {
            rotation: p.rotation(),
            translation: p.translation(),
        }
    }
    fn to_pose<To: Frame, From: Frame>(self) -> Pose<To, From> {
        Pose::from_parts(self.translation, self.rotation)
    }
    fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation.transform_vector(p) + self.translation
    }
}

/// A validated PnP problem in plain nalgebra types.
struct Problem {
    points: Vec<Vector3<f64>>,
    pixels: Vec<[f64; 2]>,
    /// Normalised image coordinates `((u − cu)/f, (v − cv)/f)`.
    normalised: Vec<[f64; 2]>,
    f: f64,
    cu: f64,
    cv: f64,
}

/// The outcome of one Levenberg–Marquardt run.
#[derive(Copy, Clone, Debug)]
struct LmOutcome {
    motion: RigidMotion,
    cost: f64,
    iterations: usize,
    converged: bool,
}

impl Problem {
    fn new<F: Frame>(camera: &CarmGeometry, points: &[Point<F>], pixels: &[[f64; 2]]) -> Result<Self, PnpError> {
        if points.len() != pixels.len() {
            return Err(PnpError::LengthMismatch {
                points: points.len(),
                pixels: pixels.len(),
            });
        }
        if let Some(index) =
            (0..points.len()).find(|&i| !points[i].is_finite() || !pixels[i].iter().all(|c| c.is_finite()))
        {
            return Err(PnpError::NonFinite { index });
        }
        if points.len() < MIN_POINTS {
            return Err(PnpError::TooFewPoints {
                got: points.len(),
                needed: MIN_POINTS,
            });
        }
        let ok = |x: f64| x.is_finite() && x > 0.0;
        if !(ok(camera.pixel_mm) && ok(camera.sdd_mm) && camera.cu.is_finite() && camera.cv.is_finite()) {
            return Err(PnpError::InvalidCamera);
        }
        let f = camera.sdd_mm / camera.pixel_mm;
        if !ok(f) {
            return Err(PnpError::InvalidCamera);
        }
        let normalised = pixels
            .iter()
            .map(|p| [(p[0] - camera.cu) / f, (p[1] - camera.cv) / f])
            .collect();
        Ok(Self {
            points: points.iter().map(|p| p.coords.coords).collect(),
            pixels: pixels.to_vec(),
            normalised,
            f,
            cu: camera.cu,
            cv: camera.cv,
        })
    }

    fn len(&self) -> usize {
        self.points.len()
    }

    fn project(&self, x: &Vector3<f64>) -> Option<[f64; 2]> {
        if x.z > 0.0 {
            let s = self.f / x.z;
            Some([self.cu + s * x.x, self.cv + s * x.y])
        } else {
            None
        }
    }

    /// Pixel error of every point (`+∞` behind the source).
    fn errors(&self, m: &RigidMotion) -> Vec<f64> {
        (0..self.len())
            .map(|i| match self.project(&m.apply(&self.points[i])) {
                Some(q) => libm::hypot(q[0] - self.pixels[i][0], q[1] - self.pixels[i][1]),
                None => f64::INFINITY,
            })
            .collect()
    }

    /// Squared pixel residuals over `idx` of the pinhole formula applied whatever the sign of
    /// `z` (the "virtual" image of points behind the source), so that EPnP's candidates are
    /// ranked by fit alone; `+∞` if a point lies in the source plane.
    fn virtual_cost(&self, m: &RigidMotion, idx: &[usize]) -> f64 {
        let mut c = 0.0;
        for &i in idx {
            let x = m.apply(&self.points[i]);
            if x.z == 0.0 {
                return f64::INFINITY;
            }
            let s = self.f / x.z;
            let du = self.cu + s * x.x - self.pixels[i][0];
            let dv = self.cv + s * x.y - self.pixels[i][1];
            c += du * du + dv * dv;
        }
        c
    }

    fn first_behind(&self, m: &RigidMotion, idx: &[usize]) -> Option<usize> {
        idx.iter().copied().find(|&i| m.apply(&self.points[i]).z <= 0.0)
    }

    fn result<F: Frame>(&self, lm: &LmOutcome, inlier_idx: &[usize], ransac: usize, seed: Option<u64>) -> PnpResult<F> {
        let residuals_px = self.errors(&lm.motion);
        let mut inliers = vec![false; self.len()];
        for &i in inlier_idx {
            inliers[i] = true;
        }
        let rms_px = rms(inlier_idx.iter().map(|&i| residuals_px[i]));
        PnpResult {
            pose: lm.motion.to_pose(),
            residuals_px,
            rms_px,
            inliers,
            num_inliers: inlier_idx.len(),
            ransac_iterations: ransac,
            refine_iterations: lm.iterations,
            converged: lm.converged,
            seed,
        }
    }

    // ---------------------------------------------------------------------------- EPnP

    /// EPnP on the correspondences `idx` (≥ 4 of them).
    fn epnp(&self, idx: &[usize]) -> Result<RigidMotion, PnpError> {
        if idx.len() < MIN_POINTS {
            return Err(PnpError::TooFewPoints {
                got: idx.len(),
                needed: MIN_POINTS,
            });
        }
        let pca = Pca::of(&self.points, idx);
        pca.check().map_err(PnpError::Degenerate)?;
        let first = self.pixels[idx[0]];
        let spread = idx
            .iter()
            .map(|&i| libm::hypot(self.pixels[i][0] - first[0], self.pixels[i][1] - first[1]))
            .fold(0.0, f64::max);
        if spread <= COINCIDENT_PIXELS_PX {
            return Err(PnpError::Degenerate(Degeneracy::Pixels));
        }
        let ratio = pca.thickness();
        let mut best: Option<(f64, RigidMotion)> = None;
        let mut consider = |cand: Option<(f64, RigidMotion)>| {
            if let Some((c, m)) = cand
                && best.as_ref().is_none_or(|(b, _)| c < *b)
            {
                best = Some((c, m));
            }
        };
        if ratio >= PLANAR_RATIO {
            consider(self.epnp_with(&pca, idx, false));
        }
        if ratio < NEAR_PLANAR_RATIO {
            consider(self.epnp_with(&pca, idx, true));
        }
        let Some((_, m)) = best else {
            return Err(PnpError::Degenerate(Degeneracy::Pixels));
        };
        // The pose that fits best puts a point behind the source: the data says so.
        match self.first_behind(&m, idx) {
            Some(index) => Err(PnpError::BehindSource { index }),
            None => Ok(m),
        }
    }

    /// One EPnP variant: four control points, or three in the plane of the points.
    /// Returns the best candidate's virtual reprojection cost and motion.
    fn epnp_with(&self, pca: &Pca, idx: &[usize], planar: bool) -> Option<(f64, RigidMotion)> {
        // Control points: the centroid and one per principal axis (largest first).
        let axes: &[usize] = if planar { &[2, 1] } else { &[2, 1, 0] };
        let nc = axes.len() + 1;
        let dim = 3 * nc;
        let mut cw = vec![pca.centroid];
        for &a in axes {
            cw.push(pca.centroid + pca.axes[a] * pca.sigma[a]);
        }
        // Barycentric coordinates.
        let alphas: Vec<[f64; 4]> = idx
            .iter()
            .map(|&i| {
                let d = self.points[i] - pca.centroid;
                let mut al = [0.0; 4];
                let mut sum = 0.0;
                for (j, &a) in axes.iter().enumerate() {
                    al[j + 1] = pca.axes[a].dot(&d) / pca.sigma[a];
                    sum += al[j + 1];
                }
                al[0] = 1.0 - sum;
                al
            })
            .collect();
        // MᵀM, accumulated row by row.
        let mut mtm = vec![0.0; dim * dim];
        let mut row = vec![0.0; dim];
        for (k, &i) in idx.iter().enumerate() {
            let [x, y] = self.normalised[i];
            for (coord, obs) in [(0usize, x), (1usize, y)] {
                row.iter_mut().for_each(|r| *r = 0.0);
                for j in 0..nc {
                    row[3 * j + coord] = alphas[k][j];
                    row[3 * j + 2] = -alphas[k][j] * obs;
                }
                for a in 0..dim {
                    if row[a] == 0.0 {
                        continue;
                    }
                    for b in 0..dim {
                        mtm[a * dim + b] += row[a] * row[b];
                    }
                }
            }
        }
        let (_, vecs) = sym_eigen(&mtm, dim);
        // Null vectors v_k (k = 0 most null), as control-point triples.
        let null: Vec<Vec<Vector3<f64>>> = (0..nc)
            .map(|k| {
                (0..nc)
                    .map(|j| {
                        Vector3::new(
                            vecs[(3 * j) * dim + k],
                            vecs[(3 * j + 1) * dim + k],
                            vecs[(3 * j + 2) * dim + k],
                        )
                    })
                    .collect()
            })
            .collect();
        // Control-point pairs and their world distances².
        let mut pairs = Vec::new();
        for a in 0..nc {
            for b in a + 1..nc {
                pairs.push((a, b, (cw[a] - cw[b]).norm_squared()));
            }
        }
        // dv[p][k] = v_k[a] − v_k[b] for pair p.
        let dv: Vec<Vec<Vector3<f64>>> = pairs
            .iter()
            .map(|&(a, b, _)| (0..nc).map(|k| null[k][a] - null[k][b]).collect())
            .collect();
        let rho: Vec<f64> = pairs.iter().map(|p| p.2).collect();
        // Coefficient of the product β_k β_l (k ≤ l) in the squared distance of pair p.
        let coef = |p: usize, k: usize, l: usize| -> f64 {
            let d = dv[p][k].dot(&dv[p][l]);
            if k == l { d } else { 2.0 * d }
        };
        let solve_products = |cols: &[(usize, usize)]| -> Vec<f64> {
            let m = pairs.len();
            let mut a = vec![0.0; m * cols.len()];
            for p in 0..m {
                for (c, &(k, l)) in cols.iter().enumerate() {
                    a[p * cols.len() + c] = coef(p, k, l);
                }
            }
            lstsq(&a, m, cols.len(), &rho)
        };

        let mut best: Option<(f64, RigidMotion)> = None;
        for n_betas in 1..=nc {
            let mut beta = [0.0; 4];
            match (n_betas, planar) {
                (1, _) => {
                    let (mut num, mut den) = (0.0, 0.0);
                    for (p, &r) in rho.iter().enumerate() {
                        let l = dv[p][0].norm();
                        num += l * r.sqrt();
                        den += l * l;
                    }
                    if den <= 0.0 {
                        continue;
                    }
                    beta[0] = num / den;
                }
                (2, _) => {
                    let b = solve_products(&[(0, 0), (0, 1), (1, 1)]);
                    beta[0] = b[0].abs().sqrt();
                    beta[1] = b[2].abs().sqrt().copysign(b[1]);
                }
                (3, false) => {
                    let b = solve_products(&[(0, 0), (0, 1), (1, 1), (0, 2), (1, 2)]);
                    beta[0] = b[0].abs().sqrt();
                    beta[1] = b[2].abs().sqrt().copysign(b[1]);
                    if beta[0] > 0.0 {
                        beta[2] = b[3] / beta[0];
                    }
                }
                _ => {
                    // N = 4 (non-planar), or N = 3 planar: products with β1 only.
                    let cols: Vec<(usize, usize)> = (0..n_betas).map(|l| (0, l)).collect();
                    let b = solve_products(&cols);
                    beta[0] = b[0].abs().sqrt();
                    if beta[0] > 0.0 {
                        for l in 1..n_betas {
                            beta[l] = b[l] / beta[0];
                        }
                    }
                }
            }
            if !beta.iter().all(|b| b.is_finite()) || beta[0] == 0.0 {
                continue;
            }
            // Refine over the N betas of this approximation, and (as in the authors' code)
            // over all of them, which rescues the N = 4 case of few points.
            let mut all_betas = beta;
            refine_betas(&mut beta[..n_betas], &dv, &rho);
            let mut tries = vec![&beta[..n_betas]];
            if n_betas < nc {
                refine_betas(&mut all_betas[..nc], &dv, &rho);
                tries.push(&all_betas[..nc]);
            }
            for b in tries {
                if let Some(cand) = self.pose_from_betas(b, &null, &alphas, idx)
                    && best.as_ref().is_none_or(|(c, _)| cand.0 < *c)
                {
                    best = Some(cand);
                }
            }
        }
        if !planar && let Some(mut beta) = relinearised_betas(&dv, &rho) {
            refine_betas(&mut beta, &dv, &rho);
            if let Some(cand) = self.pose_from_betas(&beta, &null, &alphas, idx)
                && best.as_ref().is_none_or(|(c, _)| cand.0 < *c)
            {
                best = Some(cand);
            }
        }
        best
    }

    /// Camera control points from the betas, the camera points, the sign, the 3D/3D fit and
    /// its virtual reprojection cost; `None` if either is not finite.
    fn pose_from_betas(
        &self,
        beta: &[f64],
        null: &[Vec<Vector3<f64>>],
        alphas: &[[f64; 4]],
        idx: &[usize],
    ) -> Option<(f64, RigidMotion)> {
        let nc = null[0].len();
        let cc: Vec<Vector3<f64>> = (0..nc)
            .map(|j| {
                beta.iter()
                    .enumerate()
                    .fold(Vector3::zeros(), |acc, (k, &b)| acc + null[k][j] * b)
            })
            .collect();
        let mut pc: Vec<Vector3<f64>> = alphas
            .iter()
            .map(|al| (0..nc).fold(Vector3::zeros(), |acc, j| acc + cc[j] * al[j]))
            .collect();
        let zsum: f64 = pc.iter().map(|p| p.z).sum();
        if zsum < 0.0 {
            pc.iter_mut().for_each(|p| *p = -*p);
        }
        // Fit world → camera on the used points.
        let mut cam = vec![Vector3::zeros(); self.len()];
        for (k, &i) in idx.iter().enumerate() {
            cam[i] = pc[k];
        }
        let (motion, _) = horn(&self.points, &cam, idx);
        let cost = self.virtual_cost(&motion, idx);
        (cost.is_finite() && motion.translation.iter().all(|c| c.is_finite())).then_some((cost, motion))
    }

    // ---------------------------------------------------------------------------- LM

    /// The other branch of the planar pose ambiguity: the start reflected along the line of
    /// sight to the centroid of `idx` and along the points' least-variance axis (exactly the
    /// second pose that gives the same image of a plane under weak perspective), with the
    /// centroid kept in place.
    fn planar_flip(&self, start: &RigidMotion, idx: &[usize]) -> Option<RigidMotion> {
        let pca = Pca::of(&self.points, idx);
        let tc = start.apply(&pca.centroid);
        let d = tc.try_normalize(0.0)?;
        let n = pca.axes[0];
        let reflect = |u: &Vector3<f64>| Matrix3::identity() - u * u.transpose() * 2.0;
        let r = reflect(&d) * start.rotation.to_rotation_matrix().into_inner() * reflect(&n);
        let rotation = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
        let translation = tc - rotation.transform_vector(&pca.centroid);
        Some(RigidMotion { rotation, translation })
    }

    /// [`Self::refine`] from `start` and from its [`Self::planar_flip`]; the lower cost wins
    /// (the start's outcome on ties up to rounding, and its error if neither succeeds).
    fn refine_both_branches(
        &self,
        start: &RigidMotion,
        idx: &[usize],
        max_iterations: usize,
        step_tolerance: f64,
    ) -> Result<LmOutcome, PnpError> {
        let direct = self.refine(start, idx, max_iterations, step_tolerance);
        let flipped = self
            .planar_flip(start, idx)
            .and_then(|f| self.refine(&f, idx, max_iterations, step_tolerance).ok());
        // Costs that differ only by rounding (e.g. both at the noise-free floor) count as a tie.
        let tie = |a: f64| 1e-12 * a + 1e-20 * idx.len() as f64;
        match (direct, flipped) {
            (Ok(a), Some(b)) => Ok(if b.cost < a.cost - tie(a.cost) { b } else { a }),
            (Err(_), Some(b)) => Ok(b),
            (direct, None) => direct,
        }
    }

    /// Levenberg–Marquardt on the correspondences `idx` from `start`.
    fn refine(
        &self,
        start: &RigidMotion,
        idx: &[usize],
        max_iterations: usize,
        step_tolerance: f64,
    ) -> Result<LmOutcome, PnpError> {
        if let Some(index) = self.first_behind(start, idx) {
            return Err(PnpError::BehindSource { index });
        }
        let nf = idx.len() as f64;
        let centroid = idx.iter().fold(Vector3::zeros(), |a, &i| a + self.points[i]) / nf;
        let q: Vec<Vector3<f64>> = idx.iter().map(|&i| self.points[i] - centroid).collect();
        let obs: Vec<[f64; 2]> = idx.iter().map(|&i| self.pixels[i]).collect();
        let mut rot = start.rotation;
        let mut tc = start.apply(&centroid);

        let cost_of = |rot: &UnitQuaternion<f64>, tc: &Vector3<f64>| -> f64 {
            let mut c = 0.0;
            for (qi, o) in q.iter().zip(&obs) {
                let x = rot.transform_vector(qi) + tc;
                match self.project(&x) {
                    Some(p) => {
                        let du = p[0] - o[0];
                        let dv = p[1] - o[1];
                        c += du * du + dv * dv;
                    }
                    None => return f64::INFINITY,
                }
            }
            c
        };

        let mut cost = cost_of(&rot, &tc);
        let mut lambda = LM_INITIAL_DAMPING;
        let mut iterations = 0;
        let mut converged = false;
        let mut fresh = true;
        let mut h = Matrix6::zeros();
        let mut g = Vector6::zeros();
        while iterations < max_iterations {
            if cost == 0.0 {
                converged = true;
                break;
            }
            if fresh {
                h = Matrix6::zeros();
                g = Vector6::zeros();
                for (qi, o) in q.iter().zip(&obs) {
                    let rq = rot.transform_vector(qi);
                    let x = rq + tc;
                    let s = self.f / x.z;
                    let ru = self.cu + s * x.x - o[0];
                    let rv = self.cv + s * x.y - o[1];
                    // d(u, v)/dX.
                    let du = Vector3::new(s, 0.0, -s * x.x / x.z);
                    let dv = Vector3::new(0.0, s, -s * x.y / x.z);
                    // dX/dω = −[Rq]ₓ, dX/dt = I: d/dω of a·X is (Rq × a).
                    let ju = Vector6::new(
                        rq.y * du.z - rq.z * du.y,
                        rq.z * du.x - rq.x * du.z,
                        rq.x * du.y - rq.y * du.x,
                        du.x,
                        du.y,
                        du.z,
                    );
                    let jv = Vector6::new(
                        rq.y * dv.z - rq.z * dv.y,
                        rq.z * dv.x - rq.x * dv.z,
                        rq.x * dv.y - rq.y * dv.x,
                        dv.x,
                        dv.y,
                        dv.z,
                    );
                    h += ju * ju.transpose() + jv * jv.transpose();
                    g += ju * ru + jv * rv;
                }
                fresh = false;
            }
            iterations += 1;
            let max_diag = (0..6).map(|i| h[(i, i)]).fold(0.0, f64::max);
            let mut a = h;
            for i in 0..6 {
                a[(i, i)] += lambda * h[(i, i)].max(1e-12 * max_diag).max(f64::MIN_POSITIVE);
            }
            let step = a.cholesky().map(|c| c.solve(&(-g)));
            let Some(step) = step.filter(|s| s.iter().all(|c| c.is_finite())) else {
                lambda *= 10.0;
                if lambda > LM_MAX_DAMPING {
                    converged = true;
                    break;
                }
                continue;
            };
            let omega = Vector3::new(step[0], step[1], step[2]);
            let dt = Vector3::new(step[3], step[4], step[5]);
            let negligible = omega.norm() <= step_tolerance && dt.norm() <= step_tolerance * (1.0 + tc.norm());
            let new_rot = UnitQuaternion::new_normalize((UnitQuaternion::from_scaled_axis(omega) * rot).into_inner());
            let new_tc = tc + dt;
            let new_cost = cost_of(&new_rot, &new_tc);
            if new_cost < cost {
                rot = new_rot;
                tc = new_tc;
                cost = new_cost;
                fresh = true;
                lambda = (lambda / 10.0).max(1e-12);
                if negligible {
                    converged = true;
                    break;
                }
            } else if negligible && lambda <= 1.0 {
                // A (nearly undamped) step below the tolerance that no longer lowers the cost:
                // the minimum, to rounding.
                converged = true;
                break;
            } else {
                lambda *= 10.0;
                if lambda > LM_MAX_DAMPING {
                    converged = true;
                    break;
                }
            }
        }
        let translation = tc - rot.transform_vector(&centroid);
        Ok(LmOutcome {
            motion: RigidMotion {
                rotation: rot,
                translation,
            },
            cost,
            iterations,
            converged,
        })
    }
}

/// The products `β_k β_l` (`k ≤ l`) of four betas, in the order used by [`relinearised_betas`].
const PRODUCTS4: [(usize, usize); 10] = [
    (0, 0),
    (0, 1),
    (0, 2),
    (0, 3),
    (1, 1),
    (1, 2),
    (1, 3),
    (2, 2),
    (2, 3),
    (3, 3),
];

fn product_index(k: usize, l: usize) -> usize {
    let (k, l) = if k <= l { (k, l) } else { (l, k) };
    PRODUCTS4.iter().position(|&p| p == (k, l)).unwrap_or(0)
}

/// EPnP's `N = 4` case by relinearisation (Lepetit et al. 2009 §3.3, after Kipnis & Shamir):
/// the six distance equations leave the ten products `b = b₀ + Σ λ_i n_i` with four free
/// `λ_i` (`n_i` the null space of `L`); the identities `b_ab b_cd = b_ac b_bd` between products
/// are linear in the 14 unknowns `λ_iλ_j`, `λ_i` and are solved by least squares. `None` when
/// the system is not usable. The betas come out up to a common sign.
fn relinearised_betas(dv: &[Vec<Vector3<f64>>], rho: &[f64]) -> Option<[f64; 4]> {
    if dv.len() != 6 || dv[0].len() != 4 {
        return None;
    }
    // L (6×10) and LᵀL.
    let mut l = [[0.0; 10]; 6];
    for (p, row) in l.iter_mut().enumerate() {
        for (c, &(k, m)) in PRODUCTS4.iter().enumerate() {
            let d = dv[p][k].dot(&dv[p][m]);
            row[c] = if k == m { d } else { 2.0 * d };
        }
    }
    let mut ltl = vec![0.0; 100];
    let mut ltr = [0.0; 10];
    for (p, row) in l.iter().enumerate() {
        for a in 0..10 {
            ltr[a] += row[a] * rho[p];
            for b in 0..10 {
                ltl[a * 10 + b] += row[a] * row[b];
            }
        }
    }
    let (vals, vecs) = sym_eigen(&ltl, 10);
    let col = |k: usize| -> [f64; 10] { core::array::from_fn(|i| vecs[i * 10 + k]) };
    let top = vals[9];
    if top.is_nan() || top <= 0.0 {
        return None;
    }
    // Minimum-norm particular solution from the six non-null directions, null space from the
    // four smallest.
    let mut b0 = [0.0; 10];
    for (k, &val) in vals.iter().enumerate().skip(4) {
        if val <= 1e-14 * top {
            return None;
        }
        let u = col(k);
        let w = u.iter().zip(&ltr).map(|(a, b)| a * b).sum::<f64>() / val;
        for (bi, ui) in b0.iter_mut().zip(&u) {
            *bi += w * ui;
        }
    }
    let null: [[f64; 10]; 4] = core::array::from_fn(col);
    // Unknowns: λ_iλ_j (i ≤ j, PRODUCTS4 order) then λ_0..λ_3.
    let mut a: Vec<f64> = Vec::new();
    let mut rhs: Vec<f64> = Vec::new();
    // Expansion of the product of two entries P, Q of b: (constant, coefficients of the 14).
    let expand = |pp: usize, qq: usize| -> (f64, [f64; 14]) {
        let mut c = [0.0; 14];
        for (u, &(i, j)) in PRODUCTS4.iter().enumerate() {
            c[u] = if i == j {
                null[i][pp] * null[i][qq]
            } else {
                null[i][pp] * null[j][qq] + null[j][pp] * null[i][qq]
            };
        }
        for i in 0..4 {
            c[10 + i] = b0[pp] * null[i][qq] + b0[qq] * null[i][pp];
        }
        (b0[pp] * b0[qq], c)
    };
    // Every multiset {a, b, c, d} of indices splits into pairs of products that must agree.
    for i0 in 0..4 {
        for i1 in i0..4 {
            for i2 in i1..4 {
                for i3 in i2..4 {
                    let ids = [i0, i1, i2, i3];
                    let splits = [
                        (product_index(ids[0], ids[1]), product_index(ids[2], ids[3])),
                        (product_index(ids[0], ids[2]), product_index(ids[1], ids[3])),
                        (product_index(ids[0], ids[3]), product_index(ids[1], ids[2])),
                    ];
                    let mut distinct: Vec<(usize, usize)> = Vec::new();
                    for (p, q) in splits {
                        let key = if p <= q { (p, q) } else { (q, p) };
                        if !distinct.contains(&key) {
                            distinct.push(key);
                        }
                    }
                    let (c0, e0) = expand(distinct[0].0, distinct[0].1);
                    for &(p, q) in &distinct[1..] {
                        let (c, e) = expand(p, q);
                        a.extend(e0.iter().zip(&e).map(|(x, y)| x - y));
                        rhs.push(c - c0);
                    }
                }
            }
        }
    }
    let rows = rhs.len();
    let x = lstsq(&a, rows, 14, &rhs);
    let mut b = b0;
    for (i, n) in null.iter().enumerate() {
        for (bk, nk) in b.iter_mut().zip(n) {
            *bk += x[10 + i] * nk;
        }
    }
    // β from the largest squared product: β_m = √b_mm, β_k = b_mk / β_m.
    let mut m = 0;
    for k in 1..4 {
        if b[product_index(k, k)].abs() > b[product_index(m, m)].abs() {
            m = k;
        }
    }
    let bm = b[product_index(m, m)].abs().sqrt();
    if !(bm > 0.0 && bm.is_finite()) {
        return None;
    }
    let beta: [f64; 4] = core::array::from_fn(|k| if k == m { bm } else { b[product_index(m, k)] / bm });
    beta.iter().all(|v| v.is_finite()).then_some(beta)
}

/// Gauss–Newton on the control-point distance residuals `‖Σ β_k dv_k‖² − ρ` over `beta`.
fn refine_betas(beta: &mut [f64], dv: &[Vec<Vector3<f64>>], rho: &[f64]) {
    let n = beta.len();
    let m = rho.len();
    let residual = |beta: &[f64]| -> f64 {
        (0..m)
            .map(|p| {
                let s = (0..n).fold(Vector3::zeros(), |a, k| a + dv[p][k] * beta[k]);
                let e = s.norm_squared() - rho[p];
                e * e
            })
            .sum()
    };
    let mut err = residual(beta);
    for _ in 0..BETA_GN_ITERATIONS {
        let mut jac = vec![0.0; m * n];
        let mut r = vec![0.0; m];
        for p in 0..m {
            let s = (0..n).fold(Vector3::zeros(), |a, k| a + dv[p][k] * beta[k]);
            r[p] = rho[p] - s.norm_squared();
            for k in 0..n {
                jac[p * n + k] = 2.0 * dv[p][k].dot(&s);
            }
        }
        let step = lstsq(&jac, m, n, &r);
        let trial: Vec<f64> = beta.iter().zip(&step).map(|(b, s)| b + s).collect();
        let trial_err = residual(&trial);
        if trial_err.is_nan() || trial_err >= err {
            break;
        }
        beta.copy_from_slice(&trial);
        err = trial_err;
    }
}

// ---------------------------------------------------------------------------------------------
// Small dense linear algebra (deterministic, fixed order)
// ---------------------------------------------------------------------------------------------

/// Principal axes of a point subset.
struct Pca {
    centroid: Vector3<f64>,
    /// Unit axes, by ascending variance.
    axes: [Vector3<f64>; 3],
    /// Standard deviations along `axes` (mm).
    sigma: [f64; 3],
}

impl Pca {
    fn of(points: &[Vector3<f64>], idx: &[usize]) -> Self {
        let nf = idx.len() as f64;
        let centroid = idx.iter().fold(Vector3::zeros(), |a, &i| a + points[i]) / nf;
        let mut cov = [0.0; 9];
        for &i in idx {
            let d = points[i] - centroid;
            for r in 0..3 {
                for c in 0..3 {
                    cov[r * 3 + c] += d[r] * d[c] / nf;
                }
            }
        }
        let (vals, vecs) = sym_eigen(&cov, 3);
        let axis = |k: usize| Vector3::new(vecs[k], vecs[3 + k], vecs[6 + k]);
        Self {
            centroid,
            axes: [axis(0), axis(1), axis(2)],
            sigma: [
                vals[0].max(0.0).sqrt(),
                vals[1].max(0.0).sqrt(),
                vals[2].max(0.0).sqrt(),
            ],
        }
    }

    fn check(&self) -> Result<(), Degeneracy> {
        let scale = 1.0 + self.centroid.amax();
        if self.sigma[2].is_nan() || self.sigma[2] <= COINCIDENT_RATIO * scale {
            return Err(Degeneracy::Coincident);
        }
        if self.sigma[1].is_nan() || self.sigma[1] < COLLINEAR_RATIO * self.sigma[2] {
            return Err(Degeneracy::Collinear);
        }
        Ok(())
    }

    /// `√(λ_min/λ_max)`.
    fn thickness(&self) -> f64 {
        self.sigma[0] / self.sigma[2]
    }
}

/// Least-squares rigid fit of `src[i] → dst[i]` over `idx` by Horn's closed-form quaternion
/// method (B. K. P. Horn, *Closed-form solution of absolute orientation using unit
/// quaternions*, JOSA A 4(4), 1987): the rotation is the unit eigenvector of the largest
/// eigenvalue of the symmetric 4×4 matrix built from the cross-covariance `H = Σ s dᵀ` of the
/// centred points (our Jacobi eigensolver, accurate to rounding for any non-collinear set).
/// A quaternion is always a proper rotation, so this *is* the reflection-guarded optimum (the
/// same as Kabsch's SVD with the sign fix); the flag says whether the unconstrained optimum
/// would have been a reflection that costs fit: `det H < 0` with a smallest singular value
/// above `1e-12` of the largest.
fn horn(src: &[Vector3<f64>], dst: &[Vector3<f64>], idx: &[usize]) -> (RigidMotion, bool) {
    let nf = idx.len() as f64;
    let cs = idx.iter().fold(Vector3::zeros(), |a, &i| a + src[i]) / nf;
    let cd = idx.iter().fold(Vector3::zeros(), |a, &i| a + dst[i]) / nf;
    let mut h = Matrix3::zeros();
    for &i in idx {
        h += (src[i] - cs) * (dst[i] - cd).transpose();
    }
    let (sxx, sxy, sxz) = (h[(0, 0)], h[(0, 1)], h[(0, 2)]);
    let (syx, syy, syz) = (h[(1, 0)], h[(1, 1)], h[(1, 2)]);
    let (szx, szy, szz) = (h[(2, 0)], h[(2, 1)], h[(2, 2)]);
    #[rustfmt::skip]
    let n = [
        sxx + syy + szz, syz - szy,       szx - sxz,        sxy - syx,
        syz - szy,       sxx - syy - szz, sxy + syx,        szx + sxz,
        szx - sxz,       sxy + syx,       -sxx + syy - szz, syz + szy,
        sxy - syx,       szx + sxz,       syz + szy,        -sxx - syy + szz,
    ];
    let (_, vecs) = sym_eigen(&n, 4);
    // Column 3: the eigenvector of the largest eigenvalue, (w, x, y, z).
    let q = Quaternion::new(vecs[3], vecs[4 + 3], vecs[8 + 3], vecs[12 + 3]);
    let rotation = UnitQuaternion::new_normalize(q);
    let translation = cd - rotation.transform_vector(&cs);
    let sv = h.singular_values();
    let reflection = h.determinant() < 0.0 && sv.min() > 1e-12 * sv.max();
    (RigidMotion { rotation, translation }, reflection)
}

/// Eigendecomposition of the symmetric `n×n` row-major matrix `a` by cyclic Jacobi rotations.
/// Returns the eigenvalues in ascending order (ties by index) and the eigenvectors as the
/// columns of a row-major `n×n` matrix, in the same order.
fn sym_eigen(a: &[f64], n: usize) -> (Vec<f64>, Vec<f64>) {
    let mut m = a.to_vec();
    let mut v = vec![0.0; n * n];
    for i in 0..n {
        v[i * n + i] = 1.0;
    }
    let frob = m.iter().map(|x| x * x).sum::<f64>().sqrt();
    let floor = (1e-30 * frob).max(f64::MIN_POSITIVE);
    for _sweep in 0..100 {
        let mut rotated = false;
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[p * n + q];
                let app = m[p * n + p];
                let aqq = m[q * n + q];
                if apq.abs() <= floor || apq.abs() <= 1e-3 * f64::EPSILON * (app * aqq).abs().sqrt() {
                    continue;
                }
                rotated = true;
                let tau = (aqq - app) / (2.0 * apq);
                let t = if tau >= 0.0 {
                    1.0 / (tau + libm::hypot(1.0, tau))
                } else {
                    -1.0 / (-tau + libm::hypot(1.0, tau))
                };
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = t * c;
                for k in 0..n {
                    let akp = m[k * n + p];
                    let akq = m[k * n + q];
                    m[k * n + p] = c * akp - s * akq;
                    m[k * n + q] = s * akp + c * akq;
                }
                for k in 0..n {
                    let apk = m[p * n + k];
                    let aqk = m[q * n + k];
                    m[p * n + k] = c * apk - s * aqk;
                    m[q * n + k] = s * apk + c * aqk;
                }
                m[p * n + q] = 0.0;
                m[q * n + p] = 0.0;
                for k in 0..n {
                    let vkp = v[k * n + p];
                    let vkq = v[k * n + q];
                    v[k * n + p] = c * vkp - s * vkq;
                    v[k * n + q] = s * vkp + c * vkq;
                }
            }
        }
        if !rotated {
            break;
        }
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[i * n + i].total_cmp(&m[j * n + j]).then(i.cmp(&j)));
    let vals = order.iter().map(|&i| m[i * n + i]).collect();
    let mut vecs = vec![0.0; n * n];
    for (new, &old) in order.iter().enumerate() {
        for k in 0..n {
            vecs[k * n + new] = v[k * n + old];
        }
    }
    (vals, vecs)
}

/// Least-squares solution of the row-major `m×k` system `a x = b` (`m ≥ k`) by Householder QR;
/// columns that are numerically dependent get `x = 0`.
fn lstsq(a: &[f64], m: usize, k: usize, b: &[f64]) -> Vec<f64> {
    let mut a = a.to_vec();
    let mut b = b.to_vec();
    let mut diag = vec![0.0; k];
    for j in 0..k.min(m) {
        let norm = (j..m).map(|i| a[i * k + j] * a[i * k + j]).sum::<f64>().sqrt();
        if norm == 0.0 {
            continue;
        }
        let alpha = if a[j * k + j] > 0.0 { -norm } else { norm };
        // v = a[j.., j] − alpha e_1, stored in place.
        a[j * k + j] -= alpha;
        let vnorm2: f64 = (j..m).map(|i| a[i * k + j] * a[i * k + j]).sum();
        if vnorm2 > 0.0 {
            for c in j + 1..k {
                let dot: f64 = (j..m).map(|i| a[i * k + j] * a[i * k + c]).sum();
                let f = 2.0 * dot / vnorm2;
                for i in j..m {
                    a[i * k + c] -= f * a[i * k + j];
                }
            }
            let dot: f64 = (j..m).map(|i| a[i * k + j] * b[i]).sum();
            let f = 2.0 * dot / vnorm2;
            for i in j..m {
                b[i] -= f * a[i * k + j];
            }
        }
        diag[j] = alpha;
    }
    let rmax = diag.iter().fold(0.0_f64, |acc, d| acc.max(d.abs()));
    let mut x = vec![0.0; k];
    for j in (0..k.min(m)).rev() {
        if diag[j].abs() <= 1e-12 * rmax || diag[j] == 0.0 {
            continue;
        }
        let mut s = b[j];
        for c in j + 1..k {
            s -= a[j * k + c] * x[c];
        }
        x[j] = s / diag[j];
    }
    x
}

fn rms(values: impl Iterator<Item = f64>) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for v in values {
        sum += v * v;
        n += 1;
    }
    if n == 0 { 0.0 } else { (sum / n as f64).sqrt() }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn jacobi_diagonalises_a_symmetric_matrix() {
        let a = [4.0, 1.0, 2.0, 1.0, 3.0, 0.5, 2.0, 0.5, 1.0];
        let (vals, vecs) = sym_eigen(&a, 3);
        assert!(vals[0] <= vals[1] && vals[1] <= vals[2]);
        for k in 0..3 {
            for r in 0..3 {
                let av: f64 = (0..3).map(|c| a[r * 3 + c] * vecs[c * 3 + k]).sum();
                assert!((av - vals[k] * vecs[r * 3 + k]).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn lstsq_solves_an_overdetermined_system() {
        // x = (1, -2) exactly.
        let a = [1.0, 0.0, 0.0, 1.0, 1.0, 1.0, 2.0, -1.0];
        let b = [1.0, -2.0, -1.0, 4.0];
        let x = lstsq(&a, 4, 2, &b);
        assert!((x[0] - 1.0).abs() < 1e-14 && (x[1] + 2.0).abs() < 1e-14, "{x:?}");
    }

    #[test]
    fn lstsq_zeroes_a_dependent_column() {
        let a = [1.0, 2.0, 2.0, 4.0, 3.0, 6.0];
        let b = [1.0, 2.0, 3.0];
        let x = lstsq(&a, 3, 2, &b);
        assert!((x[0] - 1.0).abs() < 1e-12 && x[1] == 0.0, "{x:?}");
    }
}
