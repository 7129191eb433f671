//! The simulated operating room around the real registration pipeline
//! ([`RegistrationSource::Pipeline`]): the example CT placed on the table with a placement error
//! and the study's spine deformation, the shipped plan, a C-arm with set-up and repeatability
//! errors ([`crate::carm`]), X-ray images rendered of the true anatomy and the injector at its
//! true pose with seeded Poisson noise, and the pipeline ([`crate::pipeline`]) run on what a real
//! system would have. Ground truth stays here: it renders the images and scores the result
//! ([`RegistrationReport`]), never reaches [`PipelineInput`].

use std::sync::Arc;
use std::time::Instant;

use foramen_controller::Controller;
use foramen_controller::config::Plan;
use foramen_controller::event::{ImageKind, RegistrationResult};
use foramen_controller::kinematics::{DhParams, Kinematics};
use foramen_geometry::{Carm, Ct, Device, DeviceMarker, Flange, PatientRef, Point, Pose, RobotBase, Vertebra, Voxel};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, render_batch};
use foramen_imaging::image::Image;
use foramen_imaging::xray::{SpineDeformation, XrayOutput, XraySettings, expose, random_spine_deformation};
use foramen_registration::se3;
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

use super::{Pending, RegistrationSource, Scenario, SimDevices};
use crate::carm::{CarmPoses, CarmSettings};
use crate::pipeline::{PipelineAssets, PipelineError, PipelineInput, PipelineSettings, ViewImages, register};

const DEG: f64 = core::f64::consts::PI / 180.0;
const S: u64 = 1_000_000_000;

/// The simulated OR's settings for [`RegistrationSource::Pipeline`].
#[derive(Clone, Debug, PartialEq)]
pub struct OrSettings {
    /// The C-arm.
    pub carm: CarmSettings,
    /// Patient placement error against the plan's nominal `T^RB_CT`: translation uniform in
    /// ±this per axis (mm)…
    pub placement_mm: f64,
    /// …rotation uniform in ±this per axis about the spine centre (deg).
    pub placement_deg: f64,
    /// The study's spine deformation: each vertebra rotated about its centroid, uniform in
    /// ±this per axis (deg; paper 5; 0 for a rigid spine).
    pub deform_deg: f64,
    /// Height of the injection device's centre above the spine centre at the taught
    /// configurations (mm, towards the detector; 130 by default: the lever between the device
    /// and the spine scales the side views' angle errors into the spine's depth, and 130 mm
    /// still leaves the device's grid about 18 mm above the plan's highest skin entry).
    pub device_height_mm: f64,
    /// The registration's settings.
    pub registration: PipelineSettings,
    /// Simulated time from the request to the result's arrival (ns). The result is computed in
    /// wall time when requested and delivered after this, so the procedure's inputs do not
    /// depend on the machine's speed.
    pub latency_ns: u64,
}

impl OrSettings {
    /// The default simulated OR with the fast registration settings ([`PipelineSettings::fast`]),
    /// seeded by `seed`: placement ±5 mm / ±2°, deformation ±5°, device 160 mm above the spine,
    /// result after 15 s (the paper's registration-time target).
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self {
            carm: CarmSettings::default(),
            placement_mm: 5.0,
            placement_deg: 2.0,
            deform_deg: 5.0,
            device_height_mm: 130.0,
            registration: PipelineSettings::fast(seed),
            latency_ns: 15 * S,
        }
    }
}

/// One object's registration error against the truth (mm, deg).
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectError {
    /// Which object.
    pub name: String,
    /// Translation error of its reference frame (mm).
    pub mm: f64,
    /// Rotation error (deg).
    pub deg: f64,
}

