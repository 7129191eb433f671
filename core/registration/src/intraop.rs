//! The whole intra-operative registration as one call: the device per view (joint over its
//! robot configurations, eq. 1) → the multi-view device recovering the C-arm views (eq. 2) →
//! the rigid spine (from a manual start or the automatic initialisation, eq. 3) → vertebra by
//! vertebra (eq. 4), with per-stage quality metrics and wall times.
//!
//! `foramen register` is a JSON front end over [`register`]; the simulated procedure calls it
//! directly. Frames: every pose is in the **reference view** (view 0) unless said otherwise;
//! `Carm` is the reference view's source frame, `CarmView` view `k`'s (docs/registration.md).

use std::time::Instant;

use foramen_geometry::{Carm, CarmView, Ct, Device, Point, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::PreparedVolume;
use foramen_imaging::image::Image;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::cmaes::StopReason;
use crate::engine::{Outcome, RegistrationError};
use crate::pipeline::{Moving, PreparedImage, Schedule, run};
use crate::workflows::{self, AutoInitSettings, VertebraObject, VertebraSettings};
use foramen_imaging::drr::DrrObject;

/// The pixel pitch (mm) that pyramid factors refer to: the CIOS Fusion detector's.
pub const REFERENCE_PIXEL_MM: f64 = 0.194;

/// What an image shows.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageKind {
    /// The spine alone (taken before the device comes into view).
    Spine,
    /// The injection device in one robot configuration.
    Device,
}

/// One fixed X-ray of the problem.
#[derive(Copy, Clone, Debug)]
pub struct IntraopImage<'a> {
    /// The *line-integral* image (`−ln(I/I0)`; log-transform intensity images first).
    pub image: &'a Image,
    /// Its camera: pixel pitch, SDD, principal point, in view `view`'s source frame.
    pub geometry: CarmGeometry,
    /// What it shows.
    pub kind: ImageKind,
    /// The C-arm view it was taken from (0 = the reference view).
    pub view: usize,
    /// The robot configuration (index into [`IntraopProblem::configs`]; device images only).
    pub config: usize,
}

/// The device model.
#[derive(Copy, Clone, Debug)]
pub struct IntraopDevice<'a> {
    /// Its attenuation volume in the `Device` frame (configuration 0's when placed by `T_{C0←D0}`).
    pub volume: &'a PreparedVolume<Device>,
    /// The point its rotations turn about, in the `Device` frame.
    pub rotation_centre: Point<Device>,
}

/// One vertebra of the spine.
#[derive(Clone, Debug)]
pub struct SpineObject<'a> {
    /// Its name (e.g. `vertebrae_L1`), reported with its pose.
    pub name: String,
    /// Its CT crop (in the `Ct` frame) and centroid (in the `Ct` frame).
    pub object: VertebraObject<'a>,
}

/// The spine: the vertebrae to register and what else of the CT moves with them.
#[derive(Clone, Debug)]
pub struct IntraopSpine<'a> {
    /// The vertebrae, in the order the result reports them.
    pub vertebrae: Vec<SpineObject<'a>>,
    /// The rest of the CT (soft tissue and ribs, the vertebrae removed), in the `Ct` frame:
    /// it moves with the rigid spine and is the vertebrae's background afterwards.
    pub context: Option<&'a PreparedVolume<Ct>>,
}

/// How the spine's registration starts.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum SpineInit {
    /// From a given `T_{C0←CT}` (e.g. landmarks).
    Manual(Pose<Carm, Ct>),
    /// From the registered device: `T_{C0←CT} = T_{C0←D0} · T_{D0←CT}` with this `T_{D0←CT}`
    /// (e.g. the robot's forward kinematics and the plan's nominal patient placement; the
    /// C-arm's set-up error then drops out). Needs device images.
    RelativeToDevice(Pose<Device, Ct>),
    /// From the nominal AP set-up ([`nominal_ap`]): the vertebrae's mean centroid at the
    /// isocentre `source_to_iso_mm` along the reference view's beam, then
    /// [`workflows::automatic_rigid_spine`] with [`IntraopSettings::auto_init`].
    Automatic {
        /// Source to isocentre (mm).
        source_to_iso_mm: f64,
    },
}

/// Initial estimates.
#[derive(Clone, Debug, PartialEq)]
pub struct IntraopInit {
    /// Per view `k` with device images, the device (configuration 0) in view `k`'s own source
    /// frame (typed `Carm`, as a registration on that view alone sees it), e.g. from PnP on its
    /// BBs or the nominal C-arm geometry.
    pub device: Vec<Pose<Carm, Device>>,
    /// The spine's start (needed with spine images).
    pub spine: Option<SpineInit>,
    /// The views `T_{Ck←C0}` as the C-arm reports them (its positioner angles about its
    /// isocentre; view 0 identity), one per view, or empty: what
    /// [`IntraopSettings::reported_views_weight`] blends the device-recovered views toward.
    pub reported_views: Vec<Pose<CarmView, Carm>>,
}

/// An intra-operative registration problem.
#[derive(Clone, Debug)]
pub struct IntraopProblem<'a> {
    /// The images; device images must cover every view from 0 to the last view of any image.
    pub images: Vec<IntraopImage<'a>>,
    /// The device model (needed with device images).
    pub device: Option<IntraopDevice<'a>>,
    /// `T_{D0←Dj}` per robot configuration `j` (tracker poses through the hand-eye
    /// calibration; `configs[0]` normally identity).
    pub configs: Vec<Pose<Device, Device>>,
    /// The spine (needed with spine images).
    pub spine: Option<IntraopSpine<'a>>,
    /// Initial estimates.
    pub init: IntraopInit,
    /// Seed of every CMA-ES run (stage seeds are derived from it).
    pub seed: u64,
}

/// The registration's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct IntraopSettings {
    /// Border crop at full resolution (px; xreg 50).
    pub crop_px: usize,
    /// Each view's joint device registration (eq. 1), or the only one with a single view.
    pub device: Schedule,
    /// The multi-view device refinement over every view and configuration (eq. 2), started
    /// from the joint results.
    pub device_refine: Schedule,
    /// The rigid spine registration (eq. 3).
    pub rigid_spine: Schedule,
    /// Vertebra-by-vertebra (eq. 4).
    pub vertebra: VertebraSettings,
    /// The automatic initialisation's multi-start search (with [`SpineInit::Automatic`]).
    pub auto_init: AutoInitSettings,
    /// Each device image minus its view's spine image (line integrals) before the device
    /// stages: the C-arm stays put between a view's spine image and its device images (the
    /// paper's Fig. 4), so the difference is the device alone and the anatomy's edges no longer
    /// compete with the device's in the similarity. Needs a spine image in every view with
    /// device images, of the same size.
    #[serde(default)]
    pub subtract_spine: bool,
    /// After the device stages, each configuration registered on its own in every view (the
    /// views as recovered), from `T_{C0←D0} · T_{D0←Dj}`: the device poses a controller checks
    /// against its tracker ([`IntraopResult::device_per_config`]). `None`: the configurations are
    /// placed by their relative poses alone.
    #[serde(default)]
    pub device_per_config: Option<Schedule>,
    /// After vertebra-by-vertebra (with several views, device and spine images): each side view
    /// `T_{Ck←C0}` refined on its spine and device images together (the vertebrae and device
    /// configurations held at their reference-view estimates, the view moving), then the
    /// multi-view device, each configuration and vertebra-by-vertebra again in the refined
    /// views (the multi-view device's and the vertebrae's schedules with their σ halved: they
    /// start from their estimates). `None`: the views are the device's alone.
    #[serde(default)]
    pub view_refine: Option<Schedule>,
    /// The rigid spine registered in every view's spine image at once (the views as the
    /// device recovered them) instead of in the reference view alone: one view fixes the
    /// spine's depth along its rays poorly, and vertebra-by-vertebra, started there, cannot
    /// always recover it (docs/simulation.md: on seed 4 of the simulated procedure the rigid
    /// spine from the AP view alone was 13–14 mm off relative to the device, from all three
    /// views 0.7–1.3 mm).
    #[serde(default)]
    pub rigid_spine_all_views: bool,
    /// Without a view refinement: vertebra-by-vertebra a second time, from the first pass's
    /// poses with the schedule's σ halved (each vertebra then starts among well-placed
    /// neighbours and its final run stops on its tolerance).
    #[serde(default)]
    pub vertebra_again: bool,
    /// With several views and [`IntraopInit::reported_views`]: each side view recovered from
    /// the device is blended toward the C-arm's reported view by this weight (rotation by slerp,
    /// translation linearly) before the multi-view device refinement; 0 keeps the device's
    /// views (the paper), 1 takes the C-arm's. The device fixes a side view's orbital angle to
    /// a few tenths of a degree, and every tenth of a degree moves the spine by about a
    /// millimetre in depth relative to the device 220 mm above it (docs/simulation.md,
    /// "Where the spine's offsets come from"); a C-arm whose angles repeat as well gives an
    /// independent estimate of the same size, and the blend of the two is better than either.
    #[serde(default)]
    pub reported_views_weight: f64,
}

