//! The simulated world and its discrete-event loop.

use foramen_controller::config::{Calibration, ControllerConfig, Plan, PlanTarget, Side};
use foramen_controller::event::{
    Event, InjectorState, Operator, RegisteredObject, RegistrationMetrics, RegistrationResult, RobotMode, RobotState,
    TrackerSample,
};
use foramen_controller::kinematics::{DhParams, Kinematics, RobotModel};
use foramen_controller::output::{Command, Decision, Hazard, Trace};
use foramen_controller::{Controller, PhaseKind};
use foramen_drivers::{Carm, DeviceError, ImageRequest, Injector, Robot, Tracker as _};
use foramen_geometry::{
    ConvexZone, Ct, Device, DeviceMarker, Flange, Line, NeedleTip, PatientRef, Point, Pose, RobotBase, Tracker,
};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

mod breathing;
mod devices;
mod display;

use foramen_geometry::Carm as CarmFrame;
mod faults;
mod link;
mod needle;
mod or;

pub use breathing::{Breathing, GATE_JITTER_NS, RespiratoryGate};
pub use devices::SimDevices;
pub use display::{DisplayCounts, DisplayLink, NEEDLE_PERIOD_NS, SlicerDisplay};
pub use faults::{FaultRecord, FaultState, Faulty};
pub use link::{CarmLink, DeviceSet, DeviceSetError, LinkError, RobotLink, TrackerLink};
pub use needle::{MOUNT_RAD, MOUNT_SD_RAD, NeedleDeflection, SCALE_SD};
pub use or::{ObjectError, Observations, OperatingRoom, OrSettings, RegistrationReport, RelativeOffset};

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

/// A fault injected into the simulated OR. Each fires once: the depth-triggered ones when the
/// true tip first reaches `at_depth_mm` past the skin entry during an insertion (the first
/// insertion, in practice), measured against ground truth.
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
    /// The patient (and the reference marker fixed to it) moves by `offset_mm` (robot base
    /// frame) at `at_depth_mm`, after the registration was verified.
    PatientMotion {
        /// Depth at which the patient moves (mm).
        at_depth_mm: f64,
        /// The rigid shift (mm, robot base frame).
        offset_mm: [f64; 3],
    },
    /// The load cell reads `force_n` for `duration_ns` from `at_depth_mm`.
    ForceSpike {
        /// Depth at which the spike starts (mm).
        at_depth_mm: f64,
        /// The force read (N).
        force_n: f64,
        /// How long it lasts (ns).
        duration_ns: u64,
    },
    /// The e-stop button (in the robot's e-stop chain) is pressed at `at_depth_mm` and released
    /// `release_after_ns` later: the robot brakes and reports an emergency stop meanwhile.
    EStop {
        /// Depth at which it is pressed (mm).
        at_depth_mm: f64,
        /// When it is released (ns after it was pressed).
        release_after_ns: u64,
    },
    /// The robot's own safety system makes a protective stop for `duration_ns` from
    /// `at_depth_mm` (it brakes, reports the stop and ignores commands, then is re-enabled).
    ProtectiveStop {
        /// Depth at which it stops (mm).
        at_depth_mm: f64,
        /// How long until it is re-enabled (ns).
        duration_ns: u64,
    },
    /// The C-arm takes the `nth_request`-th image request (0-based) but its image never
    /// arrives.
    LostImage {
        /// Which request (0-based, in order of the controller's requests).
        nth_request: u32,
    },
    /// The robot's state stream freezes for `duration_ns` from `at_depth_mm`: it repeats its
    /// last report (timestamp and all) while the robot goes on executing its last command
    /// until that command's hold time ends.
    StaleRobot {
        /// Depth at which it freezes (mm).
        at_depth_mm: f64,
        /// How long (ns).
        duration_ns: u64,
    },
}

impl Fault {
    /// The depth into an insertion that triggers it (mm), for the depth-triggered faults.
    #[must_use]
    pub fn at_depth_mm(&self) -> Option<f64> {
        match *self {
            Fault::TrackerDropout { at_depth_mm, .. }
            | Fault::PatientMotion { at_depth_mm, .. }
            | Fault::ForceSpike { at_depth_mm, .. }
            | Fault::EStop { at_depth_mm, .. }
            | Fault::ProtectiveStop { at_depth_mm, .. }
            | Fault::StaleRobot { at_depth_mm, .. } => Some(at_depth_mm),
            Fault::LostImage { .. } => None,
        }
    }

    /// How long its effect lasts (ns), for the faults with a duration.
    #[must_use]
    pub fn duration_ns(&self) -> Option<u64> {
        match *self {
            Fault::TrackerDropout { duration_ns, .. }
            | Fault::ForceSpike { duration_ns, .. }
            | Fault::ProtectiveStop { duration_ns, .. }
            | Fault::StaleRobot { duration_ns, .. } => Some(duration_ns),
            Fault::EStop { release_after_ns, .. } => Some(release_after_ns),
            Fault::PatientMotion { .. } | Fault::LostImage { .. } => None,
        }
    }

