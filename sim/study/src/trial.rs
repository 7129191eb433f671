//! One trial of the study: sampling, X-ray simulation, the workflows, the errors.

use std::time::Instant;

use foramen_geometry::{Carm, CarmView, Ct, Device, Point, Pose, Vertebra};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::device::DeviceModel;
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, PreparedVolume, render_batch};
use foramen_imaging::image::Image;
use foramen_imaging::xray::{SpineDeformation, XrayOutput, XraySettings, expose, random_spine_deformation};
use foramen_registration::pipeline::{PreparedImage, Schedule};
use foramen_registration::preprocess::log_transform;
use foramen_registration::se3;
use foramen_registration::workflows::{self, AutoInitSettings, VertebraSettings};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::StudyError;
use crate::anatomy::Anatomy;

const DEG: f64 = core::f64::consts::PI / 180.0;

/// Which of the study's workflows run (`foramen study --workflows`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[allow(clippy::struct_excessive_bools)]
pub struct Workflows {
    /// `single_view_device`.
    pub single_device: bool,
    /// `single_view_joint_device` (eq. 1).
    pub joint_device: bool,
    /// `multi_view_device` (eq. 2 in the simulated views; runs the joint registration first).
    pub multi_device: bool,
    /// `multi_view_device_recovered` and `recovered_views` (the views recovered from the device).
    pub recovered: bool,
    /// `single_view_rigid_spine` and `single_view_vertebra`.
    pub single_spine: bool,
    /// `multi_view_rigid_spine` and `multi_view_vertebra`.
    pub multi_spine: bool,
    /// `auto_init_rigid_spine` (no manual initialisation).
    pub auto_init: bool,
}

impl Workflows {
    /// Every workflow.
    pub const ALL: Self = Self {
        single_device: true,
        joint_device: true,
        multi_device: true,
        recovered: true,
        single_spine: true,
        multi_spine: true,
        auto_init: true,
    };
    /// None.
    pub const NONE: Self = Self {
        single_device: false,
        joint_device: false,
        multi_device: false,
        recovered: false,
        single_spine: false,
        multi_spine: false,
        auto_init: false,
    };

    /// Parses a comma-separated list of groups: `all`, `single` (single-view device and
    /// spine), `multi` (joint device, multi-view device and spine), `device`, `spine`, `auto`,
    /// `recovered`; or single members: `single_device`, `joint_device`, `multi_device`,
    /// `single_spine`, `multi_spine`.
    ///
    /// # Errors
    /// A message naming the unknown group.
    pub fn parse(list: &str) -> Result<Self, String> {
        let mut w = Self::NONE;
        for g in list.split(',').map(str::trim) {
            match g {
                "all" => w = Self::ALL,
                "single" => {
                    w.single_device = true;
                    w.single_spine = true;
                }
                "multi" => {
                    w.joint_device = true;
                    w.multi_device = true;
                    w.multi_spine = true;
                }
                "device" => {
                    w.single_device = true;
                    w.joint_device = true;
                    w.multi_device = true;
                    w.recovered = true;
                }
                "spine" => {
                    w.single_spine = true;
                    w.multi_spine = true;
                }
                "auto" | "auto_init" => w.auto_init = true,
                "recovered" => w.recovered = true,
                "single_device" => w.single_device = true,
                "joint_device" => w.joint_device = true,
                "multi_device" => w.multi_device = true,
                "single_spine" => w.single_spine = true,
                "multi_spine" => w.multi_spine = true,
                other => {
                    return Err(format!(
                        "--workflows {list:?}: unknown group {other:?}; expected a comma-separated list of \
                         all, single, multi, device, spine, auto, recovered, or one of single_device, \
                         joint_device, multi_device, single_spine, multi_spine"
                    ));
                }
            }
        }
        Ok(w)
    }

    fn any_device(self) -> bool {
        self.single_device || self.joint_device || self.multi_device || self.recovered
    }

    fn any_spine(self) -> bool {
        self.single_spine || self.multi_spine || self.auto_init
    }
}

