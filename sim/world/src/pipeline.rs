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
//! The steps (paper §II, Fig. 4), through [`foramen_registration::intraop::register`] (the code
//! path of `foramen register`):
//! 1. each image is log-transformed (smoothed-max `I0`);
//! 2. the device's relative poses `T_{D0←Dj}` come from the tracker through the calibration
//!    (`T^SF_Dj = T^SF_DF,j · T^DF_D`);
//! 3. the multi-view device registration (eq. 1 per view, then eq. 2) from the nominal set-up
//!    (`T_{Ck←D0} ≈ V_k^nom · T_{C0←RB}^nom · FK(q_0) · T^F_DF · T^DF_D`) gives `T_{C0←D0}` and
//!    recovers the views `T_{Ck←C0}`;
//! 4. each configuration on its own in every view (the device poses the controller checks
//!    against the tracker);
//! 5. the rigid spine (eq. 3) in every view at once (the views as the device recovered them),
//!    started relative to the registered device from the plan's nominal placement
//!    (`T_{C0←CT} ≈ T_{C0←D0} · (FK(q_0) · T^F_D)⁻¹ · T^RB_CT,nom`), then vertebra-by-vertebra
//!    (eq. 4) in every view, twice;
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
use foramen_registration::intraop::{
    self, ImageKind as IntraopImageKind, IntraopDevice, IntraopImage, IntraopInit, IntraopProblem, IntraopSettings,
    IntraopSpine, SpineInit, SpineObject,
};
use foramen_registration::pipeline::Schedule;
use foramen_registration::preprocess::log_transform;
use foramen_registration::se3;
use foramen_registration::workflows::VertebraSettings;
use foramen_study::anatomy::Anatomy;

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

/// The registration's settings: [`foramen_registration::intraop::register`]'s (the code path
/// of `foramen register`) and the seed.
#[derive(Clone, Debug, PartialEq)]
pub struct PipelineSettings {
    /// Seed of every CMA-ES run.
    pub seed: u64,
    /// The registration's settings.
    pub intraop: IntraopSettings,
}

const DEG: f64 = core::f64::consts::PI / 180.0;

impl PipelineSettings {
    /// The simulated procedure's settings on a 2-core machine (docs/simulation.md): the device
    /// images as acquired (the anatomy in them); per view the standard two levels (λ 12 × 40
    /// coarse, 30 fine generations); a fine multi-view level; each configuration on its own
    /// from a 0.5° / 0.5 mm σ; a coarse rigid spine (4 mm DRR step) in all views at once,
    /// started from the registered device; one fine level per vertebra from a 2° / 2 mm σ, two
    /// passes (the second from 1° / 1 mm). The fine levels stop on a CMA-ES TolX
    /// of 0.25 (original units, as xreg's: 0.25 mm of translation spread; the rotations' is
    /// always met there, and the controller checks the final rotation spread itself).
    #[must_use]
    pub fn fast(seed: u64) -> Self {
        let std = Schedule::standard();
        let mut device = std.clone();
        device.step_mm = 0.5;
        device.levels[0].population = 12;
        device.levels[0].max_iterations = 40;
        device.levels[1].max_iterations = 30;
        let mut device_refine = device.clone();
        device_refine.levels.remove(0);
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
        local.levels[0].max_iterations = 40;
        for s in [&mut device, &mut device_refine, &mut device_check, &mut local] {
            for l in &mut s.levels {
                if l.ds >= 0.25 {
                    l.tol_x = l.tol_x.max(0.25);
                }
            }
        }
        let mut intraop = IntraopSettings::standard();
        intraop.crop_px = 50;
        intraop.device = device;
        // The multi-view device's budget: 60 generations (it stops on its tolerance first on
        // most seeds; seed 7 of the simulated procedure hit 30 with an accurate result).
        device_refine.levels[0].max_iterations = 60;
        intraop.device_refine = device_refine;
        intraop.device_per_config = Some(device_check);
        intraop.rigid_spine = rigid;
        intraop.vertebra = VertebraSettings {
            schedule: local,
            sweeps: 1,
        };
        intraop.subtract_spine = false;
        // The rigid spine in all three views at once, then vertebra-by-vertebra twice (the
        // second from the first's poses, σ halved); no view refinement: the views the device
        // recovers put the vertebrae within 0.1–0.3 mm (projected) of the truth, and refining
        // the side views on the spine moved them off (docs/simulation.md, seeds 4 and 8).
        intraop.rigid_spine_all_views = true;
        intraop.vertebra_again = true;
        intraop.view_refine = None;
        // The side views half from the device, half from the C-arm's reported angles: the
        // device-recovered views' rotation was measured at 0.2–0.5° off (seeds 1–20; 0.19° per
        // axis), the simulated C-arm's repeats to ±0.3° per axis (0.17°), so equal weights
        // (docs/simulation.md, "Where the spine's offsets come from").
        intraop.reported_views_weight = 0.5;
        Self { seed, intraop }
    }