/// The registration measured against ground truth (in the world; never fed back).
#[derive(Clone, Debug, PartialEq)]
pub struct RegistrationReport {
    /// The request answered.
    pub request_id: u32,
    /// Each vertebra's `T^SF_CT` at its centroid frame (`δ = G⁻¹·E`).
    pub vertebrae: Vec<ObjectError>,
    /// Each vertebra's `T_{C0←CT,m}` in the reference view at its centroid frame (the
    /// registration's own frame, before the chain through the device and the tracker).
    pub vertebrae_in_carm: Vec<ObjectError>,
    /// The device `T_{C0←D0}` at its rotation centre, then `T^SF_Dj` per configuration.
    pub device: Vec<ObjectError>,
    /// Each recovered view `T_{Ck←C0}` (translation at the spine centre).
    pub views: Vec<ObjectError>,
    /// Each vertebra's position error relative to the device's, in the reference view `C0`
    /// (centroid against the device's rotation centre): what survives the chain through the
    /// device into the patient frame. Depth is along `C0`'s central ray, where the side views'
    /// angles act.
    pub relative_to_device: Vec<RelativeOffset>,
    /// The initial estimates' errors: the device per view (at its rotation centre), then the
    /// rigid spine (at each vertebra's centroid frame, the worst).
    pub init: Vec<ObjectError>,
    /// What the controller was sent.
    pub result: Option<RegistrationResult>,
    /// Why there was no result.
    pub error: Option<String>,
}

/// An object's position error relative to another's, split along the reference view's central
/// ray (mm).
#[derive(Clone, Debug, PartialEq)]
pub struct RelativeOffset {
    /// Which object.
    pub name: String,
    /// Across the ray (the image plane's two axes, their norm).
    pub in_plane_mm: f64,
    /// Along the ray (`C0`'s z, towards the detector positive).
    pub depth_mm: f64,
}

/// What the C-arm delivered so far in this acquisition.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Observations {
    /// Per view: the spine image.
    pub spine: Vec<Option<Image>>,
    /// Per view and configuration: the device image.
    pub device: Vec<Vec<Option<Image>>>,
    /// The joint readings at each configuration's image in view 0.
    pub joints: Vec<Option<[f64; 6]>>,
}

/// The simulated OR's state (truth, the C-arm, what was observed).
pub struct OperatingRoom {
    assets: Arc<PipelineAssets>,
    settings: OrSettings,
    poses: CarmPoses,
    /// `D_m`: each vertebra's deformation, pre-operative CT → deformed CT coordinates.
    deformation: Vec<Pose<Ct, Ct>>,
    true_rb_from_ct: Pose<RobotBase, Ct>,
    view: usize,
    anatomy_li: Vec<Option<(Vector3<f64>, Image)>>,
    /// The images and readings of the current acquisition.
    pub observations: Observations,
    noise_seed: u64,
    /// The last registration, scored.
    pub report: Option<RegistrationReport>,
    /// Wall time of the last registration (s; not part of any outcome).
    pub wall_s: f64,
    /// Wall time of each of its stages (s).
    pub stage_seconds: Vec<(String, f64)>,
    /// Cost evaluations of each of its stages.
    pub stage_evaluations: Vec<(String, usize)>,
    /// Its final runs: name, stop reason, mean cost per view.
    pub finals: Vec<(String, foramen_registration::cmaes::StopReason, Vec<f64>)>,
    /// The last registration's full output (for the report's overlays; never fed back).
    pub output: Option<crate::pipeline::PipelineOutput>,
}

impl OperatingRoom {
    /// The OR's settings.
    #[must_use]
    pub fn settings(&self) -> &OrSettings {
        &self.settings
    }

    /// The CT, its vertebrae and the device model the OR renders.
    #[must_use]
    pub fn assets(&self) -> &PipelineAssets {
        &self.assets
    }
}

fn uniform(rng: &mut StdRng, max: f64) -> f64 {
    (2.0 * rng.random::<f64>() - 1.0) * max
}

fn error_of<F: foramen_geometry::Frame, G: foramen_geometry::Frame>(
    name: String,
    truth: &Pose<F, G>,
    est: &Pose<F, G>,
) -> ObjectError {
    let d: Pose<G, G> = truth.inverse() * *est;
    let (r, t) = se3::magnitude(&d);
    ObjectError {
        name,
        mm: t,
        deg: r / DEG,
    }
}

