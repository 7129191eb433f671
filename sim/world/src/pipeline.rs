//! The intra-operative registration pipeline as the simulated operating room runs it
//! ([`crate::RegistrationSource::Pipeline`]): from the acquired X-rays, the tracker and robot
//! readings and the calibration to the controller's [`RegistrationResult`].
//!
//! [`PipelineInput`] holds only what a real system has when the controller asks for a
//! registration: the images (as the C-arm delivers them: photon counts) with the detector's
//! intrinsics, the nominal C-arm set-up (the views themselves are unknown and recovered from
//! the injection device), the robot's joint readings and the tracker's device-marker poses at
//! each taught configuration (as the controller received them, noise included), the
//! controller's configuration (calibration, nominal kinematics) and the plan. With
//! [`PipelineAssets`] (the CT, its labels and the device model, read from files) it is all
//! [`register`] sees; ground truth stays in the world ([`crate::world`]).
//!
//! The steps (paper §II, Fig. 4):
//! 1. each image is log-transformed (smoothed-max `I0`) and prepared (crop, pyramid);
//! 2. the device's relative poses `T_{D0←Dj}` come from the tracker through the calibration
//!    (`T^SF_Dj = T^SF_DF,j · T^DF_D`);
//! 3. the multi-view device registration (eq. 1 per view, then eq. 2) from the nominal set-up
//!    (`T_{Ck←D0} ≈ V_k^nom · T_{C0←RB}^nom · FK(q_0) · T^F_DF · T^DF_D`) gives `T_{C0←D0}` and
//!    recovers the views `T_{Ck←C0}`;
//! 4. optionally each configuration is registered on its own in every view (the device poses
//!    the controller checks against the tracker);
//! 5. the rigid spine (eq. 3) in the reference view from the plan's nominal placement carried
//!    through the registered device (`T_{C0←CT} ≈ T_{C0←D0} · (FK(q_0) · T^F_D)⁻¹ · T^RB_CT,nom`),
//!    then vertebra-by-vertebra (eq. 4) in every view;
//! 6. the spine into the patient reference frame as the paper chains it:
//!    `T^SF_CT,m = T^SF_D0 · T_{C0←D0}⁻¹ · T_{C0←CT,m}`, with `T^SF_D0` from the tracker and the
//!    calibration.

use foramen_controller::config::{ControllerConfig, MAX_CONFIGS, MAX_TARGETS, MAX_VIEWS, Plan};
use foramen_controller::event::{RegisteredObject, RegistrationMetrics, RegistrationResult};
use foramen_controller::kinematics::Kinematics;
use foramen_geometry::{Carm, CarmView, Ct, Device, DeviceMarker, PatientRef, Pose, RawPose, RobotBase, Vertebra};
use foramen_imaging::camera::CarmGeometry;
use std::path::Path;

use foramen_controller::kinematics::RobotModel;
use foramen_imaging::device::{DeviceDesign, DeviceModel, RasterSettings};
use foramen_imaging::drr::PreparedVolume;
use foramen_imaging::image::Image;
use foramen_imaging::labels::{LabelTable, LabelVolume};
use foramen_planning::{CheckConfig, PlanFile, check_plan};
use foramen_registration::cmaes::StopReason;
use foramen_registration::engine::{Outcome, RegistrationError};
use foramen_registration::pipeline::{PreparedImage, Schedule};
use foramen_registration::preprocess::log_transform;
use foramen_registration::se3;
use foramen_registration::workflows::{self, VertebraSettings};
use foramen_study::anatomy::Anatomy;

/// The pixel pitch (mm) pyramid factors refer to: the CIOS Fusion detector's.
const REFERENCE_PIXEL_MM: f64 = 0.194;

/// Why the pipeline could not produce a result.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The input is inconsistent (counts of images, configurations, views; a bad pose).
    #[error("registration input: {0}")]
    Input(String),
    /// A registration stage failed.
    #[error("registration stage {stage}: {source}")]
    Registration {
        /// Which stage.
        stage: &'static str,
        /// The registration's error.
        source: RegistrationError,
    },
    /// The CT, its labels, the device model or the plan could not be read or used.
    #[error("registration assets: {0}")]
    Assets(String),
}

