//! The simulated OR's devices: one UR-10, one optical tracker, one injector and one C-arm, which
//! share one physics (the true robot, the true chain of frames, the patient) and one seeded RNG.
//! They implement the device traits of [`foramen_drivers`], through which the scenario loop
//! reaches them, exactly as it would reach real devices.

use foramen_controller::event::{ImageArrived, InjectorState, RobotMode, RobotState, TrackerSample};
use foramen_controller::kinematics::Kinematics;
use foramen_drivers::{Carm, ImageRequest, Injector, Nanos, Robot, SimError, Tracker, XrayImage};
use foramen_geometry::{
    Ct, DeviceMarker, Flange, Line, NeedleTip, PatientRef, Pose, RawPose, RobotBase, Tracker as TrackerFrame,
};
use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, Normal};

use super::OperatingRoom;
use super::breathing::{Breathing, RespiratoryGate};

const MS: u64 = 1_000_000;

/// Delay from an image request to the image's arrival (ns).
pub const IMAGE_LATENCY_NS: u64 = 400 * MS;
/// Time the syringe mount takes to release the needle (ns).
pub const DETACH_NS: u64 = 300 * MS;
/// Injector reading period (ns), and the first reading's time.
pub const INJECTOR_PERIOD_NS: u64 = 10 * MS;
const INJECTOR_FIRST_NS: u64 = 5 * MS;

/// The simulated devices and the ground truth they share. Nothing here is visible to the
/// controller except through the device traits' readings.
pub struct SimDevices {
    /// The world's one RNG (tracker noise and load-cell noise draw from it in event order).
    pub(crate) rng: StdRng,
    /// The true robot's kinematics (DH errors against the controller's nominal model).
    pub(crate) true_kin: Kinematics,
    /// True joint positions (rad).
    pub(crate) q: [f64; 6],
    qd_cmd: [f64; 6],
    cmd_until: u64,
    period: u64,
    next_robot: u64,
    pub(crate) flange_from_tip: Pose<Flange, NeedleTip>,
    pub(crate) flange_from_marker: Pose<Flange, DeviceMarker>,
    pub(crate) marker_from_device: Pose<DeviceMarker, foramen_geometry::Device>,
    pub(crate) rb_from_tracker: Pose<RobotBase, TrackerFrame>,
    pub(crate) rb_from_sf: Pose<RobotBase, PatientRef>,
    /// `T^SF_CT` of the still anatomy (its mean position; breathing moves it about this).
    pub(crate) sf_from_ct: Pose<PatientRef, Ct>,
    /// The patient's breathing (the anatomy against `SF`).
    pub(crate) breathing: Breathing,
    /// The C-arm's respiratory gate (`None`: exposures at whatever phase the patient is in).
    pub(crate) gate: Option<RespiratoryGate>,
    tracker_noise_mm: f64,
    tracker_rot_noise_rad: f64,
    tracker_period: u64,
    tracker_latency: u64,
    next_measure: u64,
    frame: u32,
    /// The device marker is hidden from the tracker until this measurement time (someone in
    /// the line of sight).
    pub(crate) occluded_until: Option<u64>,
    needle_attached: bool,
    next_injector: u64,
    detach_at: Option<u64>,
    /// The true line of the tissue the needle is in (the runtime's active target, the world's
    /// simplification: tissue exists along the planned lines only).
    pub(crate) active_line: Option<Line<PatientRef>>,
    image_id: u32,
    images: Vec<(u64, XrayImage)>,
    /// Render images (the simulated OR of the pipeline registration).
    pub(crate) render: bool,
    /// The C-arm and anatomy of [`crate::RegistrationSource::Pipeline`].
    pub(crate) or: Option<Box<OperatingRoom>>,
}

/// How the devices are built (see [`SimDevices::new`]).
pub(crate) struct DeviceSetup {
    pub rng: StdRng,
    pub true_kin: Kinematics,
    pub q: [f64; 6],
    pub period: u64,
    pub flange_from_tip: Pose<Flange, NeedleTip>,
    pub flange_from_marker: Pose<Flange, DeviceMarker>,
    pub marker_from_device: Pose<DeviceMarker, foramen_geometry::Device>,
    pub rb_from_tracker: Pose<RobotBase, TrackerFrame>,
    pub rb_from_sf: Pose<RobotBase, PatientRef>,
    pub sf_from_ct: Pose<PatientRef, Ct>,
    pub breathing: Breathing,
    pub gate: Option<RespiratoryGate>,
    pub tracker_noise_mm: f64,
    pub tracker_rot_noise_rad: f64,
    pub tracker_rate_hz: f64,
    pub tracker_latency_ns: u64,
    pub render: bool,
}