impl Scenario {
    /// A procedure in the simulated OR with the real registration pipeline: the plan `plan`
    /// (made on the CT of `assets`; its vertebra indices follow the anatomy's order), the
    /// patient placed at the plan's nominal `T^RB_CT` off by the placement error, the C-arm set
    /// up over the spine, and acquisition configurations taught with the device above the spine
    /// (so that it stays in the field of every view). `cfg.registration` is set to
    /// [`RegistrationSource::Pipeline`].
    ///
    /// # Errors
    /// [`PipelineError::Input`] when the settings are out of range, the plan names a vertebra
    /// the anatomy lacks, or a taught configuration is unreachable.
    pub fn with_pipeline(
        mut cfg: super::ScenarioConfig,
        plan: Plan,
        assets: Arc<PipelineAssets>,
        settings: OrSettings,
    ) -> Result<Self, PipelineError> {
        let bad = PipelineError::Input;
        settings.carm.validate().map_err(bad)?;
        for (what, v) in [
            ("placement_mm", settings.placement_mm),
            ("placement_deg", settings.placement_deg),
            ("deform_deg", settings.deform_deg),
            ("device_height_mm", settings.device_height_mm),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(bad(format!("OR setting {what} = {v}: must be finite and non-negative")));
            }
        }
        let n_vert = assets.anatomy.vertebrae.len();
        if let Some(t) = plan.targets.iter().find(|t| usize::from(t.vertebra) >= n_vert) {
            return Err(bad(format!(
                "plan target {:?} is on vertebra {}, but the anatomy has {n_vert}",
                t.label.as_str(),
                t.vertebra
            )));
        }
        cfg.registration = RegistrationSource::Pipeline;
        let seed = cfg.seed;
        let mut s = Self::new(cfg);
        // The OR's own random numbers, so that the rest of the world draws as before.
        let mut rng = StdRng::seed_from_u64(seed ^ 0x0F0E_5A11_C0A2_77ED);
        let nominal_rb_from_ct = plan
            .nominal_rb_from_ct
            .validate()
            .map_err(|e| bad(format!("plan nominal_rb_from_ct: {e}")))?;
        let centre_ct = {
            let mut c = Vector3::zeros();
            for v in &assets.anatomy.vertebrae {
                c += v.centroid_frame.translation();
            }
            Point::<Ct>::from(nalgebra::Point3::from(c / n_vert.max(1) as f64))
        };
        // Placement error about the spine centre.
        let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), uniform(&mut rng, settings.placement_deg * DEG))
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), uniform(&mut rng, settings.placement_deg * DEG))
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), uniform(&mut rng, settings.placement_deg * DEG));
        let t = Vector3::new(
            uniform(&mut rng, settings.placement_mm),
            uniform(&mut rng, settings.placement_mm),
            uniform(&mut rng, settings.placement_mm),
        );
        let c = centre_ct.coords.coords;
        let placement: Pose<Ct, Ct> = Pose::from_parts(c - r * c + t, r);
        let true_rb_from_ct = nominal_rb_from_ct * placement;
        s.dev.sf_from_ct = s.dev.rb_from_sf.inverse() * true_rb_from_ct;
        let frames: Vec<Pose<Ct, Vertebra>> = assets.anatomy.vertebrae.iter().map(|v| v.centroid_frame).collect();
        let bounds = SpineDeformation {
            max_rotation_deg: [settings.deform_deg; 3],
            max_translation_mm: [0.0; 3],
        };
        let deformation = random_spine_deformation(&frames, &bounds, &mut rng)
            .map_err(|e| bad(format!("spine deformation: {e}")))?
            .iter()
            .map(|m| m.moved_from_original)
            .collect();

        // The C-arm: nominally AP over the plan's spine centre (the isocentre above it).
        let centre_rb = nominal_rb_from_ct * centre_ct;
        let ap = foramen_study::trial::ap_rotation() * nominal_rb_from_ct.rotation().inverse();
        let up = nominal_rb_from_ct.rotation() * Vector3::y(); // CT +y (posterior) in RB
        let iso_rb = centre_rb.coords.coords + up * settings.carm.iso_above_spine_mm;
        let iso_c = Vector3::new(0.0, 0.0, settings.carm.source_to_iso_mm);
        let nominal_carm_from_rb: Pose<Carm, RobotBase> = Pose::from_parts(iso_c - ap * iso_rb, ap);
        let views = usize::from(s.controller.config().acquisition.views);
        let poses = CarmPoses::draw(&settings.carm, nominal_carm_from_rb, views, &mut rng);

        // Taught configurations: the device centre above the spine centre, the tube leaning
        // 35° ± 8° along the patient's long axis (seen obliquely in every orbital view, never
        // end-on), a little left–right tilt and sideways offset between them.
        let mut config = s.controller.config().clone();
        let nominal_kin = Kinematics::new(DhParams::nominal(config.robot));
        let limits = config.joint_limits.with_margin(config.guards.joint_margin_rad);
        let h = core::f64::consts::FRAC_PI_2;
        let seed_q = [0.0, -h, h, -h, -h, 0.0];
        let n_configs = config.acquisition.configs.len().max(1);
        // The device must stay clear of the patient: the highest skin entry of the plan (at the
        // nominal placement) and the device grid's corners, both as heights along `up` from the
        // spine centre.
        let height = |p: Vector3<f64>| (p - centre_rb.coords.coords).dot(&up);
        let skin = plan
            .targets
            .iter()
            .map(|t| height((nominal_rb_from_ct * t.line.entry).coords.coords))
            .fold(f64::NEG_INFINITY, f64::max);
        let grid = &assets.device.volume;
        let e = grid.extent_mm();
        let corners: Vec<Point<Device>> = (0..8u8)
            .map(|c| {
                let at = |bit: u8, a: usize| if c & bit == 0 { 0.0 } else { e[a] };
                grid.frame_from_voxel * Point::<Voxel>::new(at(1, 0), at(2, 1), at(4, 2))
            })
            .collect();
        let mut configs = heapless::Vec::new();
        for j in 0..n_configs {
            let (dx, lean, tilt) = match j % 3 {
                0 => (0.0, 35.0, 0.0),
                1 => (25.0, 43.0, 8.0),
                _ => (-25.0, 27.0, -8.0),
            };
            let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), lean * DEG)
                * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), tilt * DEG)
                * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::PI);
            let centre = centre_rb.coords.coords + up * settings.device_height_mm + Vector3::new(dx, 0.0, 0.0);
            let rb_from_device: Pose<RobotBase, Device> = Pose::from_parts(centre, r);
            let lowest = corners
                .iter()
                .map(|p| height((rb_from_device * *p).coords.coords))
                .fold(f64::INFINITY, f64::min);
            if lowest <= skin {
                return Err(bad(format!(
                    "OR setting device_height_mm = {}: taught configuration {j} puts the device's \
                     lowest point {lowest:.1} mm above the spine centre, not above the plan's \
                     highest skin entry ({skin:.1} mm)",
                    settings.device_height_mm
                )));
            }
            let flange = rb_from_device * s.dev.true_flange_from_device().inverse();
            let q = nominal_kin
                .inverse(&flange, &seed_q, &limits, 300, 1e-6, 1e-8)
                .ok_or_else(|| bad(format!("taught acquisition configuration {j} is unreachable")))?;
            let _ = configs.push(q);
        }
        config.acquisition.configs = configs;
        s.dev.q = config.acquisition.configs[0];
        s.controller = Controller::new(config);
        s.plan = plan;
        s.aim_around_the_bend();
        s.dev.or = Some(Box::new(OperatingRoom {
            assets,
            settings,
            poses,
            deformation,
            true_rb_from_ct,
            view: 0,
            anatomy_li: vec![None; views],
            observations: Observations::default(),
            noise_seed: rng.random(),
            report: None,
            wall_s: 0.0,
            stage_seconds: Vec::new(),
            stage_evaluations: Vec::new(),
            finals: Vec::new(),
            output: None,
        }));
        Ok(s)
    }

    /// `T^SF_CT` of target `t`'s vertebra at `at_ns` (truth: the placement, the breathing and,
    /// in the simulated OR, the vertebra's deformation).
    pub(super) fn true_sf_from_ct_of(&self, t: usize, at_ns: u64) -> Pose<PatientRef, Ct> {
        self.vertebra_on(t, self.dev.sf_from_ct_at(at_ns))
    }

    /// `T^SF_CT` of target `t`'s vertebra on the still anatomy (its mean position).
    pub(super) fn true_mean_sf_from_ct_of(&self, t: usize) -> Pose<PatientRef, Ct> {
        self.vertebra_on(t, self.dev.sf_from_ct)
    }

    fn vertebra_on(&self, t: usize, sf_from_ct: Pose<PatientRef, Ct>) -> Pose<PatientRef, Ct> {
        match &self.dev.or {
            Some(or) => {
                let m = usize::from(self.plan.targets[t].vertebra);
                sf_from_ct * or.deformation.get(m).copied().unwrap_or_else(Pose::identity)
            }
            None => sf_from_ct,
        }
    }

    /// The simulated OR's state, when the scenario runs the pipeline.
    #[must_use]
    pub fn operating_room(&self) -> Option<&OperatingRoom> {
        self.dev.or.as_deref()
    }

    /// The simulated OR's state, to alter (tests).
    pub fn operating_room_mut(&mut self) -> Option<&mut OperatingRoom> {
        self.dev.or.as_deref_mut()
    }
}