impl IntraopSettings {
    /// `foramen register`'s defaults: the standard two-level schedule for the device (DRR step
    /// 0.5 mm) and the rigid spine, its fine level alone for the multi-view device refinement
    /// (step 0.5 mm) and for each vertebra (one sweep), the default automatic initialisation.
    #[must_use]
    pub fn standard() -> Self {
        let mut device = Schedule::standard();
        device.step_mm = 0.5;
        let mut fine = Schedule::standard();
        fine.levels.remove(0);
        let mut device_refine = fine.clone();
        device_refine.step_mm = 0.5;
        Self {
            crop_px: 50,
            device,
            device_refine,
            rigid_spine: Schedule::standard(),
            vertebra: VertebraSettings {
                schedule: fine,
                sweeps: 1,
            },
            auto_init: AutoInitSettings::default(),
            subtract_spine: false,
            device_per_config: None,
            view_refine: None,
            rigid_spine_all_views: false,
            vertebra_again: false,
            reported_views_weight: 0.0,
        }
    }

    /// [`IntraopSettings::standard`] with about a third of its CPU time. **Not yet as accurate**:
    /// on the exported full-preset trials measured (docs/registration.md, "Speed") the device
    /// and vertebra errors were 1.1–1.7 mm and 1.2–1.3 mm against the standard settings'
    /// 0.38 mm and 0.29 mm, so `standard` stays the default. What it changes:
    ///
    /// * the rigid spine is its coarse level alone (λ 16 × 30 generations, the whole CT at a
    ///   4 mm DRR step), as the study does: vertebra-by-vertebra refines it at the fine level,
    ///   and the standard fine level over the whole CT was two thirds of the standard time;
    /// * the per-view joint device registrations render the device at a 1 mm DRR step (2 mm on
    ///   the coarse level) instead of 0.5 mm, with the standard populations and generations;
    /// * the multi-view device refinement (still at 0.5 mm) starts from the joint result with
    ///   half the σ (0.75°, 0.75 mm, 2 mm in depth), a 3 mm margin and 15 generations.
    ///
    /// The vertebrae keep the standard schedule. Shorter per-view joint searches (λ 12 × 30
    /// coarse, 20 fine generations) were measured and left out: the recovered views come from
    /// them, and a side view lost 0.7°, which doubled the vertebrae's error.
    #[must_use]
    pub fn fast() -> Self {
        let deg = core::f64::consts::PI / 180.0;
        let mut s = Self::standard();
        s.device.step_mm = 1.0;
        let r = &mut s.device_refine.levels[0];
        r.sigma = [0.75 * deg, 0.75 * deg, 0.75 * deg, 0.75, 0.75, 2.0];
        r.max_iterations = 15;
        r.margin_mm = 3.0;
        s.rigid_spine.levels.truncate(1);
        let c = &mut s.rigid_spine.levels[0];
        c.step_factor = 4.0;
        c.population = 16;
        c.max_iterations = 30;
        s
    }

    /// The pyramid factors device images need, in order, without repeats.
    fn device_factors(&self) -> Vec<f64> {
        let mut s = vec![&self.device, &self.device_refine];
        s.extend(self.device_per_config.as_ref());
        s.extend(self.view_refine.as_ref());
        union_factors(&s)
    }

    /// The pyramid factors spine images need.
    fn spine_factors(&self, automatic: bool) -> Vec<f64> {
        let mut s = vec![&self.rigid_spine, &self.vertebra.schedule];
        if automatic {
            s.push(&self.auto_init.search);
        }
        s.extend(self.view_refine.as_ref());
        union_factors(&s)
    }
}

/// Blends each side view in `views` toward the C-arm's reported one by `weight`
/// ([`IntraopSettings::reported_views_weight`]); nothing with a zero weight, an error when a
/// positive weight has no reported view for every view.
fn blend_reported_views(
    views: &mut [Pose<CarmView, Carm>],
    reported: &[Pose<CarmView, Carm>],
    weight: f64,
) -> Result<(), RegistrationError> {
    if !(weight.is_finite() && (0.0..=1.0).contains(&weight)) {
        return Err(setting(format!("reported_views_weight = {weight}: must lie in [0, 1]")));
    }
    if weight == 0.0 {
        return Ok(());
    }
    if reported.len() != views.len() {
        return Err(setting(format!(
            "init.reported_views has {} views for {} views with device images",
            reported.len(),
            views.len()
        )));
    }
    for (v, r) in views.iter_mut().zip(reported).skip(1) {
        // Slerp through `libm` (nalgebra's calls the platform's): along the shortest arc.
        let qv = v.rotation();
        let d = qv.inverse() * r.rotation();
        let (w, im) = if d.w < 0.0 { (-d.w, -d.imag()) } else { (d.w, d.imag()) };
        let s = libm::sqrt(im.x * im.x + im.y * im.y + im.z * im.z);
        let q = if s < 1e-300 {
            qv
        } else {
            qv * crate::se3::axis_angle(&(im / s), weight * 2.0 * libm::atan2(s, w))
        };
        let t = v.translation() * (1.0 - weight) + r.translation() * weight;
        *v = Pose::from_parts(t, q);
    }
    Ok(())
}

fn union_factors(schedules: &[&Schedule]) -> Vec<f64> {
    let mut f: Vec<f64> = Vec::new();
    for s in schedules {
        for d in s.factors() {
            if !f.contains(&d) {
                f.push(d);
            }
        }
    }
    f
}

/// One stage's report: what the controller's registration check and the timing report read.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StageReport {
    /// Which registration: `joint_device` (one view), `joint_device_view{k}` and
    /// `multi_view_device` (several views), `rigid_spine`, `vertebra_by_vertebra`.
    pub stage: String,
    /// Per level (vertebra-by-vertebra: per vertebra and level, in order): generations,
    /// evaluations, stop reason, per-shot similarity, population spread.
    pub levels: Vec<Outcome>,
    /// Wall time of the stage's optimisation (s; image preparation excluded).
    pub seconds: f64,
    /// Per view (index = view), the worst final similarity (patch gradient-NCC cost over the
    /// crop, 0 = perfect, 1 = uncorrelated) of the stage's images in that view; `None` where the
    /// stage used no image of that view.
    #[serde(default)]
    pub view_cost: Vec<Option<f64>>,
    /// Every final level (each vertebra's, for vertebra-by-vertebra) stopped on a tolerance
    /// (TolFun or TolX), not a limit.
    #[serde(default)]
    pub converged: bool,
    /// Largest rotation spread (rad) of a final level's last population.
    #[serde(default)]
    pub spread_rad: f64,
    /// Largest translation spread (mm) of a final level's last population.
    #[serde(default)]
    pub spread_mm: f64,
    /// Cost evaluations of the stage (CMA-ES and local refiner, every level).
    #[serde(default)]
    pub evaluations: usize,
}

impl StageReport {
    /// A report from a run's levels; `finals` are the indices of the final levels, `shot_views`
    /// the view of each shot (in shot order), `views` the number of views.
    fn new(
        stage: &str,
        levels: Vec<Outcome>,
        finals: &[usize],
        shot_views: &[usize],
        views: usize,
        seconds: f64,
    ) -> Self {
        let mut view_cost: Vec<Option<f64>> = vec![None; views];
        let (mut converged, mut spread_rad, mut spread_mm) = (true, 0.0f64, 0.0f64);
        for &f in finals {
            let Some(o) = levels.get(f) else { continue };
            converged &= matches!(o.stop, StopReason::TolFun | StopReason::TolX);
            for (s, c) in o.shot_similarity.iter().enumerate() {
                if let Some(&k) = shot_views.get(s)
                    && let Some(v) = view_cost.get_mut(k)
                {
                    *v = Some(v.map_or(*c, |w| w.max(*c)));
                }
            }
            for (i, s) in o.final_population_spread.iter().enumerate() {
                if i % 6 < 3 {
                    spread_rad = spread_rad.max(*s);
                } else {
                    spread_mm = spread_mm.max(*s);
                }
            }
        }
        let evaluations = levels.iter().map(|l| l.evaluations + l.local_evaluations).sum();
        Self {
            stage: stage.to_string(),
            levels,
            seconds,
            view_cost,
            converged,
            spread_rad,
            spread_mm,
            evaluations,
        }
    }
}

