//! The simulated world and its discrete-event loop.

use foramen_controller::config::{Calibration, ControllerConfig, Plan, PlanTarget, Side};
use foramen_controller::event::{
    Event, ImageArrived, InjectorState, Operator, RegisteredObject, RegistrationMetrics, RegistrationResult, RobotMode,
    RobotState, TrackerSample,
};
use foramen_controller::kinematics::{DhParams, Kinematics, RobotModel};
use foramen_controller::output::{Command, Decision, Hazard, Trace};
use foramen_controller::{Controller, PhaseKind};
use foramen_geometry::{
    ConvexZone, Ct, Device, DeviceMarker, Flange, Line, NeedleTip, PatientRef, Point, Pose, RawPose, RobotBase, Tracker,
};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

mod or;

pub use or::{ObjectError, Observations, OperatingRoom, OrSettings, RegistrationReport};

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;

/// Where registration results come from.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum RegistrationSource {
    /// The true poses (a perfect registration). Used to test the controller and the closed loop
    /// in isolation; the real registration pipeline replaces it.
    Perfect,
    /// A result that fails verification: the device pose disagrees with the tracker by 5 mm.
    Mislabelled,
    /// The real registration pipeline on simulated X-rays ([`Scenario::with_pipeline`]): the
    /// example CT, the injector model, a simulated C-arm ([`crate::carm`]).
    Pipeline,
}

/// A fault injected into the simulated OR.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Fault {
    /// The device marker is occluded for `duration_ns` once the true tip is `at_depth_mm` past
    /// the skin entry of the first target.
    TrackerDropout {
        /// Depth at which the occlusion starts (mm).
        at_depth_mm: f64,
        /// How long it lasts (ns).
        duration_ns: u64,
    },
}

/// Parameters of one simulated procedure.
#[derive(Clone, Debug, PartialEq)]
pub struct ScenarioConfig {
    /// Seed of every random number in the run.
    pub seed: u64,
    /// Robot model.
    pub robot: RobotModel,
    /// Standard deviation of the true robot's DH length errors (mm).
    pub dh_error_mm: f64,
    /// Standard deviation of its DH angle errors (rad).
    pub dh_error_rad: f64,
    /// Tracker marker position noise, 3D RMS (mm).
    pub tracker_noise_mm: f64,
    /// Tracker marker rotation noise per axis (rad).
    pub tracker_rot_noise_rad: f64,
    /// Tracker frame rate (Hz).
    pub tracker_rate_hz: f64,
    /// Delay from measurement to arrival (ns).
    pub tracker_latency_ns: u64,
    /// Registration source.
    pub registration: RegistrationSource,
    /// Injected faults.
    pub faults: Vec<Fault>,
    /// Simulation time limit (ns).
    pub max_time_ns: u64,
    /// Run at most this many times faster than real time (`None`: as fast as possible). Only
    /// the pacing of the loop changes, never its inputs.
    pub pace: Option<f64>,
    /// The calibration the controller is given (`None`: the true chain, [`true_chain`]). The
    /// world's physics always uses the truth.
    pub calibration: Option<Calibration>,
}

impl Default for ScenarioConfig {
    fn default() -> Self {
        Self {
            seed: 1,
            robot: RobotModel::Ur10,
            dh_error_mm: 1.0,
            dh_error_rad: 0.002,
            tracker_noise_mm: 0.25,
            tracker_rot_noise_rad: 0.0005,
            tracker_rate_hz: 60.0,
            tracker_latency_ns: 12 * MS,
            registration: RegistrationSource::Perfect,
            faults: Vec::new(),
            max_time_ns: 600 * S,
            pace: None,
            calibration: None,
        }
    }
}

/// How one target ended, measured against ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetOutcome {
    /// Target index.
    pub target: u8,
    /// True tip distance to the planned target when the insertion completed (mm).
    pub tip_error_mm: f64,
    /// True needle-axis angle to the planned line at completion (deg).
    pub axis_error_deg: f64,
    /// Largest true lateral distance of the tip from the line past the skin entry (mm).
    pub max_lateral_mm: f64,
    /// Whether the true tip lay in the safety zone.
    pub in_zone: bool,
    /// The achieved needle tip in the plan's CT frame (LPS mm): the true tip mapped by the true
    /// pose of the target's vertebra, as a post-operative CT registered vertebra by vertebra to
    /// the pre-operative one would give it.
    pub tip_ct: [f64; 3],
    /// A point on the achieved needle's shaft, the needle length behind the tip (its hub), in
    /// the same frame.
    pub base_ct: [f64; 3],
    /// Where the tip error came from ([`ErrorBudget`]).
    pub budget: ErrorBudget,
}