/// The study's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyConfig {
    /// Resolution of the simulated images relative to the CIOS detector (1 = 1536², 0.5 = a
    /// 2×2-binned 768² image; registration runs at ds 0.125 and 0.25 either way).
    pub detector_scale: f64,
    /// Source to isocentre (mm); the spine's centroid is placed at the isocentre.
    pub source_to_iso_mm: f64,
    /// Vertebra rotations, uniform in ±this per axis (deg; paper 5).
    pub deform_deg: f64,
    /// Initial rotation error, uniform in ±this per axis (deg; paper 10).
    pub init_rot_deg: f64,
    /// Initial translation error, length uniform in [0, this] (mm; paper 10).
    pub init_trans_mm: f64,
    /// Side-view separation, uniform in this range (deg; paper 20–25).
    pub side_view_deg: [f64; 2],
    /// Registration schedule for rigid spine and device registrations.
    pub schedule: Schedule,
    /// Vertebra-by-vertebra settings.
    pub vertebra: VertebraSettings,
    /// Rigid spine schedule.
    pub rigid_spine: Schedule,
    /// The border crop at full resolution (px; xreg 50).
    pub crop_px: usize,
    /// Photons per pixel of the simulated exposures at full resolution (`None`: noise-free
    /// line integrals). A binned image collects `1/scale²` times as many per pixel.
    pub photons_per_pixel: Option<f64>,
    /// Device configurations per view (the paper's joint registration: 3).
    pub device_configs: usize,
    /// Robot moves between configurations: rotation uniform in ±this per axis (deg).
    pub config_rot_deg: f64,
    /// … and translation length uniform in [0, this] (mm).
    pub config_trans_mm: f64,
    /// Device height above the spine centroid, towards the detector (mm).
    pub device_height_mm: f64,
    /// Registration schedule of the multi-view device refinement (eq. 2).
    pub device_refine: Schedule,
    /// Which workflows run.
    pub workflows: Workflows,
    /// The automatic initialisation's search.
    pub auto_init: AutoInitSettings,
    /// Where the C-arm's set-up leaves the automatic initialisation's start: uniform in ±this
    /// per reference-camera axis about the nominal pose (mm; y is the patient's long axis).
    pub auto_offset_mm: [f64; 3],
}

impl Default for StudyConfig {
    fn default() -> Self {
        let std = Schedule::standard();
        // Vertebra-by-vertebra starts from the rigid spine: a local search, coarse then fine.
        let mut local = std.clone();
        local.levels[0].sigma = [3.0 * DEG, 3.0 * DEG, 3.0 * DEG, 3.0, 3.0, 6.0];
        local.levels[0].margin_mm = 10.0;
        local.levels[0].population = 12;
        local.levels[0].max_iterations = 60;
        local.levels[1].max_iterations = 80;
        Self {
            detector_scale: 0.5,
            source_to_iso_mm: 700.0,
            deform_deg: 5.0,
            init_rot_deg: 10.0,
            init_trans_mm: 10.0,
            side_view_deg: [20.0, 25.0],
            schedule: Schedule::standard(),
            vertebra: VertebraSettings {
                schedule: local,
                sweeps: 1,
            },
            rigid_spine: {
                // An initialisation for vertebra-by-vertebra: the coarse level suffices.
                let mut s = std.clone();
                s.levels.truncate(1);
                // The whole CT moves: coarse samples through the soft tissue suffice here.
                s.levels[0].step_factor = 4.0;
                s.levels[0].population = 16;
                s.levels[0].max_iterations = 40;
                s
            },
            crop_px: 50,
            photons_per_pixel: Some(2000.0),
            device_configs: 3,
            config_rot_deg: 10.0,
            config_trans_mm: 20.0,
            device_height_mm: 90.0,
            device_refine: {
                let mut s = Schedule::standard();
                s.levels.remove(0);
                s
            },
            workflows: Workflows::ALL,
            auto_init: AutoInitSettings::default(),
            auto_offset_mm: [10.0, 30.0, 10.0],
        }
    }
}

impl StudyConfig {
    /// The reduced configuration CI runs (`foramen study --preset ci`): 384² images, two device
    /// configurations, smaller populations and generation limits, no separate multi-view
    /// device refinement level beyond one. The same trials and perturbations as the full study;
    /// its accuracy is somewhat worse, and CI's thresholds say so (README).
    #[must_use]
    pub fn ci() -> Self {
        let mut c = Self {
            detector_scale: 0.25,
            device_configs: 2,
            ..Self::default()
        };
        for s in [
            &mut c.schedule,
            &mut c.rigid_spine,
            &mut c.vertebra.schedule,
            &mut c.device_refine,
        ] {
            for l in &mut s.levels {
                l.population = l.population.min(12);
                l.max_iterations = l.max_iterations.min(35);
            }
        }
        c
    }