/// The quality metrics of the whole registration, over its final stages (the last device stage
/// and vertebra-by-vertebra): what the controller verifies before any motion.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct IntraopQuality {
    /// Per view, the worst final similarity of the final stages' images in it (1 − NCC);
    /// `None` for a view no final stage used.
    pub view_cost: Vec<Option<f64>>,
    /// Every final stage converged ([`StageReport::converged`]).
    pub converged: bool,
    /// Largest rotation spread (rad) over the final stages.
    pub spread_rad: f64,
    /// Largest translation spread (mm) over the final stages.
    pub spread_mm: f64,
}

/// What [`register`] found.
#[derive(Clone, Debug)]
pub struct IntraopResult {
    /// `T_{C0←D0}`: the device (configuration 0) in the reference view (`None` without device
    /// images).
    pub device: Option<Pose<Carm, Device>>,
    /// `T_{C0←Dj}` per configuration `j` of [`IntraopProblem::configs`]: registered on its own
    /// with [`IntraopSettings::device_per_config`], else `T_{C0←D0} · T_{D0←Dj}` (empty without
    /// device images).
    pub device_per_config: Vec<Pose<Carm, Device>>,
    /// `T_{Ck←C0}` per view (view 0 the identity; recovered from the device with several views).
    pub views: Vec<Pose<CarmView, Carm>>,
    /// `T_{C0←CT}` of the rigid spine registration (`None` without spine images).
    pub rigid_spine: Option<Pose<Carm, Ct>>,
    /// Which start of the automatic initialisation won, and every start's final cost.
    pub auto_init: Option<(usize, Vec<f64>)>,
    /// Per vertebra, its name and `T_{C0←CT,m}`, in [`IntraopSpine::vertebrae`]'s order.
    pub vertebrae: Vec<(String, Pose<Carm, Ct>)>,
    /// Every stage, in the order run.
    pub stages: Vec<StageReport>,
    /// The quality metrics over the final stages.
    pub quality: IntraopQuality,
}

/// The nominal AP set-up: the CT point `centre` (e.g. the spine's centre) at the isocentre,
/// `source_to_iso_mm` along the reference view's beam, CT x along the image columns, CT −z down
/// the rows, rays along CT +y.
#[must_use]
pub fn nominal_ap(centre: &Point<Ct>, source_to_iso_mm: f64) -> Pose<Carm, Ct> {
    let ap = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0,
    )));
    Pose::from_parts(Vector3::new(0.0, 0.0, source_to_iso_mm) - ap * centre.coords.coords, ap)
}

fn setting(msg: String) -> RegistrationError {
    RegistrationError::Setting(msg)
}

/// Prepares image `i` for `factors`: the image's scale relative to the reference pitch is
/// snapped to 1e-6 (0.194/0.776 = 0.25 up to rounding).
fn prepare(
    problem: &IntraopProblem<'_>,
    i: usize,
    crop_px: usize,
    factors: &[f64],
) -> Result<PreparedImage, RegistrationError> {
    prepare_image(problem, i, problem.images[i].image, crop_px, factors)
}

/// [`prepare`] of `pixels` in place of image `i`'s own (its geometry and view).
fn prepare_image(
    problem: &IntraopProblem<'_>,
    i: usize,
    pixels: &Image,
    crop_px: usize,
    factors: &[f64],
) -> Result<PreparedImage, RegistrationError> {
    let im = &problem.images[i];
    let g = &im.geometry;
    if !(g.pixel_mm.is_finite() && g.pixel_mm > 0.0) {
        return Err(setting(format!(
            "image {i}: pixel pitch {} mm must be positive",
            g.pixel_mm
        )));
    }
    let scale = ((REFERENCE_PIXEL_MM / g.pixel_mm * 1e6).round() / 1e6).min(1.0);
    PreparedImage::new(pixels, g, crop_px, factors, scale, Pose::identity_between())
        .map_err(|e| setting(format!("image {i}: {e}")))
}

/// Device image `i` minus its view's spine image `spine` (line integrals, pixel by pixel).
fn subtract(problem: &IntraopProblem<'_>, i: usize, spine: Option<usize>) -> Result<Image, RegistrationError> {
    let im = &problem.images[i];
    let s = spine.map(|s| problem.images[s].image).ok_or_else(|| {
        setting(format!(
            "image {i}: subtract_spine needs a spine image in view {}",
            im.view
        ))
    })?;
    if s.width != im.image.width || s.height != im.image.height {
        return Err(setting(format!(
            "image {i}: {}×{} px, but view {}'s spine image is {}×{} px (subtract_spine)",
            im.image.width, im.image.height, im.view, s.width, s.height
        )));
    }
    let mut d = im.image.clone();
    for (a, b) in d.pixels.iter_mut().zip(&s.pixels) {
        *a -= *b;
    }
    Ok(d)
}

/// Each configuration `j` registered on its own in every view (`per_view[k][j]`), from
/// `starts[j]`, which it updates. Returns the levels (in configuration order), the indices of
/// each configuration's final level and the views of a level's shots.
type PerConfig = (Vec<Outcome>, Vec<usize>, Vec<usize>);
fn per_config(
    per_view: &[Vec<PreparedImage>],
    views: &[Pose<CarmView, Carm>],
    model: &IntraopDevice<'_>,
    starts: &mut [Pose<Carm, Device>],
    schedule: &Schedule,
    seed: u64,
) -> Result<PerConfig, RegistrationError> {
    let mut levels = Vec::new();
    let mut finals = Vec::new();
    let mut shot_views = Vec::new();
    for (j, start) in starts.iter_mut().enumerate() {
        let imgs: Vec<Vec<PreparedImage>> = per_view
            .iter()
            .map(|v| v.get(j).cloned().into_iter().collect())
            .collect();
        let r = workflows::device_in_views(
            &imgs,
            views,
            model.volume,
            &model.rotation_centre,
            *start,
            &[Pose::identity()],
            schedule,
            seed.wrapping_add(2000 + j as u64),
        )
        .map_err(|e| setting(format!("device configuration {j} registration: {e}")))?;
        *start = r.pose;
        levels.extend(r.run.levels);
        finals.push(levels.len() - 1);
        shot_views = imgs
            .iter()
            .enumerate()
            .flat_map(|(k, v)| std::iter::repeat_n(k, v.len()))
            .collect();
    }
    Ok((levels, finals, shot_views))
}

