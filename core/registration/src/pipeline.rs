//! Multi-level registration runs: fixed-image preparation (crop, pyramid, level geometry) and
//! the coarse-to-fine CMA-ES schedule that every workflow of [`crate::workflows`] uses.
//!
//! A run keeps, per moving object, the accumulated update `ΔT_o: Pose<Carm, Carm>` (the
//! reference view's camera frame onto itself); a workflow turns it into a typed result by
//! `T_o = ΔT_o · T_o,initial`. Each level rebuilds its [`Problem`] at the current estimate
//! (crops re-centred, pivots moved with their objects) and starts CMA-ES from `x = 0`, as
//! xreg's `MultiLevelMultiObjRegi` does.

use foramen_geometry::{Carm, CarmView, Point, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::{DrrObject, DrrSettings};
use foramen_imaging::image::Image;
use serde::{Deserialize, Serialize};

use crate::cmaes::CmaesSettings;
use crate::engine::{Appearance, Outcome, Prior, Problem, RegistrationError, Shot, optimise_then_refine};
use crate::neldermead::NelderMeadSettings;
use crate::preprocess::{crop_border, downsample, downsampled_len};
use crate::se3;
use crate::similarity::PatchGradNccConfig;

/// A fixed image's geometry at pyramid level `ds`, matching [`downsample`]'s sampling
/// (output pixel `i` samples input index `i/ds`, xreg's `DownsampleCameraModel`): pixel pitch
/// `pixel/ds`, principal point `c·ds`, size `round(n·ds)`.
#[must_use]
pub fn level_geometry(g: &CarmGeometry, ds: f64) -> CarmGeometry {
    CarmGeometry {
        width: downsampled_len(g.width, ds),
        height: downsampled_len(g.height, ds),
        pixel_mm: g.pixel_mm / ds,
        sdd_mm: g.sdd_mm,
        cu: g.cu * ds,
        cv: g.cv * ds,
    }
}

/// The geometry of an image cropped by `px` on every border.
#[must_use]
pub fn cropped_geometry(g: &CarmGeometry, px: usize) -> CarmGeometry {
    CarmGeometry {
        width: g.width - 2 * px,
        height: g.height - 2 * px,
        cu: g.cu - px as f64,
        cv: g.cv - px as f64,
        ..*g
    }
}

/// One fixed X-ray prepared for registration: its pyramid levels with their geometries, and
/// the view it was taken from.
#[derive(Clone, Debug)]
pub struct PreparedImage {
    /// `(ds, geometry, image)` per level, in the order requested.
    pub levels: Vec<(f64, CarmGeometry, Image)>,
    /// The reference view's `Carm` frame into this image's view (identity for view 0).
    pub view_from_ref: Pose<CarmView, Carm>,
}

impl PreparedImage {
    /// Crops `crop_px` from every border of a *line-integral* image (`−ln(I/I0)`, as the
    /// preprocessing's log transform gives), then builds one level per factor in `levels`.
    /// Factors are relative to the full-resolution detector; `scale` is the image's own
    /// resolution relative to it (1 for a full 1536² CIOS image, 0.5 for a 2×2-binned one), so
    /// a level `ds` is resampled by `ds / scale` and the crop is `round(crop_px · scale)`.
    ///
    /// # Errors
    /// [`RegistrationError::ImageSize`] if the image does not match the geometry or is too small
    /// to crop; [`RegistrationError::NonFinite`] if a level factor is not in (0, scale].
    pub fn new(
        line_integral: &Image,
        geometry: &CarmGeometry,
        crop_px: usize,
        levels: &[f64],
        scale: f64,
        view_from_ref: Pose<CarmView, Carm>,
    ) -> Result<Self, RegistrationError> {
        if !(scale.is_finite() && scale > 0.0 && scale <= 1.0 + 1e-9) {
            return Err(RegistrationError::Setting(format!(
                "image scale {scale} must be in (0, 1]"
            )));
        }
        let crop_px = (crop_px as f64 * scale).round() as usize;
        if line_integral.width != geometry.width
            || line_integral.height != geometry.height
            || 2 * crop_px >= geometry.width
            || 2 * crop_px >= geometry.height
        {
            return Err(RegistrationError::ImageSize {
                shot: 0,
                got_w: line_integral.width,
                got_h: line_integral.height,
                want_w: geometry.width,
                want_h: geometry.height,
            });
        }
        // A scale computed from pixel pitches may miss a level factor by rounding.
        if let Some(ds) = levels
            .iter()
            .find(|d| !(d.is_finite() && **d > 0.0 && **d <= scale * (1.0 + 1e-9)))
        {
            return Err(RegistrationError::Setting(format!(
                "pyramid factor {ds} needs an image of at least that resolution; this one is at scale {scale}"
            )));
        }
        let cropped = crop_border(line_integral, crop_px);
        let cg = cropped_geometry(geometry, crop_px);
        let levels = levels
            .iter()
            .map(|&ds| {
                let f = ds / scale;
                let img = if f == 1.0 {
                    cropped.clone()
                } else {
                    downsample(&cropped, f)
                };
                (ds, level_geometry(&cg, f), img)
            })
            .collect();
        Ok(Self { levels, view_from_ref })
    }

    fn level(&self, ds: f64) -> Option<&(f64, CarmGeometry, Image)> {
        self.levels.iter().find(|l| l.0 == ds)
    }
}

/// One level of a schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Level {
    /// Pyramid factor (0.125 coarse, 0.25 the paper's 4×).
    pub ds: f64,
    /// CMA-ES population λ.
    pub population: usize,
    /// Initial σ per object parameter: rotations (rad) about the camera x, y, z axes, then
    /// translations (mm) along them (z = depth).
    pub sigma: [f64; 6],
    /// Generation limit.
    pub max_iterations: usize,
    /// CMA-ES TolFun.
    pub tol_fun: f64,
    /// CMA-ES TolX (rad and mm mixed, as xreg).
    pub tol_x: f64,
    /// How far objects may move in this level (mm): it sizes the similarity's crop.
    pub margin_mm: f64,
    /// This level's DRR step (mm) as a multiple of the schedule's (`1` = the schedule's).
    #[serde(default = "one")]
    pub step_factor: f64,
    /// A Nelder–Mead search after CMA-ES on this level (`None`: CMA-ES alone).
    #[serde(default)]
    pub local: Option<NelderMeadSettings>,
}