impl SimDevices {
    pub(crate) fn new(s: DeviceSetup) -> Self {
        Self {
            rng: s.rng,
            true_kin: s.true_kin,
            q: s.q,
            qd_cmd: [0.0; 6],
            cmd_until: 0,
            period: s.period,
            next_robot: 0,
            flange_from_tip: s.flange_from_tip,
            flange_from_marker: s.flange_from_marker,
            marker_from_device: s.marker_from_device,
            rb_from_tracker: s.rb_from_tracker,
            rb_from_sf: s.rb_from_sf,
            sf_from_ct: s.sf_from_ct,
            breathing: s.breathing,
            gate: s.gate,
            tracker_noise_mm: s.tracker_noise_mm,
            tracker_rot_noise_rad: s.tracker_rot_noise_rad,
            tracker_period: (1e9 / s.tracker_rate_hz) as u64,
            tracker_latency: s.tracker_latency_ns,
            next_measure: 0,
            frame: 0,
            occluded_until: None,
            needle_attached: true,
            next_injector: INJECTOR_FIRST_NS,
            detach_at: None,
            active_line: None,
            image_id: 100,
            images: Vec::new(),
            render: s.render,
            or: None,
        }
    }

    /// `T^SF_CT` of the anatomy at `t_ns` (the still anatomy displaced by the breathing).
    #[must_use]
    pub fn sf_from_ct_at(&self, t_ns: u64) -> Pose<PatientRef, Ct> {
        self.sf_from_ct * self.breathing.pose(t_ns)
    }

    /// The true tip pose in the patient reference frame.
    #[must_use]
    pub fn true_tip_sf(&self) -> Pose<PatientRef, NeedleTip> {
        self.rb_from_sf.inverse() * self.true_kin.forward(&self.q) * self.flange_from_tip
    }

    /// The true joint positions (rad).
    #[must_use]
    pub fn joints(&self) -> [f64; 6] {
        self.q
    }

    /// The true flange pose in the robot base (the true kinematics at the true joints): what
    /// a robot controller reports as its TCP pose with no tool offset set.
    #[must_use]
    pub fn true_flange_pose(&self) -> Pose<RobotBase, Flange> {
        self.true_kin.forward(&self.q)
    }

    /// Whether the robot's state report is due at `now` (its schedule, for a robot reached
    /// over the wire whose emulated controller cycles on it).
    pub(crate) fn robot_due(&self, now: u64) -> bool {
        now >= self.next_robot
    }

    /// Moves the robot's schedule on by one period (the cycle due now has been taken).
    pub(crate) fn advance_robot_schedule(&mut self) {
        self.next_robot += self.period;
    }