    /// The smallest useful settings (tests): every level at ds 0.125 with a handful of
    /// generations, one vertebra pass, no per-configuration stage.
    #[must_use]
    pub fn tiny(seed: u64) -> Self {
        let mut s = Self::fast(seed);
        let i = &mut s.intraop;
        if let Some(v) = i.view_refine.as_mut() {
            v.levels.truncate(1);
        }
        let view = i.view_refine.as_mut();
        for sch in [
            &mut i.device,
            &mut i.device_refine,
            &mut i.rigid_spine,
            &mut i.vertebra.schedule,
        ]
        .into_iter()
        .chain(view)
        {
            for l in &mut sch.levels {
                l.ds = 0.125;
                l.population = 8;
                l.max_iterations = 12;
            }
        }
        i.device_per_config = None;
        i.vertebra_again = false;
        s
    }

    /// The device's DRR step (mm) of the multi-view refinement.
    #[must_use]
    pub fn device_step_mm(&self) -> f64 {
        self.intraop.device_refine.step_mm
    }
}

/// What [`register`] found, in the reference C-arm frame.
#[derive(Clone, Debug)]
pub struct PipelineOutput {
    /// `T_{C0←D0}`.
    pub device: Pose<Carm, Device>,
    /// The device's initial estimate per view, in that view's source frame (`T_{Ck←D0}`).
    pub device_init: Vec<Pose<Carm, Device>>,
    /// The rigid spine's initial estimate `T_{C0←CT}` (from the registered device).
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
    pub stage_seconds: Vec<(String, f64)>,
    /// Cost evaluations of each stage (CMA-ES and local refiner, every level).
    pub stage_evaluations: Vec<(String, usize)>,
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

fn as_carm(p: &Pose<CarmView, Device>) -> Pose<Carm, Device> {
    Pose::from_isometry(*p.isometry())
}

/// Runs the registration (module docs) through [`intraop::register`], the code path of
/// `foramen register`: the images log-transformed, the device's relative poses from the tracker,
/// its initial estimates from the nominal set-up and the robot's kinematics, the spine's start
/// from the registered device and the plan's nominal placement; then the result into the
/// patient reference frame.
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

    // 1. Images: line integrals.
    let li = |img: &Image, what: String| -> Result<Image, PipelineError> {
        log_transform(img).ok_or_else(|| bad(format!("{what}: no pixel above 1e-6, cannot log-transform")))
    };
    let mut spine_li = Vec::with_capacity(views);
    let mut device_li = Vec::with_capacity(views);
    for (k, v) in input.images.iter().enumerate() {
        spine_li.push(li(&v.spine, format!("view {k} spine image"))?);
        device_li.push(
            v.device
                .iter()
                .enumerate()
                .map(|(j, im)| li(im, format!("view {k} device image {j}")))
                .collect::<Result<Vec<_>, _>>()?,
        );
    }
    let mut images = Vec::new();
    for k in 0..views {
        images.push(IntraopImage {
            image: &spine_li[k],
            geometry: input.geometry,
            kind: IntraopImageKind::Spine,
            view: k,
            config: 0,
        });
        for (j, image) in device_li[k].iter().enumerate() {
            images.push(IntraopImage {
                image,
                geometry: input.geometry,
                kind: IntraopImageKind::Device,
                view: k,
                config: j,
            });
        }
    }

    // 2. Relative configurations from the tracker.
    let sf_from_device: Vec<Pose<PatientRef, Device>> =
        input.marker_in_sf.iter().map(|m| *m * marker_from_device).collect();
    let relative: Vec<Pose<Device, Device>> = sf_from_device
        .iter()
        .map(|p| sf_from_device[0].inverse() * *p)
        .collect();