    /// What is injected, in words (for the report).
    #[must_use]
    pub fn describe(&self) -> String {
        let ms = |ns: u64| ns as f64 * 1e-6;
        match *self {
            Fault::TrackerDropout {
                at_depth_mm,
                duration_ns,
            } => format!(
                "device marker occluded for {:.0} ms at {at_depth_mm} mm",
                ms(duration_ns)
            ),
            Fault::PatientMotion { at_depth_mm, offset_mm } => format!(
                "patient moved by ({:.1}, {:.1}, {:.1}) mm at {at_depth_mm} mm",
                offset_mm[0], offset_mm[1], offset_mm[2]
            ),
            Fault::ForceSpike {
                at_depth_mm,
                force_n,
                duration_ns,
            } => format!(
                "load cell reads {force_n} N for {:.0} ms at {at_depth_mm} mm",
                ms(duration_ns)
            ),
            Fault::EStop {
                at_depth_mm,
                release_after_ns,
            } => format!(
                "e-stop pressed at {at_depth_mm} mm, released after {:.0} ms",
                ms(release_after_ns)
            ),
            Fault::ProtectiveStop {
                at_depth_mm,
                duration_ns,
            } => format!(
                "robot protective stop at {at_depth_mm} mm, re-enabled after {:.0} ms",
                ms(duration_ns)
            ),
            Fault::LostImage { nth_request } => format!("image of request #{nth_request} (0-based) lost"),
            Fault::StaleRobot {
                at_depth_mm,
                duration_ns,
            } => format!(
                "robot state stream frozen for {:.0} ms at {at_depth_mm} mm",
                ms(duration_ns)
            ),
        }
    }
}

/// The documented fault scenarios of `foramen simulate --fault NAME` (the table in
/// docs/simulation.md): what each injects, and when.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum FaultScenario {
    /// The device marker is occluded for 1 s, 10 mm into the first insertion.
    TrackerDropout,
    /// The patient moves by (2, 2, 0) mm (2.8 mm) 10 mm into the first insertion.
    PatientMotion,
    /// The registration result fails verification (device pose off by 5 mm).
    BadRegistration,
    /// The load cell reads 25 N for 50 ms, 10 mm into the first insertion.
    ForceSpike,
    /// The e-stop is pressed 10 mm into the first insertion and released 3 s later.
    EStop,
    /// The robot makes a protective stop 10 mm into the first insertion, re-enabled after 1 s.
    ProtectiveStop,
    /// The second image (the device at configuration 0 in view 0) never arrives.
    LostImage,
    /// The robot's state stream freezes for 200 ms, 10 mm into the first insertion.
    StaleRobot,
}

impl FaultScenario {
    /// Every scenario, in the table's order.
    pub const ALL: [FaultScenario; 8] = [
        FaultScenario::TrackerDropout,
        FaultScenario::PatientMotion,
        FaultScenario::BadRegistration,
        FaultScenario::ForceSpike,
        FaultScenario::EStop,
        FaultScenario::ProtectiveStop,
        FaultScenario::LostImage,
        FaultScenario::StaleRobot,
    ];

    /// Its `--fault` name.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            FaultScenario::TrackerDropout => "tracker-dropout",
            FaultScenario::PatientMotion => "patient-motion",
            FaultScenario::BadRegistration => "bad-registration",
            FaultScenario::ForceSpike => "force-spike",
            FaultScenario::EStop => "e-stop",
            FaultScenario::ProtectiveStop => "protective-stop",
            FaultScenario::LostImage => "lost-image",
            FaultScenario::StaleRobot => "stale-robot",
        }
    }

    /// Adds the scenario's fault to `cfg` (the fault is then part of the configuration that
    /// the procedure log records).
    pub fn apply(self, cfg: &mut ScenarioConfig) {
        const AT: f64 = 10.0;
        let fault = match self {
            FaultScenario::TrackerDropout => Fault::TrackerDropout {
                at_depth_mm: AT,
                duration_ns: S,
            },
            FaultScenario::PatientMotion => Fault::PatientMotion {
                at_depth_mm: AT,
                offset_mm: [2.0, 2.0, 0.0],
            },
            FaultScenario::BadRegistration => {
                cfg.registration = RegistrationSource::Mislabelled;
                return;
            }
            FaultScenario::ForceSpike => Fault::ForceSpike {
                at_depth_mm: AT,
                force_n: 25.0,
                duration_ns: 50 * MS,
            },
            FaultScenario::EStop => Fault::EStop {
                at_depth_mm: AT,
                release_after_ns: 3 * S,
            },
            FaultScenario::ProtectiveStop => Fault::ProtectiveStop {
                at_depth_mm: AT,
                duration_ns: S,
            },
            FaultScenario::LostImage => Fault::LostImage { nth_request: 1 },
            FaultScenario::StaleRobot => Fault::StaleRobot {
                at_depth_mm: AT,
                duration_ns: 200 * MS,
            },
        };
        cfg.faults.push(fault);
    }
}

/// How a procedure is expected to end (the documented outcome of a fault scenario).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ExpectedEnd {
    /// The final phase.
    pub phase: PhaseKind,
    /// For [`PhaseKind::Done`]: whether it ended by abort (a retract after a SafeStop).
    pub aborted: bool,
    /// Targets left without an insertion in a procedure that reaches Done unaborted (an
    /// aborted or held procedure completes none here: every fault strikes in the first
    /// insertion).
    pub skipped_targets: usize,
}

impl ExpectedEnd {
    /// Whether `o` ended this way, for a plan of `targets` targets.
    #[must_use]
    pub fn matches(&self, o: &RunOutcome, targets: usize) -> bool {
        o.final_phase == self.phase && o.aborted == self.aborted && o.targets.len() == self.completed(targets)
    }

    /// Insertions completed, for a plan of `targets` targets.
    #[must_use]
    pub fn completed(&self, targets: usize) -> usize {
        if self.phase == PhaseKind::Done && !self.aborted {
            targets.saturating_sub(self.skipped_targets)
        } else {
            0
        }
    }

    /// In words.
    #[must_use]
    pub fn describe(&self, targets: usize) -> String {
        let n = self.completed(targets);
        match (self.phase, self.aborted) {
            (PhaseKind::Done, true) => format!("Done (aborted), {n} of {targets} targets"),
            (p, _) => format!("{p:?}, {n} of {targets} targets"),
        }
    }
}