    /// Advances the true robot by one control period with the last commanded velocity (zero
    /// once the `speedj` hold time has passed) and returns its state report.
    pub fn tick(&mut self, now: u64) -> RobotState {
        let dt = self.period as f64 * 1e-9;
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

    /// A tracker frame measured at `measured_at` (noise from the seeded RNG; the device marker
    /// is missing while occluded).
    pub fn measure(&mut self, measured_at: u64) -> TrackerSample {
        self.frame += 1;
        let sigma = self.tracker_noise_mm / 3f64.sqrt();
        let n = Normal::new(0.0, sigma.max(1e-12)).expect("sigma");
        let nr = Normal::new(0.0, self.tracker_rot_noise_rad.max(1e-12)).expect("sigma");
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
        TrackerSample {
            time_ns: measured_at,
            frame: self.frame,
            device_marker: if occluded {
                None
            } else {
                Some(Pose::<TrackerFrame, DeviceMarker>::from_parts(mp, mr).to_raw())
            },
            patient_marker: Some(RawPose::<TrackerFrame, PatientRef>::new(
                [pp.x, pp.y, pp.z],
                [pr.w, pr.i, pr.j, pr.k],
            )),
        }
    }

    /// The injector's reading at `now` (force from the true depth along the active line).
    pub fn reading(&mut self, now: u64) -> InjectorState {
        let force = self.force();
        InjectorState {
            time_ns: now,
            force_n: force,
            needle_attached: self.needle_attached,
        }
    }

    fn force(&mut self) -> f64 {
        let Some(line) = self.active_line else {
            return 0.0;
        };
        if !self.needle_attached {
            return 0.0;
        }
        let depth = line.depth_of(&self.true_tip_sf().origin());
        let noise: f64 = self.rng.random_range(-0.05..0.05);
        if depth > 0.0 { 1.0 + 0.08 * depth + noise } else { 0.0 }
    }

    /// Whether the needle is still held by the injector.
    #[must_use]
    pub fn needle_attached(&self) -> bool {
        self.needle_attached
    }

    /// Re-arms the injector with a fresh needle (a person loads one after an insertion).
    pub fn reload_needle(&mut self) {
        self.needle_attached = true;
    }

    /// Moves the patient (and its reference marker) by `offset` mm in the robot base frame.
    pub fn move_patient(&mut self, offset: Vector3<f64>) {
        self.rb_from_sf = Pose::from_parts(self.rb_from_sf.translation() + offset, self.rb_from_sf.rotation());
    }

    /// Applies a needle release that is due at or before `now`; true if one was.
    pub fn apply_due_release(&mut self, now: u64) -> bool {
        if self.detach_at.is_some_and(|t| t <= now) {
            self.detach_at = None;
            self.needle_attached = false;
            return true;
        }
        false
    }

    /// When a commanded needle release completes, if one is under way.
    #[must_use]
    pub fn release_due(&self) -> Option<u64> {
        self.detach_at
    }

    /// The earliest image due, if any.
    #[must_use]
    pub fn image_due(&self) -> Option<u64> {
        self.images.iter().map(|(t, _)| *t).min()
    }
}

impl Robot for SimDevices {
    type Error = SimError;

    fn period_ns(&self) -> Nanos {
        self.period
    }

    fn next_due(&self) -> Option<Nanos> {
        Some(self.next_robot)
    }

    fn poll_state(&mut self, now: Nanos) -> Result<Option<RobotState>, SimError> {
        if now < self.next_robot {
            return Ok(None);
        }
        let s = self.tick(now);
        self.next_robot += self.period;
        Ok(Some(s))
    }

    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), SimError> {
        self.qd_cmd = *qd;
        self.cmd_until = now + hold_ns;
        Ok(())
    }

    fn stop(&mut self, now: Nanos) -> Result<(), SimError> {
        self.qd_cmd = [0.0; 6];
        self.cmd_until = now;
        Ok(())
    }
}

impl Tracker for SimDevices {
    type Error = SimError;

    fn next_due(&self) -> Option<Nanos> {
        Some(self.next_measure + self.tracker_latency)
    }

    fn poll_frame(&mut self, now: Nanos) -> Result<Option<TrackerSample>, SimError> {
        if now < self.next_measure + self.tracker_latency {
            return Ok(None);
        }
        let s = self.measure(self.next_measure);
        self.next_measure += self.tracker_period;
        Ok(Some(s))
    }
}

impl Injector for SimDevices {
    type Error = SimError;

    fn next_due(&self) -> Option<Nanos> {
        Some(self.detach_at.map_or(self.next_injector, |t| t.min(self.next_injector)))
    }

    /// A reading due at `now` is taken before a release that completes at the same instant
    /// (after one that completed earlier).
    fn poll_state(&mut self, now: Nanos) -> Result<Option<InjectorState>, SimError> {
        if self.detach_at.is_some_and(|t| t < now) {
            self.apply_due_release(now);
        }
        let reading = if now >= self.next_injector {
            self.next_injector += INJECTOR_PERIOD_NS;
            Some(self.reading(now))
        } else {
            None
        };
        self.apply_due_release(now);
        Ok(reading)
    }

    fn release_needle(&mut self, now: Nanos) -> Result<(), SimError> {
        self.detach_at = Some(now + DETACH_NS);
        Ok(())
    }
}

impl Carm for SimDevices {
    type Error = SimError;

