//! The intensity-based 2D/3D registration engine: fixed X-ray images ("shots"), moving
//! objects, the batched cost, and the multi-level CMA-ES runner that every registration of
//! the paper (eq. 1–4) is an instance of.
//!
//! # Model
//!
//! * A **shot** is one fixed X-ray image, taken from C-arm view `k` (`view_from_ref`, the
//!   reference view's `Carm` frame into view `k`'s source; identity for the reference view).
//! * A **moving object** has a pose `T_o: Pose<Carm, S_o>` in the reference view and one or
//!   more **appearances**: the shots it is seen in, each with the object's pose in that shot at
//!   the start (for the joint device registration the device appears in shot `j` at
//!   `T_o · T_{D0←Dj}`, eq. 1). Every appearance of object `o` moves with the same update
//!   `ΔT_o(x_o)` (see [`crate::se3`]): appearance pose `= ΔT_o · initial`.
//! * **Static objects** are rendered once per shot into a background image that is added to
//!   every DRR (xreg's `set_bg_projs`).
//! * The cost of a candidate `x = [x_0, …, x_{n−1}]` (6 parameters per moving object) is the
//!   **mean over shots** of the patch gradient-NCC between the shot's fixed image and the DRR
//!   (sum of its appearances and the background), plus the weighted prior penalty
//!   (xreg's `ImgSimMetric2DCombineMean` + `Regi2D3DPenaltyFnSE3Mag`).
//!
//! # Region of interest (an exact shortcut, documented because it changes the cost's scale)
//!
//! A patch whose moving image is constant (no object projects near it) has `ncc = 0` and cost
//! exactly 1 whatever the fixed image holds. So the cost over the whole image is an affine
//! function of the cost over the patches that *can* see an object, and both have the same
//! minimiser. Each shot is therefore cropped to the bounding box of its appearances' projected
//! boxes, widened by `margin_mm` (the search range, converted to pixels at the nearest corner)
//! plus the patch radius and the smoothing/Sobel support; both the fixed image and the DRRs use
//! that crop. Reported similarities are over the crop (mean over its patches), which makes them
//! comparable between candidates of one registration, not between registrations with
//! different crops.
//!
//! # Determinism
//!
//! DRRs come from [`render_batch`] (bit-identical for any thread count), every cost from
//! [`PatchGradNcc::cost`] (fixed-order reductions), and the combination over shots is a
//! sequential loop in shot order, so a registration's result depends only on its inputs and the
//! CMA-ES seed.

use foramen_geometry::{Carm, CarmView, Point, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, render_batch, render_batch_into};
use foramen_imaging::image::Image;
use rayon::prelude::{IndexedParallelIterator, IntoParallelRefMutIterator, ParallelIterator};
use serde::{Deserialize, Serialize};
use std::sync::{Mutex, PoisonError};

use crate::cmaes::{self, CmaesError, CmaesResult, CmaesSettings, StopReason};
use crate::neldermead::{self, NelderMeadSettings};
use crate::preprocess::SMOOTH_KERNEL_WIDTH;
use crate::se3;
use crate::similarity::{PatchGradNcc, PatchGradNccConfig, SimilarityError};

/// Why a registration could not be set up or run.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum RegistrationError {
    /// A shot's fixed image does not match its geometry's size.
    #[error("shot {shot}: image is {got_w}x{got_h}, geometry says {want_w}x{want_h}")]
    ImageSize {
        /// Shot index.
        shot: usize,
        /// Image width.
        got_w: usize,
        /// Image height.
        got_h: usize,
        /// Geometry width.
        want_w: usize,
        /// Geometry height.
        want_h: usize,
    },
    /// No moving object projects into the shot's image (nothing to register against).
    #[error("shot {shot}: no moving object projects into the image")]
    NothingVisible {
        /// Shot index.
        shot: usize,
    },
    /// The similarity could not be built for a shot (e.g. its crop is smaller than a patch).
    #[error("shot {shot}: similarity: {source}")]
    Similarity {
        /// Shot index.
        shot: usize,
        /// The similarity's error.
        source: SimilarityError,
    },
    /// An appearance refers to a moving object that does not exist.
    #[error("appearance in shot {shot} refers to object {object}, but there are {objects} objects")]
    BadObject {
        /// Shot index.
        shot: usize,
        /// The object index given.
        object: usize,
        /// Number of moving objects.
        objects: usize,
    },
    /// A moving object appears in no shot.
    #[error("moving object {object} appears in no shot")]
    Unseen {
        /// Object index.
        object: usize,
    },
    /// The problem has no shots or no moving objects.
    #[error("a registration needs at least one shot and one moving object")]
    Empty,
    /// A pose, pivot or setting is not finite.
    #[error("{what} is not finite")]
    NonFinite {
        /// What was not finite.
        what: String,
    },
    /// A setting is out of its range, or inputs do not fit together.
    #[error("{0}")]
    Setting(String),
    /// The optimiser refused its settings.
    #[error("optimiser: {0}")]
    Optimiser(#[from] CmaesError),
}