    /// Checks the settings a trial relies on.
    ///
    /// # Errors
    /// [`StudyError::Settings`] naming the setting.
    pub fn validate(&self) -> Result<(), StudyError> {
        let bad = |what: &str, v: f64| Err(StudyError::Settings(format!("{what} = {v} is out of range")));
        if !(self.detector_scale.is_finite() && (0.25..=1.0).contains(&self.detector_scale)) {
            return bad("detector_scale", self.detector_scale);
        }
        for (what, v) in [
            ("deform_deg", self.deform_deg),
            ("init_rot_deg", self.init_rot_deg),
            ("init_trans_mm", self.init_trans_mm),
            ("config_rot_deg", self.config_rot_deg),
            ("config_trans_mm", self.config_trans_mm),
            ("auto_offset_mm[0]", self.auto_offset_mm[0]),
            ("auto_offset_mm[1]", self.auto_offset_mm[1]),
            ("auto_offset_mm[2]", self.auto_offset_mm[2]),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return bad(what, v);
            }
        }
        if let Some(n0) = self.photons_per_pixel
            && !(n0.is_finite() && n0 > 0.0)
        {
            return bad("photons_per_pixel", n0);
        }
        if self.device_configs == 0 {
            return bad("device_configs", 0.0);
        }
        Ok(())
    }
}

/// A rotation uniform in ±`max` per axis (rad), as `Rz·Ry·Rx`.
fn random_rotation(rng: &mut StdRng, max: f64) -> UnitQuaternion<f64> {
    let mut a = [0.0; 3];
    for v in &mut a {
        *v = (rng.random::<f64>() * 2.0 - 1.0) * max;
    }
    se3::axis_angle(&Vector3::z(), a[2]) * se3::axis_angle(&Vector3::y(), a[1]) * se3::axis_angle(&Vector3::x(), a[0])
}

/// A translation of length uniform in [0, max] in a uniformly random direction.
fn random_translation(rng: &mut StdRng, max: f64) -> Vector3<f64> {
    let z: f64 = rng.random::<f64>() * 2.0 - 1.0;
    let phi = rng.random::<f64>() * 2.0 * core::f64::consts::PI;
    let r = libm::sqrt((1.0 - z * z).max(0.0));
    let len = rng.random::<f64>() * max;
    Vector3::new(r * libm::cos(phi), r * libm::sin(phi), z) * len
}

/// `T_{Ck←C0}` for an orbital rotation by `angle` about the axis through `iso` along the
/// reference camera's y axis (the patient's long axis in the AP view).
#[must_use]
pub fn orbital_view(iso: &Point<Carm>, angle: f64) -> Pose<CarmView, Carm> {
    let r = se3::axis_angle(&Vector3::y(), angle);
    let c = iso.coords.coords;
    let c0_from_ck: Pose<Carm, CarmView> = Pose::from_parts(c - r * c, r);
    c0_from_ck.inverse()
}

/// The reference AP view: CT x (left) along image columns, CT −z (inferior) down the rows, rays
/// along CT +y (anterior → posterior, the source under the table of a prone patient).
#[must_use]
pub fn ap_rotation() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0,
    )))
}

/// What one trial draws.
#[derive(Clone, Debug)]
pub struct Setup {
    /// Trial index.
    pub index: usize,
    /// The trial's seed (logged in the CSV).
    pub seed: u64,
    /// Where the (undeformed) CT is: `T_{C0←CT}`.
    pub spine: Pose<Carm, Ct>,
    /// Each vertebra's true pose `T_{C0←CT,m}` (the deformed spine).
    pub vertebrae: Vec<Pose<Carm, Ct>>,
    /// The initial estimate of the spine.
    pub spine_init: Pose<Carm, Ct>,
    /// The mean of the vertebrae's centroids (CT frame).
    pub spine_centre: Point<Ct>,
    /// The automatic initialisation's start: the nominal AP set-up (the spine's centre at the
    /// isocentre) moved by the C-arm's centring error.
    pub spine_nominal: Pose<Carm, Ct>,
    /// The views `T_{Ck←C0}` (view 0 identity).
    pub views: Vec<Pose<CarmView, Carm>>,
    /// The device's true pose in configuration 0, `T_{C0←D0}`.
    pub device: Pose<Carm, Device>,
    /// The configurations `T_{D0←Dj}` (`configs[0]` identity), as tracker and hand-eye give them.
    pub configs: Vec<Pose<Device, Device>>,
    /// The device's initial estimate per view, in that view's own source frame.
    pub device_init: Vec<Pose<Carm, Device>>,
    /// The seeds of the exposures' photon noise: spine image of view k is `noise_seed + 100k`,
    /// device image (k, j) `noise_seed + 100k + 1 + j`.
    pub noise_seed: u64,
}