impl SimDevices {
    /// The true `T^Flange_D` (the world's own chain, [`crate::true_chain`]; the controller may
    /// hold a calibrated estimate of it, which the world never uses for physics).
    pub(crate) fn true_flange_from_device(&self) -> Pose<Flange, Device> {
        self.flange_from_marker * self.marker_from_device
    }

    /// The C-arm moved to view `view` (the operator positions it).
    pub(super) fn or_position(&mut self, view: u8) {
        if let Some(or) = self.or.as_mut() {
            or.view = usize::from(view);
            if usize::from(view) == 0 {
                or.observations = Observations::default();
            }
        }
    }

    /// The C-arm takes an image in its current (true) pose at `now`: the anatomy where the
    /// breathing has it then, and the injector at the robot's true pose for a device image.
    /// Records it with the joint readings, and returns it with the detector's geometry.
    pub(super) fn or_acquire(&mut self, now: u64, image_id: u32, kind: ImageKind) -> Option<(Image, CarmGeometry)> {
        let q = self.q;
        let breathing: Pose<Ct, Ct> = self.breathing.pose(now);
        let breath = breathing.translation();
        let flange_from_device = self.true_flange_from_device();
        let rb_from_flange = self.true_kin.forward(&q);
        let or = self.or.as_mut()?;
        let k = or.view;
        let g = or.settings.carm.detector();
        let view = or
            .poses
            .true_views
            .get(k)
            .copied()
            .unwrap_or_else(Pose::identity_between);
        // The anatomy where the breathing has it at the exposure.
        let carm_from_ct = or.poses.true_carm_from_rb * or.true_rb_from_ct * breathing;
        if or.anatomy_li.len() <= k {
            or.anatomy_li.resize(k + 1, None);
        }
        // The view's anatomy is rendered once while it stays put (a still patient), again for
        // every image of a breathing one.
        if or.anatomy_li[k].as_ref().is_none_or(|(at, _)| *at != breath) {
            let a = &or.assets.anatomy;
            let mut objects = vec![DrrObject::prepared(&a.prepared_background, carm_from_ct).in_view(&view)];
            for (v, d) in a.prepared.iter().zip(&or.deformation) {
                objects.push(DrrObject::prepared(v, carm_from_ct * *d).in_view(&view));
            }
            let req = [DrrRequest {
                geometry: &g,
                objects: &objects,
            }];
            or.anatomy_li[k] = render_batch(&req, &DrrSettings::default()).pop().map(|li| (breath, li));
        }
        let mut li = or.anatomy_li[k].as_ref()?.1.clone();
        if let ImageKind::Device { .. } = kind {
            let carm_from_device: Pose<Carm, Device> = or.poses.true_carm_from_rb * rb_from_flange * flange_from_device;
            let objects = [DrrObject::prepared(&or.assets.device_prepared, carm_from_device).in_view(&view)];
            let req = [DrrRequest {
                geometry: &g,
                objects: &objects,
            }];
            let step = 0.5 * or.settings.registration.device_step_mm();
            if let Some(d) = render_batch(&req, &DrrSettings { step_mm: step }).pop() {
                for (a, b) in li.pixels.iter_mut().zip(&d.pixels) {
                    *a += *b;
                }
            }
        }
        let scale = or.settings.carm.detector_scale;
        let xs = XraySettings {
            photons_per_pixel: or.settings.carm.photons_per_pixel / (scale * scale),
            seed: or.noise_seed.wrapping_add(u64::from(image_id)),
            noise: true,
            blur_sigma_px: None,
            output: XrayOutput::Counts,
        };
        // The settings were validated with the OR's; an exposure error leaves the image out,
        // and the registration then reports the missing image.
        let img = expose(&li, &xs).ok()?;
        let delivered = img.clone();
        let obs = &mut or.observations;
        if obs.spine.len() <= k {
            obs.spine.resize(k + 1, None);
            obs.device.resize(k + 1, Vec::new());
        }
        match kind {
            ImageKind::Spine => obs.spine[k] = Some(img),
            ImageKind::Device { config } => {
                let j = usize::from(config);
                if obs.device[k].len() <= j {
                    obs.device[k].resize(j + 1, None);
                }
                obs.device[k][j] = Some(img);
                if k == 0 {
                    if obs.joints.len() <= j {
                        obs.joints.resize(j + 1, None);
                    }
                    obs.joints[j] = Some(q);
                }
            }
        }
        Some((delivered, g))
    }
}