/// The X-rays of one C-arm view, as the C-arm delivered them (photon counts).
#[derive(Clone, Debug, PartialEq)]
pub struct ViewImages {
    /// The spine alone (the device out of the field).
    pub spine: Image,
    /// The device at each taught configuration, in order.
    pub device: Vec<Image>,
}

/// Everything the registration is given (module docs): no ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineInput {
    /// The registration request this answers.
    pub request_id: u32,
    /// The detector's intrinsics (the same for every view).
    pub geometry: CarmGeometry,
    /// Per view, its images.
    pub images: Vec<ViewImages>,
    /// The nominal C-arm set-up `T_{C0←RB}` (the operator's positioning, an initial estimate).
    pub nominal_carm_from_rb: Pose<Carm, RobotBase>,
    /// The nominal views `T_{Ck←C0}` (the intended orbital angles, an initial estimate).
    pub nominal_views: Vec<Pose<CarmView, Carm>>,
    /// The robot's joint readings when each configuration's image was taken in view 0.
    pub joints: Vec<[f64; 6]>,
    /// The tracker's device-marker pose in `SF` at each configuration (the controller's
    /// averaged measurement, sent with the request).
    pub marker_in_sf: Vec<Pose<PatientRef, DeviceMarker>>,
    /// The controller's configuration: calibration, nominal kinematics, acquisition.
    pub config: ControllerConfig,
    /// The plan (its nominal `T^RB_CT` initialises the spine).
    pub plan: Plan,
}

/// The registration's fixed inputs read from files: the CT with its vertebrae and the device.
#[derive(Debug)]
pub struct PipelineAssets {
    /// The CT, its vertebrae (in the plan's order) and the soft-tissue background.
    pub anatomy: Anatomy,
    /// The injection device model.
    pub device: DeviceModel,
    /// The device model prepared for rendering.
    pub device_prepared: PreparedVolume<Device>,
}

impl PipelineAssets {
    /// Wraps a loaded anatomy and device model.
    #[must_use]
    pub fn new(anatomy: Anatomy, device: DeviceModel) -> Self {
        let device_prepared = PreparedVolume::new(&device.volume);
        Self {
            anatomy,
            device,
            device_prepared,
        }
    }
}

/// Loads the plan (converted for the controller, each target's bone clearance measured by
/// [`foramen_planning::check_plan`] on the CT's labels) and the assets: the CT of `ct_dir`
/// (`cxr.nii.gz`, `mask.nii.gz`, `structures.csv`) with the plan's vertebrae in the plan's
/// order, and the parametric injector model ([`DeviceDesign::default`] at 0.4 mm).
///
/// # Errors
/// [`PipelineError::Assets`] naming the file and the problem.
pub fn load_assets(ct_dir: &Path, plan_path: &Path) -> Result<(Plan, PipelineAssets), PipelineError> {
    let err = |s: String| PipelineError::Assets(s);
    let plan = PlanFile::load(plan_path).map_err(|e| err(e.to_string()))?;
    let names: Vec<&str> = plan.vertebrae.iter().map(String::as_str).collect();
    let anatomy = Anatomy::load(ct_dir, &names).map_err(|e| err(e.to_string()))?;
    let mask = ct_dir.join("mask.nii.gz");
    let csv = ct_dir.join("structures.csv");
    let table = LabelTable::read_csv(&csv).map_err(|e| err(format!("{}: {e}", csv.display())))?;
    let labels = LabelVolume::read_nifti(&mask)
        .map_err(|e| err(format!("{}: {e}", mask.display())))?
        .with_table(table);
    let controller = match plan.robot.model {
        RobotModel::Ur10 => ControllerConfig::ur10(),
        RobotModel::Ur10e => ControllerConfig::ur10e(),
    };
    let check = CheckConfig::from_controller(&controller);
    let reports = check_plan(
        &plan,
        &foramen_planning::check::Anatomy {
            labels: &labels,
            ct: None,
        },
        &check,
        &controller,
    )
    .map_err(|e| err(format!("{}: {e}", plan_path.display())))?;
    let clearances: Vec<f64> = reports.iter().map(|r| r.clearance.min_mm).collect();
    let plan = plan
        .to_controller(&clearances)
        .map_err(|e| err(format!("{}: {e}", plan_path.display())))?;
    let device = DeviceDesign::default()
        .build(&RasterSettings::default())
        .map_err(|e| err(format!("device model: {e}")))?;
    Ok((plan, PipelineAssets::new(anatomy, device)))
}