/// Runs the whole intra-operative registration: with device images, the device per view
/// (joint over its configurations) and, with several views, the multi-view device refinement
/// that recovers the views `T_{Ck←C0}`; with spine images, the rigid spine (from
/// [`IntraopInit::spine`]) in the reference view's spine image, then vertebra by vertebra in
/// every view's spine image. `on_stage` is called after each stage with its report. Seeds: the
/// device per view `seed + 100·k`, the refinement `seed + 1000`, the rigid spine `seed + 1`,
/// vertebra-by-vertebra `seed + 2`.
///
/// # Errors
/// [`RegistrationError::Setting`] naming the input for inconsistent inputs (missing model,
/// spine or initial estimates, views without device images, a configuration without its pose,
/// an image that cannot be prepared); otherwise the workflows' errors.
#[allow(clippy::too_many_lines)]
pub fn register(
    problem: &IntraopProblem<'_>,
    settings: &IntraopSettings,
    on_stage: &mut dyn FnMut(&StageReport),
) -> Result<IntraopResult, RegistrationError> {
    let seed = problem.seed;
    let mut stages: Vec<StageReport> = Vec::new();
    let mut report = |r: StageReport, stages: &mut Vec<StageReport>| {
        on_stage(&r);
        stages.push(r);
    };
    let n_views = problem.images.iter().map(|i| i.view + 1).max().unwrap_or(0);

    // Device: per view, its configurations in order.
    let device_factors = settings.device_factors();
    let mut device_images: Vec<Vec<(usize, PreparedImage)>> = vec![Vec::new(); n_views];
    // The first spine image of each view (the one a device image's background is taken from).
    let mut spine_of_view: Vec<Option<usize>> = vec![None; n_views];
    for (i, im) in problem.images.iter().enumerate() {
        if im.kind == ImageKind::Spine && spine_of_view[im.view].is_none() {
            spine_of_view[im.view] = Some(i);
        }
    }
    for (i, im) in problem.images.iter().enumerate() {
        if im.kind == ImageKind::Device {
            let p = if settings.subtract_spine {
                let d = subtract(problem, i, spine_of_view[im.view])?;
                prepare_image(problem, i, &d, settings.crop_px, &device_factors)?
            } else {
                prepare(problem, i, settings.crop_px, &device_factors)?
            };
            device_images[im.view].push((im.config, p));
        }
    }
    let mut views: Vec<Pose<CarmView, Carm>> = vec![Pose::identity_between()];
    let mut device_pose: Option<Pose<Carm, Device>> = None;
    let mut final_device_stage = None;
    let mut config_stage = None;
    let mut device_per_config = Vec::new();
    // Kept for the view refinement: the device model, its prepared images per view (in
    // configuration order) and the configurations' relative poses.
    let mut device_model: Option<IntraopDevice<'_>> = None;
    let mut device_views: Vec<Vec<PreparedImage>> = Vec::new();
    let mut device_rel: Vec<Pose<Device, Device>> = Vec::new();
    if device_images.iter().any(|v| !v.is_empty()) {
        let model = problem
            .device
            .as_ref()
            .ok_or_else(|| setting("device images need the device model".into()))?;
        if device_images.iter().any(Vec::is_empty) {
            return Err(setting(
                "device images: every view from 0 to the last must have some".into(),
            ));
        }
        let inits = &problem.init.device;
        if inits.len() != device_images.len() {
            return Err(setting(format!(
                "init.device has {} poses for {} views with device images",
                inits.len(),
                device_images.len()
            )));
        }
        // Each view's images in configuration order, with their relative poses (those of
        // view 0's configurations).
        let mut per_view: Vec<Vec<PreparedImage>> = Vec::new();
        let mut rel = Vec::new();
        for v in &device_images {
            let mut v: Vec<&(usize, PreparedImage)> = v.iter().collect();
            v.sort_by_key(|(c, _)| *c);
            if rel.is_empty() {
                for (c, _) in &v {
                    rel.push(
                        *problem
                            .configs
                            .get(*c)
                            .ok_or_else(|| setting(format!("configuration {c} has no entry in configs")))?,
                    );
                }
            }
            per_view.push(v.into_iter().map(|(_, p)| p.clone()).collect());
        }
        if per_view.len() == 1 {
            let t = Instant::now();
            let r = workflows::device(
                &per_view[0],
                model.volume,
                &model.rotation_centre,
                inits[0],
                &rel,
                &settings.device,
                seed,
            )
            .map_err(|e| setting(format!("device registration: {e}")))?;
            let finals = [r.run.levels.len().saturating_sub(1)];
            let shot_views = vec![0; per_view[0].len()];
            let s = t.elapsed().as_secs_f64();
            report(
                StageReport::new("joint_device", r.run.levels, &finals, &shot_views, n_views, s),
                &mut stages,
            );
            device_pose = Some(r.pose);
        } else {
            // The multi-view device registration (workflows::multi_view_device), stage by stage.
            let mut found = Vec::with_capacity(per_view.len());
            for (k, imgs) in per_view.iter().enumerate() {
                let t = Instant::now();
                let r = workflows::device(
                    imgs,
                    model.volume,
                    &model.rotation_centre,
                    inits[k],
                    &rel,
                    &settings.device,
                    seed.wrapping_add(100 * k as u64),
                )
                .map_err(|e| setting(format!("multi-view device registration: {e}")))?;
                let finals = [r.run.levels.len().saturating_sub(1)];
                let shot_views = vec![k; imgs.len()];
                let s = t.elapsed().as_secs_f64();
                report(
                    StageReport::new(
                        &format!("joint_device_view{k}"),
                        r.run.levels,
                        &finals,
                        &shot_views,
                        n_views,
                        s,
                    ),
                    &mut stages,
                );
                found.push(r.pose);
            }
            let t = Instant::now();
            views = found.iter().map(|p| workflows::view_from_ref(p, &found[0])).collect();
            blend_reported_views(&mut views, &problem.init.reported_views, settings.reported_views_weight)?;
            let r = workflows::device_in_views(
                &per_view,
                &views,
                model.volume,
                &model.rotation_centre,
                found[0],
                &rel,
                &settings.device_refine,
                seed.wrapping_add(1000),
            )
            .map_err(|e| setting(format!("multi-view device registration: {e}")))?;
            let finals = [r.run.levels.len().saturating_sub(1)];
            let shot_views: Vec<usize> = per_view
                .iter()
                .enumerate()
                .flat_map(|(k, v)| std::iter::repeat_n(k, v.len()))
                .collect();
            let s = t.elapsed().as_secs_f64();
            report(
                StageReport::new("multi_view_device", r.run.levels, &finals, &shot_views, n_views, s),
                &mut stages,
            );
            device_pose = Some(r.pose);
        }
        final_device_stage = Some(stages.len() - 1);
        if let Some(d0) = device_pose {
            device_per_config = rel.iter().map(|r| d0 * *r).collect();
        }
        // With the view refinement the configurations are registered once, in the refined views.
        let refine_views =
            settings.view_refine.is_some() && per_view.len() > 1 && !spine_of_view.iter().all(Option::is_none);
        if let Some(schedule) = settings.device_per_config.as_ref().filter(|_| !refine_views) {
            let t = Instant::now();
            let (levels, finals, shot_views) =
                per_config(&per_view, &views, model, &mut device_per_config, schedule, seed)?;
            let s = t.elapsed().as_secs_f64();
            report(
                StageReport::new("device_per_config", levels, &finals, &shot_views, n_views, s),
                &mut stages,
            );
            config_stage = Some(stages.len() - 1);
        }
        device_model = Some(*model);
        device_views = per_view;
        device_rel = rel;
    }

    // Spine.
    let spine_idx: Vec<usize> = (0..problem.images.len())
        .filter(|&i| problem.images[i].kind == ImageKind::Spine)
        .collect();
    let mut rigid_spine = None;
    let mut auto_init = None;
    let mut vertebrae = Vec::new();
    let mut final_spine_stage = None;
    if !spine_idx.is_empty() {
        let spine = problem
            .spine
            .as_ref()
            .ok_or_else(|| setting("spine images need the spine's vertebrae".into()))?;
        let init = problem
            .init
            .spine
            .ok_or_else(|| setting("spine images need init.spine or init.automatic".into()))?;
        let factors = settings.spine_factors(matches!(init, SpineInit::Automatic { .. }));
        // The reference view's image first (the rigid spine registers in it), then the others.
        let mut by_view: Vec<(usize, PreparedImage)> = Vec::new();
        for &i in &spine_idx {
            let k = problem.images[i].view;
            let mut p = prepare(problem, i, settings.crop_px, &factors)?;
            p.view_from_ref = *views.get(k).ok_or_else(|| {
                setting(format!(
                    "spine image {i} is in view {k}, but only {} views are known (device images recover them)",
                    views.len()
                ))
            })?;
            if k == 0 {
                by_view.insert(0, (k, p));
            } else {
                by_view.push((k, p));
            }
        }
        let shot_views: Vec<usize> = by_view.iter().map(|(k, _)| *k).collect();
        let mut by_view: Vec<PreparedImage> = by_view.into_iter().map(|(_, p)| p).collect();
        let verts: Vec<VertebraObject<'_>> = spine.vertebrae.iter().map(|v| v.object).collect();
        let t = Instant::now();
        let rigid_from = |start: Pose<Carm, Ct>| {
            workflows::rigid_spine(
                if settings.rigid_spine_all_views {
                    &by_view[..]
                } else {
                    &by_view[..1]
                },
                &verts,
                spine.context,
                start,
                &settings.rigid_spine,
                seed.wrapping_add(1),
            )
            .map_err(|e| setting(format!("rigid spine registration: {e}")))
        };
        let rigid = match init {
            SpineInit::Manual(start) => rigid_from(start)?,
            SpineInit::RelativeToDevice(d0_from_ct) => rigid_from(
                device_pose.ok_or_else(|| setting("init.spine relative to the device needs device images".into()))?
                    * d0_from_ct,
            )?,
            SpineInit::Automatic { source_to_iso_mm } => {
                if !(source_to_iso_mm.is_finite() && source_to_iso_mm > 0.0) {
                    return Err(setting(format!(
                        "init.automatic.source_to_iso_mm = {source_to_iso_mm}: must be a positive distance"
                    )));
                }
                let n = verts.len().max(1) as f64;
                let c = verts.iter().fold(Vector3::zeros(), |s, v| s + v.centroid.coords.coords) / n;
                let nominal = nominal_ap(&Point::from(nalgebra::Point3::from(c)), source_to_iso_mm);
                let r = workflows::automatic_rigid_spine(
                    &by_view[..1],
                    &verts,
                    spine.context,
                    nominal,
                    &settings.auto_init,
                    &settings.rigid_spine,
                    seed.wrapping_add(1),
                )
                .map_err(|e| setting(format!("automatic spine initialisation: {e}")))?;
                tracing::info!(start = r.start, costs = ?r.start_costs, "automatic initialisation");
                auto_init = Some((r.start, r.start_costs));
                r.registered
            }
        };
        let finals = [rigid.run.levels.len().saturating_sub(1)];
        let rigid_shots = if settings.rigid_spine_all_views {
            &shot_views[..]
        } else {
            &shot_views[..1]
        };
        let s = t.elapsed().as_secs_f64();
        report(
            StageReport::new("rigid_spine", rigid.run.levels, &finals, rigid_shots, n_views, s),
            &mut stages,
        );
        rigid_spine = Some(rigid.pose);
        let est = vec![rigid.pose; verts.len()];
        let pass = VertebraPass {
            images: &by_view,
            vertebrae: &verts,
            context: spine.context.map(|c| (c, rigid.pose)),
            shot_views: &shot_views,
            n_views,
        };
        let (r, mut poses) = pass.run(&est, &settings.vertebra, seed.wrapping_add(2), "")?;
        report(r, &mut stages);
        final_spine_stage = Some(stages.len() - 1);
        let mut refined = false;
        if let (Some(vr), Some(dm), Some(d0)) = (&settings.view_refine, device_model, device_pose)
            && n_views > 1
        {
            refined = true;
            // Each side view refined on its spine and device images at once, the vertebrae and
            // the device configurations where the registrations put them in the reference view:
            // the device alone fixes a view's rotation poorly over the 200 mm from the device to
            // the spine, and an error there moves every vertebra relative to the device.
            let t = Instant::now();
            let mut levels = Vec::new();
            let n = poses.len().max(1) as f64;
            let pivot_c = verts.iter().zip(&poses).fold(Vector3::zeros(), |s, (v, p)| {
                s + p.transform_point(&v.centroid).coords.coords
            }) / n;
            let pivot = Point::<Carm>::from(nalgebra::Point3::from(pivot_c));
            #[allow(clippy::needless_range_loop)] // view k is updated from its own images
            for k in 1..n_views {
                let mut imgs: Vec<PreparedImage> = shot_views
                    .iter()
                    .zip(&by_view)
                    .filter(|(v, _)| **v == k)
                    .map(|(_, p)| p.clone())
                    .collect();
                let n_spine = imgs.len();
                let mut appearances = Vec::new();
                for i in 0..n_spine {
                    for (v, p) in verts.iter().zip(&poses) {
                        appearances.push((i, DrrObject::prepared(v.volume, *p)));
                    }
                }
                for (j, d) in device_views.get(k).into_iter().flatten().enumerate() {
                    let mut d = d.clone();
                    d.view_from_ref = views[k];
                    imgs.push(d);
                    if let Some(p) = device_per_config.get(j) {
                        appearances.push((n_spine + j, DrrObject::prepared(dm.volume, *p)));
                    }
                }
                // The rest of the CT as each spine image's background, rendered once at the
                // view's current estimate (it is smooth; the vertebrae and the device carry
                // the view's information).
                let statics: Vec<Vec<DrrObject<'_>>> = (0..n_spine)
                    .map(|_| {
                        spine
                            .context
                            .map(|c| DrrObject::prepared(c, rigid.pose))
                            .into_iter()
                            .collect()
                    })
                    .collect();
                let moving = Moving { appearances, pivot };
                let r = run(&imgs, &[moving], &statics, vr, seed.wrapping_add(3000 + k as u64))
                    .map_err(|e| setting(format!("view {k} refinement: {e}")))?;
                views[k] = views[k] * r.deltas[0];
                levels.extend(r.levels);
            }
            let s = t.elapsed().as_secs_f64();
            report(
                StageReport::new("view_refine", levels, &[], &[], n_views, s),
                &mut stages,
            );
            for (p, k) in by_view.iter_mut().zip(&shot_views) {
                p.view_from_ref = views[*k];
            }
            // The device again, in the refined views, from its estimate: the schedule's σ halved
            // (the vertebrae follow below).
            let device_again = halved(&settings.device_refine);
            let t = Instant::now();
            let r = workflows::device_in_views(
                &device_views,
                &views,
                dm.volume,
                &dm.rotation_centre,
                d0,
                &device_rel,
                &device_again,
                seed.wrapping_add(1001),
            )
            .map_err(|e| setting(format!("multi-view device registration (refined views): {e}")))?;
            let finals = [r.run.levels.len().saturating_sub(1)];
            let dev_shots: Vec<usize> = device_views
                .iter()
                .enumerate()
                .flat_map(|(k, v)| std::iter::repeat_n(k, v.len()))
                .collect();
            let s = t.elapsed().as_secs_f64();
            report(
                StageReport::new("multi_view_device", r.run.levels, &finals, &dev_shots, n_views, s),
                &mut stages,
            );
            final_device_stage = Some(stages.len() - 1);
            device_pose = Some(r.pose);
            device_per_config = device_rel.iter().map(|q| r.pose * *q).collect();
            if let Some(schedule) = &settings.device_per_config {
                let t = Instant::now();
                let (levels, finals, cfg_shots) =
                    per_config(&device_views, &views, &dm, &mut device_per_config, schedule, seed + 1)?;
                let s = t.elapsed().as_secs_f64();
                report(
                    StageReport::new("device_per_config", levels, &finals, &cfg_shots, n_views, s),
                    &mut stages,
                );
                config_stage = Some(stages.len() - 1);
            }
        }
        // The vertebrae again from their estimates, the schedule's σ halved: in the refined views
        // when they were refined, or as a second pass.
        if refined || settings.vertebra_again {
            let again = VertebraSettings {
                schedule: halved(&settings.vertebra.schedule),
                sweeps: settings.vertebra.sweeps,
            };
            let pass = VertebraPass {
                images: &by_view,
                vertebrae: &verts,
                context: spine.context.map(|c| (c, rigid.pose)),
                shot_views: &shot_views,
                n_views,
            };
            let what = if refined { " (refined views)" } else { " (second pass)" };
            let (r, p) = pass.run(&poses, &again, seed.wrapping_add(4), what)?;
            report(r, &mut stages);
            final_spine_stage = Some(stages.len() - 1);
            poses = p;
        }
        vertebrae = spine
            .vertebrae
            .iter()
            .zip(&poses)
            .map(|(v, p)| (v.name.clone(), *p))
            .collect();
    }
    let mut quality = IntraopQuality {
        view_cost: vec![None; n_views],
        converged: true,
        spread_rad: 0.0,
        spread_mm: 0.0,
    };
    for s in [final_device_stage, config_stage, final_spine_stage]
        .into_iter()
        .flatten()
    {
        let r = &stages[s];
        quality.converged &= r.converged;
        quality.spread_rad = quality.spread_rad.max(r.spread_rad);
        quality.spread_mm = quality.spread_mm.max(r.spread_mm);
        for (q, c) in quality.view_cost.iter_mut().zip(&r.view_cost) {
            if let Some(c) = c {
                *q = Some(q.map_or(*c, |w: f64| w.max(*c)));
            }
        }
    }
    Ok(IntraopResult {
        device: device_pose,
        device_per_config,
        views,
        rigid_spine,
        auto_init,
        vertebrae,
        stages,
        quality,
    })
}