impl ScenarioConfig {
    /// The documented end of this scenario (docs/simulation.md, the fault table), given the
    /// scripted operator of [`Scenario::run`]: Done with every target when nothing is injected
    /// or the fault is transient (tracker dropout, protective stop, lost image, stale robot
    /// state: the guard holds, the operator resumes once the data is back); Done without the
    /// first target after patient motion or a force spike in tissue (the guard holds, the
    /// operator retracts that needle along its axis; the procedure goes on, re-registering
    /// after patient motion); Done (aborted) after an e-stop (SafeStop, then a retract); Hold
    /// after a registration that fails verification (no motion toward the patient; a person
    /// must re-check the views).
    #[must_use]
    pub fn expected_end(&self) -> ExpectedEnd {
        let mut e = ExpectedEnd {
            phase: PhaseKind::Done,
            aborted: false,
            skipped_targets: 0,
        };
        if self.registration == RegistrationSource::Mislabelled {
            e.phase = PhaseKind::Hold;
            return e;
        }
        for f in &self.faults {
            match f {
                Fault::PatientMotion { .. } | Fault::ForceSpike { .. } => e.skipped_targets += 1,
                Fault::EStop { .. } => e.aborted = true,
                Fault::TrackerDropout { .. }
                | Fault::ProtectiveStop { .. }
                | Fault::LostImage { .. }
                | Fault::StaleRobot { .. } => {}
            }
        }
        e
    }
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
    /// How many times the scripted operator answers a rejected registration (an H1 hold before
    /// any line motion) by re-acquiring: Resume, which takes new images in every view and asks
    /// for a new registration, as a person re-checks the views and re-shoots them. After that
    /// many rejections the hold is left to a person, which ends the run.
    pub reacquisitions: u8,
    /// The patient's breathing: peak anterior–posterior displacement of the anatomy against
    /// the patient reference marker (mm; half of it cranio-caudal; [`Breathing`]). 0, the
    /// default: a still patient, as the paper assumes (the library's tests keep that idealised
    /// world; `foramen simulate` defaults to 0.5 mm, gated).
    pub breathing_mm: f64,
    /// Whether the C-arm's exposures are respiratory-gated ([`RespiratoryGate`]: each taken as
    /// the anatomy passes its mean position; true, the default) or taken at whatever phase the
    /// patient is in. Nothing changes for a still patient.
    pub respiratory_gating: bool,
    /// The needle type's lateral tip deflection at 60 mm inserted (mm; [`NeedleDeflection`]).
    /// 0, the default: a straight needle (`foramen simulate` defaults to 0.5 mm, compensated).
    pub deflection_mm: f64,
    /// Whether the host gives each planned target the bend it predicts
    /// ([`NeedleDeflection::predicted_offset`]) for the controller to aim around (true, the
    /// default); false aims the straight shaft at the target.
    pub compensate_deflection: bool,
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
            reacquisitions: 1,
            breathing_mm: 0.0,
            respiratory_gating: true,
            deflection_mm: 0.0,
            compensate_deflection: true,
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
/// target (where the anatomy is then), `B` the target the controller believed (the plan's
/// target through the registration it held), `Ĉ` the tip the controller's calibration puts at
/// the true device-marker pose (as a noise-free tracker would show it; with the predicted bend
/// of [`foramen_controller::config::PlanTarget::tip_offset_mm`] when the host compensates), `T`
/// the needle's true tip and `p̂` that predicted bend at the true rigid tip, the five vectors
/// (`SF`, mm)
///
/// * registration `B − P̄`: the registered vs the true pose of the target's vertebra, at the
///   target, `P̄` the true target on the still anatomy (its mean position, what the images
///   average over);
/// * motion `P̄ − P`: where the breathing has the target when the insertion completes
///   ([`Breathing`]; zero for a still patient);
/// * calibration `R + p̂ − Ĉ`: the controller's marker → tip calibration vs the true chain, at
///   the tip, `R` the rigid tip (the shaft's straight end, where the robot holds it);
/// * deflection `T − R − p̂`: how far the needle bent beyond the bend the host predicted
///   ([`NeedleDeflection`]; zero for a straight needle; the whole bend without compensation);
/// * control `Ĉ − B`: where the controller put its (noise-free) tip vs the target it believed;
///   it holds tracker noise, filtering and the closed loop's residual;
///
/// sum exactly to the tip error vector `T − P`.
#[derive(Copy, Clone, Debug, PartialEq, Default)]
pub struct ErrorBudget {
    /// `B − P̄` (mm, `SF`).
    pub registration: [f64; 3],
    /// `P̄ − P` (mm, `SF`).
    pub motion: [f64; 3],
    /// `R + p̂ − Ĉ` (mm, `SF`).
    pub calibration: [f64; 3],
    /// `T − R − p̂` (mm, `SF`).
    pub deflection: [f64; 3],
    /// `Ĉ − B` (mm, `SF`).
    pub control: [f64; 3],
    /// Angle between the believed and the true planned line on the still anatomy (deg).
    pub registration_deg: f64,
    /// Angle between the needle axis the calibration implies and the true one (deg).
    pub calibration_deg: f64,
    /// Angle between the calibration's needle axis and the believed line (deg).
    pub control_deg: f64,
}

impl ErrorBudget {
    /// The tip error vector `T − P`: the sum of the five parts (mm, `SF`).
    #[must_use]
    pub fn total(&self) -> [f64; 3] {
        [0, 1, 2]
            .map(|k| self.registration[k] + self.motion[k] + self.calibration[k] + self.deflection[k] + self.control[k])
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
    /// Whether the final Done followed an abort (a retract after a SafeStop).
    pub aborted: bool,
    /// Every injected fault that fired: when, and what was injected.
    pub faults: Vec<FaultRecord>,
    /// What the scripted operator did (time, input).
    pub operator: Vec<(u64, Operator)>,
    /// The patient's breathing in this run (truth).
    pub breathing: Breathing,
    /// Whether the exposures were respiratory-gated ([`ScenarioConfig::respiratory_gating`]).
    pub respiratory_gated: bool,
    /// The needles' deflection in this run (truth).
    pub deflection: NeedleDeflection,
    /// Whether the host gave the controller the bends it predicted
    /// ([`ScenarioConfig::compensate_deflection`]).
    pub deflection_compensated: bool,
    /// The controller's refusal of the plan (H9), if it refused it: the target, the check,
    /// the value and the limit.
    pub plan_rejected: Option<(u8, foramen_controller::output::PlanCheck, f64, f64)>,
}

/// A host-side input the loop will feed (the registration worker's answer, the operator's
/// confirmation), with its arrival time.
#[derive(Clone, Debug)]
enum Pending {
    Registration(Box<RegistrationResult>),
    Operator(Operator),
}

/// One simulated procedure: world, devices, operator and controller. The loop ([`Scenario::run`])
/// is the runtime: it owns the clock, reaches the devices only through the device traits of
/// [`foramen_drivers`] (with the configured faults injected by [`Faulty`]), feeds their readings
/// to the controller and carries out its commands.
pub struct Scenario {
    cfg: ScenarioConfig,
    /// The controller under test.
    pub controller: Controller,
    plan: Plan,
    /// The simulated devices and the truth they share; the loop reaches them only through the
    /// device traits (wrapped by [`Faulty`]).
    dev: SimDevices,
    faults: FaultState,
    pending: Vec<(u64, Pending)>,
    last_visible_ns: u64,
    /// Device errors (time, device, message); the simulated devices raise none.
    pub device_errors: Vec<(u64, &'static str, String)>,
    /// Every input fed to the controller, in order, with its time (the procedure log).
    pub inputs: Vec<(u64, Input)>,
    /// Every command the controller produced, in order.
    pub commands: Vec<Command>,
    /// Every trace record, in order.
    pub traces: Vec<Trace>,
    /// Receives every step as it happens (the procedure recorder, on the live path).
    pub sink: Option<Box<dyn StepSink>>,
    /// The robot over the wire (its protocol driver and emulator), if set: the loop then
    /// reaches the robot through it, and its emulated controller integrates these devices'
    /// joints; `None`: the simulated robot directly.
    pub robot_link: Option<Box<dyn RobotLink>>,
    /// The tracker over the wire (its protocol driver and emulator), if set: the simulated
    /// tracker's frames then reach the loop through it; `None`: directly.
    pub tracker_link: Option<Box<dyn TrackerLink>>,
    /// The C-arm over the wire (an emulated C-arm pushing to our image receiver), if set: the
    /// simulated C-arm's images then reach the loop, and the registration, through it.
    pub carm_link: Option<Box<dyn CarmLink>>,
    /// The navigation display (3D Slicer over OpenIGTLink), if set: sent the plan, the needle
    /// and the registered X-rays ([`DisplayLink`]); output only, never read back.
    pub display_link: Option<Box<dyn DisplayLink>>,
    /// What the display refused (time, message): kept apart from the device errors, never
    /// given to the controller.
    pub display_errors: Vec<(u64, String)>,
    display_next_ns: u64,
    displayed_request: Option<u32>,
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
                tip_offset_mm: [0.0; 3],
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
        let dev = SimDevices::new(devices::DeviceSetup {
            rng,
            true_kin,
            q: q0,
            period: config.motion.control_period_ns,
            flange_from_tip,
            flange_from_marker,
            marker_from_device,
            rb_from_tracker,
            rb_from_sf,
            sf_from_ct,
            breathing: Breathing::draw(cfg.breathing_mm, cfg.seed),
            gate: cfg.respiratory_gating.then(|| RespiratoryGate::new(cfg.seed)),
            tracker_noise_mm: cfg.tracker_noise_mm,
            tracker_rot_noise_rad: cfg.tracker_rot_noise_rad,
            tracker_rate_hz: cfg.tracker_rate_hz,
            tracker_latency_ns: cfg.tracker_latency_ns,
            render: cfg.registration == RegistrationSource::Pipeline,
        });
        let mut s = Self {
            controller: Controller::new(config),
            faults: FaultState::new(&cfg.faults),
            cfg,
            plan,
            dev,
            pending: Vec::new(),
            last_visible_ns: 0,
            device_errors: Vec::new(),
            inputs: Vec::new(),
            commands: Vec::new(),
            traces: Vec::new(),
            sink: None,
            robot_link: None,
            tracker_link: None,
            carm_link: None,
            display_link: None,
            display_errors: Vec::new(),
            display_next_ns: 0,
            displayed_request: None,
        };
        s.aim_around_the_bend();
        s
    }

