//! Outputs: commands to devices and trace records for the log.

use foramen_geometry::{DeviceMarker, PatientRef, Point, RawPose};
use heapless::Vec;
use serde::{Deserialize, Serialize};

use crate::config::{MAX_CONFIGS, MAX_IMAGES};
use crate::event::ImageKind;
use crate::phase::PhaseKind;

/// Where the controller wants the needle tip this cycle, in the patient reference frame.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TipSetpoint {
    /// The target being worked on.
    pub target: u8,
    /// The setpoint position (mm, `SF`).
    pub position: Point<PatientRef>,
    /// Its depth along the planned line from the skin entry (mm; negative above the skin).
    pub depth_mm: f64,
}

/// Why the controller commanded zero velocity.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopCause {
    /// A guard fired (see the accompanying trace record).
    Guard(Hazard),
    /// The operator asked (abort, e-stop).
    Operator,
    /// The phase's motion completed.
    Arrived,
    /// The robot left normal mode.
    RobotMode,
    /// An internal error.
    Fault,
}

/// A command to a device. Drained with `poll_command` after every input.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[allow(clippy::large_enum_variant)] // no heap to box into; the queue is bounded
pub enum Command {
    /// Joint velocities for the next cycle (`speedj`, rad/s). `setpoint` is present when the
    /// motion follows a planned line.
    JointVelocity {
        /// Joint velocities (rad/s).
        qd: [f64; 6],
        /// The tip setpoint this velocity tracks, for line motions.
        setpoint: Option<TipSetpoint>,
    },
    /// Zero velocity now (`stopj`/`speedj 0`).
    Stop {
        /// Why.
        cause: StopCause,
    },
    /// Ask the operator to position the C-arm for view `k`.
    PositionCarm {
        /// The view.
        view: u8,
    },
    /// Take one X-ray image.
    AcquireImage {
        /// Id the image event must echo.
        request_id: u32,
        /// The C-arm view it is taken in.
        view: u8,
        /// What it shows.
        kind: ImageKind,
    },
    /// Run the intra-operative registration on these images.
    RequestRegistration {
        /// Id the result must echo.
        request_id: u32,
        /// The images, in acquisition order.
        images: Vec<u32, MAX_IMAGES>,
        /// The device marker pose in `SF` measured at each taught configuration (view 0).
        marker_in_sf: Vec<RawPose<PatientRef, DeviceMarker>, MAX_CONFIGS>,
    },
    /// Release the needle from the syringe mount.
    DetachNeedle,
    /// Raise an alarm to the operator.
    Alarm {
        /// The hazard concerned.
        hazard: Hazard,
        /// True for a warning, false for a stop.
        warning: bool,
    },
}

/// The hazards of `docs/hazards.md`, with stable codes for the log.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
#[repr(u8)]
pub enum Hazard {
    /// H1: motion toward the patient without a verified registration.
    H1Registration = 1,
    /// H2: lateral deviation from the planned line.
    H2Deviation = 2,
    /// H3: overshoot past the target depth.
    H3Depth = 3,
    /// H4: excessive tip or joint speed/acceleration.
    H4Speed = 4,
    /// H5: stale or missing device data.
    H5Stale = 5,
    /// H6: patient motion after registration.
    H6PatientMotion = 6,
    /// H7: excessive force or loss of resistance.
    H7Force = 7,
    /// H8: operator abort or emergency stop.
    H8EStop = 8,
    /// H9: unsafe plan.
    H9Plan = 9,
    /// H10: joint limits or singularity.
    H10Joint = 10,
    /// H11: invalid input.
    H11Input = 11,
}

impl Hazard {
    /// Every hazard, in code order.
    pub const ALL: [Hazard; 11] = [
        Hazard::H1Registration,
        Hazard::H2Deviation,
        Hazard::H3Depth,
        Hazard::H4Speed,
        Hazard::H5Stale,
        Hazard::H6PatientMotion,
        Hazard::H7Force,
        Hazard::H8EStop,
        Hazard::H9Plan,
        Hazard::H10Joint,
        Hazard::H11Input,
    ];
}