/// Prior on each object's update: folded normals on its rotation angle and translation length
/// (xreg's `Regi2D3DPenaltyFnSE3Mag`), as a negative log-density without its constant.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Prior {
    /// σ of the rotation angle (rad).
    pub sigma_rot_rad: f64,
    /// σ of the translation length (mm).
    pub sigma_trans_mm: f64,
    /// Weight of the penalty in the cost (xreg's Gao device app: 1.0 with 0.9 on similarity).
    pub weight: f64,
}

impl Prior {
    /// `θ²/(2σ_r²) + ‖t‖²/(2σ_t²)` of one update.
    #[must_use]
    pub fn penalty(&self, delta: &Pose<Carm, Carm>) -> f64 {
        let (theta, t) = se3::magnitude(delta);
        theta * theta / (2.0 * self.sigma_rot_rad * self.sigma_rot_rad)
            + t * t / (2.0 * self.sigma_trans_mm * self.sigma_trans_mm)
    }
}

/// An object seen in a shot, at its pose when the registration starts.
#[derive(Copy, Clone, Debug)]
pub struct Appearance<'a> {
    /// Which moving object (index into the problem's objects).
    pub object: usize,
    /// The object's volume at its initial pose in this shot, in the *reference* view's frame.
    pub drr: DrrObject<'a>,
}

/// One fixed image prepared for the cost: the ROI crop of the fixed image, its similarity,
/// the background of static objects, and the moving appearances.
#[derive(Debug)]
pub struct Shot<'a> {
    geometry: CarmGeometry,
    metric: PatchGradNcc,
    view_from_ref: Pose<CarmView, Carm>,
    moving: Vec<Appearance<'a>>,
    background: Option<Image>,
    roi: [usize; 4],
}

/// The pixel rectangle `[u0, v0, width, height]` of a crop.
pub type Roi = [usize; 4];

impl<'a> Shot<'a> {
    /// Prepares one shot.
    ///
    /// * `geometry`, `fixed`: the level's geometry and preprocessed fixed image (same size);
    /// * `view_from_ref`: the reference view's `Carm` into this shot's view;
    /// * `moving`: the appearances to move; `statics`: objects rendered once as background
    ///   (poses in the reference view);
    /// * `margin_mm`: how far (mm, at the object) the objects may move — it widens the crop;
    /// * `config`: the similarity; `drr`: the DRR sampling.
    ///
    /// # Errors
    /// [`RegistrationError::ImageSize`], [`RegistrationError::NothingVisible`],
    /// [`RegistrationError::Similarity`], [`RegistrationError::NonFinite`].
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        index: usize,
        geometry: &CarmGeometry,
        fixed: &Image,
        view_from_ref: Pose<CarmView, Carm>,
        moving: Vec<Appearance<'a>>,
        statics: &[DrrObject<'_>],
        margin_mm: f64,
        config: PatchGradNccConfig,
        drr: &DrrSettings,
    ) -> Result<Self, RegistrationError> {
        if fixed.width != geometry.width || fixed.height != geometry.height {
            return Err(RegistrationError::ImageSize {
                shot: index,
                got_w: fixed.width,
                got_h: fixed.height,
                want_w: geometry.width,
                want_h: geometry.height,
            });
        }
        if !margin_mm.is_finite() || margin_mm < 0.0 || !view_from_ref.is_finite() {
            return Err(RegistrationError::NonFinite {
                what: format!("shot {index}: margin or view pose"),
            });
        }
        let pad = config.patch_radius + SMOOTH_KERNEL_WIDTH / 2 + 2;
        let roi = roi_of(geometry, &view_from_ref, &moving, margin_mm, pad)
            .ok_or(RegistrationError::NothingVisible { shot: index })?;
        let crop_geometry = crop_geometry(geometry, &roi);
        let crop = crop_image(fixed, &roi);
        let metric = PatchGradNcc::new(&crop, config, None)
            .map_err(|source| RegistrationError::Similarity { shot: index, source })?;
        let background = if statics.is_empty() {
            None
        } else {
            let objs: Vec<DrrObject<'_>> = statics.iter().map(|o| o.in_view(&view_from_ref)).collect();
            let mut img = render_batch(
                &[DrrRequest {
                    geometry: &crop_geometry,
                    objects: &objs,
                }],
                drr,
            );
            img.pop()
        };
        Ok(Self {
            geometry: crop_geometry,
            metric,
            view_from_ref,
            moving,
            background,
            roi,
        })
    }