    fn position(&mut self, _now: Nanos, view: u8) -> Result<(), SimError> {
        self.or_position(view);
        Ok(())
    }

    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), SimError> {
        self.image_id += 1;
        let arrived = ImageArrived {
            request_id: request.request_id,
            image_id: self.image_id,
            view: request.view,
            kind: request.kind,
        };
        // A gated C-arm holds the exposure for the breathing phase it is gated to.
        let exposed = self
            .gate
            .map_or(now, |g| g.exposure_time(&self.breathing, now, self.image_id));
        let (pixels, geometry) = if self.render {
            match self.or_acquire(exposed, self.image_id, request.kind) {
                Some((img, g)) => (Some(img), Some(g)),
                None => (None, None),
            }
        } else {
            (None, None)
        };
        self.images.push((
            exposed + IMAGE_LATENCY_NS,
            XrayImage {
                arrived,
                pixels,
                geometry,
            },
        ));
        Ok(())
    }

    fn next_due(&self) -> Option<Nanos> {
        self.image_due()
    }

    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, SimError> {
        let first = self
            .images
            .iter()
            .enumerate()
            .filter(|(_, (t, _))| *t <= now)
            .min_by_key(|(i, (t, _))| (*t, *i))
            .map(|(i, _)| i);
        Ok(first.map(|i| self.images.remove(i).1))
    }
}

#[cfg(test)]
mod tests {
    use foramen_controller::event::{ImageKind, RobotMode};
    use foramen_drivers::{Carm, ImageRequest, Injector, Robot, Tracker};

    use super::{IMAGE_LATENCY_NS, MS};
    use crate::world::{DeviceSet, Fault, FaultState, Faulty};
    use crate::{Scenario, ScenarioConfig};

    fn scenario(faults: Vec<Fault>) -> Scenario {
        Scenario::new(ScenarioConfig {
            faults,
            ..ScenarioConfig::default()
        })
    }

    #[test]
    fn the_robot_holds_a_command_for_its_hold_time_then_stops() {
        let mut s = scenario(Vec::new());
        let d = &mut s.dev;
        let p = d.period_ns();
        assert_eq!(Robot::next_due(d), Some(0));
        d.command_joint_velocity(0, &[0.1; 6], 2 * p).expect("sim");
        let qd: Vec<[f64; 6]> = (0..4)
            .map(|k| Robot::poll_state(d, k * p).expect("sim").expect("due").qd)
            .collect();
        assert_eq!(qd[0], [0.1; 6]);
        assert_eq!(qd[2], [0.1; 6]);
        assert_eq!(qd[3], [0.0; 6], "stopped once the hold time passed");
        assert!(
            Robot::poll_state(d, 3 * p).expect("sim").is_none(),
            "one report per period"
        );
    }

    #[test]
    fn tracker_frames_arrive_after_the_latency_stamped_with_their_measurement_time() {
        let mut s = scenario(Vec::new());
        let latency = s.scenario_config().tracker_latency_ns;
        let d = &mut s.dev;
        assert_eq!(Tracker::next_due(d), Some(latency));
        assert!(d.poll_frame(latency - 1).expect("sim").is_none());
        let f = d.poll_frame(latency).expect("sim").expect("due");
        assert_eq!((f.time_ns, f.frame), (0, 1));
        assert!(f.device_marker.is_some() && f.patient_marker.is_some());
    }

    #[test]
    fn the_needle_release_shows_in_the_readings_after_it_completes() {
        let mut s = scenario(Vec::new());
        let d = &mut s.dev;
        d.release_needle(0).expect("sim");
        assert_eq!(Injector::next_due(d), Some(5 * MS));
        let r = Injector::poll_state(d, 5 * MS).expect("sim").expect("due");
        assert!(r.needle_attached);
        let r = Injector::poll_state(d, 305 * MS).expect("sim").expect("due");
        assert!(!r.needle_attached, "released 300 ms after the command");
    }

    #[test]
    fn the_carm_answers_each_request_once_with_its_id() {
        let mut s = scenario(Vec::new());
        let d = &mut s.dev;
        let req = ImageRequest {
            request_id: 7,
            view: 0,
            kind: ImageKind::Spine,
        };
        d.request_image(0, &req).expect("sim");
        assert_eq!(Carm::next_due(d), Some(IMAGE_LATENCY_NS));
        assert!(d.poll_image(IMAGE_LATENCY_NS - 1).expect("sim").is_none());
        let img = d.poll_image(IMAGE_LATENCY_NS).expect("sim").expect("due");
        assert_eq!((img.arrived.request_id, img.arrived.kind), (7, ImageKind::Spine));
        assert!(img.pixels.is_none(), "no pixels without the pipeline's OR");
        assert!(d.poll_image(IMAGE_LATENCY_NS).expect("sim").is_none());
    }

