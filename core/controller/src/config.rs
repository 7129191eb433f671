//! Controller configuration and the procedure plan, with their validation.
//!
//! Every threshold a guard uses lives here, with the default the hazard analysis chose
//! (`docs/hazards.md`); a reviewer changes behaviour only by changing this structure, which the
//! procedure log records at its start.

use foramen_geometry::{
    ConvexZone, Ct, Device, DeviceMarker, Flange, Line, NeedleTip, PatientRef, RawPose, RobotBase, Tracker,
};
use heapless::Vec;
use serde::{Deserialize, Serialize};

use crate::kinematics::{DhParams, DlsParams, JointLimits, RobotModel};

/// Most targets in one plan.
pub const MAX_TARGETS: usize = 8;
/// Most C-arm views in one acquisition.
pub const MAX_VIEWS: usize = 4;
/// Most taught robot configurations per view.
pub const MAX_CONFIGS: usize = 8;
/// Most images one registration request names: per view one spine image and one per config.
pub const MAX_IMAGES: usize = MAX_VIEWS * (MAX_CONFIGS + 1);

const DEG: f64 = core::f64::consts::PI / 180.0;
const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;

/// Calibration of the chain of frames (paper Fig. 3a), produced by the calibration tools.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Calibration {
    /// Robot base in the tracker frame's inverse: `T^RB_Tracker` (hand-eye of the device marker).
    pub rb_from_tracker: RawPose<RobotBase, Tracker>,
    /// Device marker on the flange: `T^Flange_DF` (hand-eye of the device marker).
    pub flange_from_marker: RawPose<Flange, DeviceMarker>,
    /// Device model in the marker frame: `T^DF_D` (hand-eye of the injection device).
    pub marker_from_device: RawPose<DeviceMarker, Device>,
    /// Needle tip in the marker frame: `T^DF_Tip`, +z along the needle (needle calibration).
    pub marker_from_tip: RawPose<DeviceMarker, NeedleTip>,
}

impl Default for Calibration {
    /// A nominal calibration: tracker 1.5 m in front of the robot looking back at it, marker
    /// 80 mm beside the flange axis, needle tip 200 mm beyond the flange along its z axis.
    fn default() -> Self {
        // Tracker frame rotated 180° about RB z and offset; only needs to be a proper rigid
        // transform for the defaults to be consistent.
        Self {
            rb_from_tracker: RawPose::new([1500.0, 0.0, 600.0], [0.0, 0.0, 0.0, 1.0]),
            flange_from_marker: RawPose::new([80.0, 0.0, 60.0], [1.0, 0.0, 0.0, 0.0]),
            marker_from_device: RawPose::new([-80.0, 0.0, 60.0], [1.0, 0.0, 0.0, 0.0]),
            marker_from_tip: RawPose::new([-80.0, 0.0, 140.0], [1.0, 0.0, 0.0, 0.0]),
        }
    }
}

/// The acquisition workflow of paper Fig. 4.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AcquisitionConfig {
    /// Number of C-arm views K (the operator positions the C-arm for each).
    pub views: u8,
    /// The J taught robot configurations visited in every view (joint angles, rad).
    pub configs: Vec<[f64; 6], MAX_CONFIGS>,
    /// A configuration counts as reached when every joint is within this of it (rad).
    pub reach_tolerance_rad: f64,
    /// …and every joint speed is below this (rad/s).
    pub settle_speed_rad_s: f64,
    /// Joint-space gain for moves between configurations (1/s).
    pub joint_gain: f64,
    /// Tracker frames averaged at each configuration before imaging.
    pub measure_samples: u8,
    /// The device marker pose (in `SF`) at configuration j must repeat across views within this
    /// translation (mm)…
    pub repeat_tolerance_mm: f64,
    /// …and rotation (rad).
    pub repeat_tolerance_rad: f64,
    /// An image request not answered within this is a lost image (ns).
    pub image_timeout_ns: u64,
}

impl Default for AcquisitionConfig {
    fn default() -> Self {
        let mut configs = Vec::new();
        for c in [
            [0.10, -1.75, 1.90, -1.72, -1.57, 0.0],
            [0.16, -1.70, 1.85, -1.75, -1.50, 0.05],
            [0.04, -1.80, 1.95, -1.68, -1.64, -0.05],
        ] {
            let _ = configs.push(c);
        }
        Self {
            views: 3,
            configs,
            reach_tolerance_rad: 0.0001,
            settle_speed_rad_s: 0.001,
            measure_samples: 12,
            joint_gain: 2.0,
            repeat_tolerance_mm: 0.5,
            repeat_tolerance_rad: 0.5 * DEG,
            image_timeout_ns: 10 * S,
        }
    }
}

