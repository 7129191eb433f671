//! Needle calibration (paper §III-A, eq. 5): the needle tip and base in the device-model frame
//! `D` from K images in which the device's pose is known (PnP on its BBs) and the tip and base
//! are marked.
//!
//! Each marked pixel `x_k` of image `k` is a ray from the X-ray source through the detector;
//! in `D` it starts at `o_k = (T^{Carm}_{D,k})⁻¹ · 0` with direction `d_k = R_k⁻¹ · ray(x_k)`.
//!
//! 1. **Linear estimate.** The point nearest to all rays in the least-squares sense,
//!    `Σ_k (I − d_k d_kᵀ)(p − o_k) = 0`, solved as the stacked projector rows by Givens QR.
//!    The matrix `M = Σ_k (I − d_k d_kᵀ)` has smallest eigenvalue `Σ_k sin² φ_k`, `φ_k` the angle
//!    between ray `k` and the rays' principal direction, so `asin √(λ_min(M)/K)` is the rays'
//!    RMS angular spread; below [`NeedleSettings::min_ray_spread_deg`] the depth along the rays
//!    is undetermined ([`NeedleError::ParallelRays`]).
//! 2. **Reprojection refinement (eq. 5).** Levenberg–Marquardt with the analytic Jacobian on
//!    `Σ_k ‖x_k − P(T_k p)‖²` (pixels) from the linear estimate, where `P` is the
//!    [`CarmGeometry`] pinhole. The paper used a brute-force local search from a manual start;
//!    the minimum is the same, reached to rounding.
//!
//! Residuals are reported per image as the 2D distance between the marked and the reprojected
//! point, in pixels and in mm at the detector (pixels × pixel pitch) — the paper's measure
//! (0.6 ± 0.5 mm tip, 0.6 ± 0.4 mm base).

use foramen_geometry::{Carm, Device, Direction, Point, Pose};
use foramen_imaging::CarmGeometry;
use foramen_imaging::device::NeedleAxis;
use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use serde::{Deserialize, Serialize};

use crate::linalg::{GivensLstSq, solve_dense, stats};

/// The fewest images [`NeedleSettings::min_images`] may ask for (two rays per point are the
/// least that determine it).
pub const MIN_IMAGES_FLOOR: usize = 2;
/// Initial Levenberg–Marquardt damping relative to the diagonal of `JᵀJ`.
const LM_INITIAL_DAMPING: f64 = 1e-3;
/// Damping at which the refinement stops lowering the cost (converged to rounding).
const LM_MAX_DAMPING: f64 = 1e12;

/// One needle-calibration image: the marked needle tip and base and the device pose.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleObservation {
    /// The needle tip in the image (pixels `(u, v)`).
    pub tip_px: [f64; 2],
    /// The needle base in the image (pixels).
    pub base_px: [f64; 2],
    /// The device model's pose in the C-arm frame for this image (PnP on the BBs).
    pub carm_from_device: Pose<Carm, Device>,
}

/// Settings of [`calibrate_needle`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleSettings {
    /// Fewest images accepted (≥ [`MIN_IMAGES_FLOOR`]; the paper used 6).
    pub min_images: usize,
    /// Smallest accepted RMS angular spread of each point's rays (deg, finite, > 0).
    pub min_ray_spread_deg: f64,
    /// Most refinement iterations (≥ 1).
    pub max_iterations: usize,
    /// A refinement step shorter than this (mm) ends it (finite, ≥ 0).
    pub step_tolerance_mm: f64,
}

impl Default for NeedleSettings {
    /// At least 6 images, rays spread ≥ 2°, 100 iterations, step tolerance 1e-12 mm.
    fn default() -> Self {
        Self {
            min_images: 6,
            min_ray_spread_deg: 2.0,
            max_iterations: 100,
            step_tolerance_mm: 1e-12,
        }
    }
}