/// The tip error of one insertion split by its sources, measured in the world against ground
/// truth when the insertion completed (nothing of it reaches the controller). With `P` the true
/// target, `B` the target the controller believed (the plan's target through the registration
/// it held), `Ĉ` the tip the controller's calibration puts at the true device-marker pose (as a
/// noise-free tracker would show it) and `T` the true tip, the three vectors (`SF`, mm)
///
/// * registration `B − P`: the registered vs the true pose of the target's vertebra, at the
///   target;
/// * calibration `T − Ĉ`: the controller's marker → tip calibration vs the true chain, at the tip;
/// * control `Ĉ − B`: where the controller put its (noise-free) tip vs the target it believed;
///   it holds tracker noise, filtering and the closed loop's residual;
///
/// sum exactly to the tip error vector `T − P`.
#[derive(Copy, Clone, Debug, PartialEq, Default)]
pub struct ErrorBudget {
    /// `B − P` (mm, `SF`).
    pub registration: [f64; 3],
    /// `T − Ĉ` (mm, `SF`).
    pub calibration: [f64; 3],
    /// `Ĉ − B` (mm, `SF`).
    pub control: [f64; 3],
    /// Angle between the believed and the true planned line (deg).
    pub registration_deg: f64,
    /// Angle between the needle axis the calibration implies and the true one (deg).
    pub calibration_deg: f64,
    /// Angle between the calibration's needle axis and the believed line (deg).
    pub control_deg: f64,
}

impl ErrorBudget {
    /// The tip error vector `T − P`: the sum of the three parts (mm, `SF`).
    #[must_use]
    pub fn total(&self) -> [f64; 3] {
        [0, 1, 2].map(|k| self.registration[k] + self.calibration[k] + self.control[k])
    }
}

/// The result of a run.
#[derive(Clone, Debug, PartialEq)]
pub struct RunOutcome {
    /// The seed used.
    pub seed: u64,
    /// Final controller phase.
    pub final_phase: PhaseKind,
    /// Per completed insertion.
    pub targets: Vec<TargetOutcome>,
    /// Every guard record that stopped, limited or warned.
    pub guard_events: Vec<(u64, Hazard, Decision, f64, f64)>,
    /// Every phase transition (time, from, to).
    pub transitions: Vec<(u64, PhaseKind, PhaseKind)>,
    /// Number of controller inputs fed.
    pub inputs: u64,
    /// Largest true tip speed observed past the skin entry (mm/s).
    pub max_tissue_speed_mm_s: f64,
    /// Whether the robot was moving at any robot cycle while the tracker was occluded beyond
    /// the staleness limit (should never be true).
    pub moved_while_stale: bool,
    /// Simulated time at the end (ns).
    pub end_time_ns: u64,
    /// When an injected tracker dropout began (ns).
    pub dropout_started_ns: Option<u64>,
    /// With [`RegistrationSource::Pipeline`]: the last registration measured against the
    /// truth (computed in the world, never fed back).
    pub registration: Option<RegistrationReport>,
}

/// An input the loop will feed, with its arrival time.
#[derive(Clone, Debug)]
enum Pending {
    Image(ImageArrived),
    Registration(Box<RegistrationResult>),
    Operator(Operator),
    Detached,
}

/// One simulated procedure: world, devices, operator and controller.
pub struct Scenario {
    cfg: ScenarioConfig,
    rng: StdRng,
    /// The controller under test.
    pub controller: Controller,
    plan: Plan,
    true_kin: Kinematics,
    q: [f64; 6],
    qd_cmd: [f64; 6],
    cmd_until: u64,
    flange_from_tip: Pose<Flange, NeedleTip>,
    flange_from_marker: Pose<Flange, DeviceMarker>,
    marker_from_device: Pose<DeviceMarker, Device>,
    rb_from_tracker: Pose<RobotBase, Tracker>,
    rb_from_sf: Pose<RobotBase, PatientRef>,
    sf_from_ct: Pose<PatientRef, Ct>,
    needle_attached: bool,
    pending: Vec<(u64, Pending)>,
    frame: u32,
    occluded_until: Option<u64>,
    dropout_done: bool,
    image_id: u32,
    last_visible_ns: u64,
    /// Every input fed to the controller, in order, with its time (the procedure log).
    pub inputs: Vec<(u64, Input)>,
    /// Every command the controller produced, in order.
    pub commands: Vec<Command>,
    /// Every trace record, in order.
    pub traces: Vec<Trace>,
    /// Receives every step as it happens (the procedure recorder, on the live path).
    pub sink: Option<Box<dyn StepSink>>,
    /// The simulated OR of [`RegistrationSource::Pipeline`] (C-arm, anatomy, truth).
    or: Option<Box<OperatingRoom>>,
}