/// The motion law: speeds, gains and completion tolerances.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionConfig {
    /// Distance of the start pose above the skin entry along the planned line (mm).
    pub standoff_mm: f64,
    /// Cartesian tip speed used in free space (approach, retract above the skin) (mm/s).
    pub free_speed_mm_s: f64,
    /// Insertion speed past the skin entry (mm/s).
    pub insert_speed_mm_s: f64,
    /// Insertion speed in the final zone before the target (mm/s).
    pub final_speed_mm_s: f64,
    /// Retraction speed inside tissue (mm/s).
    pub retract_speed_mm_s: f64,
    /// Proportional gain on the tip position error (1/s).
    pub position_gain: f64,
    /// Proportional gain on the needle-axis misalignment (1/s).
    pub orientation_gain: f64,
    /// Largest angular rate commanded to align the needle (rad/s).
    pub max_angular_rate: f64,
    /// Weight of a new tracker sample in the tip estimate's exponential filter (0, 1].
    pub tip_filter_alpha: f64,
    /// The approach is complete when the tip is within this of the start point (mm)…
    pub arrive_tolerance_mm: f64,
    /// …and the needle axis within this of the planned line (rad)…
    pub arrive_tolerance_rad: f64,
    /// …for this many consecutive control cycles.
    pub settle_cycles: u16,
    /// Insertion ends when the estimated tip is within this of the target (mm).
    pub target_tolerance_mm: f64,
    /// Damped least-squares parameters for θ̇ = J⁻¹·v.
    pub dls: DlsParams,
    /// Nominal robot control period (ns): 8 ms at 125 Hz (CB3), 2 ms at 500 Hz (e-Series).
    pub control_period_ns: u64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            standoff_mm: 20.0,
            free_speed_mm_s: 25.0,
            insert_speed_mm_s: 2.0,
            final_speed_mm_s: 1.0,
            retract_speed_mm_s: 2.0,
            position_gain: 2.0,
            orientation_gain: 2.0,
            max_angular_rate: 0.2,
            tip_filter_alpha: 0.25,
            arrive_tolerance_mm: 0.5,
            arrive_tolerance_rad: 0.5 * DEG,
            settle_cycles: 25,
            target_tolerance_mm: 0.2,
            dls: DlsParams::default(),
            control_period_ns: 8 * MS,
        }
    }
}

/// Thresholds for verifying a registration result before any motion toward the patient (H1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegistrationChecks {
    /// Largest acceptable final patch gradient-NCC cost (1 − NCC, in [0, 2]) in any view.
    pub max_view_cost: f64,
    /// Largest acceptable spread of the final CMA-ES population, translation (mm).
    pub max_spread_mm: f64,
    /// Largest acceptable spread of the final CMA-ES population, rotation (rad).
    pub max_spread_rad: f64,
    /// Registered device poses must agree with tracker × calibration within this (mm)…
    pub max_tracker_disagreement_mm: f64,
    /// …and this (rad).
    pub max_tracker_disagreement_rad: f64,
    /// Largest plausible motion of a vertebra relative to its neighbour since the CT (mm)…
    pub max_intervertebral_mm: f64,
    /// …and (rad).
    pub max_intervertebral_rad: f64,
    /// Largest age of a registration used for a new target (ns).
    pub max_age_ns: u64,
    /// A result not delivered within this after the request is a failure (ns).
    pub timeout_ns: u64,
}

impl Default for RegistrationChecks {
    fn default() -> Self {
        Self {
            max_view_cost: 0.6,
            max_spread_mm: 1.0,
            max_spread_rad: 1.0 * DEG,
            max_tracker_disagreement_mm: 2.0,
            max_tracker_disagreement_rad: 2.0 * DEG,
            max_intervertebral_mm: 6.0,
            // Above the simulated OR's spine deformation (the paper's ±5° per axis per vertebra
            // gave up to 14.7° between neighbours over 2000 drawn spines, 4.5 % of them above
            // 12°: the test `the_intervertebral_limits_pass_every_simulated_spine_deformation`),
            // with room for the registration's error; a wrong-level or flipped vertebra is far
            // beyond it.
            max_intervertebral_rad: 18.0 * DEG,
            max_age_ns: 30 * 60 * S,
            timeout_ns: 120 * S,
        }
    }
}