/// One vertebra-by-vertebra stage over the spine images: its report (each vertebra's final
/// level in the last sweep) and the poses.
struct VertebraPass<'a, 'v> {
    images: &'a [PreparedImage],
    vertebrae: &'a [VertebraObject<'v>],
    context: Option<(&'v PreparedVolume<Ct>, Pose<Carm, Ct>)>,
    shot_views: &'a [usize],
    n_views: usize,
}

impl VertebraPass<'_, '_> {
    /// Runs the pass from `start`; `what` names it in an error (after "vertebra-by-vertebra
    /// registration").
    fn run(
        &self,
        start: &[Pose<Carm, Ct>],
        settings: &VertebraSettings,
        seed: u64,
        what: &str,
    ) -> Result<(StageReport, Vec<Pose<Carm, Ct>>), RegistrationError> {
        let t = Instant::now();
        let vbv = workflows::vertebra_by_vertebra(self.images, self.vertebrae, self.context, start, settings, seed)
            .map_err(|e| setting(format!("vertebra-by-vertebra registration{what}: {e}")))?;
        // Each vertebra's final level, in the last sweep (the earlier sweeps' are superseded).
        let per = settings.schedule.levels.len();
        let n = self.vertebrae.len();
        let finals: Vec<usize> = (0..n).map(|m| vbv.run.levels.len() - (n - m - 1) * per - 1).collect();
        let s = t.elapsed().as_secs_f64();
        let r = StageReport::new(
            "vertebra_by_vertebra",
            vbv.run.levels,
            &finals,
            self.shot_views,
            self.n_views,
            s,
        );
        Ok((r, vbv.pose))
    }
}