/// Observer of every controller step: the procedure recorder implements it. `input` is called
/// before the controller sees the input (the log records every input before it is handled),
/// `outputs` right after the step's commands and traces were drained.
pub trait StepSink: std::any::Any {
    /// The input about to be handled at `now`.
    fn input(&mut self, now: u64, input: &Input);
    /// What it produced; `controller` is the state after the step.
    fn outputs(&mut self, now: u64, commands: &[Command], traces: &[Trace], controller: &Controller);
}

pub use foramen_controller::event::Input;

/// The simulated operating room's true chain of frames (paper Fig. 3a), which its physics uses.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct TrueChain {
    /// `T^{Flange}_{Tip}`: the needle tip, 200 mm along the flange axis.
    pub flange_from_tip: Pose<Flange, NeedleTip>,
    /// `T^{Flange}_{DF}`: the device marker, 80 mm beside the flange axis.
    pub flange_from_marker: Pose<Flange, DeviceMarker>,
    /// `T^{Flange}_D`: the device model frame of `foramen_imaging::device::DeviceDesign` (the
    /// needle leaves its guide tube at `z = 40` mm of `D` along `+z`), placed so that the tip
    /// is 50 mm beyond the tube: `D`'s origin 110 mm along the flange axis.
    pub flange_from_device: Pose<Flange, Device>,
    /// `T^{RB}_{Tracker}`: the optical tracker in the robot base.
    pub rb_from_tracker: Pose<RobotBase, Tracker>,
}

impl TrueChain {
    /// The exact calibration of this chain (what the controller gets by default).
    #[must_use]
    pub fn calibration(&self) -> Calibration {
        let marker_from_flange = self.flange_from_marker.inverse();
        Calibration {
            rb_from_tracker: self.rb_from_tracker.to_raw(),
            flange_from_marker: self.flange_from_marker.to_raw(),
            marker_from_device: (marker_from_flange * self.flange_from_device).to_raw(),
            marker_from_tip: (marker_from_flange * self.flange_from_tip).to_raw(),
        }
    }
}

/// The simulated operating room's true chain (the same in every scenario).
#[must_use]
pub fn true_chain() -> TrueChain {
    TrueChain {
        flange_from_tip: Pose::from_parts(Vector3::new(0.0, 0.0, 200.0), UnitQuaternion::identity()),
        flange_from_marker: Pose::from_parts(Vector3::new(80.0, 0.0, 60.0), UnitQuaternion::identity()),
        flange_from_device: Pose::from_parts(Vector3::new(0.0, 0.0, 110.0), UnitQuaternion::identity()),
        rb_from_tracker: Pose::from_parts(
            Vector3::new(-400.0, 1600.0, 900.0),
            rot(Vector3::z(), -1.9) * rot(Vector3::x(), 0.5),
        ),
    }
}

fn rot(axis: Vector3<f64>, angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(axis), angle)
}

impl Scenario {
    /// Builds the world, the plan and the controller configuration for `cfg`.
    #[must_use]
    pub fn new(cfg: ScenarioConfig) -> Self {
        let mut rng = StdRng::seed_from_u64(cfg.seed);
        let nominal = DhParams::nominal(cfg.robot);
        let mut true_dh = nominal;
        let nl = Normal::new(0.0, cfg.dh_error_mm.max(1e-12)).expect("positive sigma");
        let na = Normal::new(0.0, cfg.dh_error_rad.max(1e-12)).expect("positive sigma");
        for i in 0..6 {
            true_dh.d[i] += nl.sample(&mut rng);
            true_dh.a[i] += nl.sample(&mut rng);
            true_dh.alpha[i] += na.sample(&mut rng);
            true_dh.theta_offset[i] += na.sample(&mut rng);
        }
        let true_kin = Kinematics::new(true_dh);
        let nominal_kin = Kinematics::new(nominal);

        // The true chain of frames; the controller gets it too unless `cfg.calibration`.
        let TrueChain {
            flange_from_tip,
            flange_from_marker,
            flange_from_device,
            rb_from_tracker,
        } = true_chain();
        let marker_from_device = flange_from_marker.inverse() * flange_from_device;
        let rb_from_sf: Pose<RobotBase, PatientRef> =
            Pose::from_parts(Vector3::new(-720.0, 60.0, 120.0), rot(Vector3::z(), 0.3));
        // CT (LPS) of a prone patient: left → −x, posterior → +z, superior → +y of the base.
        let m = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0);
        let ct_rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        let rb_from_ct: Pose<RobotBase, Ct> = Pose::from_parts(Vector3::new(-500.0, -450.0, -20.0), ct_rot);
        let sf_from_ct = rb_from_sf.inverse() * rb_from_ct;
        let ct_from_rb = rb_from_ct.inverse();