/// Draws trial `index` of a study seeded with `study_seed`.
#[must_use]
pub fn sample(anatomy: &Anatomy, config: &StudyConfig, study_seed: u64, index: usize) -> Setup {
    let seed = study_seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(index as u64);
    let mut rng = StdRng::seed_from_u64(seed);
    let n = anatomy.vertebrae.len() as f64;
    let mut c = Vector3::zeros();
    for v in &anatomy.vertebrae {
        c += v.centroid_frame.translation();
    }
    c /= n;
    let iso = Point::<Carm>::new(0.0, 0.0, config.source_to_iso_mm);
    // Patient placement: a few degrees and millimetres off the nominal AP set-up.
    let place_r = random_rotation(&mut rng, 3.0 * DEG) * ap_rotation();
    let place_t = iso.coords.coords + random_translation(&mut rng, 5.0) - place_r * c;
    let spine: Pose<Carm, Ct> = Pose::from_parts(place_t, place_r);
    let frames: Vec<_> = anatomy.vertebrae.iter().map(|v| v.centroid_frame).collect();
    let bounds = SpineDeformation {
        max_rotation_deg: [config.deform_deg; 3],
        max_translation_mm: [0.0; 3],
    };
    // The bounds are checked by `StudyConfig::validate`; a bad one gives the undeformed spine.
    let motions = random_spine_deformation(&frames, &bounds, &mut rng).unwrap_or_default();
    let vertebrae = if motions.len() == frames.len() {
        motions.iter().map(|m| m.carm_from_crop(spine)).collect()
    } else {
        vec![spine; frames.len()]
    };
    let init_r = random_rotation(&mut rng, config.init_rot_deg * DEG);
    let init_t = random_translation(&mut rng, config.init_trans_mm);
    let pivot = spine.transform_point(&Point::from(nalgebra::Point3::from(c)));
    let d = se3::delta_about(&pivot, &se3::log(&init_r, &Vector3::zeros()));
    let spine_init = Pose::<Carm, Carm>::from_parts(init_t, UnitQuaternion::identity()) * d * spine;
    let [lo, hi] = config.side_view_deg;
    let a1 = (lo + rng.random::<f64>() * (hi - lo)) * DEG;
    let a2 = (lo + rng.random::<f64>() * (hi - lo)) * DEG;
    let views = vec![
        Pose::identity_between(),
        orbital_view(&iso, a1),
        orbital_view(&iso, -a2),
    ];
    // The device above the spine (towards the detector), its tube aimed down at the spine at
    // the oblique angle of a transforaminal approach (35° from the beam, turned a little), so
    // the tube is seen along its length rather than end-on.
    let down = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
    )));
    let oblique = se3::axis_angle(&Vector3::y(), 35.0 * DEG);
    let dev_r = random_rotation(&mut rng, 15.0 * DEG) * oblique * down;
    let dev_t =
        iso.coords.coords + Vector3::new(0.0, 0.0, -config.device_height_mm) + random_translation(&mut rng, 10.0);
    let device: Pose<Carm, Device> = Pose::from_parts(dev_t, dev_r);
    let mut configs = vec![Pose::identity()];
    for _ in 1..config.device_configs.max(1) {
        let r = random_rotation(&mut rng, config.config_rot_deg * DEG);
        let t = random_translation(&mut rng, config.config_trans_mm);
        configs.push(Pose::from_parts(t, r));
    }
    let device_init = views
        .iter()
        .map(|v| {
            // The device's pose in view k's own source frame (the study knows the views).
            let in_view: Pose<CarmView, Device> = *v * device;
            let truth: Pose<Carm, Device> = Pose::from_isometry(*in_view.isometry());
            let r = random_rotation(&mut rng, config.init_rot_deg * DEG);
            let t = random_translation(&mut rng, config.init_trans_mm);
            let pivot = truth.origin();
            let d = se3::delta_about(&pivot, &se3::log(&r, &Vector3::zeros()));
            Pose::<Carm, Carm>::from_parts(t, UnitQuaternion::identity()) * d * truth
        })
        .collect();
    let noise_seed = rng.random::<u64>();
    // Drawn last, so the draws above are those of the study before it had this.
    let a = config.auto_offset_mm;
    let off = Vector3::new(
        a[0] * (2.0 * rng.random::<f64>() - 1.0),
        a[1] * (2.0 * rng.random::<f64>() - 1.0),
        a[2] * (2.0 * rng.random::<f64>() - 1.0),
    );
    let spine_nominal = Pose::from_parts(iso.coords.coords + off - ap_rotation() * c, ap_rotation());
    Setup {
        index,
        seed,
        spine,
        vertebrae,
        spine_init,
        spine_centre: Point::from(nalgebra::Point3::from(c)),
        spine_nominal,
        views,
        device,
        configs,
        device_init,
        noise_seed,
    }
}