    // 3. Initial estimates: the device from the nominal set-up through the robot's forward
    // kinematics; the spine relative to it from the plan's nominal placement.
    let kin = Kinematics::new(input.config.dh);
    let rb_from_device0 = kin.forward(&input.joints[0]) * flange_from_marker * marker_from_device;
    let c0_from_device_nominal = input.nominal_carm_from_rb * rb_from_device0;
    let inits: Vec<Pose<Carm, Device>> = input
        .nominal_views
        .iter()
        .map(|v| as_carm(&(*v * c0_from_device_nominal)))
        .collect();
    let d0_from_ct = rb_from_device0.inverse() * rb_from_ct_nominal;
    let anatomy = &assets.anatomy;
    let problem = IntraopProblem {
        images,
        device: Some(IntraopDevice {
            volume: &assets.device_prepared,
            rotation_centre: assets.device.rotation_centre,
        }),
        configs: relative.clone(),
        spine: Some(IntraopSpine {
            vertebrae: anatomy
                .vertebrae
                .iter()
                .zip(anatomy.objects())
                .map(|(v, object)| SpineObject {
                    name: v.name.clone(),
                    object,
                })
                .collect(),
            context: Some(&anatomy.prepared_background),
        }),
        init: IntraopInit {
            device: inits.clone(),
            spine: Some(SpineInit::RelativeToDevice(d0_from_ct)),
            reported_views: input.nominal_views.clone(),
        },
        seed: settings.seed,
    };
    let r =
        intraop::register(&problem, &settings.intraop, &mut |_| {}).map_err(|source| PipelineError::Registration {
            stage: "intra-operative registration",
            source,
        })?;
    let device = r
        .device
        .ok_or_else(|| bad("the registration found no device pose".into()))?;
    let rigid_spine = r
        .rigid_spine
        .ok_or_else(|| bad("the registration found no spine pose".into()))?;
    let vertebrae: Vec<Pose<Carm, Ct>> = r.vertebrae.iter().map(|(_, p)| *p).collect();
    if vertebrae.len() != anatomy.vertebrae.len() || r.device_per_config.len() != configs {
        return Err(bad(format!(
            "the registration returned {} vertebrae and {} configurations for {} and {configs}",
            vertebrae.len(),
            r.device_per_config.len(),
            anatomy.vertebrae.len()
        )));
    }

    // The final runs: the multi-view device (every view and configuration), each
    // configuration on its own (one shot per view), each vertebra (one shot per view, the
    // reference view first as the images above are ordered).
    let mut finals: Vec<Final<'_>> = Vec::new();
    // The last stage of each name (with the view refinement, the device and vertebra stages
    // run again in the refined views).
    let last_of = |name: &str| r.stages.iter().rposition(|s| s.stage == name);
    let wanted = [
        "joint_device",
        "multi_view_device",
        "device_per_config",
        "vertebra_by_vertebra",
    ];
    let mut order: Vec<usize> = wanted.iter().filter_map(|n| last_of(n)).collect();
    order.sort_unstable();
    for st in order.iter().map(|&i| &r.stages[i]) {
        match st.stage.as_str() {
            "multi_view_device" | "joint_device" => {
                if let Some(o) = st.levels.last() {
                    finals.push(Final {
                        name: "multi-view device".into(),
                        outcome: o,
                        shot_view: (0..views).flat_map(|k| std::iter::repeat_n(k, configs)).collect(),
                    });
                }
            }
            "device_per_config" => {
                let per = st.levels.len() / configs.max(1);
                for j in 0..configs {
                    if let Some(o) = st.levels.get((j + 1) * per.max(1) - 1) {
                        finals.push(Final {
                            name: format!("device configuration {j}"),
                            outcome: o,
                            shot_view: (0..views).collect(),
                        });
                    }
                }
            }
            "vertebra_by_vertebra" => {
                let n = anatomy.vertebrae.len();
                let per = settings.intraop.vertebra.schedule.levels.len().max(1);
                let last_sweep = st.levels.len().saturating_sub(n * per);
                for (m, v) in anatomy.vertebrae.iter().enumerate() {
                    if let Some(o) = st.levels.get(last_sweep + (m + 1) * per - 1) {
                        finals.push(Final {
                            name: v.name.clone(),
                            outcome: o,
                            shot_view: (0..views).collect(),
                        });
                    }
                }
            }
            _ => {}
        }
    }