/// The registration's settings.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSettings {
    /// Seed of every CMA-ES run.
    pub seed: u64,
    /// Border crop at full resolution (px).
    pub crop_px: usize,
    /// DRR step of the device (mm).
    pub device_step_mm: f64,
    /// Per-view joint device registration (eq. 1).
    pub device: Schedule,
    /// Multi-view device refinement (eq. 2).
    pub device_refine: Schedule,
    /// Per-configuration device registration in every view (`None`: the device poses per
    /// configuration are the registered `T_{C0←D0}` moved by the tracker's relative poses, so
    /// the controller's tracker check sees only configuration 0's own disagreement, none).
    pub device_check: Option<Schedule>,
    /// Rigid spine (eq. 3) in the reference view.
    pub rigid: Schedule,
    /// Vertebra-by-vertebra (eq. 4) in every view.
    pub vertebra: VertebraSettings,
}

const DEG: f64 = core::f64::consts::PI / 180.0;

impl PipelineSettings {
    /// Fast settings for the simulated procedure on a 2-core machine: the standard two levels
    /// (ds 0.125, 0.25) per device view, a fine multi-view level (ds 0.25), a fine level per
    /// configuration, a coarse rigid spine, one fine level per vertebra; smaller populations
    /// and generation limits than [`Schedule::standard`].
    #[must_use]
    pub fn fast(seed: u64) -> Self {
        let std = Schedule::standard();
        let mut device = std.clone();
        device.levels[0].population = 12;
        device.levels[0].max_iterations = 40;
        device.levels[1].max_iterations = 30;
        let mut device_refine = std.clone();
        device_refine.levels.remove(0);
        device_refine.levels[0].max_iterations = 30;
        let mut device_check = device_refine.clone();
        device_check.levels[0].sigma = [0.5 * DEG, 0.5 * DEG, 0.5 * DEG, 0.5, 0.5, 1.0];
        device_check.levels[0].max_iterations = 20;
        let mut rigid = std.clone();
        rigid.levels.truncate(1);
        rigid.levels[0].step_factor = 4.0;
        rigid.levels[0].population = 12;
        rigid.levels[0].max_iterations = 30;
        let mut local = std.clone();
        local.levels.remove(0);
        local.levels[0].sigma = [2.0 * DEG, 2.0 * DEG, 2.0 * DEG, 2.0, 2.0, 4.0];
        local.levels[0].max_iterations = 30;
        // The fine levels also stop once every coordinate's search spread is below 0.25 (CMA-ES
        // TolX in original units, as xreg's: 0.25 mm for translations; for rotations it is
        // always met, and the controller checks the final rotation spread itself). With the
        // standard TolX of 1e-2 (and TolFun 1e-4 or 1e-3) every final run of a seed-1
        // procedure ended at its generation limit.
        for s in [&mut device, &mut device_refine, &mut device_check, &mut local] {
            for l in &mut s.levels {
                l.tol_x = l.tol_x.max(0.25);
            }
        }
        Self {
            seed,
            crop_px: 50,
            device_step_mm: 0.5,
            device,
            device_refine,
            device_check: Some(device_check),
            rigid,
            vertebra: VertebraSettings {
                schedule: local,
                sweeps: 1,
            },
        }
    }