/// The simulated detector.
#[must_use]
pub fn detector(config: &StudyConfig) -> CarmGeometry {
    let full = CarmGeometry::cios_fusion();
    let w = (full.width as f64 * config.detector_scale).round() as usize;
    CarmGeometry::centred(w, w, full.pixel_mm * full.width as f64 / w as f64, full.sdd_mm)
}

/// The spine X-ray of each view (line integrals, noise-free): the soft-tissue background at the
/// undeformed pose plus every vertebra at its true pose.
#[must_use]
pub fn spine_images(anatomy: &Anatomy, setup: &Setup, config: &StudyConfig) -> Vec<Image> {
    let g = detector(config);
    let objects: Vec<Vec<DrrObject<'_>>> = setup
        .views
        .iter()
        .map(|view| {
            let mut o = vec![DrrObject::prepared(&anatomy.prepared_background, setup.spine).in_view(view)];
            for (v, p) in anatomy.prepared.iter().zip(&setup.vertebrae) {
                o.push(DrrObject::prepared(v, *p).in_view(view));
            }
            o
        })
        .collect();
    let requests: Vec<DrrRequest<'_>> = objects
        .iter()
        .map(|o| DrrRequest {
            geometry: &g,
            objects: o,
        })
        .collect();
    render_batch(&requests, &DrrSettings::default())
}

/// One workflow's errors in one trial.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Workflow name.
    pub workflow: String,
    /// Trial index.
    pub trial: usize,
    /// Trial seed.
    pub seed: u64,
    /// Mean translation error over the workflow's objects (mm).
    pub trans_mm: f64,
    /// Mean rotation error (deg).
    pub rot_deg: f64,
    /// Worst object's translation error (mm).
    pub max_trans_mm: f64,
    /// Worst object's rotation error (deg).
    pub max_rot_deg: f64,
    /// Initial translation error (mm), mean over objects.
    pub init_trans_mm: f64,
    /// Initial rotation error (deg).
    pub init_rot_deg: f64,
    /// Wall time of the registration (s).
    pub seconds: f64,
    /// Final similarity of the last level, mean over shots.
    pub similarity: f64,
}

/// Errors of estimated vertebra poses: per vertebra `δ = G⁻¹·E` of its centroid frame.
fn vertebra_errors(anatomy: &Anatomy, truth: &[Pose<Carm, Ct>], est: &[Pose<Carm, Ct>]) -> Vec<(f64, f64)> {
    anatomy
        .vertebrae
        .iter()
        .zip(truth.iter().zip(est))
        .map(|(v, (g, e))| {
            let gf: Pose<Carm, Vertebra> = *g * v.centroid_frame;
            let ef: Pose<Carm, Vertebra> = *e * v.centroid_frame;
            let (r, t) = se3::magnitude(&(gf.inverse() * ef));
            (t, r / DEG)
        })
        .collect()
}

fn summarise(workflow: &str, setup: &Setup, errs: &[(f64, f64)], init: &[(f64, f64)], seconds: f64, sim: f64) -> Row {
    let n = errs.len().max(1) as f64;
    tracing::info!(
        trial = setup.index,
        workflow,
        trans_mm = errs.iter().map(|e| e.0).sum::<f64>() / n,
        rot_deg = errs.iter().map(|e| e.1).sum::<f64>() / n,
        seconds,
        "workflow done"
    );
    Row {
        workflow: workflow.to_string(),
        trial: setup.index,
        seed: setup.seed,
        trans_mm: errs.iter().map(|e| e.0).sum::<f64>() / n,
        rot_deg: errs.iter().map(|e| e.1).sum::<f64>() / n,
        max_trans_mm: errs.iter().map(|e| e.0).fold(0.0, f64::max),
        max_rot_deg: errs.iter().map(|e| e.1).fold(0.0, f64::max),
        init_trans_mm: init.iter().map(|e| e.0).sum::<f64>() / init.len().max(1) as f64,
        init_rot_deg: init.iter().map(|e| e.1).sum::<f64>() / init.len().max(1) as f64,
        seconds,
        similarity: sim,
    }
}

fn last_similarity(r: &foramen_registration::pipeline::RunResult) -> f64 {
    r.levels.last().map_or(f64::NAN, |o| {
        o.shot_similarity.iter().sum::<f64>() / o.shot_similarity.len().max(1) as f64
    })
}

