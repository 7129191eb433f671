//! Input events: everything the controller learns arrives as one of these, with the time.
//!
//! Device readings carry their own measurement time (`time_ns`, the device clock mapped onto
//! the procedure clock by the runtime); the controller's `now` is the arrival time. Poses arrive
//! as [`RawPose`]s and are validated by the controller (H11), never trusted.

use foramen_geometry::{Ct, Device, DeviceMarker, PatientRef, RawPose, Tracker};
use heapless::Vec;
use serde::{Deserialize, Serialize};

use crate::config::{MAX_CONFIGS, MAX_TARGETS, MAX_VIEWS, Plan};

/// One optical-tracker frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackerSample {
    /// When the frame was measured (ns, procedure clock).
    pub time_ns: u64,
    /// The tracker's frame counter.
    pub frame: u32,
    /// The injector's marker `T^Tracker_DF`, or `None` if it is not visible.
    pub device_marker: Option<RawPose<Tracker, DeviceMarker>>,
    /// The patient reference marker `T^Tracker_SF`, or `None` if it is not visible.
    pub patient_marker: Option<RawPose<Tracker, PatientRef>>,
}

/// The robot's operating mode as its controller reports it.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RobotMode {
    /// Running normally; velocity commands are executed.
    Normal,
    /// The robot's safety system made a protective stop.
    ProtectiveStop,
    /// An emergency stop is engaged (robot or system).
    EmergencyStop,
    /// Any other state in which the robot does not execute commands (power off, fault…).
    NotReady,
}

/// One robot state report (one control cycle).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RobotState {
    /// When the state was sampled (ns).
    pub time_ns: u64,
    /// Actual joint positions (rad).
    pub q: [f64; 6],
    /// Actual joint velocities (rad/s).
    pub qd: [f64; 6],
    /// Operating mode.
    pub mode: RobotMode,
}

/// One injector report.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InjectorState {
    /// When it was sampled (ns).
    pub time_ns: u64,
    /// Axial load-cell force (N, positive = resistance to insertion).
    pub force_n: f64,
    /// True while the needle is held by the syringe mount.
    pub needle_attached: bool,
}

/// What an image shows.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum ImageKind {
    /// The spine, robot out of the field (one per view).
    Spine,
    /// The injection device at taught configuration `j`.
    Device {
        /// Configuration index.
        config: u8,
    },
}

/// An X-ray image arrived (its pixels go to the log and the registration worker, not here).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageArrived {
    /// The request this answers.
    pub request_id: u32,
    /// The image's id (the log's key for its pixels).
    pub image_id: u32,
    /// The C-arm view the image was taken in.
    pub view: u8,
    /// What it shows.
    pub kind: ImageKind,
}

/// The pose of one registered vertebra, as the registration worker reports it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegisteredObject {
    /// The plan's vertebra index.
    pub vertebra: u8,
    /// `T^SF_CT` for this vertebra: maps its pre-operative CT coordinates into the patient
    /// reference frame.
    pub sf_from_ct: RawPose<PatientRef, Ct>,
    /// Motion relative to the neighbouring registered vertebra since the CT (mm).
    pub intervertebral_mm: f64,
    /// …(rad).
    pub intervertebral_rad: f64,
}

/// Quality metrics of a registration, verified by the controller before any motion.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegistrationMetrics {
    /// Final patch gradient-NCC cost per view (1 − NCC).
    pub view_cost: Vec<f64, MAX_VIEWS>,
    /// True when every object's optimisation met its convergence tolerance.
    pub converged: bool,
    /// Spread of the final CMA-ES population, translation (mm, largest over objects).
    pub spread_mm: f64,
    /// …rotation (rad).
    pub spread_rad: f64,
}

/// The registration worker's answer.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegistrationResult {
    /// The request this answers.
    pub request_id: u32,
    /// Every registered vertebra.
    pub objects: Vec<RegisteredObject, MAX_TARGETS>,
    /// The registered device pose at each taught configuration, in `SF` (`T^SF_D`), from the
    /// images alone; compared with tracker × calibration.
    pub device_in_sf: Vec<RawPose<PatientRef, Device>, MAX_CONFIGS>,
    /// Quality metrics.
    pub metrics: RegistrationMetrics,
}

/// Operator input (pendant, foot switch, console).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Operator {
    /// The C-arm is in position for view `k`.
    ConfirmView(u8),
    /// Pause: zero velocity and Hold (resumable with `Resume`).
    Pause,
    /// Resume from Hold.
    Resume,
    /// Retract the needle along the line now (from Hold or SafeStop).
    Retract,
    /// Abort the procedure: zero velocity, SafeStop.
    Abort,
    /// Emergency stop pressed.
    EStop,
}

/// Every input event of the controller.
///
/// `P` and `R` hold the two large events: the plan (about 5 KB inline) and a registration
/// result (about 1 KB). The controller takes them inline (the defaults, [`Event`] as written
/// everywhere); a host with a heap may keep them boxed, as the procedure log does
/// (`Event<Box<Plan>, Box<RegistrationResult>>`), so that an event is a hundred-odd bytes to
/// store and move. Both forms serialise to the same bytes (serde encodes a box as its content).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(clippy::large_enum_variant)] // the plan arrives once; no queue holds events
pub enum Event<P = Plan, R = RegistrationResult> {
    /// Load and validate a plan (Idle only).
    LoadPlan(P),
    /// An optical-tracker frame.
    Tracker(TrackerSample),
    /// A robot state report: also the control-cycle tick.
    Robot(RobotState),
    /// An injector report.
    Injector(InjectorState),
    /// An X-ray image arrived.
    Image(ImageArrived),
    /// A registration result.
    Registration(R),
    /// Operator input.
    Operator(Operator),
}

/// One controller input as a log records it: `handle_event(now, event)` or
/// `handle_timeout(now)`. `P` and `R` as for [`Event`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(clippy::large_enum_variant)] // the plan event is large; inputs are handled one at a time
pub enum Input<P = Plan, R = RegistrationResult> {
    /// [`crate::Controller::handle_event`].
    Event(Event<P, R>),
    /// [`crate::Controller::handle_timeout`].
    Timeout,
}

impl<P, R> Event<P, R> {
    /// The same event with the plan or registration result passed through `plan` or
    /// `registration` (e.g. to box or unbox it); every other event is cloned.
    pub fn convert<P2, R2>(&self, plan: impl FnOnce(&P) -> P2, registration: impl FnOnce(&R) -> R2) -> Event<P2, R2> {
        match self {
            Event::LoadPlan(p) => Event::LoadPlan(plan(p)),
            Event::Tracker(s) => Event::Tracker(s.clone()),
            Event::Robot(s) => Event::Robot(s.clone()),
            Event::Injector(s) => Event::Injector(s.clone()),
            Event::Image(i) => Event::Image(i.clone()),
            Event::Registration(r) => Event::Registration(registration(r)),
            Event::Operator(o) => Event::Operator(*o),
        }
    }
}

impl<P, R> Input<P, R> {
    /// The same input with its event converted as by [`Event::convert`].
    pub fn convert<P2, R2>(&self, plan: impl FnOnce(&P) -> P2, registration: impl FnOnce(&R) -> R2) -> Input<P2, R2> {
        match self {
            Input::Event(e) => Input::Event(e.convert(plan, registration)),
            Input::Timeout => Input::Timeout,
        }
    }
}