/// Why a needle calibration could not be computed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum NeedleError {
    /// Fewer images than [`NeedleSettings::min_images`].
    #[error("{got} needle-calibration images given, at least {needed} needed")]
    TooFewImages {
        /// Images given.
        got: usize,
        /// Images needed.
        needed: usize,
    },
    /// An image's pixel or pose has a NaN or infinite component.
    #[error("needle-calibration image {index}: the {what} is not finite")]
    NonFinite {
        /// Index of the first offending image.
        index: usize,
        /// Which value (`"tip pixel"`, `"base pixel"`, `"device pose"`).
        what: &'static str,
    },
    /// One point's rays are (nearly) parallel, so its depth is undetermined.
    #[error("the needle {point}'s rays are (nearly) parallel: RMS spread {spread_deg:.4}° < {min_deg}°")]
    ParallelRays {
        /// `"tip"` or `"base"`.
        point: &'static str,
        /// The rays' RMS angular spread (deg).
        spread_deg: f64,
        /// The minimum ([`NeedleSettings::min_ray_spread_deg`]).
        min_deg: f64,
    },
    /// The triangulated point lies at or behind the X-ray source in an image.
    #[error("the triangulated needle {point} lies at or behind the X-ray source in image {index}")]
    BehindSource {
        /// `"tip"` or `"base"`.
        point: &'static str,
        /// The image.
        index: usize,
    },
    /// The camera geometry has a non-finite value or a non-positive pixel pitch or SDD.
    #[error("invalid camera geometry (pixel pitch and SDD must be finite and > 0, principal point finite)")]
    InvalidCamera,
    /// A settings value is out of range; the text names it.
    #[error("invalid needle settings: {0}")]
    InvalidSettings(&'static str),
}

/// One triangulated point with its per-image residuals.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PointEstimate {
    /// The refined point (eq. 5) in the device frame.
    pub position: Point<Device>,
    /// The linear (ray) estimate the refinement started from.
    pub linear: Point<Device>,
    /// 2D reprojection residual per image (pixels).
    pub residuals_px: Vec<f64>,
    /// 2D reprojection residual per image at the detector (mm).
    pub residuals_mm: Vec<f64>,
    /// Mean of `residuals_mm`.
    pub mean_mm: f64,
    /// Sample standard deviation of `residuals_mm`.
    pub std_mm: f64,
    /// Largest of `residuals_mm`.
    pub max_mm: f64,
    /// Mean of `residuals_px`.
    pub mean_px: f64,
    /// RMS angular spread of the rays (deg).
    pub ray_spread_deg: f64,
    /// Refinement iterations.
    pub iterations: usize,
    /// Whether the refinement converged.
    pub converged: bool,
}

/// The needle calibration: tip and base in `D`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleCalibration {
    /// The needle tip.
    pub tip: PointEstimate,
    /// The needle base.
    pub base: PointEstimate,
}

impl NeedleCalibration {
    /// The calibrated needle as an axis: entry at the base, direction base → tip (`None` when
    /// they coincide).
    #[must_use]
    pub fn axis(&self) -> Option<NeedleAxis> {
        let d = self.tip.position.coords - self.base.position.coords;
        Direction::try_new(d, 1e-9).map(|direction| NeedleAxis {
            entry: self.base.position,
            direction,
        })
    }
}

fn check_camera(c: &CarmGeometry) -> Result<(), NeedleError> {
    let ok = c.pixel_mm.is_finite()
        && c.pixel_mm > 0.0
        && c.sdd_mm.is_finite()
        && c.sdd_mm > 0.0
        && c.cu.is_finite()
        && c.cv.is_finite();
    if ok { Ok(()) } else { Err(NeedleError::InvalidCamera) }
}