    /// The smallest useful settings (tests): every level at ds 0.125 with a handful of
    /// generations, no per-configuration check.
    #[must_use]
    pub fn tiny(seed: u64) -> Self {
        let mut s = Self::fast(seed);
        for sch in [
            &mut s.device,
            &mut s.device_refine,
            &mut s.rigid,
            &mut s.vertebra.schedule,
        ] {
            for l in &mut sch.levels {
                l.ds = 0.125;
                l.population = 8;
                l.max_iterations = 12;
            }
        }
        s.device_check = None;
        s
    }
}

/// What [`register`] found, in the reference C-arm frame.
#[derive(Clone, Debug)]
pub struct PipelineOutput {
    /// `T_{C0←D0}`.
    pub device: Pose<Carm, Device>,
    /// The device's initial estimate per view, in that view's source frame (`T_{Ck←D0}`).
    pub device_init: Vec<Pose<Carm, Device>>,
    /// The rigid spine's initial estimate `T_{C0←CT}`.
    pub spine_init: Pose<Carm, Ct>,
    /// `T_{C0←Dj}` per configuration.
    pub device_per_config: Vec<Pose<Carm, Device>>,
    /// The recovered views `T_{Ck←C0}`.
    pub views: Vec<Pose<CarmView, Carm>>,
    /// The rigid spine `T_{C0←CT}`.
    pub rigid_spine: Pose<Carm, Ct>,
    /// `T_{C0←CT,m}` per vertebra.
    pub vertebrae: Vec<Pose<Carm, Ct>>,
    /// The controller's result.
    pub result: RegistrationResult,
    /// Wall time of each stage (s; reported, never part of the result).
    pub stage_seconds: Vec<(&'static str, f64)>,
    /// Each final run (the multi-view device, each configuration, each vertebra): its name,
    /// why CMA-ES stopped, and its mean cost per view.
    pub finals: Vec<(String, StopReason, Vec<f64>)>,
}

/// The final level of a run, with which of its shots belong to which view.
struct Final<'a> {
    name: String,
    outcome: &'a Outcome,
    shot_view: Vec<usize>,
}

fn stage(stage: &'static str) -> impl Fn(RegistrationError) -> PipelineError {
    move |source| PipelineError::Registration { stage, source }
}

fn as_carm(p: &Pose<CarmView, Device>) -> Pose<Carm, Device> {
    Pose::from_isometry(*p.isometry())
}