        // Two targets, left and right of the spine, oblique lines ~25° from vertical.
        let mut targets = heapless::Vec::new();
        for (k, (tx, lean, side)) in [(-20.0, 0.35, Side::Left), (30.0, -0.35, Side::Right)]
            .into_iter()
            .enumerate()
        {
            let target_rb = Point::<RobotBase>::new(-690.0 + tx, -170.0 + 20.0 * k as f64, 150.0);
            let dir = Vector3::new(lean, 0.15, -1.0).normalize();
            let entry_rb = Point::<RobotBase>::from(target_rb.coords - dir * 60.0);
            let entry = ct_from_rb * entry_rb;
            let target = ct_from_rb * target_rb;
            let half = 3.0;
            let zone = ConvexZone::axis_box(
                Point::new(target.coords.x - half, target.coords.y - half, target.coords.z - half),
                Point::new(target.coords.x + half, target.coords.y + half, target.coords.z + half),
            );
            let label = if side == Side::Left {
                "L1/L2 left"
            } else {
                "L1/L2 right"
            };
            let _ = targets.push(PlanTarget {
                label: heapless::String::try_from(label).expect("short label"),
                side,
                vertebra: 0,
                line: Line { entry, target },
                zone,
                bone_clearance_mm: 4.0,
                needle_length_mm: 90.0,
            });
        }
        let plan = Plan {
            targets,
            nominal_rb_from_ct: rb_from_ct.to_raw(),
        };