    // 4. Into the patient reference frame.
    let frames: Vec<Pose<Ct, Vertebra>> = anatomy.vertebrae.iter().map(|v| v.centroid_frame).collect();
    let (objects, device_in_sf) =
        into_patient_frame(sf_from_device[0], &device, &vertebrae, &frames, &r.device_per_config)?;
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
        spine_init: device * d0_from_ct,
        device_per_config: r.device_per_config.clone(),
        views: r.views.clone(),
        rigid_spine,
        vertebrae,
        result: RegistrationResult {
            request_id: input.request_id,
            objects,
            device_in_sf,
            metrics,
        },
        stage_seconds: r.stages.iter().map(|s| (s.stage.clone(), s.seconds)).collect(),
        stage_evaluations: r.stages.iter().map(|s| (s.stage.clone(), s.evaluations)).collect(),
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

    /// H1's intervertebral limits sit above what the simulated OR's spine deformation (the
    /// paper's ±5° per axis per vertebra, [`crate::OrSettings::deform_deg`]) puts between
    /// neighbours, so an exact registration is never rejected by them: over 2000 drawn spines
    /// of five vertebrae 30 mm apart the worst neighbour motion, measured as the pipeline
    /// measures it, stays 2° (the registration's error) below the limit. The old 12° limit
    /// rejected a few percent of exact registrations.
    #[test]
    fn the_intervertebral_limits_pass_every_simulated_spine_deformation() {
        use foramen_imaging::xray::{SpineDeformation, random_spine_deformation};
        use rand::SeedableRng;
        let deg = crate::OrSettings::new(1).deform_deg;
        assert!(deg >= 5.0, "the paper's deformation is ±5°, the OR's {deg}°");
        let limits = foramen_controller::config::RegistrationChecks::default();
        let frames: Vec<Pose<Ct, Vertebra>> = (0..5)
            .map(|m| pose([0.0, 80.0, -250.0 - 30.0 * f64::from(m)], [0.0, 0.0, 0.0]))
            .collect();
        let bounds = SpineDeformation {
            max_rotation_deg: [deg; 3],
            max_translation_mm: [0.0; 3],
        };
        let c0_from_d0: Pose<Carm, Device> = pose([0.0, 0.0, 420.0], [0.0, 0.0, 0.0]);
        let sf_from_c0: Pose<PatientRef, Carm> = pose([0.0, 0.0, 900.0], [0.0, 0.0, 0.0]);
        let (mut worst_rad, mut worst_mm, mut above_12) = (0.0f64, 0.0f64, 0usize);
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..2000 {
            let d = random_spine_deformation(&frames, &bounds, &mut rng).unwrap();
            let registered: Vec<Pose<Carm, Ct>> = d
                .iter()
                .map(|v| sf_from_c0.inverse() * pose::<PatientRef, Ct>([0.0; 3], [0.0; 3]) * v.moved_from_original)
                .collect();
            let (objects, _) =
                into_patient_frame(sf_from_c0 * c0_from_d0, &c0_from_d0, &registered, &frames, &[]).unwrap();
            let rad = objects.iter().map(|o| o.intervertebral_rad).fold(0.0, f64::max);
            worst_rad = worst_rad.max(rad);
            worst_mm = worst_mm.max(objects.iter().map(|o| o.intervertebral_mm).fold(0.0, f64::max));
            above_12 += usize::from(rad > 12f64.to_radians());
        }
        eprintln!(
            "worst neighbour motion {:.2}° / {worst_mm:.2} mm, {above_12} of 2000 spines above 12°",
            worst_rad.to_degrees()
        );
        assert!(
            worst_rad + 2f64.to_radians() <= limits.max_intervertebral_rad,
            "worst {:.2}° vs limit {:.2}°",
            worst_rad.to_degrees(),
            limits.max_intervertebral_rad.to_degrees()
        );
        assert!(worst_mm + 1.0 <= limits.max_intervertebral_mm, "worst {worst_mm:.2} mm");
        assert!(above_12 > 20, "{above_12} of 2000 above 12°");
    }
}