    /// Gives every planned target the bend the host predicts for its needle at the target's
    /// depth ([`NeedleDeflection::predicted_offset`]), or none when
    /// [`ScenarioConfig::compensate_deflection`] is off or the needles are straight.
    fn aim_around_the_bend(&mut self) {
        let deflection = self.deflection();
        let on = self.cfg.compensate_deflection;
        for t in &mut self.plan.targets {
            t.tip_offset_mm = if on {
                deflection.predicted_offset(t.line.length())
            } else {
                [0.0; 3]
            };
        }
    }

    /// Hands `f` the display, if there is one, and keeps its error apart.
    fn display(&mut self, now: u64, f: impl FnOnce(&mut dyn DisplayLink) -> Result<(), LinkError>) {
        if let Some(d) = self.display_link.as_deref_mut()
            && let Err(e) = f(d)
        {
            self.display_errors.push((now, e.to_string()));
        }
    }

    /// The needle as the controller measures it (the tracker sample `s` through its
    /// calibration and the predicted bend), in the CT through the registered pose of the
    /// vertebra of the target being worked on, at most every [`NEEDLE_PERIOD_NS`].
    fn display_needle(&mut self, now: u64, s: &TrackerSample) {
        if self.display_link.is_none() || now < self.display_next_ns {
            return;
        }
        let Some((target, _)) = self.controller.active_geometry() else {
            return;
        };
        let Some(t) = self.plan.targets.get(usize::from(target)) else {
            return;
        };
        let offset = t.tip_offset_mm;
        let Some(sf_from_ct) = self.controller.permit().and_then(|p| p.sf_from_ct(t.vertebra)) else {
            return;
        };
        let (Some(m), Some(p)) = (s.device_marker, s.patient_marker) else {
            return;
        };
        let (Ok(m), Ok(p), Ok(marker_from_tip)) = (
            m.validate(),
            p.validate(),
            self.controller.config().calibration.marker_from_tip.validate(),
        ) else {
            return;
        };
        let bend: Pose<NeedleTip, NeedleTip> = Pose::from_parts(
            Vector3::new(offset[0], offset[1], offset[2]),
            UnitQuaternion::identity(),
        );
        let ct_from_tip = sf_from_ct.inverse() * p.inverse() * m * marker_from_tip * bend;
        // The next slot on the 20 Hz grid (a tracker frame every 16.7 ms then lands in each).
        self.display_next_ns = (now / NEEDLE_PERIOD_NS + 1).saturating_mul(NEEDLE_PERIOD_NS);
        self.display(now, |d| d.needle(now, &ct_from_tip));
    }