    #[test]
    fn a_gated_carm_exposes_at_the_breathing_mean_and_a_free_one_at_once() {
        for gated in [true, false] {
            let mut s = Scenario::new(ScenarioConfig {
                breathing_mm: 0.5,
                respiratory_gating: gated,
                ..ScenarioConfig::default()
            });
            let d = &mut s.dev;
            let b = d.breathing;
            let mut offsets = Vec::new();
            for (id, now) in [(1u32, 1_000_000_000u64), (2, 2_700_000_000), (3, 9_100_000_000)] {
                let req = ImageRequest {
                    request_id: id,
                    view: 0,
                    kind: ImageKind::Spine,
                };
                d.request_image(now, &req).expect("sim");
                let due = Carm::next_due(d).expect("pending");
                let exposed = due - IMAGE_LATENCY_NS;
                let img = d.poll_image(due).expect("sim").expect("due");
                assert_eq!(img.arrived.request_id, id);
                if gated {
                    assert!(exposed >= now && exposed - now <= 4_700_000_000, "within a breath");
                } else {
                    assert_eq!(exposed, now, "a free C-arm exposes at once");
                }
                offsets.push(b.offset_ct(exposed).norm());
            }
            if gated {
                assert!(offsets.iter().all(|o| *o < 0.04), "at the mean: {offsets:?}");
            } else {
                assert!(offsets.iter().any(|o| *o > 0.1), "at whatever phase: {offsets:?}");
            }
        }
    }

    #[test]
    fn faulty_devices_inject_each_fault_only_while_it_lasts() {
        let faults = vec![
            Fault::LostImage { nth_request: 0 },
            Fault::ForceSpike {
                at_depth_mm: 0.0,
                force_n: 30.0,
                duration_ns: 20 * MS,
            },
            Fault::EStop {
                at_depth_mm: 0.0,
                release_after_ns: 16 * MS,
            },
        ];
        let mut s = scenario(faults.clone());
        let mut state = FaultState::new(&faults);
        assert_eq!(state.arm_at_depth(0, 1.0).len(), 2, "the two depth faults fire");
        assert!(state.arm_at_depth(8 * MS, 2.0).is_empty(), "once");
        let mut f = Faulty {
            inner: DeviceSet::simulated(&mut s.dev),
            state: &mut state,
        };
        // The first image is lost, the second arrives.
        for id in [1, 2] {
            let req = ImageRequest {
                request_id: id,
                view: 0,
                kind: ImageKind::Spine,
            };
            f.request_image(0, &req).expect("sim");
        }
        let img = f.poll_image(IMAGE_LATENCY_NS).expect("sim").expect("the second image");
        assert_eq!(img.arrived.request_id, 2);
        assert!(f.poll_image(IMAGE_LATENCY_NS).expect("sim").is_none());
        // The e-stop: reported and commands refused while pressed, then normal.
        f.command_joint_velocity(0, &[0.1; 6], 100 * MS).expect("sim");
        let r = Robot::poll_state(&mut f, 0).expect("sim").expect("due");
        assert_eq!((r.mode, r.qd), (RobotMode::EmergencyStop, [0.0; 6]));
        f.command_joint_velocity(8 * MS, &[0.1; 6], 100 * MS).expect("sim");
        let r = Robot::poll_state(&mut f, 8 * MS).expect("sim").expect("due");
        assert_eq!((r.mode, r.qd), (RobotMode::EmergencyStop, [0.0; 6]));
        let r = Robot::poll_state(&mut f, 16 * MS).expect("sim").expect("due");
        assert_eq!((r.mode, r.qd), (RobotMode::Normal, [0.0; 6]), "released, still stopped");
        // The force spike, then the load cell again.
        let r = Injector::poll_state(&mut f, 5 * MS).expect("sim").expect("due");
        assert_eq!(r.force_n, 30.0);
        let r = Injector::poll_state(&mut f, 25 * MS).expect("sim").expect("due");
        assert_eq!(r.force_n, 0.0, "no needle in tissue: the load cell reads 0");
        assert!(state.clear_since(121 * MS, 100 * MS) && !state.clear_since(120 * MS, 100 * MS));
        assert_eq!(state.records.len(), 3);
    }
}