impl SimDevices {
    /// Keeps the pixels of an image as they were delivered (over the wire) in place of the
    /// ones the simulated C-arm recorded when it took it: the registration then works on
    /// what the receiver read, as a real runtime's does. An image without pixels, or with a
    /// view or configuration the acquisition did not record, changes nothing.
    pub(crate) fn store_delivered(&mut self, img: &foramen_drivers::XrayImage) {
        let (Some(or), Some(pixels)) = (self.or.as_mut(), img.pixels.as_ref()) else {
            return;
        };
        let k = usize::from(img.arrived.view);
        let obs = &mut or.observations;
        let slot = match img.arrived.kind {
            ImageKind::Spine => obs.spine.get_mut(k),
            ImageKind::Device { config } => obs.device.get_mut(k).and_then(|v| v.get_mut(usize::from(config))),
        };
        if let Some(slot) = slot
            && slot.is_some()
        {
            *slot = Some(pixels.clone());
        }
    }
}

impl Scenario {
    /// The registration's input for `request_id`: the observations, the nominal C-arm set-up,
    /// the controller's measurements and configuration, the plan. Nothing else of the world.
    ///
    /// # Errors
    /// [`PipelineError::Input`] naming a missing image or reading, or a bad pose.
    pub fn pipeline_input(
        &self,
        request_id: u32,
        marker_in_sf: &[foramen_geometry::RawPose<PatientRef, DeviceMarker>],
    ) -> Result<PipelineInput, PipelineError> {
        let bad = PipelineError::Input;
        let or = self
            .dev
            .or
            .as_ref()
            .ok_or_else(|| bad("no simulated C-arm in this scenario".into()))?;
        let config = self.controller.config().clone();
        let views = usize::from(config.acquisition.views);
        let n = config.acquisition.configs.len();
        let obs = &or.observations;
        let mut images = Vec::with_capacity(views);
        for k in 0..views {
            let spine = obs
                .spine
                .get(k)
                .cloned()
                .flatten()
                .ok_or_else(|| bad(format!("no spine image in view {k}")))?;
            let device = (0..n)
                .map(|j| {
                    obs.device
                        .get(k)
                        .and_then(|v| v.get(j))
                        .cloned()
                        .flatten()
                        .ok_or_else(|| bad(format!("no device image for configuration {j} in view {k}")))
                })
                .collect::<Result<Vec<_>, _>>()?;
            images.push(ViewImages { spine, device });
        }
        let joints = (0..n)
            .map(|j| {
                obs.joints
                    .get(j)
                    .copied()
                    .flatten()
                    .ok_or_else(|| bad(format!("no joint reading for configuration {j}")))
            })
            .collect::<Result<Vec<_>, _>>()?;
        let marker_in_sf = marker_in_sf
            .iter()
            .enumerate()
            .map(|(j, m)| m.validate().map_err(|e| bad(format!("marker pose {j}: {e}"))))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(PipelineInput {
            request_id,
            geometry: or.settings.carm.detector(),
            images,
            nominal_carm_from_rb: or.poses.nominal_carm_from_rb,
            nominal_views: or.poses.nominal_views.clone(),
            joints,
            marker_in_sf,
            config,
            plan: self.plan.clone(),
        })
    }