/// Triangulates the needle tip and base from the images (see the module docs).
///
/// # Errors
///
/// [`NeedleError`]: too few images, a non-finite input (naming the image), parallel rays, a
/// point behind the source, an invalid camera or settings.
pub fn calibrate_needle(
    camera: &CarmGeometry,
    images: &[NeedleObservation],
    settings: &NeedleSettings,
) -> Result<NeedleCalibration, NeedleError> {
    if settings.min_images < MIN_IMAGES_FLOOR {
        return Err(NeedleError::InvalidSettings("min_images must be ≥ 2"));
    }
    if !(settings.min_ray_spread_deg.is_finite() && settings.min_ray_spread_deg > 0.0) {
        return Err(NeedleError::InvalidSettings(
            "min_ray_spread_deg must be finite and > 0",
        ));
    }
    if settings.max_iterations == 0 {
        return Err(NeedleError::InvalidSettings("max_iterations must be ≥ 1"));
    }
    if !(settings.step_tolerance_mm.is_finite() && settings.step_tolerance_mm >= 0.0) {
        return Err(NeedleError::InvalidSettings("step_tolerance_mm must be finite and ≥ 0"));
    }
    check_camera(camera)?;
    if images.len() < settings.min_images {
        return Err(NeedleError::TooFewImages {
            got: images.len(),
            needed: settings.min_images,
        });
    }
    for (index, im) in images.iter().enumerate() {
        if !im.tip_px.iter().all(|v| v.is_finite()) {
            return Err(NeedleError::NonFinite {
                index,
                what: "tip pixel",
            });
        }
        if !im.base_px.iter().all(|v| v.is_finite()) {
            return Err(NeedleError::NonFinite {
                index,
                what: "base pixel",
            });
        }
        if !im.carm_from_device.is_finite() {
            return Err(NeedleError::NonFinite {
                index,
                what: "device pose",
            });
        }
    }
    let poses: Vec<Pose<Carm, Device>> = images.iter().map(|im| im.carm_from_device).collect();
    let tips: Vec<[f64; 2]> = images.iter().map(|im| im.tip_px).collect();
    let bases: Vec<[f64; 2]> = images.iter().map(|im| im.base_px).collect();
    let tip = triangulate(camera, &poses, &tips, settings, "tip")?;
    let base = triangulate(camera, &poses, &bases, settings, "base")?;
    Ok(NeedleCalibration { tip, base })
}

/// The pixel residuals of `p` in every image; `None` for an image where it is behind the source.
fn pixel_errors(
    camera: &CarmGeometry,
    poses: &[Pose<Carm, Device>],
    pixels: &[[f64; 2]],
    p: &Point<Device>,
) -> Vec<Option<[f64; 2]>> {
    poses
        .iter()
        .zip(pixels)
        .map(|(t, x)| {
            camera
                .project(&t.transform_point(p))
                .map(|q| [q[0] - x[0], q[1] - x[1]])
        })
        .collect()
}