/// Runs the registration (module docs).
///
/// # Errors
/// [`PipelineError::Input`] for an inconsistent input, [`PipelineError::Registration`] when a
/// stage fails.
#[allow(clippy::too_many_lines)]
pub fn register(
    input: &PipelineInput,
    assets: &PipelineAssets,
    settings: &PipelineSettings,
) -> Result<PipelineOutput, PipelineError> {
    let bad = |s: String| PipelineError::Input(s);
    let views = input.images.len();
    let configs = input.marker_in_sf.len();
    if views == 0 || views > MAX_VIEWS {
        return Err(bad(format!("{views} views (1 to {MAX_VIEWS})")));
    }
    if input.nominal_views.len() != views {
        return Err(bad(format!(
            "{} nominal views for {views} views of images",
            input.nominal_views.len()
        )));
    }
    if configs == 0 || input.joints.len() != configs {
        return Err(bad(format!(
            "{configs} tracker poses and {} joint readings (one each per configuration)",
            input.joints.len()
        )));
    }
    for (k, v) in input.images.iter().enumerate() {
        if v.device.len() != configs {
            return Err(bad(format!(
                "view {k} has {} device images for {configs} configurations",
                v.device.len()
            )));
        }
    }
    let cal = &input.config.calibration;
    let marker_from_device = cal
        .marker_from_device
        .validate()
        .map_err(|e| bad(format!("calibration marker_from_device: {e}")))?;
    let flange_from_marker = cal
        .flange_from_marker
        .validate()
        .map_err(|e| bad(format!("calibration flange_from_marker: {e}")))?;
    let rb_from_ct_nominal = input
        .plan
        .nominal_rb_from_ct
        .validate()
        .map_err(|e| bad(format!("plan nominal_rb_from_ct: {e}")))?;

    // 1. Images.
    let g = &input.geometry;
    let scale = ((REFERENCE_PIXEL_MM / g.pixel_mm * 1e6).round() / 1e6).min(1.0);
    let mut factors = Vec::new();
    for s in [
        Some(&settings.device),
        Some(&settings.device_refine),
        settings.device_check.as_ref(),
        Some(&settings.rigid),
        Some(&settings.vertebra.schedule),
    ]
    .into_iter()
    .flatten()
    {
        for f in s.factors() {
            if !factors.contains(&f) {
                factors.push(f);
            }
        }
    }
    let prep = |img: &Image, what: String| -> Result<PreparedImage, PipelineError> {
        let li = log_transform(img).ok_or_else(|| bad(format!("{what}: no pixel above 1e-6, cannot log-transform")))?;
        PreparedImage::new(&li, g, settings.crop_px, &factors, scale, Pose::identity_between())
            .map_err(|e| bad(format!("{what}: {e}")))
    };
    let mut device_images = Vec::with_capacity(views);
    let mut spine_images = Vec::with_capacity(views);
    for (k, v) in input.images.iter().enumerate() {
        spine_images.push(prep(&v.spine, format!("view {k} spine image"))?);
        device_images.push(
            v.device
                .iter()
                .enumerate()
                .map(|(j, im)| prep(im, format!("view {k} device image {j}")))
                .collect::<Result<Vec<_>, _>>()?,
        );
    }

    // 2. Relative configurations from the tracker.
    let sf_from_device: Vec<Pose<PatientRef, Device>> =
        input.marker_in_sf.iter().map(|m| *m * marker_from_device).collect();
    let relative: Vec<Pose<Device, Device>> = sf_from_device
        .iter()
        .map(|p| sf_from_device[0].inverse() * *p)
        .collect();

    // 3. Multi-view device from the nominal set-up.
    let kin = Kinematics::new(input.config.dh);
    let rb_from_device0 = kin.forward(&input.joints[0]) * flange_from_marker * marker_from_device;
    let c0_from_device_nominal = input.nominal_carm_from_rb * rb_from_device0;
    let inits: Vec<Pose<Carm, Device>> = input
        .nominal_views
        .iter()
        .map(|v| as_carm(&(*v * c0_from_device_nominal)))
        .collect();
    let model = &assets.device;
    let prepared = &assets.device_prepared;
    let mut single = settings.device.clone();
    single.step_mm = settings.device_step_mm;
    let mut refine = settings.device_refine.clone();
    refine.step_mm = settings.device_step_mm;
    let mut stage_seconds = Vec::new();
    let clock = std::time::Instant::now();
    let mv = workflows::multi_view_device(
        &device_images,
        prepared,
        &model.rotation_centre,
        &inits,
        &relative,
        &single,
        &refine,
        settings.seed,
    )
    .map_err(stage("multi-view device"))?;
    stage_seconds.push(("multi-view device", clock.elapsed().as_secs_f64()));
    let device = mv.device;
    let refine_run = mv.runs.last().ok_or_else(|| bad("no device run".into()))?;
    let mut finals: Vec<Final<'_>> = Vec::new();
    if let Some(o) = refine_run.levels.last() {
        finals.push(Final {
            name: "multi-view device".into(),
            outcome: o,
            shot_view: (0..views).flat_map(|k| std::iter::repeat_n(k, configs)).collect(),
        });
    }

    // 4. Each configuration on its own.
    let mut device_per_config: Vec<Pose<Carm, Device>> = relative.iter().map(|r| device * *r).collect();
    let mut check_runs = Vec::new();
    let clock = std::time::Instant::now();
    if let Some(check) = &settings.device_check {
        let mut check = check.clone();
        check.step_mm = settings.device_step_mm;
        for (j, start) in device_per_config.iter_mut().enumerate() {
            let imgs: Vec<Vec<PreparedImage>> = device_images.iter().map(|v| vec![v[j].clone()]).collect();
            let r = workflows::device_in_views(
                &imgs,
                &mv.views,
                prepared,
                &model.rotation_centre,
                *start,
                &[Pose::identity()],
                &check,
                settings.seed.wrapping_add(2000 + j as u64),
            )
            .map_err(stage("device per configuration"))?;
            *start = r.pose;
            check_runs.push(r.run);
        }
    }
    stage_seconds.push(("device per configuration", clock.elapsed().as_secs_f64()));
    for (j, r) in check_runs.iter().enumerate() {
        if let Some(o) = r.levels.last() {
            finals.push(Final {
                name: format!("device configuration {j}"),
                outcome: o,
                shot_view: (0..views).collect(),
            });
        }
    }

    // 5. Spine: rigid in the reference view, then vertebra by vertebra in every view.
    let c0_from_ct_init = device * rb_from_device0.inverse() * rb_from_ct_nominal;
    for (k, p) in spine_images.iter_mut().enumerate() {
        p.view_from_ref = mv.views[k];
    }
    let anatomy = &assets.anatomy;
    let verts = anatomy.objects();
    let context = &anatomy.prepared_background;
    let clock = std::time::Instant::now();
    let rigid = workflows::rigid_spine(
        &spine_images[..1],
        &verts,
        Some(context),
        c0_from_ct_init,
        &settings.rigid,
        settings.seed.wrapping_add(1),
    )
    .map_err(stage("rigid spine"))?;
    stage_seconds.push(("rigid spine", clock.elapsed().as_secs_f64()));
    let clock = std::time::Instant::now();
    let est = vec![rigid.pose; verts.len()];
    let vbv = workflows::vertebra_by_vertebra(
        &spine_images,
        &verts,
        Some((context, rigid.pose)),
        &est,
        &settings.vertebra,
        settings.seed.wrapping_add(2),
    )
    .map_err(stage("vertebra by vertebra"))?;
    stage_seconds.push(("vertebra by vertebra", clock.elapsed().as_secs_f64()));
    // The last sweep's final level of each vertebra.
    let per_vertebra = settings.vertebra.schedule.levels.len().max(1);
    let last_sweep = (settings.vertebra.sweeps.max(1) - 1) * verts.len() * per_vertebra;
    for (m, v) in anatomy.vertebrae.iter().enumerate() {
        let last = last_sweep + (m + 1) * per_vertebra - 1;
        if let Some(o) = vbv.run.levels.get(last) {
            finals.push(Final {
                name: v.name.clone(),
                outcome: o,
                shot_view: (0..views).collect(),
            });
        }
    }

    // 6. Into the patient reference frame.
    let frames: Vec<Pose<Ct, Vertebra>> = anatomy.vertebrae.iter().map(|v| v.centroid_frame).collect();
    let (objects, device_in_sf) =
        into_patient_frame(sf_from_device[0], &device, &vbv.pose, &frames, &device_per_config)?;
    let metrics = metrics(&finals, views);
    let final_costs = finals
        .iter()
        .map(|f| {
            (
                f.name.clone(),
                f.outcome.stop,
                (0..views).map(|k| view_mean(f, k)).collect(),
            )
        })
        .collect();
    Ok(PipelineOutput {
        device,
        device_init: inits,
        spine_init: c0_from_ct_init,
        device_per_config,
        views: mv.views,
        rigid_spine: rigid.pose,
        vertebrae: vbv.pose,
        result: RegistrationResult {
            request_id: input.request_id,
            objects,
            device_in_sf,
            metrics,
        },
        stage_seconds,
        finals: final_costs,
    })
}