    /// Runs the pipeline for a registration request, scores it against the truth, and
    /// schedules the result (if any) `latency_ns` later.
    pub(super) fn or_register(
        &mut self,
        now: u64,
        request_id: u32,
        marker_in_sf: &[foramen_geometry::RawPose<PatientRef, DeviceMarker>],
    ) {
        let wall = Instant::now();
        let outcome = self.pipeline_input(request_id, marker_in_sf).and_then(|input| {
            let or = self
                .dev
                .or
                .as_ref()
                .ok_or_else(|| PipelineError::Input("no simulated C-arm".into()))?;
            register(&input, &or.assets, &or.settings.registration)
        });
        let wall_s = wall.elapsed().as_secs_f64();
        let mut stages = Vec::new();
        let mut evaluations = Vec::new();
        let mut finals = Vec::new();
        let mut output = None;
        let report = match outcome {
            Ok(out) => {
                let r = self.score(request_id, &out);
                stages.clone_from(&out.stage_seconds);
                evaluations.clone_from(&out.stage_evaluations);
                finals.clone_from(&out.finals);
                if let Some(or) = self.dev.or.as_ref() {
                    self.pending.push((
                        now + or.settings.latency_ns,
                        Pending::Registration(Box::new(out.result.clone())),
                    ));
                }
                output = Some(out);
                r
            }
            Err(e) => RegistrationReport {
                request_id,
                vertebrae: Vec::new(),
                vertebrae_in_carm: Vec::new(),
                relative_to_device: Vec::new(),
                device: Vec::new(),
                views: Vec::new(),
                init: Vec::new(),
                result: None,
                error: Some(e.to_string()),
            },
        };
        if let Some(or) = self.dev.or.as_mut() {
            or.report = Some(report);
            or.wall_s = wall_s;
            or.stage_seconds = stages;
            or.stage_evaluations = evaluations;
            or.finals = finals;
            or.output = output;
        }
    }