    /// The crop `[u0, v0, width, height]` of the level image this shot uses.
    #[must_use]
    pub fn roi(&self) -> Roi {
        self.roi
    }

    /// The crop's geometry.
    #[must_use]
    pub fn geometry(&self) -> &CarmGeometry {
        &self.geometry
    }

    /// The DRR for per-object updates `deltas` (background included).
    #[must_use]
    pub fn render(&self, deltas: &[Pose<Carm, Carm>], drr: &DrrSettings) -> Image {
        let objs = self.objects_for(deltas);
        let mut img = render_batch(
            &[DrrRequest {
                geometry: &self.geometry,
                objects: &objs,
            }],
            drr,
        )
        .pop()
        .unwrap_or_else(|| Image::zeros(self.geometry.width, self.geometry.height));
        self.add_background(&mut img);
        img
    }

    fn objects_for(&self, deltas: &[Pose<Carm, Carm>]) -> Vec<DrrObject<'a>> {
        self.moving
            .iter()
            .map(|a| a.drr.moved(&deltas[a.object]).in_view(&self.view_from_ref))
            .collect()
    }

    fn add_background(&self, img: &mut Image) {
        if let Some(bg) = &self.background {
            for (p, b) in img.pixels.iter_mut().zip(&bg.pixels) {
                *p += *b;
            }
        }
    }
}

/// The crop of `geometry` to `roi`: same pixels, principal point shifted.
#[must_use]
pub fn crop_geometry(geometry: &CarmGeometry, roi: &Roi) -> CarmGeometry {
    CarmGeometry {
        width: roi[2],
        height: roi[3],
        cu: geometry.cu - roi[0] as f64,
        cv: geometry.cv - roi[1] as f64,
        ..*geometry
    }
}

/// The pixels of `img` inside `roi`.
#[must_use]
pub fn crop_image(img: &Image, roi: &Roi) -> Image {
    let [u0, v0, w, h] = *roi;
    let mut pixels = Vec::with_capacity(w * h);
    for v in v0..v0 + h {
        pixels.extend_from_slice(&img.pixels[v * img.width + u0..v * img.width + u0 + w]);
    }
    Image {
        width: w,
        height: h,
        pixels,
    }
}

fn roi_of(
    g: &CarmGeometry,
    view_from_ref: &Pose<CarmView, Carm>,
    moving: &[Appearance<'_>],
    margin_mm: f64,
    pad: usize,
) -> Option<Roi> {
    let (mut umin, mut umax, mut vmin, mut vmax) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for a in moving {
        for c in a.drr.box_corners() {
            let p = view_from_ref.transform_point(&c);
            let pc = Point::<Carm>::from(p.coords);
            let Some([u, v]) = g.project(&pc) else {
                // A corner behind the source: use the whole image.
                return Some([0, 0, g.width, g.height]);
            };
            let m = margin_mm * g.sdd_mm / (pc.coords.z * g.pixel_mm);
            umin = umin.min(u - m);
            umax = umax.max(u + m);
            vmin = vmin.min(v - m);
            vmax = vmax.max(v + m);
        }
    }
    if !(umin.is_finite() && umax.is_finite() && vmin.is_finite() && vmax.is_finite()) {
        return None;
    }
    let pad = pad as f64;
    let u0 = (umin.floor() - pad).max(0.0);
    let v0 = (vmin.floor() - pad).max(0.0);
    let u1 = (umax.ceil() + pad).min(g.width as f64 - 1.0);
    let v1 = (vmax.ceil() + pad).min(g.height as f64 - 1.0);
    if u1 < u0 || v1 < v0 {
        return None;
    }
    let (u0, v0, u1, v1) = (u0 as usize, v0 as usize, u1 as usize, v1 as usize);
    Some([u0, v0, u1 - u0 + 1, v1 - v0 + 1])
}

/// A registration problem: shots, the moving objects' pivots, the prior.
#[derive(Debug)]
pub struct Problem<'a> {
    shots: Vec<Shot<'a>>,
    pivots: Vec<Point<Carm>>,
    prior: Option<Prior>,
    drr: DrrSettings,
    /// The DRR buffers of the last [`Problem::costs`] batch, reused by the next one (taken
    /// out while a batch runs; a concurrent batch finds it empty and allocates its own).
    images: Mutex<Vec<Image>>,
}