/// The DRR step used for the device's registration (mm); its simulation uses half of it.
pub const DEVICE_STEP_MM: f64 = 0.5;

/// Exposes line integrals as the C-arm would (photon counts with Poisson noise, at the
/// binned pixel's photon budget) and log-transforms them as the registration's preprocessing
/// does (smoothed-max `I0`); noise-free line integrals when `config.photons_per_pixel` is `None`.
fn exposure(line_integrals: &Image, config: &StudyConfig, seed: u64) -> Image {
    let Some(n0) = config.photons_per_pixel else {
        return line_integrals.clone();
    };
    let settings = XraySettings {
        photons_per_pixel: n0 / (config.detector_scale * config.detector_scale),
        seed,
        noise: true,
        blur_sigma_px: None,
        output: XrayOutput::Counts,
    };
    // Settings are validated with the study config; fall back to the noise-free image.
    expose(line_integrals, &settings)
        .ok()
        .and_then(|c| log_transform(&c))
        .unwrap_or_else(|| line_integrals.clone())
}

/// Every simulated X-ray of a trial.
#[derive(Clone, Debug)]
pub struct Images {
    /// Spine image per view (after exposure and log transform).
    pub spine: Vec<Image>,
    /// Device image per view and configuration, `device[k][j]` (the anatomy behind it).
    pub device: Vec<Vec<Image>>,
}

/// Simulates the trial's X-rays: per view the spine alone, then the device in each
/// configuration over the same anatomy.
#[must_use]
pub fn simulate(anatomy: &Anatomy, model: &PreparedVolume<Device>, setup: &Setup, config: &StudyConfig) -> Images {
    let g = detector(config);
    let anatomy_li = spine_images(anatomy, setup, config);
    let dev_objects: Vec<Vec<DrrObject<'_>>> = setup
        .views
        .iter()
        .flat_map(|v| {
            setup
                .configs
                .iter()
                .map(move |c| vec![DrrObject::prepared(model, setup.device * *c).in_view(v)])
        })
        .collect();
    let requests: Vec<DrrRequest<'_>> = dev_objects
        .iter()
        .map(|o| DrrRequest {
            geometry: &g,
            objects: o,
        })
        .collect();
    let dev_li = render_batch(
        &requests,
        &DrrSettings {
            step_mm: 0.5 * DEVICE_STEP_MM,
        },
    );
    let nj = setup.configs.len();
    let spine = anatomy_li
        .iter()
        .enumerate()
        .map(|(k, li)| exposure(li, config, setup.noise_seed.wrapping_add(100 * k as u64)))
        .collect();
    let device = anatomy_li
        .iter()
        .enumerate()
        .map(|(k, li)| {
            (0..nj)
                .map(|j| {
                    let mut sum = li.clone();
                    for (a, b) in sum.pixels.iter_mut().zip(&dev_li[k * nj + j].pixels) {
                        *a += *b;
                    }
                    exposure(
                        &sum,
                        config,
                        setup.noise_seed.wrapping_add(100 * k as u64 + 1 + j as u64),
                    )
                })
                .collect()
        })
        .collect();
    Images { spine, device }
}

fn registration_error(
    trial: usize,
    workflow: &'static str,
) -> impl Fn(foramen_registration::engine::RegistrationError) -> StudyError {
    move |source| StudyError::Registration {
        trial,
        workflow,
        source,
    }
}

fn device_error(truth: &Pose<Carm, Device>, est: &Pose<Carm, Device>) -> (f64, f64) {
    let (r, t) = se3::magnitude(&(truth.inverse() * *est));
    (t, r / DEG)
}