    /// The pipeline's output against ground truth: the anatomy's still (mean) pose, about which
    /// the breathing moved it while the images were taken.
    fn score(&self, request_id: u32, out: &crate::pipeline::PipelineOutput) -> RegistrationReport {
        let Some(or) = self.dev.or.as_ref() else {
            return RegistrationReport {
                request_id,
                vertebrae: Vec::new(),
                vertebrae_in_carm: Vec::new(),
                relative_to_device: Vec::new(),
                device: Vec::new(),
                views: Vec::new(),
                init: Vec::new(),
                result: Some(out.result.clone()),
                error: None,
            };
        };
        let a = &or.assets.anatomy;
        let vertebrae = a
            .vertebrae
            .iter()
            .zip(&or.deformation)
            .zip(&out.result.objects)
            .map(|((v, d), o)| {
                let truth: Pose<PatientRef, Vertebra> = self.dev.sf_from_ct * *d * v.centroid_frame;
                let est = o
                    .sf_from_ct
                    .validate()
                    .map_or(truth, |p: Pose<PatientRef, Ct>| p * v.centroid_frame);
                error_of(v.name.clone(), &truth, &est)
            })
            .collect();
        let flange_from_device = self.dev.true_flange_from_device();
        let pivot = or.assets.device.rotation_centre.coords.coords;
        let at_pivot = |p: Pose<Carm, Device>| -> Pose<Carm, Device> {
            p * Pose::<Device, Device>::from_parts(pivot, UnitQuaternion::identity())
        };
        let configs = self.controller.config().acquisition.configs.clone();
        let mut device = Vec::new();
        let mut init = Vec::new();
        let mut device_offset = None;
        if let Some(q0) = or.observations.joints.first().copied().flatten() {
            let truth = or.poses.true_carm_from_rb * self.dev.true_kin.forward(&q0) * flange_from_device;
            device.push(error_of("device C0←D0".into(), &at_pivot(truth), &at_pivot(out.device)));
            device_offset = Some(at_pivot(out.device).translation() - at_pivot(truth).translation());
            for (k, (v, est)) in or.poses.true_views.iter().zip(&out.device_init).enumerate() {
                let t: Pose<Carm, Device> = Pose::from_isometry(*(*v * truth).isometry());
                init.push(error_of(format!("device init view {k}"), &at_pivot(t), &at_pivot(*est)));
            }
        }
        let carm_from_ct = or.poses.true_carm_from_rb * or.true_rb_from_ct;
        let worst = a
            .vertebrae
            .iter()
            .zip(&or.deformation)
            .map(|(v, d)| {
                let truth: Pose<Carm, Vertebra> = carm_from_ct * *d * v.centroid_frame;
                error_of("spine init".into(), &truth, &(out.spine_init * v.centroid_frame))
            })
            .max_by(|x, y| x.mm.total_cmp(&y.mm));
        init.extend(worst);
        let vertebrae_in_carm = a
            .vertebrae
            .iter()
            .zip(&or.deformation)
            .zip(&out.vertebrae)
            .map(|((v, d), est)| {
                let truth: Pose<Carm, Vertebra> = carm_from_ct * *d * v.centroid_frame;
                error_of(format!("{} in C0", v.name), &truth, &(*est * v.centroid_frame))
            })
            .collect();
        let relative_to_device = device_offset.map_or_else(Vec::new, |dev| {
            a.vertebrae
                .iter()
                .zip(&or.deformation)
                .zip(&out.vertebrae)
                .map(|((v, d), est)| {
                    let truth: Pose<Carm, Vertebra> = carm_from_ct * *d * v.centroid_frame;
                    let r = (*est * v.centroid_frame).translation() - truth.translation() - dev;
                    RelativeOffset {
                        name: v.name.clone(),
                        in_plane_mm: r.x.hypot(r.y),
                        depth_mm: r.z,
                    }
                })
                .collect()
        });
        for (j, (q, reg)) in configs.iter().zip(&out.result.device_in_sf).enumerate() {
            let truth: Pose<PatientRef, Device> =
                self.dev.rb_from_sf.inverse() * self.dev.true_kin.forward(q) * flange_from_device;
            if let Ok(est) = reg.validate() {
                device.push(error_of(format!("device SF←D{j}"), &truth, &est));
            }
        }
        let centre = {
            let mut c = Vector3::zeros();
            for v in &a.vertebrae {
                c += v.centroid_frame.translation();
            }
            let c = Point::<Ct>::from(nalgebra::Point3::from(c / a.vertebrae.len().max(1) as f64));
            (or.poses.true_carm_from_rb * or.true_rb_from_ct) * c
        };
        let views = or
            .poses
            .true_views
            .iter()
            .zip(&out.views)
            .enumerate()
            .skip(1)
            .map(|(k, (truth, est))| {
                let d = truth.transform_point(&centre).coords.coords - est.transform_point(&centre).coords.coords;
                let (r, _) = se3::magnitude(&Pose::<Carm, Carm>::from_isometry(*(truth.inverse() * *est).isometry()));
                ObjectError {
                    name: format!("view {k}"),
                    mm: d.norm(),
                    deg: r / DEG,
                }
            })
            .collect();
        RegistrationReport {
            request_id,
            vertebrae,
            vertebrae_in_carm,
            relative_to_device,
            device,
            views,
            init,
            result: Some(out.result.clone()),
            error: None,
        }
    }
}