impl<'a> Problem<'a> {
    /// A problem over `shots` with one moving object per pivot (the point its rotations turn
    /// about, in the reference view's camera frame, at the initial pose).
    ///
    /// # Errors
    /// [`RegistrationError::Empty`], [`RegistrationError::BadObject`],
    /// [`RegistrationError::Unseen`], [`RegistrationError::NonFinite`].
    pub fn new(
        shots: Vec<Shot<'a>>,
        pivots: Vec<Point<Carm>>,
        prior: Option<Prior>,
        drr: DrrSettings,
    ) -> Result<Self, RegistrationError> {
        if shots.is_empty() || pivots.is_empty() {
            return Err(RegistrationError::Empty);
        }
        for (o, p) in pivots.iter().enumerate() {
            if !p.is_finite() {
                return Err(RegistrationError::NonFinite {
                    what: format!("pivot of object {o}"),
                });
            }
        }
        let mut seen = vec![false; pivots.len()];
        for (s, shot) in shots.iter().enumerate() {
            for a in &shot.moving {
                if a.object >= pivots.len() {
                    return Err(RegistrationError::BadObject {
                        shot: s,
                        object: a.object,
                        objects: pivots.len(),
                    });
                }
                seen[a.object] = true;
            }
        }
        if let Some(o) = seen.iter().position(|s| !s) {
            return Err(RegistrationError::Unseen { object: o });
        }
        Ok(Self {
            shots,
            pivots,
            prior,
            drr,
            images: Mutex::new(Vec::new()),
        })
    }

    /// Number of parameters (6 per moving object).
    #[must_use]
    pub fn dim(&self) -> usize {
        6 * self.pivots.len()
    }

    /// The shots.
    #[must_use]
    pub fn shots(&self) -> &[Shot<'a>] {
        &self.shots
    }

    /// The per-object updates for parameters `x`.
    ///
    /// # Panics
    /// If `x.len() != self.dim()`.
    #[must_use]
    pub fn deltas(&self, x: &[f64]) -> Vec<Pose<Carm, Carm>> {
        assert_eq!(x.len(), self.dim(), "parameter vector length");
        self.pivots
            .iter()
            .enumerate()
            .map(|(o, p)| {
                let mut xi = [0.0; 6];
                xi.copy_from_slice(&x[6 * o..6 * o + 6]);
                se3::delta_about(p, &xi)
            })
            .collect()
    }

    /// The cost of every candidate, rendering all candidates × shots in one batch.
    #[must_use]
    pub fn costs(&self, xs: &[Vec<f64>]) -> Vec<f64> {
        let deltas: Vec<Vec<Pose<Carm, Carm>>> = xs.iter().map(|x| self.deltas(x)).collect();
        let ns = self.shots.len();
        let objects: Vec<Vec<DrrObject<'a>>> = deltas
            .iter()
            .flat_map(|d| self.shots.iter().map(move |s| s.objects_for(d)))
            .collect();
        let requests: Vec<DrrRequest<'_>> = objects
            .iter()
            .enumerate()
            .map(|(i, objs)| DrrRequest {
                geometry: &self.shots[i % ns].geometry,
                objects: objs,
            })
            .collect();
        // A poisoned lock only means another batch panicked; the buffers are overwritten anyway.
        let mut images = std::mem::take(&mut *self.images.lock().unwrap_or_else(PoisonError::into_inner));
        render_batch_into(&requests, &self.drr, &mut images);
        let sims: Vec<f64> = images
            .par_iter_mut()
            .enumerate()
            .map(|(i, img)| {
                let shot = &self.shots[i % ns];
                shot.add_background(img);
                shot.metric.cost(img)
            })
            .collect();
        *self.images.lock().unwrap_or_else(PoisonError::into_inner) = images;
        deltas
            .iter()
            .enumerate()
            .map(|(c, d)| {
                let mut sum = 0.0;
                for s in 0..ns {
                    sum += sims[c * ns + s];
                }
                let mut cost = sum / ns as f64;
                if let Some(p) = &self.prior {
                    for delta in d {
                        cost += p.weight * p.penalty(delta);
                    }
                }
                cost
            })
            .collect()
    }