/// The device workflows: single image, joint over the configurations (eq. 1), multi-view
/// (eq. 2) in the simulated views as the paper's Table I (initialised by the joint result), and
/// the whole multi-view pipeline that recovers the views from the device itself
/// (`multi_view_device_recovered`, and the recovered views' errors as `recovered_views`).
///
/// # Errors
/// [`StudyError::Registration`].
pub fn device_workflows(
    model: &DeviceModel,
    prepared: &PreparedVolume<Device>,
    setup: &Setup,
    config: &StudyConfig,
    images: &Images,
) -> Result<Vec<Row>, StudyError> {
    let g = detector(config);
    let mut schedule = config.schedule.clone();
    schedule.step_mm = DEVICE_STEP_MM;
    let mut refine = config.device_refine.clone();
    refine.step_mm = DEVICE_STEP_MM;
    let factors = schedule.factors();
    let e = |w| registration_error(setup.index, w);
    let prep = |img: &Image| {
        PreparedImage::new(
            img,
            &g,
            config.crop_px,
            &factors,
            config.detector_scale,
            Pose::identity_between(),
        )
    };
    let per_view: Vec<Vec<PreparedImage>> = images
        .device
        .iter()
        .map(|v| v.iter().map(prep).collect::<Result<Vec<_>, _>>())
        .collect::<Result<_, _>>()
        .map_err(e("prepare"))?;
    let init0 = setup.device_init[0];
    let init_err = vec![device_error(&setup.device, &init0)];
    let mut rows = Vec::new();

    let w = config.workflows;
    if w.single_device {
        let t = Instant::now();
        let single = workflows::device(
            &per_view[0][..1],
            prepared,
            &model.rotation_centre,
            init0,
            &setup.configs[..1],
            &schedule,
            setup.seed.wrapping_add(11),
        )
        .map_err(e("single_view_device"))?;
        rows.push(summarise(
            "single_view_device",
            setup,
            &[device_error(&setup.device, &single.pose)],
            &init_err,
            t.elapsed().as_secs_f64(),
            last_similarity(&single.run),
        ));
    }
    if w.joint_device || w.multi_device {
        let t = Instant::now();
        let joint = workflows::device(
            &per_view[0],
            prepared,
            &model.rotation_centre,
            init0,
            &setup.configs,
            &schedule,
            setup.seed.wrapping_add(13),
        )
        .map_err(e("single_view_joint_device"))?;
        let t_joint = t.elapsed().as_secs_f64();
        rows.push(summarise(
            "single_view_joint_device",
            setup,
            &[device_error(&setup.device, &joint.pose)],
            &init_err,
            t_joint,
            last_similarity(&joint.run),
        ));

        if w.multi_device {
            let t = Instant::now();
            let multi = workflows::device_in_views(
                &per_view,
                &setup.views,
                prepared,
                &model.rotation_centre,
                joint.pose,
                &setup.configs,
                &refine,
                setup.seed.wrapping_add(19),
            )
            .map_err(e("multi_view_device"))?;
            rows.push(summarise(
                "multi_view_device",
                setup,
                &[device_error(&setup.device, &multi.pose)],
                &init_err,
                t_joint + t.elapsed().as_secs_f64(),
                last_similarity(&multi.run),
            ));
        }
    }
    if !w.recovered {
        return Ok(rows);
    }
    let t = Instant::now();
    let recovered = workflows::multi_view_device(
        &per_view,
        prepared,
        &model.rotation_centre,
        &setup.device_init,
        &setup.configs,
        &schedule,
        &refine,
        setup.seed.wrapping_add(17),
    )
    .map_err(e("multi_view_device_recovered"))?;
    let seconds = t.elapsed().as_secs_f64();
    let sim = recovered.runs.last().map_or(f64::NAN, last_similarity);
    rows.push(summarise(
        "multi_view_device_recovered",
        setup,
        &[device_error(&setup.device, &recovered.device)],
        &init_err,
        seconds,
        sim,
    ));
    let iso = setup.spine.transform_point(&setup.spine_centre);
    let view_errs: Vec<(f64, f64)> = setup
        .views
        .iter()
        .zip(&recovered.views)
        .skip(1)
        .map(|(truth, est)| view_error(truth, est, &iso))
        .collect();
    rows.push(summarise("recovered_views", setup, &view_errs, &[], seconds, sim));
    Ok(rows)
}

/// The error of a recovered view `T_{Ck←C0}`: how far it maps a point of interest (the spine's
/// centre) from where the true view does (mm), and its rotation error (deg).
fn view_error(truth: &Pose<CarmView, Carm>, est: &Pose<CarmView, Carm>, at: &Point<Carm>) -> (f64, f64) {
    let d = truth.transform_point(at).coords.coords - est.transform_point(at).coords.coords;
    let (r, _) = se3::magnitude(&Pose::<Carm, Carm>::from_isometry(*(truth.inverse() * *est).isometry()));
    (d.norm(), r / DEG)
}