/// The registered vertebrae and the device poses per configuration, in the patient reference
/// frame (the controller's result's `objects` and `device_in_sf`).
pub type InPatientFrame = (
    heapless::Vec<RegisteredObject, MAX_TARGETS>,
    heapless::Vec<RawPose<PatientRef, Device>, MAX_CONFIGS>,
);

/// The registered poses in the patient reference frame, as the paper chains them: with
/// `T^SF_D0` from the tracker and the calibration, `T^SF_C0 = T^SF_D0 · T_{C0←D0}⁻¹`; each
/// vertebra `T^SF_CT,m = T^SF_C0 · T_{C0←CT,m}` with its motion relative to the previous one
/// (at its centroid frame `frames[m]`); each configuration's device `T^SF_Dj = T^SF_C0 · T_{C0←Dj}`.
///
/// # Errors
/// [`PipelineError::Input`] when there are more vertebrae or configurations than a result holds.
pub fn into_patient_frame(
    sf_from_device0: Pose<PatientRef, Device>,
    carm_from_device0: &Pose<Carm, Device>,
    vertebrae: &[Pose<Carm, Ct>],
    frames: &[Pose<Ct, Vertebra>],
    device_per_config: &[Pose<Carm, Device>],
) -> Result<InPatientFrame, PipelineError> {
    let bad = PipelineError::Input;
    let sf_from_c0: Pose<PatientRef, Carm> = sf_from_device0 * carm_from_device0.inverse();
    let mut objects = heapless::Vec::new();
    for (m, (f, pose)) in frames.iter().zip(vertebrae).enumerate() {
        let (mm, rad) = if m == 0 {
            (0.0, 0.0)
        } else {
            // The motion of vertebra m relative to m−1 since the CT, at m's centroid frame.
            let a: Pose<Carm, Vertebra> = *pose * *f;
            let b: Pose<Carm, Vertebra> = vertebrae[m - 1] * *f;
            let (r, t) = se3::magnitude(&(b.inverse() * a));
            (t, r)
        };
        let vertebra = u8::try_from(m).map_err(|_| bad(format!("{m} vertebrae")))?;
        objects
            .push(RegisteredObject {
                vertebra,
                sf_from_ct: (sf_from_c0 * *pose).to_raw(),
                intervertebral_mm: mm,
                intervertebral_rad: rad,
            })
            .map_err(|_| bad(format!("more vertebrae ({}) than a result holds", vertebrae.len())))?;
    }
    let mut device_in_sf = heapless::Vec::new();
    for p in device_per_config {
        device_in_sf.push((sf_from_c0 * *p).to_raw()).map_err(|_| {
            bad(format!(
                "more configurations ({}) than a result holds",
                device_per_config.len()
            ))
        })?;
    }
    Ok((objects, device_in_sf))
}