fn one() -> f64 {
    1.0
}

/// A coarse-to-fine schedule.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Schedule {
    /// Levels, run in order.
    pub levels: Vec<Level>,
    /// Optional prior on each object's update per level.
    pub prior: Option<Prior>,
    /// DRR ray step (mm).
    pub step_mm: f64,
}

impl Schedule {
    /// The default two-level schedule: a coarse search at ds 0.125 (DRR step twice the
    /// schedule's) covering the study's initial errors (10 mm, 10°) and a fine search at ds 0.25 (the paper's level, Gao's
    /// device σ of 2.5°/2.5 mm narrowed to 1.5°/1.5 mm with λ = 12, TolFun 1e-4).
    #[must_use]
    pub fn standard() -> Self {
        let deg = core::f64::consts::PI / 180.0;
        Self {
            levels: vec![
                Level {
                    ds: 0.125,
                    population: 20,
                    sigma: [6.0 * deg, 6.0 * deg, 6.0 * deg, 6.0, 6.0, 12.0],
                    max_iterations: 50,
                    tol_fun: 1e-3,
                    tol_x: 1e-2,
                    margin_mm: 20.0,
                    step_factor: 2.0,
                    local: None,
                },
                Level {
                    ds: 0.25,
                    population: 12,
                    sigma: [1.5 * deg, 1.5 * deg, 1.5 * deg, 1.5, 1.5, 4.0],
                    max_iterations: 40,
                    tol_fun: 1e-4,
                    tol_x: 1e-2,
                    margin_mm: 6.0,
                    step_factor: 1.0,
                    local: None,
                },
            ],
            prior: None,
            step_mm: 1.0,
        }
    }

    /// The pyramid factors the schedule needs, in order, without repeats.
    #[must_use]
    pub fn factors(&self) -> Vec<f64> {
        let mut f: Vec<f64> = Vec::new();
        for l in &self.levels {
            if !f.contains(&l.ds) {
                f.push(l.ds);
            }
        }
        f
    }
}