/// The thresholds of guards H2–H11 (H1 is [`RegistrationChecks`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuardThresholds {
    /// H2: lateral deviation of the tip from the planned line that raises a warning (mm).
    pub lateral_warn_mm: f64,
    /// H2: lateral deviation that stops the robot and holds (mm).
    pub lateral_stop_mm: f64,
    /// H2: needle-axis angle to the planned line that stops the robot (rad).
    pub axis_stop_rad: f64,
    /// H3: measured overshoot past the target depth that stops the robot (mm).
    pub overshoot_stop_mm: f64,
    /// H4: tip speed limit past the skin entry (mm/s).
    pub tissue_speed_mm_s: f64,
    /// H4: tip speed limit within `final_zone_mm` of the target (mm/s).
    pub final_speed_mm_s: f64,
    /// H4: the motion law commands at most this fraction of each tip speed limit, leaving room
    /// for the difference between the robot's true and modelled kinematics.
    pub model_speed_margin: f64,
    /// H4: length of the final zone before the target (mm).
    pub final_zone_mm: f64,
    /// H4 and the retraction: the tissue speed applies from this far before the registered
    /// skin entry (mm). The registered line's entry differs from the true one by the
    /// registration's error along the line: with a 1 mm margin the simulated procedure's
    /// retractions sped up to 12 mm/s with the true tip still 0.0–0.2 mm under the skin (seed
    /// 1, the believed depth −1.4 to −1.6 mm; docs/simulation.md).
    #[serde(default = "default_skin_margin_mm")]
    pub skin_margin_mm: f64,
    /// H4: tip speed limit in free space (mm/s).
    pub free_speed_mm_s: f64,
    /// H5: oldest tracker sample the control loop may use (ns).
    pub tracker_max_age_ns: u64,
    /// H5: robot states missed before the watchdog stops motion (cycles).
    pub robot_max_missed_cycles: u8,
    /// H6: motion of the patient reference marker since registration that holds (mm)…
    pub patient_motion_mm: f64,
    /// H6: …or (rad).
    pub patient_motion_rad: f64,
    /// H7: injector load-cell force that stops the robot (N).
    pub force_max_n: f64,
    /// H7: a force fall faster than this (N/s)…
    pub force_drop_rate_n_s: f64,
    /// H7: …from above this force (N) is a loss of resistance that stops the robot.
    pub force_drop_min_n: f64,
    /// H9: smallest clearance of the planned path from bone (mm).
    pub min_bone_clearance_mm: f64,
    /// H9: the target must lie this far inside its safety zone (mm).
    pub zone_margin_mm: f64,
    /// H9: usable needle length beyond the insertion depth (mm).
    pub needle_length_margin_mm: f64,
    /// H9: longest predicted tip offset ([`PlanTarget::tip_offset_mm`]) a plan may carry (mm).
    #[serde(default = "default_max_tip_offset_mm")]
    pub max_tip_offset_mm: f64,
    /// H10: software joint limits sit this far inside the mechanical ones (rad).
    pub joint_margin_rad: f64,
    /// H10: smallest manipulability at which motion continues (dimensionless).
    pub manipulability_min: f64,
}

/// [`GuardThresholds::skin_margin_mm`]'s default (mm; also for configurations written before
/// it existed).
#[must_use]
pub const fn default_skin_margin_mm() -> f64 {
    5.0
}

/// [`GuardThresholds::max_tip_offset_mm`]'s default (mm; also for configurations written
/// before it existed). The epidural target is about 4 mm wide; a predicted bend above 3 mm is
/// taken for a plan error, not a bend to aim around.
#[must_use]
pub const fn default_max_tip_offset_mm() -> f64 {
    3.0
}

impl Default for GuardThresholds {
    fn default() -> Self {
        Self {
            lateral_warn_mm: 1.0,
            lateral_stop_mm: 2.0,
            axis_stop_rad: 5.0 * DEG,
            overshoot_stop_mm: 0.5,
            tissue_speed_mm_s: 2.0,
            final_speed_mm_s: 1.0,
            model_speed_margin: 0.9,
            final_zone_mm: 5.0,
            skin_margin_mm: default_skin_margin_mm(),
            free_speed_mm_s: 50.0,
            tracker_max_age_ns: 50 * MS,
            robot_max_missed_cycles: 2,
            patient_motion_mm: 1.5,
            patient_motion_rad: 1.5 * DEG,
            force_max_n: 15.0,
            force_drop_rate_n_s: 60.0,
            force_drop_min_n: 3.0,
            min_bone_clearance_mm: 2.0,
            zone_margin_mm: 0.5,
            needle_length_margin_mm: 10.0,
            max_tip_offset_mm: default_max_tip_offset_mm(),
            joint_margin_rad: 2.0 * DEG,
            manipulability_min: 0.005,
        }
    }
}