/// A schedule with every level's σ halved (a stage started from an earlier stage's estimate).
fn halved(s: &Schedule) -> Schedule {
    let mut s = s.clone();
    for l in &mut s.levels {
        for x in &mut l.sigma {
            *x *= 0.5;
        }
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::{Frame, Voxel};
    use foramen_imaging::drr::{DrrObject, DrrSettings, render};
    use foramen_imaging::volume::Volume;

    #[test]
    fn the_reported_views_blend_along_the_arc_between_the_two_estimates() {
        let deg = core::f64::consts::PI / 180.0;
        let iso = Vector3::new(0.0, 0.0, 700.0);
        let orbit = |a: f64, dx: f64| -> Pose<CarmView, Carm> {
            let r = crate::se3::axis_angle(&Vector3::y(), a);
            let c0_from_ck: Pose<Carm, CarmView> = Pose::from_parts(iso - r * iso + Vector3::new(dx, 0.0, 0.0), r);
            c0_from_ck.inverse()
        };
        let recovered = vec![
            Pose::identity_between(),
            orbit(22.9 * deg, 0.4),
            orbit(-22.1 * deg, 0.0),
        ];
        let reported = vec![
            Pose::identity_between(),
            orbit(22.5 * deg, 0.0),
            orbit(-22.5 * deg, 0.0),
        ];
        let angle = |v: &Pose<CarmView, Carm>| {
            let q = v.rotation();
            2.0 * libm::atan2(q.imag().y, q.w)
        };
        // Weight 0 (the paper) leaves the device's views as they are, with or without reported ones.
        for reported in [&reported[..], &[][..]] {
            let mut v = recovered.clone();
            blend_reported_views(&mut v, reported, 0.0).unwrap();
            assert_eq!(v, recovered);
        }
        // Halfway: the orbital angle and the translation halfway, view 0 untouched.
        let mut v = recovered.clone();
        blend_reported_views(&mut v, &reported, 0.5).unwrap();
        assert_eq!(v[0], recovered[0]);
        assert!((angle(&v[1]) / deg + 22.7).abs() < 1e-9, "{}", angle(&v[1]) / deg);
        assert!((angle(&v[2]) / deg - 22.3).abs() < 1e-9, "{}", angle(&v[2]) / deg);
        let t = (v[1].translation() - (recovered[1].translation() + reported[1].translation()) * 0.5).norm();
        assert!(t < 1e-9, "{t}");
        // Weight 1 takes the C-arm's views.
        let mut v = recovered.clone();
        blend_reported_views(&mut v, &reported, 1.0).unwrap();
        for (a, b) in v.iter().zip(&reported).skip(1) {
            let (r, mm) = crate::se3::magnitude(&Pose::<Carm, Carm>::from_isometry(*(a.inverse() * *b).isometry()));
            assert!(r < 1e-12 && mm < 1e-9, "{r} {mm}");
        }
        // Bad input names itself.
        for w in [-0.1, 1.5, f64::NAN] {
            let e = blend_reported_views(&mut recovered.clone(), &reported, w)
                .unwrap_err()
                .to_string();
            assert!(e.contains("reported_views_weight"), "{e}");
        }
        for (r, n) in [(&reported[..2], 2), (&[][..], 0)] {
            let e = blend_reported_views(&mut recovered.clone(), r, 0.5)
                .unwrap_err()
                .to_string();
            assert!(e.contains(&format!("init.reported_views has {n} views for 3")), "{e}");
        }
    }

    /// A small asymmetric phantom, 1 mm voxels, centred on its frame.
    fn phantom<F: Frame>() -> Volume<F> {
        let n = 16;
        let data = (0..n * n * n)
            .map(|p| {
                let (i, j, k) = (p % n, (p / n) % n, p / (n * n));
                let rod = (i as f64 - 5.0).powi(2) + (j as f64 - 9.0).powi(2) < 5.0;
                let ball = (i as f64 - 11.0).powi(2) + (j as f64 - 5.0).powi(2) + (k as f64 - 8.0).powi(2) < 7.0;
                0.01 + if rod { 0.05 } else { 0.0 } + if ball { 0.08 } else { 0.0 }
            })
            .collect();
        let c = -(n as f64 - 1.0) / 2.0;
        Volume::new(
            [n; 3],
            [1.0; 3],
            Pose::<F, Voxel>::from_parts(Vector3::new(c, c, c), UnitQuaternion::identity()),
            data,
        )
        .unwrap()
    }

    /// 1536 CIOS pixels binned 8×: the 0.125 level's scale.
    fn camera() -> CarmGeometry {
        CarmGeometry::centred(192, 192, REFERENCE_PIXEL_MM * 8.0, 1020.0)
    }

    fn one_level() -> Schedule {
        let mut s = Schedule::standard();
        s.levels.truncate(1);
        s.levels[0].population = 6;
        s.levels[0].max_iterations = 3;
        s
    }

    fn small_settings() -> IntraopSettings {
        let s = one_level();
        IntraopSettings {
            crop_px: 8,
            device: s.clone(),
            device_refine: s.clone(),
            rigid_spine: s.clone(),
            vertebra: VertebraSettings { schedule: s, sweeps: 1 },
            auto_init: AutoInitSettings::default(),
            subtract_spine: false,
            device_per_config: None,
            view_refine: None,
            rigid_spine_all_views: false,
            vertebra_again: false,
            reported_views_weight: 0.0,
        }
    }

    struct DeviceScene {
        model: Volume<Device>,
        views: Vec<Pose<CarmView, Carm>>,
        configs: Vec<Pose<Device, Device>>,
        images: Vec<Vec<Image>>,
        init: Vec<Pose<Carm, Device>>,
    }

    fn device_scene() -> DeviceScene {
        let model = phantom::<Device>();
        let iso = Vector3::new(0.0, 0.0, 700.0);
        let views: Vec<Pose<CarmView, Carm>> = [0.0f64, 0.35]
            .iter()
            .map(|a| {
                let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), *a);
                Pose::<Carm, CarmView>::from_parts(iso - r * iso, r).inverse()
            })
            .collect();
        let truth: Pose<Carm, Device> = Pose::from_parts(
            Vector3::new(-3.0, 4.0, 690.0),
            UnitQuaternion::from_euler_angles(0.4, 0.2, -0.3),
        );
        let configs: Vec<Pose<Device, Device>> = vec![
            Pose::identity(),
            Pose::from_parts(
                Vector3::new(6.0, -3.0, 2.0),
                UnitQuaternion::from_euler_angles(0.1, 0.1, -0.1),
            ),
        ];
        let images = views
            .iter()
            .map(|v| {
                configs
                    .iter()
                    .map(|c| {
                        render(
                            &camera(),
                            &[DrrObject::new(&model, truth * *c).in_view(v)],
                            &DrrSettings::default(),
                        )
                    })
                    .collect()
            })
            .collect();
        let init = views
            .iter()
            .map(|v| {
                let t: Pose<CarmView, Device> = *v * truth;
                let t: Pose<Carm, Device> = Pose::from_isometry(*t.isometry());
                Pose::<Carm, Carm>::from_parts(Vector3::new(2.0, -1.0, 3.0), UnitQuaternion::identity()) * t
            })
            .collect();
        DeviceScene {
            model,
            views,
            configs,
            images,
            init,
        }
    }

    fn device_problem<'a>(s: &'a DeviceScene, prepared: &'a PreparedVolume<Device>) -> IntraopProblem<'a> {
        let mut images = Vec::new();
        // Out of order on purpose: the registration sorts by view and configuration.
        for (k, v) in s.images.iter().enumerate().rev() {
            for (j, image) in v.iter().enumerate().rev() {
                images.push(IntraopImage {
                    image,
                    geometry: camera(),
                    kind: ImageKind::Device,
                    view: k,
                    config: j,
                });
            }
        }
        IntraopProblem {
            images,
            device: Some(IntraopDevice {
                volume: prepared,
                rotation_centre: Point::origin(),
            }),
            configs: s.configs.clone(),
            spine: None,
            init: IntraopInit {
                device: s.init.clone(),
                spine: None,
                reported_views: Vec::new(),
            },
            seed: 9,
        }
    }

    #[test]
    fn the_multi_view_device_stages_are_the_workflow_bit_for_bit() {
        let scene = device_scene();
        let prepared = PreparedVolume::new(&scene.model);
        let settings = small_settings();
        let problem = device_problem(&scene, &prepared);
        let mut seen = Vec::new();
        let got = register(&problem, &settings, &mut |s| seen.push(s.stage.clone())).unwrap();

        let factors = settings.device_factors();
        let prepared_images: Vec<Vec<PreparedImage>> = scene
            .images
            .iter()
            .map(|v| {
                v.iter()
                    .map(|img| {
                        PreparedImage::new(img, &camera(), 8, &factors, 0.125, Pose::identity_between()).unwrap()
                    })
                    .collect()
            })
            .collect();
        let want = workflows::multi_view_device(
            &prepared_images,
            &prepared,
            &Point::origin(),
            &scene.init,
            &scene.configs,
            &settings.device,
            &settings.device_refine,
            9,
        )
        .unwrap();
        assert_eq!(got.device.unwrap().to_array(), want.device.to_array());
        let arrays = |v: &[Pose<CarmView, Carm>]| v.iter().map(Pose::to_array).collect::<Vec<_>>();
        assert_eq!(arrays(&got.views), arrays(&want.views));
        assert_eq!(seen, ["joint_device_view0", "joint_device_view1", "multi_view_device"]);
        assert_eq!(got.stages.len(), want.runs.len());
        for (a, b) in got.stages.iter().zip(&want.runs) {
            assert_eq!(a.levels, b.levels);
            assert!(a.seconds.is_finite() && a.seconds >= 0.0);
            assert_eq!(a.evaluations, b.levels.iter().map(|l| l.evaluations).sum::<usize>());
            assert!(a.evaluations > 0);
        }
        // The refinement sees both views; each joint stage its own.
        let last = got.stages.last().unwrap();
        assert!(last.view_cost.iter().all(Option::is_some), "{:?}", last.view_cost);
        assert!(got.stages[1].view_cost[0].is_none() && got.stages[1].view_cost[1].is_some());
        let worst0 = last.levels[0].shot_similarity[..2]
            .iter()
            .copied()
            .fold(f64::MIN, f64::max);
        assert_eq!(got.quality.view_cost[0], Some(worst0));
        // Three generations cannot meet the tolerances.
        assert!(!got.quality.converged);
        assert!(got.quality.spread_mm > 0.0 && got.quality.spread_rad > 0.0);
        assert!(got.rigid_spine.is_none() && got.vertebrae.is_empty());
        // View 0 is the reference; the side view (20° from it) is recovered nearer the truth
        // than the reference is (three generations of λ = 6 leave it some degrees off).
        let v0 = got.views[0].to_array();
        assert!(
            v0[..3].iter().all(|t| t.abs() < 1e-9) && (v0[3] - 1.0).abs() < 1e-12,
            "{v0:?}"
        );
        let e = scene.views[1].inverse() * got.views[1];
        assert!(e.rotation().angle() < 10f64.to_radians(), "{}", e.rotation().angle());
    }

    #[test]
    fn the_presets_round_trip_through_json_and_fast_does_less() {
        for s in [IntraopSettings::standard(), IntraopSettings::fast()] {
            let text = serde_json::to_string(&s).unwrap();
            assert_eq!(serde_json::from_str::<IntraopSettings>(&text).unwrap(), s);
            assert_eq!(s.device_factors(), [0.125, 0.25]);
            assert_eq!(s.spine_factors(true), [0.125, 0.25]);
        }
        let (std, fast) = (IntraopSettings::standard(), IntraopSettings::fast());
        let evals = |s: &Schedule| s.levels.iter().map(|l| l.population * l.max_iterations).sum::<usize>();
        assert!(evals(&fast.rigid_spine) < evals(&std.rigid_spine) / 2);
        assert!(evals(&fast.device_refine) < evals(&std.device_refine));
        assert!(fast.device.step_mm > std.device.step_mm);
        assert_eq!(fast.vertebra, std.vertebra);
    }

    #[test]
    fn inconsistent_problems_are_errors_naming_the_input() {
        let scene = device_scene();
        let prepared = PreparedVolume::new(&scene.model);
        let settings = small_settings();
        let msg = |p: &IntraopProblem<'_>| register(p, &settings, &mut |_| {}).unwrap_err().to_string();

        let mut p = device_problem(&scene, &prepared);
        p.device = None;
        assert!(msg(&p).contains("device model"), "{}", msg(&p));

        let mut p = device_problem(&scene, &prepared);
        p.init.device.pop();
        assert!(msg(&p).contains("init.device has 1 poses for 2 views"), "{}", msg(&p));

        let mut p = device_problem(&scene, &prepared);
        p.configs.pop();
        assert!(msg(&p).contains("configuration 1"), "{}", msg(&p));

        // A view without device images.
        let mut p = device_problem(&scene, &prepared);
        p.images[0].view = 3;
        assert!(msg(&p).contains("every view"), "{}", msg(&p));

        let mut p = device_problem(&scene, &prepared);
        p.images[1].geometry.pixel_mm = 0.0;
        assert!(msg(&p).starts_with("image 1:"), "{}", msg(&p));

        // Spine images without the spine or its start.
        let mut p = device_problem(&scene, &prepared);
        p.images.push(IntraopImage {
            kind: ImageKind::Spine,
            view: 0,
            ..p.images[0]
        });
        assert!(msg(&p).contains("spine's vertebrae"), "{}", msg(&p));
    }

    #[test]
    fn a_two_vertebra_spine_reports_each_vertebras_final_level() {
        let vol = phantom::<Ct>();
        let prepared = PreparedVolume::new(&vol);
        let centre = Point::<Ct>::origin();
        let g = camera();
        // Two copies 20 mm apart along CT z, seen AP at 700 mm.
        let a = Pose::<Ct, Ct>::from_parts(Vector3::new(0.0, 0.0, 10.0), UnitQuaternion::identity());
        let b = Pose::<Ct, Ct>::from_parts(Vector3::new(0.0, 0.0, -10.0), UnitQuaternion::identity());
        let truth = nominal_ap(&centre, 700.0);
        let image = render(
            &g,
            &[DrrObject::new(&vol, truth * a), DrrObject::new(&vol, truth * b)],
            &DrrSettings::default(),
        );
        // The vertebra objects sit at their offsets through their own prepared volumes: model
        // them as one crop each by shifting the start instead (both share the CT frame here).
        let objects = [
            VertebraObject {
                volume: &prepared,
                centroid: centre,
            },
            VertebraObject {
                volume: &prepared,
                centroid: centre,
            },
        ];
        let start =
            Pose::<Carm, Carm>::from_parts(Vector3::new(1.5, -1.0, 2.0), UnitQuaternion::identity()) * truth * a;
        let mut settings = small_settings();
        settings.vertebra.sweeps = 2;
        let problem = IntraopProblem {
            images: vec![IntraopImage {
                image: &image,
                geometry: g,
                kind: ImageKind::Spine,
                view: 0,
                config: 0,
            }],
            device: None,
            configs: Vec::new(),
            spine: Some(IntraopSpine {
                vertebrae: objects
                    .iter()
                    .enumerate()
                    .map(|(i, o)| SpineObject {
                        name: format!("v{i}"),
                        object: *o,
                    })
                    .collect(),
                context: None,
            }),
            init: IntraopInit {
                device: Vec::new(),
                spine: Some(SpineInit::Manual(start)),
                reported_views: Vec::new(),
            },
            seed: 3,
        };
        let r = register(&problem, &settings, &mut |_| {}).unwrap();
        assert_eq!(r.stages.len(), 2);
        assert_eq!(r.stages[0].stage, "rigid_spine");
        let vbv = &r.stages[1];
        // Two sweeps over two vertebrae, one level each.
        assert_eq!(vbv.levels.len(), 4);
        let worst = vbv.levels[2].shot_similarity[0].max(vbv.levels[3].shot_similarity[0]);
        assert_eq!(vbv.view_cost, vec![Some(worst)]);
        assert_eq!(r.quality.view_cost, vec![Some(worst)]);
        assert_eq!(
            r.vertebrae.iter().map(|(n, _)| n.as_str()).collect::<Vec<_>>(),
            ["v0", "v1"]
        );
        assert!(r.device.is_none() && r.views.len() == 1 && r.auto_init.is_none());

        let mut p = problem.clone();
        p.init.spine = None;
        assert!(
            register(&p, &settings, &mut |_| {})
                .unwrap_err()
                .to_string()
                .contains("init.spine or init.automatic")
        );
        p.init.spine = Some(SpineInit::Automatic { source_to_iso_mm: -1.0 });
        assert!(
            register(&p, &settings, &mut |_| {})
                .unwrap_err()
                .to_string()
                .contains("source_to_iso_mm")
        );
    }

    /// The spine (one phantom vertebra) 40 mm beyond the device along the beam, turned a little.
    fn spine_truth() -> Pose<Carm, Ct> {
        Pose::from_parts(
            Vector3::new(2.0, -3.0, 730.0),
            UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
        )
    }

    /// The spine's image in each of the scene's views.
    fn spine_images(scene: &DeviceScene, vol: &Volume<Ct>) -> Vec<Image> {
        scene
            .views
            .iter()
            .map(|v| {
                render(
                    &camera(),
                    &[DrrObject::new(vol, spine_truth()).in_view(v)],
                    &DrrSettings::default(),
                )
            })
            .collect()
    }

    /// Adds the spine images and the vertebra to the device problem, the spine started
    /// relative to the device `offset` (in `C0`) away from its truth.
    fn add_spine<'a>(
        problem: &mut IntraopProblem<'a>,
        scene: &DeviceScene,
        images: &'a [Image],
        spine: &'a PreparedVolume<Ct>,
        offset: Vector3<f64>,
    ) {
        for (k, image) in images.iter().enumerate() {
            problem.images.push(IntraopImage {
                image,
                geometry: camera(),
                kind: ImageKind::Spine,
                view: k,
                config: 0,
            });
        }
        let device_truth: Pose<Carm, Device> = Pose::from_isometry(*scene.init[0].isometry());
        let offset = Pose::<Carm, Carm>::from_parts(offset, UnitQuaternion::identity());
        let d0_from_ct: Pose<Device, Ct> = device_truth.inverse() * offset * spine_truth();
        problem.spine = Some(IntraopSpine {
            vertebrae: vec![SpineObject {
                name: "v".into(),
                object: VertebraObject {
                    volume: spine,
                    centroid: Point::origin(),
                },
            }],
            context: None,
        });
        problem.init.spine = Some(SpineInit::RelativeToDevice(d0_from_ct));
    }

    /// The rigid spine in every view and a second vertebra pass: the stages in order, the rigid
    /// spine's cost read in both views, the second pass's levels the quality's.
    #[test]
    fn the_rigid_spine_can_use_every_view_and_the_vertebrae_a_second_pass() {
        let scene = device_scene();
        let prepared = PreparedVolume::new(&scene.model);
        let vol = phantom::<Ct>();
        let spine_prepared = PreparedVolume::new(&vol);
        let images = spine_images(&scene, &vol);
        let mut problem = device_problem(&scene, &prepared);
        add_spine(
            &mut problem,
            &scene,
            &images,
            &spine_prepared,
            Vector3::new(1.0, 0.5, -4.0),
        );
        let mut settings = small_settings();
        settings.device_per_config = Some(one_level());
        let one = register(&problem, &settings, &mut |_| {}).unwrap();
        let rigid = |r: &IntraopResult| r.stages.iter().find(|s| s.stage == "rigid_spine").unwrap().clone();
        assert!(rigid(&one).view_cost[0].is_some() && rigid(&one).view_cost[1].is_none());
        settings.rigid_spine_all_views = true;
        settings.vertebra_again = true;
        let got = register(&problem, &settings, &mut |_| {}).unwrap();
        let names: Vec<&str> = got.stages.iter().map(|s| s.stage.as_str()).collect();
        assert_eq!(
            names,
            [
                "joint_device_view0",
                "joint_device_view1",
                "multi_view_device",
                "device_per_config",
                "rigid_spine",
                "vertebra_by_vertebra",
                "vertebra_by_vertebra"
            ]
        );
        assert!(rigid(&got).view_cost.iter().all(Option::is_some));
        assert_ne!(rigid(&got).levels, rigid(&one).levels);
        let last = &got.stages[6];
        for k in 0..2 {
            let worst = [&got.stages[2], &got.stages[3], last]
                .iter()
                .filter_map(|s| s.view_cost[k])
                .fold(f64::MIN, f64::max);
            assert_eq!(got.quality.view_cost[k], Some(worst));
        }
        // The second pass starts from the first's pose with the σ halved.
        let first = got.stages[5].levels.last().unwrap();
        let second = last.levels.last().unwrap();
        assert_ne!(first.shot_similarity, second.shot_similarity);
    }

    /// With the view refinement and the per-configuration stage: the stages run in the
    /// documented order, the quality reads the last device and vertebra stages, the spine
    /// starts relative to the registered device, and each configuration gets its own pose.
    #[test]
    fn the_view_refinement_registers_the_device_and_vertebrae_again_in_the_refined_views() {
        let scene = device_scene();
        let prepared = PreparedVolume::new(&scene.model);
        let vol = phantom::<Ct>();
        let spine_prepared = PreparedVolume::new(&vol);
        let spine_images = spine_images(&scene, &vol);
        let mut settings = small_settings();
        settings.device_per_config = Some(one_level());
        settings.view_refine = Some(one_level());
        let mut problem = device_problem(&scene, &prepared);
        add_spine(
            &mut problem,
            &scene,
            &spine_images,
            &spine_prepared,
            Vector3::new(1.0, 0.5, -1.0),
        );
        let got = register(&problem, &settings, &mut |_| {}).unwrap();
        let names: Vec<&str> = got.stages.iter().map(|s| s.stage.as_str()).collect();
        assert_eq!(
            names,
            [
                "joint_device_view0",
                "joint_device_view1",
                "multi_view_device",
                "rigid_spine",
                "vertebra_by_vertebra",
                "view_refine",
                "multi_view_device",
                "device_per_config",
                "vertebra_by_vertebra"
            ]
        );
        // One view refined (the side view), one level each; one configuration level each.
        assert_eq!(got.stages[5].levels.len(), 1);
        assert_eq!(got.stages[7].levels.len(), 2);
        assert_eq!(got.device_per_config.len(), 2);
        // The quality reads the last stages: its worst view cost is one of theirs.
        let last = |n: &str| got.stages.iter().rposition(|s| s.stage == n).unwrap();
        for k in 0..2 {
            let worst = [
                last("multi_view_device"),
                last("device_per_config"),
                last("vertebra_by_vertebra"),
            ]
            .iter()
            .filter_map(|&i| got.stages[i].view_cost[k])
            .fold(f64::MIN, f64::max);
            assert_eq!(got.quality.view_cost[k], Some(worst));
        }
        // The configurations were registered on their own: not just the relative poses.
        let d0 = got.device.unwrap();
        let (mm, _) = (d0 * scene.configs[1]).difference(&got.device_per_config[1]);
        assert!(mm > 0.0);
        let e = scene.views[1].inverse() * got.views[1];
        assert!(e.rotation().angle() < 10f64.to_radians(), "{}", e.rotation().angle());

        // Without device images the spine cannot start relative to the device.
        let mut p = problem.clone();
        p.images.retain(|i| i.kind == ImageKind::Spine && i.view == 0);
        p.device = None;
        let msg = register(&p, &settings, &mut |_| {}).unwrap_err().to_string();
        assert!(msg.contains("relative to the device needs device images"), "{msg}");
        // Subtraction needs each view's spine image, of the same size.
        let mut p = device_problem(&scene, &prepared);
        let mut s = settings.clone();
        s.subtract_spine = true;
        let msg = register(&p, &s, &mut |_| {}).unwrap_err().to_string();
        assert!(msg.contains("subtract_spine needs a spine image in view"), "{msg}");
        let small = Image::zeros(4, 4);
        for k in 0..2 {
            p.images.push(IntraopImage {
                image: &small,
                geometry: camera(),
                kind: ImageKind::Spine,
                view: k,
                config: 0,
            });
        }
        let msg = register(&p, &s, &mut |_| {}).unwrap_err().to_string();
        assert!(msg.contains("(subtract_spine)"), "{msg}");
    }
}