/// Whether a run's final level met a convergence tolerance (rather than a budget limit).
fn met_tolerance(o: &Outcome) -> bool {
    matches!(
        o.stop,
        StopReason::TolFun | StopReason::TolX | StopReason::NoEffectCoord
    )
}

/// The mean cost of run `f`'s shots in view `k` (NaN when it has none there).
fn view_mean(f: &Final<'_>, k: usize) -> f64 {
    let s: Vec<f64> = f
        .outcome
        .shot_similarity
        .iter()
        .zip(&f.shot_view)
        .filter(|(_, v)| **v == k)
        .map(|(s, _)| *s)
        .collect();
    if s.is_empty() {
        f64::NAN
    } else {
        s.iter().sum::<f64>() / s.len() as f64
    }
}

/// The controller's quality metrics from the final levels: per view the mean over the final
/// runs (the multi-view device, each configuration, each vertebra) of the run's mean cost in
/// that view (a NaN, an empty crop, stays NaN and fails the check); convergence of every run;
/// the largest final population spread (rotations are parameters 0–2, rad; translations 3–5,
/// mm). The rigid spine is only the vertebrae's initial estimate and is not among the final
/// runs.
fn metrics(finals: &[Final<'_>], views: usize) -> RegistrationMetrics {
    let mut view_cost = heapless::Vec::new();
    for k in 0..views {
        let costs: Vec<f64> = finals.iter().map(|f| view_mean(f, k)).collect();
        let n = costs.len();
        let cost = if n == 0 {
            f64::NAN
        } else {
            costs.iter().sum::<f64>() / n as f64
        };
        let _ = view_cost.push(cost);
    }
    let mut converged = !finals.is_empty();
    let mut spread_mm = 0.0f64;
    let mut spread_rad = 0.0f64;
    for o in finals.iter().map(|f| f.outcome) {
        converged &= met_tolerance(o);
        for (i, s) in o.final_population_spread.iter().enumerate() {
            if i % 6 < 3 {
                spread_rad = spread_rad.max(*s);
            } else {
                spread_mm = spread_mm.max(*s);
            }
        }
    }
    RegistrationMetrics {
        view_cost,
        converged,
        spread_mm,
        spread_rad,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn pose<A: foramen_geometry::Frame, B: foramen_geometry::Frame>(t: [f64; 3], r: [f64; 3]) -> Pose<A, B> {
        Pose::from_parts(Vector3::from(t), UnitQuaternion::from_euler_angles(r[0], r[1], r[2]))
    }

    /// With exact registrations the chain gives the true `T^SF_CT,m` and `T^SF_Dj`, and the
    /// intervertebral motion is the one put in.
    #[test]
    fn the_chain_into_the_patient_frame_is_the_papers() {
        let sf_from_c0: Pose<PatientRef, Carm> = pose([-120.0, 40.0, 900.0], [0.3, -0.2, 1.1]);
        let c0_from_d0: Pose<Carm, Device> = pose([5.0, -8.0, 420.0], [2.5, 0.1, -0.4]);
        let sf_from_d0 = sf_from_c0 * c0_from_d0;
        let frames: Vec<Pose<Ct, Vertebra>> = vec![
            pose([10.0, 80.0, -250.0], [0.0, 0.0, 0.1]),
            pose([12.0, 82.0, -280.0], [0.0, 0.05, 0.1]),
        ];
        let sf_from_ct: Pose<PatientRef, Ct> = pose([-600.0, 100.0, 50.0], [1.5, 0.0, 3.0]);
        // Vertebra 1 turned 3° about its centroid's x axis relative to vertebra 0.
        let turn: Pose<Vertebra, Vertebra> = pose([0.0; 3], [3f64.to_radians(), 0.0, 0.0]);
        let moved: Pose<Ct, Ct> = frames[1] * turn * frames[1].inverse();
        let truth = [sf_from_ct, sf_from_ct * moved];
        let registered: Vec<Pose<Carm, Ct>> = truth.iter().map(|t| sf_from_c0.inverse() * *t).collect();
        let dj: Pose<Carm, Device> = c0_from_d0 * pose::<Device, Device>([3.0, 1.0, -2.0], [0.1, 0.0, 0.05]);
        let (objects, devices) =
            into_patient_frame(sf_from_d0, &c0_from_d0, &registered, &frames, &[c0_from_d0, dj]).unwrap();
        for (o, t) in objects.iter().zip(&truth) {
            let (mm, rad) = o.sf_from_ct.validate().unwrap().difference(t);
            assert!(mm < 1e-9 && rad < 1e-12, "{mm} mm {rad} rad");
        }
        assert_eq!(objects[0].intervertebral_mm, 0.0);
        assert!(
            (objects[1].intervertebral_rad - 3f64.to_radians()).abs() < 1e-9,
            "{}",
            objects[1].intervertebral_rad
        );
        assert!(
            objects[1].intervertebral_mm < 1e-9,
            "about the centroid: no translation"
        );
        let (mm, _) = devices[1].validate().unwrap().difference(&(sf_from_c0 * dj));
        assert!(mm < 1e-9);
        let (mm, _) = devices[0].validate().unwrap().difference(&sf_from_d0);
        assert!(mm < 1e-9);
    }
}