    /// The similarity of each shot (no prior) at `x`.
    #[must_use]
    pub fn shot_similarities(&self, x: &[f64]) -> Vec<f64> {
        let d = self.deltas(x);
        self.shots
            .iter()
            .map(|s| s.metric.cost(&s.render(&d, &self.drr)))
            .collect()
    }
}

/// The outcome of one optimisation of a [`Problem`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// The parameters chosen (the best candidate ever evaluated).
    pub x: Vec<f64>,
    /// Cost at `x`.
    pub cost: f64,
    /// Per-shot similarity at `x` (patch gradient-NCC over the shot's crop, 0 = perfect,
    /// 1 = uncorrelated).
    pub shot_similarity: Vec<f64>,
    /// Generations run.
    pub iterations: usize,
    /// Cost evaluations.
    pub evaluations: usize,
    /// Why CMA-ES stopped.
    pub stop: StopReason,
    /// Spread (standard deviation) of the final population per parameter (rad, mm).
    pub final_population_spread: Vec<f64>,
    /// Cost evaluations of the local refiner after CMA-ES (0 when the level has none).
    #[serde(default)]
    pub local_evaluations: usize,
    /// Cost improvement the local refiner made (`≥ 0`; 0 when it found nothing better).
    #[serde(default)]
    pub local_gain: f64,
}

/// Runs CMA-ES on `problem` from `x = 0` with `settings` (σ per parameter, population, limits,
/// seed).
///
/// # Errors
/// [`RegistrationError::Optimiser`] for invalid settings.
pub fn optimise(problem: &Problem<'_>, settings: &CmaesSettings) -> Result<Outcome, RegistrationError> {
    optimise_then_refine(problem, settings, None)
}

/// [`optimise`], then (with `local`) a Nelder–Mead search from CMA-ES's best point whose
/// initial simplex steps are the final population's spread (floored at 0.01° and 0.01 mm, so
/// a collapsed population still probes its neighbourhood). The refined point replaces CMA-ES's
/// only if its cost is lower; [`Outcome::local_gain`] says by how much.
///
/// # Errors
/// [`RegistrationError::Optimiser`] for invalid settings; [`RegistrationError::Setting`] if
/// the refiner refuses its start.
pub fn optimise_then_refine(
    problem: &Problem<'_>,
    settings: &CmaesSettings,
    local: Option<&NelderMeadSettings>,
) -> Result<Outcome, RegistrationError> {
    let x0 = vec![0.0; problem.dim()];
    let r: CmaesResult = cmaes::minimize(&x0, settings, |xs| problem.costs(xs))?;
    let (mut x, mut cost, mut local_evaluations, mut local_gain) = (r.x, r.f, 0, 0.0);
    if let Some(nm) = local {
        let floor = [
            1e-2f64.to_radians(),
            1e-2f64.to_radians(),
            1e-2f64.to_radians(),
            1e-2,
            1e-2,
            1e-2,
        ];
        let steps: Vec<f64> = r
            .final_population_spread
            .iter()
            .enumerate()
            .map(|(i, s)| {
                if s.is_finite() {
                    s.max(floor[i % 6])
                } else {
                    floor[i % 6]
                }
            })
            .collect();
        let m = neldermead::minimize(&x, &steps, nm, |xs| problem.costs(xs))
            .map_err(|e| RegistrationError::Setting(format!("local refiner: {e}")))?;
        local_evaluations = m.evaluations;
        if m.f < cost {
            local_gain = cost - m.f;
            x = m.x;
            cost = m.f;
        }
    }
    let shot_similarity = problem.shot_similarities(&x);
    Ok(Outcome {
        x,
        cost,
        shot_similarity,
        iterations: r.iterations,
        evaluations: r.evaluations,
        stop: r.stop,
        final_population_spread: r.final_population_spread,
        local_evaluations,
        local_gain,
    })
}