        // Taught acquisition configurations: tip ~100 mm above the first entry, three tilts,
        // solved with the nominal model (as an operator teaching by hand-guiding would store
        // joint angles).
        let h = core::f64::consts::FRAC_PI_2;
        let seed_q = [0.0, -h, h, -h, -h, 0.0];
        let mut config = match cfg.robot {
            RobotModel::Ur10 => ControllerConfig::ur10(),
            RobotModel::Ur10e => ControllerConfig::ur10e(),
        };
        let limits = config.joint_limits.with_margin(config.guards.joint_margin_rad);
        let mut configs = heapless::Vec::new();
        let base_tip = Point::<RobotBase>::new(-700.0, -160.0, 330.0);
        for (dx, tilt) in [(0.0, 0.0), (40.0, 0.15), (-40.0, -0.15)] {
            let p = base_tip.coords + Vector3::new(dx, 0.0, 0.0);
            let r = rot(Vector3::y(), tilt) * rot(Vector3::x(), core::f64::consts::PI);
            let tip: Pose<RobotBase, NeedleTip> = Pose::from_parts(p.coords, r);
            let flange = tip * flange_from_tip.inverse();
            let q = nominal_kin
                .inverse(&flange, &seed_q, &limits, 300, 1e-6, 1e-8)
                .expect("taught configuration reachable");
            let _ = configs.push(q);
        }
        config.acquisition.configs = configs;
        config.calibration = cfg.calibration.clone().unwrap_or_else(|| true_chain().calibration());
        let q0 = config.acquisition.configs[0];
        let _ = rng.random::<u64>();
        Self {
            controller: Controller::new(config),
            cfg,
            rng,
            plan,
            true_kin,
            q: q0,
            qd_cmd: [0.0; 6],
            cmd_until: 0,
            flange_from_tip,
            flange_from_marker,
            marker_from_device,
            rb_from_tracker,
            rb_from_sf,
            sf_from_ct,
            needle_attached: true,
            pending: Vec::new(),
            frame: 0,
            occluded_until: None,
            dropout_done: false,
            image_id: 100,
            last_visible_ns: 0,
            inputs: Vec::new(),
            commands: Vec::new(),
            traces: Vec::new(),
            sink: None,
            or: None,
        }
    }

    /// The plan the scenario loads.
    #[must_use]
    pub fn plan(&self) -> &Plan {
        &self.plan
    }

    /// The plan, to alter before [`Scenario::run`] (tests of plan validation).
    pub fn plan_mut(&mut self) -> &mut Plan {
        &mut self.plan
    }

    /// The true tip pose in the patient reference frame (ground truth).
    #[must_use]
    pub fn true_tip_sf(&self) -> Pose<PatientRef, NeedleTip> {
        self.rb_from_sf.inverse() * self.true_kin.forward(&self.q) * self.flange_from_tip
    }

    /// The plan's line of target `t` in `SF` (truth).
    #[must_use]
    pub fn true_line(&self, t: usize) -> Line<PatientRef> {
        let l = &self.plan.targets[t].line;
        let sf_from_ct = self.true_sf_from_ct_of(t);
        Line {
            entry: sf_from_ct * l.entry,
            target: sf_from_ct * l.target,
        }
    }

    /// Feeds one input to the controller, records it, and executes and records every command
    /// and trace it produces.
    pub fn feed(&mut self, now: u64, input: Input) {
        if let Some(sink) = self.sink.as_mut() {
            sink.input(now, &input);
        }
        self.controller.handle(now, &input);
        let first_command = self.commands.len();
        let first_trace = self.traces.len();
        while let Some(c) = self.controller.poll_command() {
            self.execute(now, &c);
            self.commands.push(c);
        }
        while let Some(t) = self.controller.poll_trace() {
            self.traces.push(t);
        }
        if let Some(sink) = self.sink.as_mut() {
            sink.outputs(
                now,
                &self.commands[first_command..],
                &self.traces[first_trace..],
                &self.controller,
            );
        }
        self.inputs.push((now, input));
    }

    fn execute(&mut self, now: u64, c: &Command) {
        match c {
            Command::JointVelocity { qd, .. } => {
                self.qd_cmd = *qd;
                // speedj with a two-cycle timeout: the robot stops if the host goes quiet.
                self.cmd_until = now + 2 * self.period();
            }
            Command::Stop { .. } => {
                self.qd_cmd = [0.0; 6];
                self.cmd_until = now;
            }
            Command::PositionCarm { view } => {
                self.or_position(*view);
                self.pending
                    .push((now + 2 * S, Pending::Operator(Operator::ConfirmView(*view))));
            }
            Command::AcquireImage { request_id, view, kind } => {
                self.image_id += 1;
                let img = ImageArrived {
                    request_id: *request_id,
                    image_id: self.image_id,
                    view: *view,
                    kind: *kind,
                };
                if self.cfg.registration == RegistrationSource::Pipeline {
                    self.or_acquire(self.image_id, *kind);
                }
                self.pending.push((now + 400 * MS, Pending::Image(img)));
            }
            Command::RequestRegistration {
                request_id,
                marker_in_sf,
                ..
            } => {
                if self.cfg.registration == RegistrationSource::Pipeline {
                    // No result (a failed registration, or no simulated OR) leaves the
                    // controller's registration timeout to act.
                    self.or_register(now, *request_id, marker_in_sf);
                } else {
                    let r = self.registration_result(*request_id);
                    self.pending.push((now + 3 * S, Pending::Registration(Box::new(r))));
                }
            }
            Command::DetachNeedle => {
                self.pending.push((now + 300 * MS, Pending::Detached));
            }
            Command::Alarm { .. } => {}
        }
    }

    /// The registration worker's answer to `request_id` (see [`RegistrationSource`]).
    pub fn registration_result(&mut self, request_id: u32) -> RegistrationResult {
        let mut objects = heapless::Vec::new();
        let _ = objects.push(RegisteredObject {
            vertebra: 0,
            sf_from_ct: self.sf_from_ct.to_raw(),
            intervertebral_mm: 0.0,
            intervertebral_rad: 0.0,
        });
        // The device's true pose (a registration sees the device, not the calibration).
        let marker_from_device = self.marker_from_device;
        let mut device_in_sf = heapless::Vec::new();
        let configs = self.controller.config().acquisition.configs.clone();
        for q in &configs {
            let sf_from_marker = self.rb_from_sf.inverse() * self.true_kin.forward(q) * self.flange_from_marker;
            let mut p = sf_from_marker * marker_from_device;
            if self.cfg.registration == RegistrationSource::Mislabelled {
                p = Pose::from_parts(p.translation() + Vector3::new(5.0, 0.0, 0.0), p.rotation());
            }
            let _ = device_in_sf.push(p.to_raw());
        }
        let mut view_cost = heapless::Vec::new();
        for _ in 0..self.controller.config().acquisition.views {
            let _ = view_cost.push(0.2);
        }
        RegistrationResult {
            request_id,
            objects,
            device_in_sf,
            metrics: RegistrationMetrics {
                view_cost,
                converged: true,
                spread_mm: 0.1,
                spread_rad: 0.001,
            },
        }
    }

    /// Advances the true robot by one control period with the last commanded velocity (zero
    /// once the `speedj` timeout of two periods has passed) and returns its state report.
    pub fn robot_tick(&mut self, now: u64) -> RobotState {
        let dt = self.period() as f64 * 1e-9;
        let qd = if now <= self.cmd_until { self.qd_cmd } else { [0.0; 6] };
        for (q, v) in self.q.iter_mut().zip(qd) {
            *q += v * dt;
        }
        RobotState {
            time_ns: now,
            q: self.q,
            qd,
            mode: RobotMode::Normal,
        }
    }

    /// Moves the patient (and its reference marker) by `offset` mm in the robot base frame.
    pub fn move_patient(&mut self, offset: Vector3<f64>) {
        self.rb_from_sf = Pose::from_parts(self.rb_from_sf.translation() + offset, self.rb_from_sf.rotation());
    }

    /// Occludes the device marker until `until_ns` (measurement time).
    pub fn occlude_until(&mut self, until_ns: u64) {
        self.occluded_until = Some(until_ns);
    }

    /// Whether the needle is still held by the injector (the simulated injector's state).
    #[must_use]
    pub fn needle_attached(&self) -> bool {
        self.needle_attached
    }

    /// The injector's reading now (force from the true depth along the active line).
    pub fn injector_state(&mut self, now: u64) -> InjectorState {
        let force = self.injector_force();
        InjectorState {
            time_ns: now,
            force_n: force,
            needle_attached: self.needle_attached,
        }
    }

    /// Delivers every scripted device answer (images, registration, operator confirmations,
    /// needle release) that is due at or before `now`, in order; returns how many.
    pub fn deliver_due(&mut self, now: u64) -> usize {
        let mut due: Vec<(u64, Pending)> = Vec::new();
        self.pending.retain(|(t, p)| {
            if *t <= now {
                due.push((*t, p.clone()));
                false
            } else {
                true
            }
        });
        due.sort_by_key(|(t, _)| *t);
        let n = due.len();
        for (_, p) in due {
            match p {
                Pending::Image(i) => self.feed(now, Input::Event(Event::Image(i))),
                Pending::Registration(r) => self.feed(now, Input::Event(Event::Registration(*r))),
                Pending::Operator(o) => self.feed(now, Input::Event(Event::Operator(o))),
                Pending::Detached => self.needle_attached = false,
            }
        }
        n
    }

    /// The time of the earliest scripted device answer, if any.
    #[must_use]
    pub fn next_due(&self) -> Option<u64> {
        self.pending.iter().map(|(t, _)| *t).min()
    }

    /// Re-arms the injector with a fresh needle (after an insertion completed).
    pub fn reload_needle(&mut self) {
        self.needle_attached = true;
    }

    /// The scenario's configuration.
    #[must_use]
    pub fn scenario_config(&self) -> &ScenarioConfig {
        &self.cfg
    }

    /// The control period (ns).
    #[must_use]
    pub fn period(&self) -> u64 {
        self.controller.config().motion.control_period_ns
    }

    /// A tracker frame measured at `measured_at` (noise from the seeded RNG; the device marker
    /// is missing while occluded).
    pub fn tracker_sample(&mut self, measured_at: u64) -> TrackerSample {
        self.frame += 1;
        let sigma = self.cfg.tracker_noise_mm / 3f64.sqrt();
        let n = Normal::new(0.0, sigma.max(1e-12)).expect("sigma");
        let nr = Normal::new(0.0, self.cfg.tracker_rot_noise_rad.max(1e-12)).expect("sigma");
        let tracker_from_rb = self.rb_from_tracker.inverse();
        let marker_true = tracker_from_rb * self.true_kin.forward(&self.q) * self.flange_from_marker;
        let patient_true = tracker_from_rb * self.rb_from_sf;
        let noisy = |p_t: Vector3<f64>, r: UnitQuaternion<f64>, rng: &mut StdRng| {
            let dp = Vector3::new(n.sample(rng), n.sample(rng), n.sample(rng));
            let dr = UnitQuaternion::from_scaled_axis(Vector3::new(nr.sample(rng), nr.sample(rng), nr.sample(rng)));
            (p_t + dp, dr * r)
        };
        let (mp, mr) = noisy(marker_true.translation(), marker_true.rotation(), &mut self.rng);
        let (pp, pr) = noisy(patient_true.translation(), patient_true.rotation(), &mut self.rng);
        let occluded = self.occluded_until.is_some_and(|t| measured_at < t);
        if !occluded {
            self.last_visible_ns = measured_at;
        }
        TrackerSample {
            time_ns: measured_at,
            frame: self.frame,
            device_marker: if occluded {
                None
            } else {
                Some(Pose::<Tracker, DeviceMarker>::from_parts(mp, mr).to_raw())
            },
            patient_marker: Some(RawPose::<Tracker, PatientRef>::new(
                [pp.x, pp.y, pp.z],
                [pr.w, pr.i, pr.j, pr.k],
            )),
        }
    }

    /// Runs the procedure to Done, SafeStop, Fault or the time limit (or a Hold that nothing
    /// resolves), and measures it against ground truth.
    pub fn run(&mut self) -> RunOutcome {
        let period = self.period();
        let tracker_period = (1e9 / self.cfg.tracker_rate_hz) as u64;
        let mut next_robot = 0u64;
        let mut next_tracker_measure = 0u64;
        let mut next_injector = 5 * MS;
        let mut now;
        let plan = self.plan.clone();
        self.feed(0, Input::Event(Event::LoadPlan(plan)));
        let mut outcome_targets = Vec::new();
        let mut max_lateral = 0.0f64;
        let mut max_tissue_speed = 0.0f64;
        let mut prev_tip: Option<(u64, Point<PatientRef>, u8)> = None;
        let mut moved_while_stale = false;
        let mut hold_since: Option<u64> = None;
        let mut dropout_started = None;
        // The line the controller last worked on (read from it, never written back).
        let mut believed_line: Option<(u8, Line<PatientRef>)> = None;
        let wall_start = std::time::Instant::now();
        loop {
            // The earliest of: robot tick, tracker arrival, injector tick, pending, timeout.
            let tracker_arrival = next_tracker_measure + self.cfg.tracker_latency_ns;
            let pending_t = self.pending.iter().map(|(t, _)| *t).min().unwrap_or(u64::MAX);
            let timeout = self.controller.poll_timeout().unwrap_or(u64::MAX);
            now = next_robot
                .min(tracker_arrival)
                .min(next_injector)
                .min(pending_t)
                .min(timeout);
            if now > self.cfg.max_time_ns {
                break;
            }
            if timeout == now {
                self.feed(now, Input::Timeout);
            }
            if next_robot == now {
                if let Some(pace) = self.cfg.pace {
                    let due = std::time::Duration::from_secs_f64(now as f64 * 1e-9 / pace.max(1e-6));
                    if let Some(wait) = due.checked_sub(wall_start.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
                let state = self.robot_tick(now);
                let qd = state.qd;
                let max_age = self.controller.config().guards.tracker_max_age_ns;
                let stale =
                    now.saturating_sub(self.last_visible_ns) > max_age + self.cfg.tracker_latency_ns + 3 * period;
                if stale && self.last_visible_ns > 0 && qd.iter().any(|v| v.abs() > 0.0) {
                    moved_while_stale = true;
                }
                self.feed(now, Input::Event(Event::Robot(state)));
                next_robot += period;

                // Ground-truth bookkeeping.
                let phase = self.controller.phase().kind();
                if let Some((t, g)) = self.controller.active_geometry() {
                    believed_line = Some((t, g.line));
                    let line = self.true_line(usize::from(t));
                    let tip = self.true_tip_sf().origin();
                    let depth = line.depth_of(&tip);
                    let near_line = line.lateral_distance(&tip) < 5.0;
                    if prev_tip.is_some_and(|(_, _, pt)| pt != t) {
                        prev_tip = None;
                    }
                    if depth > 0.0 && near_line {
                        if phase == PhaseKind::Insert {
                            max_lateral = max_lateral.max(line.lateral_distance(&tip));
                        }
                        if let Some((t0, p0, _)) = prev_tip {
                            let dt = (now - t0) as f64 * 1e-9;
                            if dt > 0.0 {
                                max_tissue_speed = max_tissue_speed.max(tip.distance(&p0) / dt);
                            }
                        }
                    }
                    prev_tip = Some((now, tip, t));
                    // Fault: tracker dropout at a depth.
                    for f in self.cfg.faults.clone() {
                        let Fault::TrackerDropout {
                            at_depth_mm,
                            duration_ns,
                        } = f;
                        if !self.dropout_done && phase == PhaseKind::Insert && depth >= at_depth_mm {
                            self.dropout_done = true;
                            self.occluded_until = Some(now + duration_ns);
                            dropout_started = Some(now);
                        }
                    }
                }
                if phase == PhaseKind::Hold {
                    let since = *hold_since.get_or_insert(now);
                    // The scripted operator resumes a transient hold after 2 s once data is back.
                    let data_ok = self.occluded_until.is_none_or(|t| now > t + 100 * MS);
                    if now - since > 2 * S && data_ok {
                        if let foramen_controller::Phase::Hold {
                            reason: Hazard::H5Stale,
                            ..
                        } = self.controller.phase()
                        {
                            self.feed(now, Input::Event(Event::Operator(Operator::Resume)));
                        } else {
                            break;
                        }
                        hold_since = None;
                    }
                } else {
                    hold_since = None;
                }
                if matches!(phase, PhaseKind::Done | PhaseKind::SafeStop | PhaseKind::Fault) {
                    break;
                }
            }
            if tracker_arrival == now {
                let s = self.tracker_sample(next_tracker_measure);
                self.feed(now, Input::Event(Event::Tracker(s)));
                next_tracker_measure += tracker_period;
            }
            if next_injector == now {
                let s = self.injector_state(now);
                self.feed(now, Input::Event(Event::Injector(s)));
                next_injector += 10 * MS;
            }
            if pending_t == now {
                self.deliver_due(now);
            }
            // Completed insertions, measured against truth.
            let completed: Vec<u8> = self
                .traces
                .iter()
                .filter_map(|t| {
                    if let Trace::InsertionComplete { target, .. } = t {
                        Some(*target)
                    } else {
                        None
                    }
                })
                .collect();
            if completed.len() > outcome_targets.len() {
                let t = *completed.last().expect("non-empty");
                let line = self.true_line(usize::from(t));
                let tip = self.true_tip_sf();
                let axis = tip.rotation() * Vector3::z();
                let sf_from_ct = self.true_sf_from_ct_of(usize::from(t));
                let zone = self.plan.targets[usize::from(t)].zone.transformed(&sf_from_ct);
                let believed = self
                    .controller
                    .active_geometry()
                    .filter(|(g, _)| *g == t)
                    .map(|(_, g)| g.line)
                    .or_else(|| believed_line.filter(|(g, _)| *g == t).map(|(_, l)| l));
                let budget = self.error_budget(&line, believed.as_ref());
                let ct_from_sf = sf_from_ct.inverse();
                let tip_ct = ct_from_sf * tip.origin();
                let length = self.plan.targets[usize::from(t)].needle_length_mm;
                let base_ct = ct_from_sf * Point::<PatientRef>::from(tip.origin().coords - axis * length);
                outcome_targets.push(TargetOutcome {
                    target: t,
                    tip_error_mm: tip.origin().distance(&line.target),
                    axis_error_deg: axis.angle(&line.direction().u).to_degrees(),
                    max_lateral_mm: max_lateral,
                    in_zone: zone.signed_depth(&tip.origin()) <= 0.0,
                    tip_ct: tip_ct.to_array(),
                    base_ct: base_ct.to_array(),
                    budget,
                });
                max_lateral = 0.0;
                // The needle stays in the patient; the injector re-arms with a new needle.
                self.reload_needle();
            }
        }
        let guard_events = self
            .traces
            .iter()
            .filter_map(|t| match t {
                Trace::Guard { time_ns, record } if record.decision != Decision::Pass => {
                    Some((*time_ns, record.hazard, record.decision, record.value, record.threshold))
                }
                _ => None,
            })
            .collect();
        let transitions = self
            .traces
            .iter()
            .filter_map(|t| {
                if let Trace::Transition { time_ns, from, to, .. } = t {
                    Some((*time_ns, *from, *to))
                } else {
                    None
                }
            })
            .collect();
        RunOutcome {
            seed: self.cfg.seed,
            final_phase: self.controller.phase().kind(),
            targets: outcome_targets,
            guard_events,
            transitions,
            inputs: self.inputs.len() as u64,
            max_tissue_speed_mm_s: max_tissue_speed,
            moved_while_stale,
            end_time_ns: now,
            dropout_started_ns: dropout_started,
            registration: self.or.as_ref().and_then(|o| o.report.clone()),
        }
    }

    /// The tip error's sources now ([`ErrorBudget`]) for the true planned line `truth` and the
    /// line the controller believed (`None`: its geometry was gone, the registration part is
    /// then taken as zero and the control part holds it).
    fn error_budget(&self, truth: &Line<PatientRef>, believed: Option<&Line<PatientRef>>) -> ErrorBudget {
        let believed = believed.copied().unwrap_or(*truth);
        let tip = self.true_tip_sf();
        let sf_from_marker = self.rb_from_sf.inverse() * self.true_kin.forward(&self.q) * self.flange_from_marker;
        let cal_tip = match self.controller.config().calibration.marker_from_tip.validate() {
            Ok(m) => sf_from_marker * m,
            Err(_) => tip,
        };
        let v = |a: &Point<PatientRef>, b: &Point<PatientRef>| {
            let d = a.coords.coords - b.coords.coords;
            [d.x, d.y, d.z]
        };
        let (p, b, c, t) = (truth.target, believed.target, cal_tip.origin(), tip.origin());
        let axis_true = tip.rotation() * Vector3::z();
        let axis_cal = cal_tip.rotation() * Vector3::z();
        let (dir_true, dir_believed) = (truth.direction().u.into_inner(), believed.direction().u.into_inner());
        ErrorBudget {
            registration: v(&b, &p),
            calibration: v(&t, &c),
            control: v(&c, &b),
            registration_deg: dir_believed.angle(&dir_true).to_degrees(),
            calibration_deg: axis_true.angle(&axis_cal).to_degrees(),
            control_deg: axis_cal.angle(&dir_believed).to_degrees(),
        }
    }

    fn injector_force(&mut self) -> f64 {
        let Some((t, _)) = self.controller.active_geometry() else {
            return 0.0;
        };
        if !self.needle_attached {
            return 0.0;
        }
        let line = self.true_line(usize::from(t));
        let depth = line.depth_of(&self.true_tip_sf().origin());
        let noise: f64 = self.rng.random_range(-0.05..0.05);
        if depth > 0.0 { 1.0 + 0.08 * depth + noise } else { 0.0 }
    }
}