    /// After the registration answering `request` was fed: if the controller verified it
    /// (and it is the pipeline's), each view's spine image, placed by the registration.
    fn display_registration(&mut self, now: u64, request: u32) {
        if self.display_link.is_none()
            || self.displayed_request == Some(request)
            || self.controller.permit().map(|p| p.request_id()) != Some(request)
        {
            return;
        }
        self.displayed_request = Some(request);
        let Some(or) = self.dev.or.as_ref() else {
            return;
        };
        let Some(out) = or.output.as_ref().filter(|o| o.result.request_id == request) else {
            return;
        };
        let geometry = or.settings().carm.detector();
        let ct_from_c0 = out.rigid_spine.inverse();
        let shots: Vec<(foramen_imaging::image::Image, Pose<Ct, CarmFrame>)> = or
            .observations
            .spine
            .iter()
            .enumerate()
            .filter_map(|(k, img)| {
                let img = img.as_ref()?;
                let c0_from_ck = match k {
                    0 => Pose::<CarmFrame, CarmFrame>::identity(),
                    _ => {
                        let v = out.views.get(k)?.inverse();
                        Pose::from_parts(v.translation(), v.rotation())
                    }
                };
                Some((img.clone(), ct_from_c0 * c0_from_ck))
            })
            .collect();
        for (img, ct_from_carm) in &shots {
            self.display(now, |d| d.xray(now, img, &geometry, ct_from_carm));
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
        self.dev.true_tip_sf()
    }

    /// The plan's line of target `t` in `SF` at time `at_ns` (truth: the anatomy where the
    /// breathing has it then).
    #[must_use]
    pub fn true_line(&self, t: usize, at_ns: u64) -> Line<PatientRef> {
        self.line_on(t, &self.true_sf_from_ct_of(t, at_ns))
    }

    /// The plan's line of target `t` in `SF` on the still anatomy (its mean position).
    #[must_use]
    pub fn true_mean_line(&self, t: usize) -> Line<PatientRef> {
        self.line_on(t, &self.true_mean_sf_from_ct_of(t))
    }

    fn line_on(&self, t: usize, sf_from_ct: &Pose<PatientRef, Ct>) -> Line<PatientRef> {
        let l = &self.plan.targets[t].line;
        Line {
            entry: *sf_from_ct * l.entry,
            target: *sf_from_ct * l.target,
        }
    }

    /// The simulated devices with the configured faults injected: the only way the loop
    /// reaches a device.
    fn devices(&mut self) -> Faulty<'_, DeviceSet<'_>> {
        Faulty {
            inner: DeviceSet {
                sim: &mut self.dev,
                robot: self.robot_link.as_deref_mut(),
                tracker: self.tracker_link.as_deref_mut(),
                carm: self.carm_link.as_deref_mut(),
            },
            state: &mut self.faults,
        }
    }

    /// Notes a device error (a simulated device raises none; a real one's would show here).
    fn device_error<E: DeviceError>(&mut self, now: u64, device: &'static str, r: Result<(), E>) {
        if let Err(e) = r {
            self.device_errors.push((now, device, format!("{e} ({:?})", e.kind())));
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

    /// The needles' deflection of this run.
    fn deflection(&self) -> NeedleDeflection {
        NeedleDeflection::new(self.cfg.deflection_mm, self.cfg.seed)
    }

    /// Carries out one command through the device traits (the registration request goes to
    /// the registration worker, on the host).
    fn execute(&mut self, now: u64, c: &Command) {
        match c {
            Command::JointVelocity { qd, .. } => {
                // speedj with a two-cycle hold: the robot stops if the host goes quiet.
                let hold = 2 * self.period();
                let r = self.devices().command_joint_velocity(now, qd, hold);
                self.device_error(now, "robot", r);
            }
            Command::Stop { .. } => {
                let r = Robot::stop(&mut self.devices(), now);
                self.device_error(now, "robot", r);
            }
            Command::PositionCarm { view } => {
                let r = self.devices().position(now, *view);
                self.device_error(now, "C-arm", r);
                // The operator confirms the C-arm in position.
                self.pending
                    .push((now + 2 * S, Pending::Operator(Operator::ConfirmView(*view))));
            }
            Command::AcquireImage { request_id, view, kind } => {
                let request = ImageRequest {
                    request_id: *request_id,
                    view: *view,
                    kind: *kind,
                };
                let r = self.devices().request_image(now, &request);
                self.device_error(now, "C-arm", r);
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
                let r = self.devices().release_needle(now);
                self.device_error(now, "injector", r);
            }
            Command::Alarm { .. } => {}
        }
    }

    /// The registration worker's answer to `request_id` (see [`RegistrationSource`]).
    pub fn registration_result(&mut self, request_id: u32) -> RegistrationResult {
        let mut objects = heapless::Vec::new();
        let _ = objects.push(RegisteredObject {
            vertebra: 0,
            sf_from_ct: self.dev.sf_from_ct.to_raw(),
            intervertebral_mm: 0.0,
            intervertebral_rad: 0.0,
        });
        // The device's true pose (a registration sees the device, not the calibration).
        let marker_from_device = self.dev.marker_from_device;
        let mut device_in_sf = heapless::Vec::new();
        let configs = self.controller.config().acquisition.configs.clone();
        for q in &configs {
            let sf_from_marker =
                self.dev.rb_from_sf.inverse() * self.dev.true_kin.forward(q) * self.dev.flange_from_marker;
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
    /// once the `speedj` timeout of two periods has passed) and returns its state report
    /// (the simulated robot's physics, without its schedule or injected faults; for test
    /// drivers that run their own schedule).
    pub fn robot_tick(&mut self, now: u64) -> RobotState {
        self.dev.tick(now)
    }

    /// The scenario's simulated devices (the true robot, tracker, injector and C-arm and the
    /// truth they share), for an emulator that serves them over a device protocol and runs its
    /// own schedule.
    #[must_use]
    pub fn into_devices(self) -> SimDevices {
        self.dev
    }

    /// Moves the patient (and its reference marker) by `offset` mm in the robot base frame.
    pub fn move_patient(&mut self, offset: Vector3<f64>) {
        self.dev.move_patient(offset);
    }

    /// Occludes the device marker until `until_ns` (measurement time).
    pub fn occlude_until(&mut self, until_ns: u64) {
        self.dev.occluded_until = Some(until_ns);
    }

    /// Whether the needle is still held by the injector (the simulated injector's state).
    #[must_use]
    pub fn needle_attached(&self) -> bool {
        self.dev.needle_attached()
    }

    /// The true line of the tissue the needle is in: the controller's active target (the
    /// simulated tissue lies along the planned lines).
    fn update_active_line(&mut self, now: u64) {
        self.dev.active_line = self
            .controller
            .active_geometry()
            .map(|(t, _)| self.true_line(usize::from(t), now));
    }

    /// The injector's reading now (force from the true depth along the active line; the
    /// simulated injector's physics, without its schedule or injected faults).
    pub fn injector_state(&mut self, now: u64) -> InjectorState {
        self.update_active_line(now);
        self.dev.reading(now)
    }

    /// Delivers every device answer (images, needle release) and host input (registration
    /// result, operator confirmation) due at or before `now`, in order of their times; returns
    /// how many.
    pub fn deliver_due(&mut self, now: u64) -> usize {
        let mut n = usize::from(self.dev.apply_due_release(now));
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
        let mut images = Vec::new();
        loop {
            match self.devices().poll_image(now) {
                Ok(Some(img)) => images.push(img),
                Ok(None) => break,
                Err(e) => {
                    self.device_error(now, "C-arm", Err(e));
                    break;
                }
            }
        }
        n += due.len() + images.len();
        // Images first (the C-arm answered before the host at the same instant).
        for img in images {
            self.feed(now, Input::Event(Event::Image(img.arrived)));
        }
        for (_, p) in due {
            match p {
                Pending::Registration(r) => {
                    let request = r.request_id;
                    self.feed(now, Input::Event(Event::Registration(*r)));
                    self.display_registration(now, request);
                }
                Pending::Operator(o) => self.feed(now, Input::Event(Event::Operator(o))),
            }
        }
        n
    }

    /// The time of the earliest device answer or host input due, if any.
    #[must_use]
    pub fn next_due(&self) -> Option<u64> {
        let host = self.pending.iter().map(|(t, _)| *t).min();
        [host, self.dev.image_due(), self.dev.release_due()]
            .into_iter()
            .flatten()
            .min()
    }

    /// Re-arms the injector with a fresh needle (after an insertion completed).
    pub fn reload_needle(&mut self) {
        self.dev.reload_needle();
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
    /// is missing while occluded; the simulated tracker's physics, without its schedule or
    /// injected faults).
    pub fn tracker_sample(&mut self, measured_at: u64) -> TrackerSample {
        self.dev.measure(measured_at)
    }

    /// The scripted operator's input, recorded.
    fn operate(&mut self, now: u64, o: Operator, log: &mut Vec<(u64, Operator)>) {
        log.push((now, o));
        self.feed(now, Input::Event(Event::Operator(o)));
    }

    /// Runs the procedure to Done, Fault or the time limit (or a Hold or SafeStop that the
    /// scripted operator does not resolve), and measures it against ground truth.
    ///
    /// The scripted operator, 2 s into a Hold once every injected fault has been over for
    /// 100 ms: resumes after stale data (H5: tracker, robot state, a lost image) and after a
    /// robot protective stop or a pause (H8); resumes after patient motion (H6: re-acquisition,
    /// when the needle is outside) or else retracts; retracts after a force stop (H7);
    /// re-acquires after a rejected registration (H1) up to [`ScenarioConfig::reacquisitions`]
    /// times; leaves any other hold (H1 beyond that, H2, H3, H4, H10) to a person, which ends
    /// the run. 2 s
    /// into a SafeStop, once the robot is out of its e-stop, it retracts (ending the procedure,
    /// aborted); if that is refused the run ends.
    #[allow(clippy::too_many_lines)]
    pub fn run(&mut self) -> RunOutcome {
        let period = self.period();
        let mut now;
        let plan = self.plan.clone();
        self.feed(0, Input::Event(Event::LoadPlan(plan)));
        let lines: Vec<Line<Ct>> = self.plan.targets.iter().map(|t| t.line).collect();
        self.display(0, |d| d.plan(0, &lines));
        let mut outcome_targets = Vec::new();
        let mut max_lateral = 0.0f64;
        let mut max_tissue_speed = 0.0f64;
        let mut prev_tip: Option<(u64, Point<PatientRef>, u8)> = None;
        let mut moved_while_stale = false;
        let mut hold_since: Option<u64> = None;
        let mut reacquisitions_left = self.cfg.reacquisitions;
        let mut dropout_started = None;
        let mut operator_log = Vec::new();
        let mut robot_normal = true;
        // The line the controller last worked on (read from it, never written back).
        let mut believed_line: Option<(u8, Line<PatientRef>)> = None;
        let wall_start = std::time::Instant::now();
        loop {
            // The earliest of: robot report, tracker frame, injector reading, device answer or
            // host input, controller timeout.
            let robot_due = Robot::next_due(&self.devices()).unwrap_or(u64::MAX);
            let tracker_due = foramen_drivers::Tracker::next_due(&self.devices()).unwrap_or(u64::MAX);
            let injector_due = Injector::next_due(&self.devices()).unwrap_or(u64::MAX);
            let image_due = Carm::next_due(&self.devices()).unwrap_or(u64::MAX);
            let host_due = self.pending.iter().map(|(t, _)| *t).min().unwrap_or(u64::MAX);
            let pending_t = image_due.min(host_due);
            let timeout = self.controller.poll_timeout().unwrap_or(u64::MAX);
            now = robot_due.min(tracker_due).min(injector_due).min(pending_t).min(timeout);
            if now > self.cfg.max_time_ns {
                break;
            }
            if timeout == now {
                self.feed(now, Input::Timeout);
            }
            if robot_due == now {
                if let Some(pace) = self.cfg.pace {
                    let due = std::time::Duration::from_secs_f64(now as f64 * 1e-9 / pace.max(1e-6));
                    if let Some(wait) = due.checked_sub(wall_start.elapsed()) {
                        std::thread::sleep(wait);
                    }
                }
                let state = match Robot::poll_state(&mut self.devices(), now) {
                    Ok(s) => s,
                    Err(e) => {
                        self.device_error(now, "robot", Err(e));
                        None
                    }
                };
                if let Some(state) = state {
                    let qd = state.qd;
                    robot_normal = state.mode == RobotMode::Normal;
                    let max_age = self.controller.config().guards.tracker_max_age_ns;
                    let stale =
                        now.saturating_sub(self.last_visible_ns) > max_age + self.cfg.tracker_latency_ns + 3 * period;
                    if stale && self.last_visible_ns > 0 && qd.iter().any(|v| v.abs() > 0.0) {
                        moved_while_stale = true;
                    }
                    self.feed(now, Input::Event(Event::Robot(state)));
                }

                // Ground-truth bookkeeping.
                let phase = self.controller.phase().kind();
                if let Some((t, g)) = self.controller.active_geometry() {
                    believed_line = Some((t, g.line));
                    let line = self.true_line(usize::from(t), now);
                    let tip = self.true_tip_sf().origin();
                    let depth = line.depth_of(&tip);
                    let near_line = line.lateral_distance(&tip) < 5.0;
                    if prev_tip.is_some_and(|(_, _, pt)| pt != t) {
                        prev_tip = None;
                        // A new target (the last one completed, or was abandoned by a retract).
                        max_lateral = 0.0;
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
                    // Faults triggered by the true depth of an insertion.
                    if phase == PhaseKind::Insert {
                        for f in self.faults.arm_at_depth(now, depth) {
                            match f {
                                Fault::TrackerDropout { .. } => dropout_started = Some(now),
                                Fault::PatientMotion { offset_mm, .. } => {
                                    self.dev
                                        .move_patient(Vector3::new(offset_mm[0], offset_mm[1], offset_mm[2]));
                                    // The jump is the patient's, not a tip speed the robot drove.
                                    prev_tip = None;
                                }
                                Fault::EStop { .. } | Fault::ProtectiveStop { .. } => {
                                    // The robot brakes at once.
                                    let r = Robot::stop(&mut self.devices(), now);
                                    self.device_error(now, "robot", r);
                                }
                                Fault::ForceSpike { .. } | Fault::StaleRobot { .. } | Fault::LostImage { .. } => {}
                            }
                        }
                    }
                }
                let data_ok = self.dev.occluded_until.is_none_or(|t| now > t + 100 * MS)
                    && self.faults.clear_since(now, 100 * MS);
                match *self.controller.phase() {
                    foramen_controller::Phase::Hold { reason, .. } => {
                        let since = *hold_since.get_or_insert(now);
                        // The scripted operator acts on a hold after 2 s once data is back.
                        if now - since > 2 * S && data_ok {
                            match reason {
                                Hazard::H5Stale => self.operate(now, Operator::Resume, &mut operator_log),
                                Hazard::H8EStop if robot_normal => {
                                    self.operate(now, Operator::Resume, &mut operator_log);
                                }
                                Hazard::H6PatientMotion => {
                                    self.operate(now, Operator::Resume, &mut operator_log);
                                    if self.controller.phase().kind() == PhaseKind::Hold {
                                        self.operate(now, Operator::Retract, &mut operator_log);
                                    }
                                }
                                Hazard::H7Force => self.operate(now, Operator::Retract, &mut operator_log),
                                Hazard::H1Registration if reacquisitions_left > 0 => {
                                    reacquisitions_left -= 1;
                                    self.operate(now, Operator::Resume, &mut operator_log);
                                    if self.controller.phase().kind() == PhaseKind::Hold {
                                        break;
                                    }
                                }
                                _ => break,
                            }
                            hold_since = None;
                        }
                    }
                    foramen_controller::Phase::SafeStop { .. } => {
                        let since = *hold_since.get_or_insert(now);
                        if now - since > 2 * S && data_ok && robot_normal {
                            self.operate(now, Operator::Retract, &mut operator_log);
                            if self.controller.phase().kind() == PhaseKind::SafeStop {
                                break;
                            }
                            hold_since = None;
                        }
                    }
                    _ => hold_since = None,
                }
                if matches!(self.controller.phase().kind(), PhaseKind::Done | PhaseKind::Fault) {
                    break;
                }
            }
            if tracker_due == now {
                match self.devices().poll_frame(now) {
                    Ok(Some(s)) => {
                        if s.device_marker.is_some() {
                            self.last_visible_ns = s.time_ns;
                        }
                        let shown = s.clone();
                        self.feed(now, Input::Event(Event::Tracker(s)));
                        self.display_needle(now, &shown);
                    }
                    Ok(None) => {}
                    Err(e) => self.device_error(now, "tracker", Err(e)),
                }
            }
            if injector_due == now {
                self.update_active_line(now);
                match Injector::poll_state(&mut self.devices(), now) {
                    Ok(Some(s)) => self.feed(now, Input::Event(Event::Injector(s))),
                    Ok(None) => {}
                    Err(e) => self.device_error(now, "injector", Err(e)),
                }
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
                let line = self.true_line(usize::from(t), now);
                let mean_line = self.true_mean_line(usize::from(t));
                // The shaft's end where the robot holds it, and the tip where the needle bent to.
                let rigid = self.true_tip_sf();
                let axis = rigid.rotation() * Vector3::z();
                let bend = self.deflection().offset(&rigid, line.depth_of(&rigid.origin()), t);
                let tip = Point::<PatientRef>::from(rigid.origin().coords + bend);
                let sf_from_ct = self.true_sf_from_ct_of(usize::from(t), now);
                let zone = self.plan.targets[usize::from(t)].zone.transformed(&sf_from_ct);
                let believed = self
                    .controller
                    .active_geometry()
                    .filter(|(g, _)| *g == t)
                    .map(|(_, g)| g.line)
                    .or_else(|| believed_line.filter(|(g, _)| *g == t).map(|(_, l)| l));
                let predicted = self.plan.targets[usize::from(t)].tip_offset_mm;
                let budget = self.error_budget(&line, &mean_line, believed.as_ref(), &tip, predicted);
                let ct_from_sf = sf_from_ct.inverse();
                let tip_ct = ct_from_sf * tip;
                let length = self.plan.targets[usize::from(t)].needle_length_mm;
                let base_ct = ct_from_sf * Point::<PatientRef>::from(rigid.origin().coords - axis * length);
                outcome_targets.push(TargetOutcome {
                    target: t,
                    tip_error_mm: tip.distance(&line.target),
                    axis_error_deg: axis.angle(&line.direction().u).to_degrees(),
                    max_lateral_mm: max_lateral,
                    in_zone: zone.signed_depth(&tip) <= 0.0,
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
            registration: self.dev.or.as_ref().and_then(|o| o.report.clone()),
            aborted: matches!(
                self.controller.phase(),
                foramen_controller::Phase::Done { aborted: true }
            ),
            faults: self.faults.records.clone(),
            operator: operator_log,
            breathing: self.dev.breathing,
            respiratory_gated: self.dev.gate.is_some(),
            deflection: self.deflection(),
            deflection_compensated: self.cfg.compensate_deflection,
            plan_rejected: self.traces.iter().find_map(|t| match t {
                Trace::PlanRejected {
                    target,
                    check,
                    value,
                    threshold,
                    ..
                } => Some((*target, *check, *value, *threshold)),
                _ => None,
            }),
        }
    }

    /// The tip error's sources now ([`ErrorBudget`]) for the true planned line `truth` and the
    /// line the controller believed (`None`: its geometry was gone, the registration part is
    /// then taken as zero and the control part holds it), the needle's true tip and the bend
    /// the host predicted for it (the needle-tip frame).
    fn error_budget(
        &self,
        truth: &Line<PatientRef>,
        mean: &Line<PatientRef>,
        believed: Option<&Line<PatientRef>>,
        needle_tip: &Point<PatientRef>,
        predicted: [f64; 3],
    ) -> ErrorBudget {
        let believed = believed.copied().unwrap_or(*mean);
        let tip = self.true_tip_sf();
        let sf_from_marker =
            self.dev.rb_from_sf.inverse() * self.dev.true_kin.forward(&self.dev.q) * self.dev.flange_from_marker;
        let cal_tip = match self.controller.config().calibration.marker_from_tip.validate() {
            Ok(m) => sf_from_marker * m,
            Err(_) => tip,
        };
        let v = |a: &Point<PatientRef>, b: &Point<PatientRef>| {
            let d = a.coords.coords - b.coords.coords;
            [d.x, d.y, d.z]
        };
        let bend = Point::<NeedleTip>::new(predicted[0], predicted[1], predicted[2]);
        let (p, m, b, c, r, t) = (
            truth.target,
            mean.target,
            believed.target,
            cal_tip * bend,
            tip * bend,
            *needle_tip,
        );
        let axis_true = tip.rotation() * Vector3::z();
        let axis_cal = cal_tip.rotation() * Vector3::z();
        let (dir_mean, dir_believed) = (mean.direction().u.into_inner(), believed.direction().u.into_inner());
        ErrorBudget {
            registration: v(&b, &m),
            motion: v(&m, &p),
            calibration: v(&r, &c),
            deflection: v(&t, &r),
            control: v(&c, &b),
            registration_deg: dir_believed.angle(&dir_mean).to_degrees(),
            calibration_deg: axis_true.angle(&axis_cal).to_degrees(),
            control_deg: axis_cal.angle(&dir_believed).to_degrees(),
        }
    }
}