/// What a guard decided.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Decision {
    /// Within limits again (recorded when a guard returns to normal).
    Pass,
    /// Within the stop limit but past the warning limit.
    Warn,
    /// The command was scaled down to respect the limit.
    Limit,
    /// Zero velocity and Hold.
    Hold,
    /// Zero velocity and SafeStop.
    SafeStop,
    /// The input, plan or result was rejected.
    Reject,
}

/// Which quantity a guard measured (so that one hazard's several checks stay distinguishable).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Quantity {
    /// Lateral tip distance from the line (mm).
    LateralMm,
    /// Needle-axis angle to the line (rad).
    AxisRad,
    /// Estimated tip depth past the target (mm).
    OvershootMm,
    /// Commanded tip speed (mm/s).
    TipSpeedMmS,
    /// Commanded joint speed (rad/s), joint index in `index`.
    JointSpeed,
    /// Commanded joint acceleration (rad/s²), joint index in `index`.
    JointAccel,
    /// Age of the tracker sample (ns as f64).
    TrackerAgeNs,
    /// A marker is not visible (value 1).
    MarkerMissing,
    /// Time since the last robot state (ns as f64).
    RobotAgeNs,
    /// Patient reference translation since registration (mm).
    PatientMm,
    /// Patient reference rotation since registration (rad).
    PatientRad,
    /// Load-cell force (N).
    ForceN,
    /// Rate of force fall (N/s).
    ForceDropNS,
    /// Distance to a software joint limit (rad, negative = beyond), joint in `index`.
    JointMarginRad,
    /// Manipulability (dimensionless).
    Manipulability,
    /// Motion toward the patient requested without a permit (value 1).
    NoPermit,
    /// Measured tip inside the approach zone before registration (mm of depth into it).
    ApproachZoneMm,
    /// Operator or robot emergency stop (value 1).
    EStop,
    /// A plan or registration check, see the accompanying record.
    Check,
}

/// One guard evaluation that was not a silent pass.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuardRecord {
    /// The hazard the guard controls.
    pub hazard: Hazard,
    /// The quantity measured.
    pub quantity: Quantity,
    /// Joint, view or target index where the quantity has one (else 0).
    pub index: u8,
    /// The measured value.
    pub value: f64,
    /// The threshold it was compared with.
    pub threshold: f64,
    /// The decision.
    pub decision: Decision,
}

/// Why a plan was rejected in Idle (H9).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PlanCheck {
    /// The plan has no targets.
    NoTargets,
    /// A target's line is degenerate or not finite.
    BadLine,
    /// A target's safety zone is malformed.
    BadZone,
    /// A target lies outside its safety zone (value: signed depth, mm).
    TargetOutsideZone,
    /// The path's bone clearance is below the margin (value: clearance, mm).
    BoneClearance,
    /// The needle is too short for the depth (value: needle length, mm).
    NeedleLength,
    /// The start or target pose is not reachable within joint limits (value: 0 start, 1 target).
    Unreachable,
    /// The reachable pose is too close to a singularity (value: manipulability).
    Singular,
    /// A configuration value is out of range (value: which, see `Controller::validate_config`).
    BadConfig,
    /// A target's vertebra index is out of range.
    BadVertebra,
    /// A target's predicted tip offset is not finite or longer than the limit (value: its
    /// length, mm).
    TipOffset,
}

/// Why a registration result failed verification (H1).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum RegistrationCheck {
    /// The result does not answer the open request.
    UnknownRequest,
    /// A pose in the result is not a valid rigid transform.
    InvalidPose,
    /// The optimisation did not converge.
    NotConverged,
    /// A view's similarity cost is too high (index: view).
    ViewCost,
    /// The number of view costs differs from the number of views.
    ViewCount,
    /// The final population spread is too large (translation).
    SpreadMm,
    /// The final population spread is too large (rotation).
    SpreadRad,
    /// Registered device poses disagree with the tracker (translation; index: config).
    TrackerMm,
    /// …rotation.
    TrackerRad,
    /// Device poses are missing for some configurations.
    DeviceCount,
    /// A target's vertebra was not registered (index: target).
    MissingVertebra,
    /// Implausible motion between neighbouring vertebrae (translation).
    IntervertebralMm,
    /// …rotation.
    IntervertebralRad,
    /// A registered target is outside its zone after transformation (numerical check).
    TargetOutsideZone,
    /// The registered start or target pose is unreachable (index: target).
    Unreachable,
    /// No result arrived in time.
    Timeout,
}