/// Runs the spine workflows of one trial: single-view rigid and vertebra-by-vertebra, and (with
/// `views` — the C-arm views as the device registration estimated them, or the truth)
/// multi-view rigid and vertebra-by-vertebra.
///
/// # Errors
/// [`StudyError::Registration`].
pub fn spine_workflows(
    anatomy: &Anatomy,
    setup: &Setup,
    config: &StudyConfig,
    images: &Images,
    views: &[Pose<CarmView, Carm>],
) -> Result<Vec<Row>, StudyError> {
    let g = detector(config);
    let factors = config.schedule.factors();
    let prep = |i: usize, view: Pose<CarmView, Carm>| {
        PreparedImage::new(
            &images.spine[i],
            &g,
            config.crop_px,
            &factors,
            config.detector_scale,
            view,
        )
    };
    let err = |w| registration_error(setup.index, w);
    let single = vec![prep(0, Pose::identity_between()).map_err(err("prepare"))?];
    let multi: Vec<PreparedImage> = views
        .iter()
        .enumerate()
        .map(|(i, v)| prep(i, *v))
        .collect::<Result<_, _>>()
        .map_err(err("prepare"))?;
    let verts = anatomy.objects();
    let init = vec![setup.spine_init; verts.len()];
    let init_err = vertebra_errors(anatomy, &setup.vertebrae, &init);
    let mut rows = Vec::new();
    let cases = [
        ("single_view_rigid_spine", "single_view_vertebra", &single),
        ("multi_view_rigid_spine", "multi_view_vertebra", &multi),
    ];
    if config.workflows.auto_init {
        let auto = &config.auto_init;
        let t0 = Instant::now();
        let name = "auto_init_rigid_spine";
        let r = workflows::automatic_rigid_spine(
            &single,
            &verts,
            Some(&anatomy.prepared_background),
            setup.spine_nominal,
            auto,
            &config.rigid_spine,
            setup.seed.wrapping_add(23),
        )
        .map_err(err(name))?;
        let est = vec![r.registered.pose; verts.len()];
        let start = vec![setup.spine_nominal; verts.len()];
        tracing::debug!(trial = setup.index, start = r.start, costs = ?r.start_costs, "automatic initialisation");
        rows.push(summarise(
            name,
            setup,
            &vertebra_errors(anatomy, &setup.vertebrae, &est),
            &vertebra_errors(anatomy, &setup.vertebrae, &start),
            t0.elapsed().as_secs_f64(),
            last_similarity(&r.registered.run),
        ));
    }
    let wanted = [config.workflows.single_spine, config.workflows.multi_spine];
    for ((name_rigid, name_vbv, imgs), _) in cases.into_iter().zip(wanted).filter(|(_, on)| *on) {
        let t0 = Instant::now();
        let context = &anatomy.prepared_background;
        let rigid = workflows::rigid_spine(
            imgs,
            &verts,
            Some(context),
            setup.spine_init,
            &config.rigid_spine,
            setup.seed,
        )
        .map_err(err(name_rigid))?;
        let t_rigid = t0.elapsed().as_secs_f64();
        let est = vec![rigid.pose; verts.len()];
        rows.push(summarise(
            name_rigid,
            setup,
            &vertebra_errors(anatomy, &setup.vertebrae, &est),
            &init_err,
            t_rigid,
            last_similarity(&rigid.run),
        ));
        let t1 = Instant::now();
        let vbv = workflows::vertebra_by_vertebra(
            imgs,
            &verts,
            Some((context, rigid.pose)),
            &est,
            &config.vertebra,
            setup.seed.wrapping_add(7),
        )
        .map_err(err(name_vbv))?;
        let t_vbv = t_rigid + t1.elapsed().as_secs_f64();
        rows.push(summarise(
            name_vbv,
            setup,
            &vertebra_errors(anatomy, &setup.vertebrae, &vbv.pose),
            &init_err,
            t_vbv,
            last_similarity(&vbv.run),
        ));
    }
    Ok(rows)
}

/// Runs every workflow of one trial: the device workflows, then the spine's. The multi-view
/// workflows of Table I run in the simulated views (the paper's study); the views the device
/// recovers are scored on their own (`recovered_views`), and `foramen register` runs the whole
/// pipeline on recovered views.
///
/// # Errors
/// [`StudyError::Registration`].
pub fn run_trial(
    anatomy: &Anatomy,
    model: &DeviceModel,
    prepared: &PreparedVolume<Device>,
    config: &StudyConfig,
    study_seed: u64,
    index: usize,
) -> Result<Vec<Row>, StudyError> {
    let setup = sample(anatomy, config, study_seed, index);
    let images = simulate(anatomy, prepared, &setup, config);
    let mut rows = if config.workflows.any_device() {
        device_workflows(model, prepared, &setup, config, &images)?
    } else {
        Vec::new()
    };
    if config.workflows.any_spine() {
        rows.extend(spine_workflows(anatomy, &setup, config, &images, &setup.views)?);
    }
    Ok(rows)
}