/// Everything the controller is configured with; recorded at the start of every log.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ControllerConfig {
    /// Which UR arm.
    pub robot: RobotModel,
    /// The kinematic model the controller uses (nominal DH unless calibrated).
    pub dh: DhParams,
    /// Mechanical joint limits (software limits are `guards.joint_margin_rad` inside).
    pub joint_limits: JointLimits,
    /// The chain of frames.
    pub calibration: Calibration,
    /// Acquisition workflow.
    pub acquisition: AcquisitionConfig,
    /// Motion law.
    pub motion: MotionConfig,
    /// Guard thresholds.
    pub guards: GuardThresholds,
    /// Registration verification.
    pub registration: RegistrationChecks,
    /// The needle release must be confirmed within this (ns).
    pub detach_timeout_ns: u64,
    /// Before registration the measured tip must stay outside this region of the patient
    /// reference frame (the approach zone, H1); `None` disables the check.
    pub approach_zone: Option<ConvexZone<PatientRef>>,
    /// Acquire and register again before every target, instead of reusing a verified
    /// registration while it is fresh and the patient has not moved.
    pub reregister_each_target: bool,
}

impl ControllerConfig {
    /// The default configuration for a UR-10 (CB3, 125 Hz).
    #[must_use]
    pub fn ur10() -> Self {
        Self {
            robot: RobotModel::Ur10,
            dh: DhParams::nominal(RobotModel::Ur10),
            joint_limits: JointLimits::mechanical(RobotModel::Ur10),
            calibration: Calibration::default(),
            acquisition: AcquisitionConfig::default(),
            motion: MotionConfig::default(),
            guards: GuardThresholds::default(),
            registration: RegistrationChecks::default(),
            detach_timeout_ns: 5 * S,
            approach_zone: None,
            reregister_each_target: false,
        }
    }

    /// The default configuration for a UR10e (e-Series, 500 Hz).
    #[must_use]
    pub fn ur10e() -> Self {
        let mut c = Self::ur10();
        c.robot = RobotModel::Ur10e;
        c.dh = DhParams::nominal(RobotModel::Ur10e);
        c.joint_limits = JointLimits::mechanical(RobotModel::Ur10e);
        c.motion.control_period_ns = 2 * MS;
        c
    }
}

impl Default for ControllerConfig {
    fn default() -> Self {
        Self::ur10()
    }
}

/// Side of the spine a target is on.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Side {
    /// Patient left.
    Left,
    /// Patient right.
    Right,
}

/// One planned injection.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PlanTarget {
    /// Human label, e.g. `"L1/L2 left"`.
    pub label: heapless::String<24>,
    /// Side of the spine.
    pub side: Side,
    /// Index of the vertebra whose registered pose carries this target (registration result
    /// objects are indexed the same way).
    pub vertebra: u8,
    /// Skin entry and target, CT frame (LPS mm).
    pub line: Line<Ct>,
    /// The safety zone around the target, CT frame.
    pub zone: ConvexZone<Ct>,
    /// Smallest clearance of the straight path from bone, computed by the planner (mm).
    pub bone_clearance_mm: f64,
    /// Needle length (mm).
    pub needle_length_mm: f64,
    /// Where this target's needle tip is predicted to be against the straight shaft when it
    /// reaches the target, in the needle-tip frame (mm): the bevel's deflection in tissue, to
    /// compensate (zeros: a straight needle, no compensation). The controller's tip estimate
    /// is the calibrated tip moved by it, so the closed loop puts the *predicted* tip on the
    /// planned line and the shaft runs beside it; bounded by
    /// [`GuardThresholds::max_tip_offset_mm`] (H9).
    #[serde(default)]
    pub tip_offset_mm: [f64; 3],
}

/// The procedure plan: the targets in order, and the expected patient placement used to check
/// reachability before registration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Plan {
    /// Targets, injected in this order.
    pub targets: Vec<PlanTarget, MAX_TARGETS>,
    /// Nominal `T^RB_CT` (robot base from CT) expected from the set-up; registration replaces
    /// it. Used only for the reachability check in Idle.
    pub nominal_rb_from_ct: RawPose<RobotBase, Ct>,
}