/// Why an input was rejected (H11).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum InputFault {
    /// `now` went backwards.
    TimeBackwards,
    /// A number is NaN or infinite.
    NonFinite,
    /// A quaternion is not unit length.
    NonUnitQuaternion,
    /// An id does not match any open request.
    UnknownId,
    /// The event is not meaningful in the current phase.
    UnexpectedInPhase,
    /// A device timestamp is older than the previous one from the same device.
    StaleTimestamp,
}

/// Why a phase changed.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Cause {
    /// The phase's work completed.
    Completed,
    /// A guard fired.
    Guard(Hazard),
    /// The operator.
    Operator,
    /// A timer expired.
    Timeout,
    /// An internal error.
    Internal,
}

/// A trace record: every decision, with its reason. Drained with `poll_trace`.
///
/// Invariants an investigator may rely on:
/// - a `Guard` record with decision `Hold` or `SafeStop` is always followed by a `Transition`
///   into that phase (unless the controller is already in it), and the same step's commands
///   begin with `Command::Stop`;
/// - `InsertionComplete` is always followed by a `Transition` from `Insert` to `Detach`;
/// - `Dropped` reports records lost to a full buffer since the previous drain.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Trace {
    /// A phase transition.
    Transition {
        /// When (ns).
        time_ns: u64,
        /// From.
        from: PhaseKind,
        /// To.
        to: PhaseKind,
        /// Why.
        cause: Cause,
    },
    /// A guard decision other than a silent pass.
    Guard {
        /// When (ns).
        time_ns: u64,
        /// The decision and its numbers.
        record: GuardRecord,
    },
    /// A plan check failed; the plan was rejected.
    PlanRejected {
        /// When (ns).
        time_ns: u64,
        /// Target index.
        target: u8,
        /// Which check.
        check: PlanCheck,
        /// The value found.
        value: f64,
        /// The limit.
        threshold: f64,
    },
    /// The plan passed every check.
    PlanAccepted {
        /// When (ns).
        time_ns: u64,
        /// Number of targets.
        targets: u8,
    },
    /// A registration result failed a check.
    RegistrationRejected {
        /// When (ns).
        time_ns: u64,
        /// Which check.
        check: RegistrationCheck,
        /// View, config or target index.
        index: u8,
        /// Value found.
        value: f64,
        /// Limit.
        threshold: f64,
    },
    /// A registration passed every check and the permit was minted.
    RegistrationVerified {
        /// When (ns).
        time_ns: u64,
        /// The request it answered.
        request_id: u32,
    },
    /// An input was rejected.
    InputRejected {
        /// When (ns).
        time_ns: u64,
        /// Why.
        fault: InputFault,
    },
    /// A taught configuration failed to repeat across views.
    ConfigNotRepeated {
        /// When (ns).
        time_ns: u64,
        /// View.
        view: u8,
        /// Configuration.
        config: u8,
        /// Translation difference (mm).
        mm: f64,
        /// Rotation difference (rad).
        rad: f64,
    },
    /// An insertion finished: where the tip estimate ended.
    InsertionComplete {
        /// When (ns).
        time_ns: u64,
        /// Target index.
        target: u8,
        /// Estimated tip (`SF`, mm).
        tip: Point<PatientRef>,
        /// Its distance to the target (mm).
        error_mm: f64,
        /// Whether it lies in the target's safety zone.
        in_zone: bool,
    },
    /// Records were lost because the buffer was full.
    Dropped {
        /// How many.
        count: u32,
    },
}