fn triangulate(
    camera: &CarmGeometry,
    poses: &[Pose<Carm, Device>],
    pixels: &[[f64; 2]],
    settings: &NeedleSettings,
    point: &'static str,
) -> Result<PointEstimate, NeedleError> {
    // Linear estimate from the rays in D.
    let mut ls = GivensLstSq::<3>::new();
    let mut m = Matrix3::zeros();
    for (t, x) in poses.iter().zip(pixels) {
        let inv = t.inverse();
        let o = inv.translation();
        let d = inv.rotation() * camera.ray(x[0], x[1]).u.into_inner();
        let proj = Matrix3::identity() - d * d.transpose();
        m += proj;
        let rhs = proj * o;
        for r in 0..3 {
            ls.add_row(&[proj[(r, 0)], proj[(r, 1)], proj[(r, 2)]], rhs[r]);
        }
    }
    let k = poses.len() as f64;
    let lmin = SymmetricEigen::new(m)
        .eigenvalues
        .iter()
        .fold(f64::INFINITY, |a, v| a.min(*v));
    let spread_deg = libm::asin(libm::sqrt((lmin / k).clamp(0.0, 1.0))).to_degrees();
    if !(spread_deg >= settings.min_ray_spread_deg) {
        return Err(NeedleError::ParallelRays {
            point,
            spread_deg,
            min_deg: settings.min_ray_spread_deg,
        });
    }
    let lin = ls.solve().ok_or(NeedleError::ParallelRays {
        point,
        spread_deg,
        min_deg: settings.min_ray_spread_deg,
    })?;
    let linear = Point::<Device>::new(lin[0], lin[1], lin[2]);
    if let Some(index) = pixel_errors(camera, poses, pixels, &linear)
        .iter()
        .position(Option::is_none)
    {
        return Err(NeedleError::BehindSource { point, index });
    }

    // Levenberg–Marquardt on the pixel residuals.
    let f = camera.sdd_mm / camera.pixel_mm;
    let cost_of = |p: &Point<Device>| -> Option<f64> {
        let e = pixel_errors(camera, poses, pixels, p);
        e.iter()
            .try_fold(0.0, |acc, r| r.map(|r| acc + r[0] * r[0] + r[1] * r[1]))
    };
    let mut p = linear;
    let mut cost = cost_of(&p).unwrap_or(f64::INFINITY);
    let mut lambda = LM_INITIAL_DAMPING;
    let (mut iterations, mut converged) = (0, false);
    while iterations < settings.max_iterations {
        iterations += 1;
        let mut jtj = [0.0; 9];
        let mut jtr = [0.0; 3];
        for (t, x) in poses.iter().zip(pixels) {
            let c = t.transform_point(&p).coords.coords;
            let r = t.rotation().to_rotation_matrix().into_inner();
            let (iz, xz, yz) = (1.0 / c.z, c.x / c.z, c.y / c.z);
            let du = Vector3::new(f * iz, 0.0, -f * iz * xz).transpose() * r;
            let dv = Vector3::new(0.0, f * iz, -f * iz * yz).transpose() * r;
            let ru = camera.cu + f * xz - x[0];
            let rv = camera.cv + f * yz - x[1];
            for a in 0..3 {
                jtr[a] -= du[a] * ru + dv[a] * rv;
                for b in 0..3 {
                    jtj[a * 3 + b] += du[a] * du[b] + dv[a] * dv[b];
                }
            }
        }
        let mut accepted = false;
        while lambda <= LM_MAX_DAMPING {
            let mut h = jtj;
            for a in 0..3 {
                h[a * 3 + a] += lambda * jtj[a * 3 + a].max(1e-12);
            }
            let Some(step) = solve_dense(&h, &jtr, 3) else {
                lambda *= 10.0;
                continue;
            };
            let trial = Point::<Device>::new(p.coords.x + step[0], p.coords.y + step[1], p.coords.z + step[2]);
            match cost_of(&trial) {
                Some(c) if c < cost => {
                    p = trial;
                    cost = c;
                    lambda = (lambda / 10.0).max(1e-12);
                    accepted = true;
                    let len = libm::sqrt(step.iter().map(|s| s * s).sum::<f64>());
                    if len < settings.step_tolerance_mm {
                        converged = true;
                    }
                    break;
                }
                _ => lambda *= 10.0,
            }
        }
        if !accepted {
            converged = true;
        }
        if converged {
            break;
        }
    }
    let errors = pixel_errors(camera, poses, pixels, &p);
    let residuals_px: Vec<f64> = errors
        .iter()
        .map(|e| e.map_or(f64::INFINITY, |r| libm::hypot(r[0], r[1])))
        .collect();
    let residuals_mm: Vec<f64> = residuals_px.iter().map(|r| r * camera.pixel_mm).collect();
    let smm = stats(&residuals_mm);
    let spx = stats(&residuals_px);
    Ok(PointEstimate {
        position: p,
        linear,
        mean_mm: smm.mean,
        std_mm: smm.std,
        max_mm: smm.max,
        mean_px: spx.mean,
        residuals_px,
        residuals_mm,
        ray_spread_deg: spread_deg,
        iterations,
        converged,
    })
}