/// A moving object of a run: where it appears (image index and its volume at the initial
/// pose in that image, in the reference view's frame) and its rotation centre at the initial
/// pose.
#[derive(Clone, Debug)]
pub struct Moving<'a> {
    /// `(image index, object)` per appearance.
    pub appearances: Vec<(usize, DrrObject<'a>)>,
    /// Rotation centre in the reference view's camera frame.
    pub pivot: Point<Carm>,
}

/// What a run found.
#[derive(Clone, Debug)]
pub struct RunResult {
    /// The accumulated update per moving object.
    pub deltas: Vec<Pose<Carm, Carm>>,
    /// One outcome per level.
    pub levels: Vec<Outcome>,
}

/// Runs `schedule` on `images` for the `moving` objects, with `statics[i]` rendered as the
/// background of image `i` (reference-view poses; missing entries mean none). `seed` seeds
/// level `l`'s CMA-ES with `seed + l`.
///
/// # Errors
/// [`RegistrationError`] from setting up a level or the optimiser.
pub fn run(
    images: &[PreparedImage],
    moving: &[Moving<'_>],
    statics: &[Vec<DrrObject<'_>>],
    schedule: &Schedule,
    seed: u64,
) -> Result<RunResult, RegistrationError> {
    let mut deltas = vec![Pose::<Carm, Carm>::identity(); moving.len()];
    let mut outcomes = Vec::with_capacity(schedule.levels.len());
    for (li, level) in schedule.levels.iter().enumerate() {
        let step = schedule.step_mm * level.step_factor;
        if !(step.is_finite() && step > 0.0) {
            return Err(RegistrationError::NonFinite {
                what: format!("DRR step {step} of level {li}"),
            });
        }
        let drr = DrrSettings { step_mm: step };
        let config = PatchGradNccConfig::for_ds(level.ds);
        let mut shots = Vec::new();
        for (i, img) in images.iter().enumerate() {
            let Some((_, g, fixed)) = img.level(level.ds) else {
                return Err(RegistrationError::NonFinite {
                    what: format!("image {i} has no pyramid level {}", level.ds),
                });
            };
            let apps: Vec<Appearance<'_>> = moving
                .iter()
                .enumerate()
                .flat_map(|(o, m)| {
                    let d = deltas[o];
                    m.appearances
                        .iter()
                        .filter(move |(s, _)| *s == i)
                        .map(move |(_, obj)| Appearance {
                            object: o,
                            drr: obj.moved(&d),
                        })
                })
                .collect();
            if apps.is_empty() {
                continue;
            }
            let st: &[DrrObject<'_>] = statics.get(i).map_or(&[], Vec::as_slice);
            shots.push(Shot::new(
                i,
                g,
                fixed,
                img.view_from_ref,
                apps,
                st,
                level.margin_mm,
                config,
                &drr,
            )?);
        }
        let pivots: Vec<Point<Carm>> = moving
            .iter()
            .zip(&deltas)
            .map(|(m, d)| d.transform_point(&m.pivot))
            .collect();
        let problem = Problem::new(shots, pivots.clone(), schedule.prior, drr)?;
        let n = problem.dim();
        let mut sigma = Vec::with_capacity(n);
        for _ in 0..moving.len() {
            sigma.extend_from_slice(&level.sigma);
        }
        let mut settings = CmaesSettings::new(sigma);
        settings.population = Some(level.population);
        settings.max_iterations = level.max_iterations;
        settings.tol_fun = level.tol_fun;
        settings.tol_x = level.tol_x;
        settings.seed = seed.wrapping_add(li as u64);
        let t0 = std::time::Instant::now();
        let outcome = optimise_then_refine(&problem, &settings, level.local.as_ref())?;
        tracing::debug!(
            level = li,
            ds = level.ds,
            shots = problem.shots().len(),
            generations = outcome.iterations,
            evaluations = outcome.evaluations,
            local_evaluations = outcome.local_evaluations,
            local_gain = outcome.local_gain,
            stop = ?outcome.stop,
            similarity = ?outcome.shot_similarity,
            seconds = t0.elapsed().as_secs_f64(),
            "level done"
        );
        for (o, d) in deltas.iter_mut().enumerate() {
            let mut xi = [0.0; 6];
            xi.copy_from_slice(&outcome.x[6 * o..6 * o + 6]);
            *d = se3::delta_about(&pivots[o], &xi) * *d;
        }
        outcomes.push(outcome);
    }
    Ok(RunResult {
        deltas,
        levels: outcomes,
    })
}
