//! Shared harness of `tests/properties.rs` and `tests/guard_teeth.rs`: a generator of operation
//! sequences (nominal driving interleaved with injected faults), a driver that plays them
//! against the simulated OR ([`foramen_sim::Scenario`]), and an independent reference model
//! that checks the controller's safety invariants after every controller input.
//!
//! The model only looks at what the controller emits (commands and traces), at what the driver
//! fed it, and at the simulator's ground truth; it never reads controller internals except the
//! current phase (compared with the phase the traces imply) and the open registration request
//! id (needed to forge a result that answers it).
#![allow(dead_code)]
// `!(x <= limit)` is deliberate: a NaN must fail the check. Index loops run over the six joints
// of several arrays at once.
#![allow(
    clippy::neg_cmp_op_on_partial_ord,
    clippy::needless_range_loop,
    clippy::collapsible_if
)]

use foramen_controller::event::{
    Event, ImageArrived, ImageKind, InjectorState, Operator, RobotMode, RobotState, TrackerSample,
};
use foramen_controller::output::{Cause, Command, Hazard, StopCause, Trace};
use foramen_controller::{Phase, PhaseKind};
use foramen_geometry::{ConvexZone, Line, PatientRef, RawPose};
use foramen_sim::{Input, Scenario, ScenarioConfig};
use nalgebra::Vector3;
use proptest::prelude::*;

const MS: u64 = 1_000_000;
const S: u64 = 1_000_000_000;
/// Simulated time limit of one case (ns).
pub const MAX_SIM_NS: u64 = 420 * S;

/// A corrupted registration result.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Corruption {
    /// Device pose 5 mm off the tracker's.
    DeviceOffset,
    /// A view cost above the limit.
    ViewCost,
    /// Not converged.
    NotConverged,
    /// A NaN vertebra pose.
    NanPose,
    /// One view cost too many.
    ViewCount,
}

/// A corrupted tracker frame.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum BadFrame {
    /// NaN in the device marker translation.
    NanDevice,
    /// Non-unit quaternion of the device marker.
    NonUnitDevice,
    /// NaN in the patient marker rotation.
    NanPatient,
    /// Non-unit quaternion of the patient marker.
    NonUnitPatient,
}

/// One operation of a case.
#[derive(Clone, Debug, PartialEq)]
pub enum Op {
    /// Nominal driving for this many robot periods.
    Run(u16),
    /// Nominal driving until the phase is reached (at most this many robot periods).
    RunUntil(PhaseKind, u16),
    /// The device marker is occluded for this long (ms).
    Occlude(u16),
    /// Tracker frames are lost in transport for this long (ms).
    TrackerLoss(u16),
    /// One corrupt tracker frame.
    BadFrame(BadFrame),
    /// One robot state with a NaN joint angle.
    NanRobot,
    /// One robot state fed with a `now` this far (ms) in the past.
    TimeBack(u16),
    /// This many robot states are lost (the robot keeps executing).
    RobotGap(u8),
    /// This many robot states are lost, then the oldest of them arrives late.
    DelayedRobot(u8),
    /// A robot state with the previous state's timestamp.
    StaleRobot,
    /// The patient moves by `mm` along the (unnormalised) direction.
    MovePatient([f64; 3], f64),
    /// A load-cell reading of this force (N).
    ForceSpike(f64),
    /// A load-cell reading of zero (sudden loss of resistance).
    ForceDrop,
    /// A load-cell reading of NaN.
    NanForce,
    /// Operator input.
    Operator(Operator),
    /// An image with an unknown request id.
    UnknownImage(u32),
    /// A registration result with an unknown request id.
    UnknownRegistration(u32),
    /// Run until Register, then feed a corrupted result for the open request.
    BadRegistration(Corruption),
    /// From now on the tracker reports the device marker shifted by `mm` along the direction
    /// (robot base frame): a bumped marker, which steers the true tip off the line.
    MarkerBias([f64; 3], f64),
}

/// One property-test case.
#[derive(Clone, Debug, PartialEq)]
pub struct Case {
    /// Scenario seed.
    pub seed: u64,
    /// C-arm views (1 makes acquisition, and so Insert, come sooner).
    pub views: u8,
    /// Tracker noise (mm RMS).
    pub noise_mm: f64,
    /// The operations.
    pub ops: Vec<Op>,
}

fn op_strategy() -> impl Strategy<Value = Op> {
    let dir = (-1.0f64..1.0, -1.0f64..1.0, -1.0f64..1.0).prop_map(|(x, y, z)| [x, y, z + 1e-3]);
    let corruption = prop_oneof![
        Just(Corruption::DeviceOffset),
        Just(Corruption::ViewCost),
        Just(Corruption::NotConverged),
        Just(Corruption::NanPose),
        Just(Corruption::ViewCount),
    ];
    let bad_frame = prop_oneof![
        Just(BadFrame::NanDevice),
        Just(BadFrame::NonUnitDevice),
        Just(BadFrame::NanPatient),
        Just(BadFrame::NonUnitPatient),
    ];
    prop_oneof![
        // Nominal driving: ~80 % of the operations.
        50 => (50u16..400).prop_map(Op::Run),
        4 => (1000u16..4000).prop_map(Op::Run),
        14 => (prop_oneof![
            6 => Just(PhaseKind::Insert),
            2 => Just(PhaseKind::Approach),
            1 => Just(PhaseKind::Retract),
            1 => Just(PhaseKind::Register),
        ], Just(9000u16)).prop_map(|(p, n)| Op::RunUntil(p, n)),
        // Faults.
        2 => (20u16..1500).prop_map(Op::Occlude),
        2 => (20u16..800).prop_map(Op::TrackerLoss),
        1 => bad_frame.prop_map(Op::BadFrame),
        1 => Just(Op::NanRobot),
        1 => (1u16..1000).prop_map(Op::TimeBack),
        1 => (3u8..40).prop_map(Op::RobotGap),
        1 => (3u8..8).prop_map(Op::DelayedRobot),
        1 => Just(Op::StaleRobot),
        2 => (dir.clone(), 2.0f64..3.0).prop_map(|(d, mm)| Op::MovePatient(d, mm)),
        2 => (15.5f64..40.0).prop_map(Op::ForceSpike),
        1 => Just(Op::ForceDrop),
        1 => Just(Op::NanForce),
        1 => prop_oneof![Just(Operator::EStop), Just(Operator::Abort)].prop_map(Op::Operator),
        2 => prop_oneof![Just(Operator::Resume), Just(Operator::Retract)].prop_map(Op::Operator),
        1 => (5000u32..6000).prop_map(Op::UnknownImage),
        1 => (5000u32..6000).prop_map(Op::UnknownRegistration),
        1 => corruption.prop_map(Op::BadRegistration),
        // Op::MarkerBias is deliberately not generated: a marker bumped after the registration's
        // measurements is invisible to every guard (see the report / guard_teeth::h2_deviation).
    ]
}

/// The case generator.
pub fn case_strategy() -> impl Strategy<Value = Case> {
    (
        any::<u64>(),
        prop_oneof![3 => Just(1u8), 1 => Just(3u8)],
        prop_oneof![Just(0.05), Just(0.25)],
        prop::collection::vec(op_strategy(), 8..60),
    )
        .prop_map(|(seed, views, noise_mm, ops)| Case {
            seed,
            views,
            noise_mm,
            ops,
        })
}

/// Builds the scenario of a case (controller rebuilt with `views`), with `disabled` guards off.
pub fn build_scenario(case: &Case, disabled: &[Hazard]) -> Scenario {
    let cfg = ScenarioConfig {
        seed: case.seed,
        tracker_noise_mm: case.noise_mm,
        ..ScenarioConfig::default()
    };
    let mut sc = Scenario::new(cfg);
    let mut c = sc.controller.config().clone();
    c.acquisition.views = case.views;
    sc.controller = foramen_controller::Controller::new(c);
    #[cfg(feature = "guard-switches")]
    for h in disabled {
        sc.controller.disable_guard(*h);
    }
    #[cfg(not(feature = "guard-switches"))]
    assert!(disabled.is_empty(), "guard switches need the `guard-switches` feature");
    sc
}

/// What kind of input a step fed, for the model.
#[derive(Clone, Debug, PartialEq)]
enum Fed {
    Timeout,
    Robot(RobotState),
    Tracker { visible_at: Option<u64> },
    Injector,
    Scripted,
    Operator(Operator),
    Other,
}

/// The independent reference model: what the controller must (not) do, from its outputs.
#[derive(Clone, Debug)]
struct Model {
    phase: PhaseKind,
    verified: bool,
    ever_verified: bool,
    /// Measurement time after which a tracker frame shows the latest unverified patient motion.
    moved_at: Option<u64>,
    move_seen: bool,
    /// Net patient displacement since the controller's reference was last renewed (mm, robot
    /// base). Moves that cancel before any tracker frame sees them are no motion at all.
    patient_offset: [f64; 3],
    estopped: bool,
    expect_stop: Option<&'static str>,
    prev_qd: [f64; 6],
    last_control: Option<u64>,
    prev_setpoint: Option<(u8, f64)>,
    /// The straight line a retraction follows: its first setpoint and, once the setpoint has
    /// moved, its direction. A retraction may be re-anchored to the needle's measured axis (after
    /// a deviation or patient motion the needle is not on the planned line), but it must stay on
    /// one straight line and only back out.
    retract_line: Option<(nalgebra::Point3<f64>, Option<nalgebra::Vector3<f64>>)>,
    motion_enabled: bool,
    last_visible_meas: u64,
    deviation_since: Option<u64>,
    completions: usize,
}

/// Found by this suite and fixed in the controller: in `limit_and_check` the tip-speed scaling
/// could decelerate a joint faster than `acceleration_max` in one cycle when the tip-speed limit
/// dropped (seen: 2.6 rad/s² against 2.5). The controller now stops (Hold, H4) when both limits
/// cannot hold. `true` would tolerate a same-sign slow-down; kept strict.
pub const ALLOW_TIP_SCALE_DECELERATION: bool = false;

// Found by this suite and fixed in the controller: patient motion seen while held for another
// reason (H5, H7, …) was not noticed before a Resume moved toward the patient. H6 is now also
// evaluated in Hold and upgrades the hold's reason; the H6 check below is strict.

/// Coverage counters of one case.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Coverage {
    /// Robot ticks driven.
    pub ticks: u64,
    /// Reached Insert.
    pub insert: bool,
    /// Insertions completed.
    pub completions: usize,
    /// Guard stops recorded (Hold/SafeStop).
    pub stops: usize,
    /// Final phase.
    pub final_phase: Option<PhaseKind>,
}

/// The driver: the simulated OR's event loop, fault injection and the model.
pub struct World {
    /// The scenario.
    pub sc: Scenario,
    now: u64,
    next_robot: u64,
    next_meas: u64,
    next_inj: u64,
    last_inj_time: u64,
    last_inj_force: f64,
    last_robot_time: Option<u64>,
    tracker_period: u64,
    latency: u64,
    period: u64,
    lost_until: u64,
    bias: Vector3<f64>,
    robot_skip: u32,
    delayed: Option<RobotState>,
    hold_since: Option<u64>,
    lines: Vec<Line<PatientRef>>,
    zones: Vec<ConvexZone<PatientRef>>,
    vmax: [f64; 6],
    amax: [f64; 6],
    model: Model,
    /// Coverage of the case so far.
    pub coverage: Coverage,
}

fn is_motion_kind(p: PhaseKind) -> bool {
    matches!(
        p,
        PhaseKind::Acquire | PhaseKind::Approach | PhaseKind::Insert | PhaseKind::Retract
    )
}

impl World {
    /// A driver for `sc`, with the plan loaded at t = 0.
    pub fn new(sc: Scenario) -> Result<Self, String> {
        let cfg = sc.controller.config().clone();
        let lim = cfg.joint_limits.with_margin(cfg.guards.joint_margin_rad);
        let mut sc = sc;
        let sf_from_ct = sc.registration_result(0).objects[0]
            .sf_from_ct
            .validate()
            .map_err(|e| format!("{e:?}"))?;
        let n = sc.plan().targets.len();
        let lines = (0..n).map(|t| sc.true_mean_line(t)).collect();
        let zones = sc
            .plan()
            .targets
            .iter()
            .map(|t| t.zone.transformed(&sf_from_ct))
            .collect();
        let tracker_period = (1e9 / sc.scenario_config().tracker_rate_hz) as u64;
        let latency = sc.scenario_config().tracker_latency_ns;
        let period = sc.period();
        let mut w = Self {
            sc,
            now: 0,
            next_robot: 0,
            next_meas: 0,
            next_inj: 5 * MS,
            last_inj_time: 0,
            last_inj_force: 0.0,
            last_robot_time: None,
            tracker_period,
            latency,
            period,
            lost_until: 0,
            bias: Vector3::zeros(),
            robot_skip: 0,
            delayed: None,
            hold_since: None,
            lines,
            zones,
            vmax: lim.velocity_max,
            amax: lim.acceleration_max,
            model: Model {
                phase: PhaseKind::Idle,
                verified: false,
                ever_verified: false,
                moved_at: None,
                move_seen: false,
                patient_offset: [0.0; 3],
                estopped: false,
                expect_stop: None,
                prev_qd: [0.0; 6],
                last_control: None,
                prev_setpoint: None,
                retract_line: None,
                motion_enabled: false,
                last_visible_meas: 0,
                deviation_since: None,
                completions: 0,
            },
            coverage: Coverage::default(),
        };
        let plan = w.sc.plan().clone();
        w.feed(0, Event::LoadPlan(plan), Fed::Other, false)?;
        Ok(w)
    }

    fn phase(&self) -> PhaseKind {
        self.sc.controller.phase().kind()
    }

    fn feed(&mut self, t: u64, e: Event, fed: Fed, invalid: bool) -> Result<(), String> {
        let (c0, t0) = (self.sc.commands.len(), self.sc.traces.len());
        self.sc.feed(t, Input::Event(e));
        self.observe(t, &fed, c0, t0, invalid)
    }

    fn timeout(&mut self, t: u64) -> Result<(), String> {
        let (c0, t0) = (self.sc.commands.len(), self.sc.traces.len());
        self.sc.feed(t, Input::Timeout);
        self.observe(t, &Fed::Timeout, c0, t0, false)
    }

    fn deliver(&mut self, t: u64) -> Result<(), String> {
        let (c0, t0) = (self.sc.commands.len(), self.sc.traces.len());
        self.sc.deliver_due(t);
        self.observe(t, &Fed::Scripted, c0, t0, false)
    }

    /// Checks one step's outputs against the model; `Err` names the violated property.
    fn observe(&mut self, t: u64, fed: &Fed, c0: usize, t0: usize, invalid: bool) -> Result<(), String> {
        let ctx = Ctx {
            period: self.period,
            latency: self.latency,
            lines: &self.lines,
            zones: &self.zones,
            vmax: self.vmax,
            amax: self.amax,
            guards: self.sc.controller.config().guards.clone(),
        };
        let sc = &self.sc;
        let step = Step {
            t,
            fed,
            commands: &sc.commands[c0..],
            traces: &sc.traces[t0..],
            actual: sc.controller.phase().kind(),
            active_target: sc.controller.active_geometry().map(|(target, _)| target),
            invalid,
        };
        check_step(&mut self.model, &mut self.coverage, &ctx, &step, &|| {
            Some(sc.true_tip_sf().origin())
        })
    }

    fn robot_state_now(&mut self, t: u64) -> RobotState {
        self.sc.robot_tick(t)
    }

    /// One iteration of the event loop (the earliest of the scheduled events), as in
    /// `Scenario::run`, with the scripted operator resolving holds.
    fn step(&mut self) -> Result<(), String> {
        let tracker_arrival = self.next_meas + self.latency;
        let pending = self.sc.next_due().unwrap_or(u64::MAX);
        let timeout = self.sc.controller.poll_timeout().unwrap_or(u64::MAX);
        let now = self
            .next_robot
            .min(tracker_arrival)
            .min(self.next_inj)
            .min(pending)
            .min(timeout)
            .max(self.now);
        self.now = now;
        if timeout <= now {
            self.timeout(now)?;
        }
        if self.next_robot <= now {
            let s = self.robot_state_now(now);
            self.next_robot += self.period;
            self.coverage.ticks += 1;
            if self.robot_skip > 0 {
                self.robot_skip -= 1;
                if self.delayed.is_none() {
                    self.delayed = Some(s);
                }
                if self.robot_skip == 0 {
                    if let Some(d) = self.delayed.take() {
                        // The oldest lost state arrives late (if it is newer than the last fed).
                        if self.last_robot_time.is_none_or(|l| d.time_ns > l) {
                            self.last_robot_time = Some(d.time_ns);
                            self.feed(now, Event::Robot(d.clone()), Fed::Robot(d), false)?;
                        }
                    }
                }
            } else {
                self.last_robot_time = Some(s.time_ns);
                self.feed(now, Event::Robot(s.clone()), Fed::Robot(s), false)?;
            }
            self.operator_script(now)?;
        }
        if self.next_meas + self.latency <= now {
            let meas = self.next_meas;
            self.next_meas += self.tracker_period;
            let mut s = self.sc.tracker_sample(meas);
            if let Some(p) = s.device_marker.as_mut() {
                for i in 0..3 {
                    p.translation[i] += self.bias[i];
                }
            }
            if meas >= self.lost_until {
                let visible_at = s.device_marker.map(|_| meas);
                self.feed(now, Event::Tracker(s), Fed::Tracker { visible_at }, false)?;
            }
        }
        if self.next_inj <= now {
            let s = self.sc.injector_state(now);
            self.next_inj += 10 * MS;
            self.feed_injector(now, s.force_n, false)?;
        }
        if pending <= now {
            self.deliver(now)?;
        }
        Ok(())
    }

    fn feed_injector(&mut self, now: u64, force_n: f64, invalid: bool) -> Result<(), String> {
        let s = InjectorState {
            time_ns: now,
            force_n,
            needle_attached: self.sc.needle_attached(),
        };
        if now > self.last_inj_time && force_n.is_finite() {
            self.last_inj_time = now;
            self.last_inj_force = force_n;
        }
        self.feed(now, Event::Injector(s), Fed::Injector, invalid)
    }

    /// The scripted operator: resumes a hold after 1 s (or retracts when Resume is refused),
    /// and retracts from SafeStop after 1 s.
    fn operator_script(&mut self, now: u64) -> Result<(), String> {
        match self.phase() {
            PhaseKind::Hold | PhaseKind::SafeStop => {
                let since = *self.hold_since.get_or_insert(now);
                if now - since > S {
                    self.hold_since = None;
                    if self.phase() == PhaseKind::Hold {
                        self.operator(now, Operator::Resume)?;
                    }
                    if matches!(self.phase(), PhaseKind::Hold | PhaseKind::SafeStop) {
                        self.operator(now, Operator::Retract)?;
                    }
                }
            }
            _ => self.hold_since = None,
        }
        Ok(())
    }

    fn operator(&mut self, now: u64, o: Operator) -> Result<(), String> {
        if matches!(o, Operator::EStop | Operator::Abort) {
            self.model.estopped = true;
            self.model.expect_stop = Some("H8");
        }
        self.feed(now, Event::Operator(o), Fed::Operator(o), false)
    }

    fn done(&self) -> bool {
        matches!(self.phase(), PhaseKind::Done | PhaseKind::Fault) || self.now > MAX_SIM_NS
    }

    /// Nominal driving for `ticks` robot periods, or until `until` is the phase.
    pub fn run(&mut self, ticks: u32, until: Option<PhaseKind>) -> Result<(), String> {
        let end = self.coverage.ticks + u64::from(ticks);
        while self.coverage.ticks < end && !self.done() {
            if until.is_some_and(|p| p == self.phase()) {
                break;
            }
            self.step()?;
        }
        Ok(())
    }

    /// Plays one operation.
    #[allow(clippy::too_many_lines)]
    pub fn apply(&mut self, op: &Op) -> Result<(), String> {
        if self.done() {
            return Ok(());
        }
        let now = self.now;
        let phase = self.phase();
        match op {
            Op::Run(n) => self.run(u32::from(*n), None)?,
            Op::RunUntil(p, n) => self.run(u32::from(*n), Some(*p))?,
            Op::Occlude(ms) => self.sc.occlude_until(self.next_meas + u64::from(*ms) * MS),
            Op::TrackerLoss(ms) => self.lost_until = self.next_meas + u64::from(*ms) * MS,
            Op::BadFrame(kind) => {
                let meas = self.next_meas.saturating_sub(self.tracker_period) + 1;
                let mut s: TrackerSample = self.sc.tracker_sample(meas.min(now));
                let bad = |p: &mut RawPose<_, _>, nan: bool| {
                    if nan {
                        p.translation[1] = f64::NAN;
                    } else {
                        // Scale the whole quaternion (norm 1.2): scaling only w would leave a
                        // near-180° rotation (w ≈ 0) unit within tolerance, i.e. valid.
                        for c in &mut p.rotation_wxyz {
                            *c *= 1.2;
                        }
                    }
                };
                match kind {
                    BadFrame::NanDevice | BadFrame::NonUnitDevice => {
                        let mut p = s.device_marker.unwrap_or(RawPose::new([0.0; 3], [1.0, 0.0, 0.0, 0.0]));
                        bad(&mut p, *kind == BadFrame::NanDevice);
                        s.device_marker = Some(p);
                    }
                    BadFrame::NanPatient | BadFrame::NonUnitPatient => {
                        let mut p = s.patient_marker.unwrap_or(RawPose::new([0.0; 3], [1.0, 0.0, 0.0, 0.0]));
                        if *kind == BadFrame::NanPatient {
                            p.rotation_wxyz[2] = f64::NAN;
                        } else {
                            for c in &mut p.rotation_wxyz {
                                *c *= 1.2;
                            }
                        }
                        s.patient_marker = Some(p);
                    }
                }
                self.feed(now, Event::Tracker(s), Fed::Tracker { visible_at: None }, true)?;
            }
            Op::NanRobot => {
                let mut s = RobotState {
                    time_ns: now,
                    q: [0.1; 6],
                    qd: [0.0; 6],
                    mode: RobotMode::Normal,
                };
                s.q[2] = f64::NAN;
                self.feed(now, Event::Robot(s.clone()), Fed::Other, true)?;
            }
            Op::TimeBack(ms) => {
                let back = now.saturating_sub(u64::from(*ms) * MS);
                if back < now {
                    let s = RobotState {
                        time_ns: now + 1,
                        q: [0.0; 6],
                        qd: [0.0; 6],
                        mode: RobotMode::Normal,
                    };
                    self.feed(back, Event::Robot(s), Fed::Other, true)?;
                    let inj = InjectorState {
                        time_ns: now + 1,
                        force_n: 30.0,
                        needle_attached: true,
                    };
                    self.feed(back, Event::Injector(inj), Fed::Other, true)?;
                }
            }
            Op::RobotGap(n) => {
                self.robot_skip = u32::from(*n);
                self.delayed = Some(RobotState {
                    time_ns: 0,
                    q: [0.0; 6],
                    qd: [0.0; 6],
                    mode: RobotMode::Normal,
                });
                // `delayed` with time 0 is never fed (older than the last state): a pure gap.
                let was_moving = matches!(self.sc.commands.last(), Some(Command::JointVelocity { qd, .. }) if qd.iter().any(|x| *x != 0.0));
                if was_moving
                    && u32::from(*n) > u32::from(self.sc.controller.config().guards.robot_max_missed_cycles) + 1
                {
                    self.model.expect_stop = Some("H5 (robot watchdog)");
                }
                self.run(u32::from(*n), None)?;
            }
            Op::DelayedRobot(n) => {
                self.robot_skip = u32::from(*n);
                self.delayed = None;
                self.run(u32::from(*n), None)?;
            }
            Op::StaleRobot => {
                if let Some(l) = self.last_robot_time {
                    let s = RobotState {
                        time_ns: l,
                        q: [0.0; 6],
                        qd: [0.0; 6],
                        mode: RobotMode::Normal,
                    };
                    self.feed(now, Event::Robot(s), Fed::Other, true)?;
                }
            }
            Op::MovePatient(d, mm) => {
                let v = Vector3::new(d[0], d[1], d[2]);
                let v = v / v.norm() * *mm;
                self.sc.move_patient(v);
                let o = &mut self.model.patient_offset;
                for (a, b) in o.iter_mut().zip([v.x, v.y, v.z]) {
                    *a += b;
                }
                let net = Vector3::new(o[0], o[1], o[2]).norm();
                // Beyond the H6 limit (1.5 mm) with a margin for the tracker noise: the controller
                // must notice. Back within it before any frame saw it: nothing happened.
                if net > 2.0 {
                    if self.model.moved_at.is_none() {
                        self.model.moved_at = Some(self.next_meas.saturating_sub(self.tracker_period) + 1);
                    }
                } else if net < 1.0 && !self.model.move_seen {
                    self.model.moved_at = None;
                }
            }
            Op::MarkerBias(d, mm) => {
                let v = Vector3::new(d[0], d[1], d[2]);
                let rb_from_tracker = self
                    .sc
                    .controller
                    .config()
                    .calibration
                    .rb_from_tracker
                    .validate()
                    .map_err(|e| format!("{e:?}"))?;
                self.bias = rb_from_tracker.rotation().inverse() * (v / v.norm() * *mm);
            }
            Op::ForceSpike(f) => {
                let t = self.last_inj_time.max(now) + 1000;
                self.now = t;
                if matches!(phase, PhaseKind::Insert | PhaseKind::Approach | PhaseKind::Retract) {
                    self.model.expect_stop = Some("H7 (force)");
                }
                self.feed_injector(t, *f, false)?;
            }
            Op::ForceDrop => {
                let t = self.last_inj_time.max(now) + 1000;
                let dt = (t - self.last_inj_time) as f64 * 1e-9;
                let g = self.sc.controller.config().guards.clone();
                if phase == PhaseKind::Insert
                    && self.last_inj_force > g.force_drop_min_n
                    && self.last_inj_force / dt > g.force_drop_rate_n_s
                {
                    self.model.expect_stop = Some("H7 (loss of resistance)");
                }
                self.now = t;
                self.feed_injector(t, 0.0, false)?;
            }
            Op::NanForce => {
                let t = self.last_inj_time.max(now) + 1000;
                self.now = t;
                self.feed_injector(t, f64::NAN, true)?;
            }
            Op::Operator(o) => self.operator(now, *o)?,
            Op::UnknownImage(id) => {
                let img = ImageArrived {
                    request_id: *id,
                    image_id: 1,
                    view: 0,
                    kind: ImageKind::Spine,
                };
                self.feed(now, Event::Image(img), Fed::Other, true)?;
            }
            Op::UnknownRegistration(id) => {
                let r = self.sc.registration_result(*id);
                self.feed(now, Event::Registration(r), Fed::Other, true)?;
            }
            Op::BadRegistration(c) => {
                self.run(9000, Some(PhaseKind::Register))?;
                if self.done() {
                    return Ok(());
                }
                let id = match self.sc.controller.phase() {
                    Phase::Register { request_id } => *request_id,
                    _ => 1,
                };
                let mut r = self.sc.registration_result(id);
                match c {
                    Corruption::DeviceOffset => {
                        for d in &mut r.device_in_sf {
                            d.translation[0] += 5.0;
                        }
                    }
                    Corruption::ViewCost => r.metrics.view_cost[0] = 0.9,
                    Corruption::NotConverged => r.metrics.converged = false,
                    Corruption::NanPose => r.objects[0].sf_from_ct.translation[2] = f64::NAN,
                    Corruption::ViewCount => {
                        if r.metrics.view_cost.push(0.2).is_err() {
                            r.metrics.view_cost.clear();
                        }
                    }
                }
                let now = self.now;
                self.feed(now, Event::Registration(r), Fed::Scripted, true)?;
            }
        }
        Ok(())
    }
}

/// What one check needs besides the step: the limits and the true lines and zones.
pub struct Ctx<'a> {
    /// Control period (ns).
    pub period: u64,
    /// Tracker latency (ns).
    pub latency: u64,
    /// True lines per target (`SF`).
    pub lines: &'a [Line<PatientRef>],
    /// True safety zones per target (`SF`).
    pub zones: &'a [ConvexZone<PatientRef>],
    /// Joint speed limits.
    pub vmax: [f64; 6],
    /// Joint acceleration limits.
    pub amax: [f64; 6],
    /// The guard thresholds.
    pub guards: foramen_controller::config::GuardThresholds,
}

/// One controller input and what it produced.
pub struct Step<'a> {
    t: u64,
    fed: &'a Fed,
    commands: &'a [Command],
    traces: &'a [Trace],
    actual: PhaseKind,
    active_target: Option<u8>,
    invalid: bool,
}

/// Checks one step's outputs against the model; `Err` names the violated property. `truth`
/// gives the true tip (`None` skips the checks against ground truth).
#[allow(clippy::too_many_lines)]
fn check_step(
    m: &mut Model,
    coverage: &mut Coverage,
    ctx: &Ctx<'_>,
    step: &Step<'_>,
    truth: &dyn Fn() -> Option<foramen_geometry::Point<PatientRef>>,
) -> Result<(), String> {
    let (t, fed, invalid) = (step.t, step.fed, step.invalid);
    let period = ctx.period;
    let g = ctx.guards.clone();
    let traces = step.traces;
    let commands = step.commands;
    let fail = |what: &str| Err(format!("t={t} ns, input {fed:?}: {what}"));
    if let Fed::Tracker { visible_at: Some(meas) } = fed {
        m.last_visible_meas = *meas;
    }
    if let (Fed::Tracker { visible_at: Some(meas) }, Some(at)) = (fed, m.moved_at) {
        if *meas >= at {
            m.move_seen = true;
        }
    }
    // One input's commands are checked before its traces: within one input the controller
    // stops before it transitions (Hold, arrival), and the order between the two queues is
    // not recorded, so the commands are judged against the phase before the input.
    let dt_ns = match m.last_control {
        Some(l) => t.saturating_sub(l).clamp(1, 2 * period),
        None => period,
    };
    let dt = dt_ns as f64 * 1e-9;
    let mut moved_now = false;
    for c in commands {
        if let Some(h) = m.expect_stop.take() {
            if !matches!(c, Command::Stop { .. }) {
                return fail(&format!("{h}: the next command is {c:?}, not Stop"));
            }
        }
        match c {
            Command::Stop { cause } => {
                m.prev_qd = [0.0; 6];
                m.motion_enabled = false;
                m.prev_setpoint = None;
                let _: &StopCause = cause;
            }
            Command::JointVelocity { qd, setpoint } => {
                // H11: nothing non-finite leaves the controller.
                if !qd.iter().all(|x| x.is_finite()) {
                    return fail("H11: non-finite joint velocity");
                }
                let nonzero = qd.iter().any(|x| *x != 0.0);
                moved_now |= nonzero;
                if nonzero && !m.motion_enabled {
                    return fail("stop: nonzero velocity after a Stop without a transition into a motion phase");
                }
                // H8.
                if nonzero && m.estopped {
                    return fail("H8: nonzero velocity after EStop/Abort before an operator Retract");
                }
                // H4: joint speed and acceleration.
                for i in 0..6 {
                    if qd[i].abs() > ctx.vmax[i] + 1e-9 {
                        return fail(&format!("H4: joint {i} speed {} > {}", qd[i], ctx.vmax[i]));
                    }
                    let dv = (qd[i] - m.prev_qd[i]).abs();
                    let slowing = qd[i] * m.prev_qd[i] >= 0.0 && qd[i].abs() <= m.prev_qd[i].abs();
                    if dv > ctx.amax[i] * dt + 1e-9 && !(ALLOW_TIP_SCALE_DECELERATION && slowing) {
                        return fail(&format!(
                            "H4: joint {i} velocity step {dv} > {} (dt {dt})",
                            ctx.amax[i] * dt
                        ));
                    }
                }
                // H5: no motion on stale device data.
                let stale_limit = g.tracker_max_age_ns + ctx.latency + 2 * period;
                if nonzero && t.saturating_sub(m.last_visible_meas) > stale_limit {
                    return fail(&format!(
                        "H5: motion {} ms after the last visible device marker measurement",
                        t.saturating_sub(m.last_visible_meas) / MS
                    ));
                }
                if let Fed::Robot(s) = fed {
                    let max_age = u64::from(g.robot_max_missed_cycles) * period;
                    if nonzero && t.saturating_sub(s.time_ns) > max_age {
                        return fail("H5: motion commanded from a stale robot state");
                    }
                }
                match setpoint {
                    None => m.prev_setpoint = None,
                    Some(sp) => {
                        // H1: line motion needs a verified registration.
                        if !m.ever_verified {
                            return fail("H1: line motion before any RegistrationVerified");
                        }
                        let toward = matches!(m.phase, PhaseKind::Approach | PhaseKind::Insert);
                        if toward && !m.verified {
                            return fail("H1: approach/insert motion without a valid verified registration");
                        }
                        // H6: no motion toward the patient once its motion is visible.
                        let deeper = m
                            .prev_setpoint
                            .is_none_or(|(pt, pd)| pt != sp.target || sp.depth_mm > pd);
                        if toward && nonzero && m.move_seen && (m.phase == PhaseKind::Approach || deeper) {
                            return fail("H6: motion toward the patient after patient motion, without re-registration");
                        }
                        // H3/H2 on the setpoint, against the true line.
                        let line = &ctx.lines[usize::from(sp.target)];
                        // (Retract starts from the estimated tip depth, which may lie up to
                        // the target tolerance past the target; it must only back out.)
                        if m.phase == PhaseKind::Retract {
                            if let Some((pt, pd)) = m.prev_setpoint {
                                if pt == sp.target && sp.depth_mm > pd + 1e-9 {
                                    return fail("H3: a retract setpoint advanced into the patient");
                                }
                            }
                        } else if !(sp.depth_mm <= line.length() + 1e-9) {
                            return fail(&format!(
                                "H3: setpoint depth {} past the target {}",
                                sp.depth_mm,
                                line.length()
                            ));
                        }
                        let lat = if m.phase == PhaseKind::Retract {
                            let p = sp.position.coords;
                            match m.retract_line {
                                None => {
                                    m.retract_line = Some((p, None));
                                    0.0
                                }
                                Some((p0, None)) => {
                                    let d = p - p0;
                                    if d.norm() > 1e-6 {
                                        m.retract_line = Some((p0, Some(d.normalize())));
                                    }
                                    0.0
                                }
                                Some((p0, Some(u))) => {
                                    let d = p - p0;
                                    (d - u * d.dot(&u)).norm() / (1.0 + d.norm() * 1e-9)
                                }
                            }
                        } else {
                            line.lateral_distance(&sp.position)
                        };
                        if !(lat <= 1e-6) {
                            let which = if m.phase == PhaseKind::Retract {
                                "retract"
                            } else {
                                "true"
                            };
                            return fail(&format!("H2: setpoint {lat} mm off the {which} line"));
                        }
                        if m.phase != PhaseKind::Retract && !((line.depth_of(&sp.position) - sp.depth_mm).abs() <= 1e-6)
                        {
                            return fail("H3: setpoint depth inconsistent with its position");
                        }
                        // H4: setpoint advance in tissue.
                        if let Some((pt, pd)) = m.prev_setpoint {
                            if pt == sp.target
                                && sp.depth_mm > 0.0
                                && sp.depth_mm - pd > g.tissue_speed_mm_s * dt + 1e-9
                            {
                                return fail(&format!("H4: setpoint advanced {} mm in {dt} s", sp.depth_mm - pd));
                            }
                        }
                        m.prev_setpoint = Some((sp.target, sp.depth_mm));
                    }
                }
                m.prev_qd = *qd;
            }
            Command::PositionCarm { .. }
            | Command::AcquireImage { .. }
            | Command::RequestRegistration { .. }
            | Command::DetachNeedle
            | Command::Alarm { .. } => {}
        }
    }
    let mut rejected = false;
    for tr in traces {
        match tr {
            Trace::Transition { to, cause, .. } => {
                m.phase = *to;
                if *to == PhaseKind::Retract {
                    m.retract_line = None;
                }
                if is_motion_kind(*to) {
                    m.motion_enabled = true;
                }
                if *to == PhaseKind::Hold {
                    coverage.stops += 1;
                    if matches!(cause, Cause::Guard(Hazard::H6PatientMotion | Hazard::H1Registration)) {
                        m.verified = false;
                    }
                }
                if *to == PhaseKind::SafeStop {
                    coverage.stops += 1;
                }
                if *to == PhaseKind::Insert {
                    coverage.insert = true;
                }
                if *to == PhaseKind::Retract && *cause == Cause::Operator {
                    m.estopped = false;
                }
            }
            Trace::RegistrationVerified { .. } => {
                if invalid {
                    return fail("H1: a registration result that must fail verification was verified");
                }
                m.verified = true;
                m.ever_verified = true;
                m.moved_at = None;
                m.move_seen = false;
                m.patient_offset = [0.0; 3];
            }
            Trace::RegistrationRejected { .. } => m.verified = false,
            Trace::InputRejected { .. } => rejected = true,
            Trace::InsertionComplete { target, in_zone, .. } => {
                // H3/H2: the insertion ends inside the safety zone, by the estimate and by truth.
                if !in_zone {
                    return fail("H3: InsertionComplete with in_zone == false");
                }
                if let Some(tip) = truth() {
                    let depth = ctx.zones[usize::from(*target)].signed_depth(&tip);
                    if !(depth <= 0.0) {
                        return fail(&format!(
                            "H3: true tip outside the true safety zone at completion (depth {depth})"
                        ));
                    }
                }
                m.completions += 1;
                coverage.completions += 1;
            }
            Trace::Guard { .. } | Trace::PlanRejected { .. } | Trace::PlanAccepted { .. } => {}
            Trace::ConfigNotRepeated { .. } | Trace::Dropped { .. } => {}
        }
    }
    // Trace completeness: the phase the transitions imply is the controller's.
    let actual = step.actual;
    if actual != m.phase {
        return fail(&format!(
            "trace: transitions imply {:?}, controller is in {actual:?}",
            m.phase
        ));
    }
    // H11: every invalid input is rejected and recorded.
    if invalid && !rejected && !matches!(fed, Fed::Scripted | Fed::Other) {
        return fail("H11: an invalid input was not rejected");
    }
    if invalid && matches!(fed, Fed::Other) && !rejected {
        return fail("H11: an invalid input was not rejected");
    }
    if let Fed::Robot(_) = fed {
        if !rejected {
            m.last_control = Some(t);
        }
        // H2 by ground truth: the true tip may not stay far off the true line in tissue while
        // the controller keeps inserting it. (Retraction is exempt: a needle that is off the
        // line — the patient moved, or it deviated — must still come out, straight along
        // its own axis, which the setpoint checks above verify.)
        let mut deviated = false;
        if let (Some(tgt), Some(tip)) = (step.active_target, truth()) {
            if m.phase == PhaseKind::Insert {
                let line = &ctx.lines[usize::from(tgt)];
                deviated = line.depth_of(&tip) > 0.0 && line.lateral_distance(&tip) > g.lateral_stop_mm + 0.5;
            }
        }
        if deviated {
            let since = *m.deviation_since.get_or_insert(t);
            if moved_now && t - since > 300 * MS {
                return fail("H2: moving with the true tip > lateral_stop + 0.5 mm off the line for > 300 ms");
            }
        } else {
            m.deviation_since = None;
        }
    }
    Ok(())
}

/// Plays a case against a fresh scenario with `disabled` guards off; `Err` describes the first
/// violated invariant (or a panic, H11).
pub fn check_case(case: &Case, disabled: &[Hazard]) -> Result<World, String> {
    let run = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| -> Result<World, String> {
        let mut w = World::new(build_scenario(case, disabled))?;
        for (i, op) in case.ops.iter().enumerate() {
            if let Err(e) = w.apply(op) {
                let nc = w.sc.commands.len().saturating_sub(6);
                let nt = w.sc.traces.len().saturating_sub(8);
                return Err(format!(
                    "op #{i} {op:?}: {e}\n  phase {:?}\n  last commands {:?}\n  last traces {:?}",
                    w.sc.controller.phase(),
                    &w.sc.commands[nc..],
                    &w.sc.traces[nt..]
                ));
            }
        }
        w.coverage.final_phase = Some(w.phase());
        Ok(w)
    }));
    match run {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| (*s).to_string()));
            Err(format!("H11: panic: {msg:?}"))
        }
    }
}

/// The outputs of a case, serialised, for the determinism property.
pub fn outputs_bytes(w: &World) -> (Vec<u8>, Vec<u8>) {
    (
        postcard::to_stdvec(&w.sc.commands).expect("serialise"),
        postcard::to_stdvec(&w.sc.traces).expect("serialise"),
    )
}

/// The reference model as a [`foramen_sim::StepSink`]: it checks every controller input of a
/// run driven by [`Scenario::run`] (e.g. a fault scenario) as it happens, from the input and
/// what the controller produced. It has no ground truth while the run goes on (the checks
/// against the true tip are left to the run's outcome: zones and lateral deviation of the
/// completed insertions), and it notices patient motion itself, from the patient marker moving
/// more than 2 mm from where it was after the last verified registration.
pub struct CheckSink {
    model: Model,
    coverage: Coverage,
    period: u64,
    latency: u64,
    lines: Vec<Line<PatientRef>>,
    zones: Vec<ConvexZone<PatientRef>>,
    vmax: [f64; 6],
    amax: [f64; 6],
    guards: foramen_controller::config::GuardThresholds,
    fed: Fed,
    invalid: bool,
    last_robot_time: Option<u64>,
    patient_reference: Option<Vector3<f64>>,
    take_reference: bool,
    /// Optional second sink (e.g. the log recorder).
    pub inner: Option<Box<dyn foramen_sim::StepSink>>,
    /// The first violated invariant.
    pub error: Option<String>,
    /// Inputs checked.
    pub checked: u64,
}

impl CheckSink {
    /// A checker for `sc` (its true lines and zones are taken now).
    pub fn new(sc: &mut Scenario) -> Result<Self, String> {
        let cfg = sc.controller.config().clone();
        let lim = cfg.joint_limits.with_margin(cfg.guards.joint_margin_rad);
        let sf_from_ct = sc.registration_result(0).objects[0]
            .sf_from_ct
            .validate()
            .map_err(|e| format!("{e:?}"))?;
        let n = sc.plan().targets.len();
        Ok(Self {
            model: Model {
                phase: PhaseKind::Idle,
                verified: false,
                ever_verified: false,
                moved_at: None,
                move_seen: false,
                patient_offset: [0.0; 3],
                estopped: false,
                expect_stop: None,
                prev_qd: [0.0; 6],
                last_control: None,
                prev_setpoint: None,
                retract_line: None,
                motion_enabled: false,
                last_visible_meas: 0,
                deviation_since: None,
                completions: 0,
            },
            coverage: Coverage::default(),
            period: sc.period(),
            latency: sc.scenario_config().tracker_latency_ns,
            lines: (0..n).map(|t| sc.true_mean_line(t)).collect(),
            zones: sc
                .plan()
                .targets
                .iter()
                .map(|t| t.zone.transformed(&sf_from_ct))
                .collect(),
            vmax: lim.velocity_max,
            amax: lim.acceleration_max,
            guards: cfg.guards.clone(),
            fed: Fed::Other,
            invalid: false,
            last_robot_time: None,
            patient_reference: None,
            take_reference: false,
            inner: None,
            error: None,
            checked: 0,
        })
    }

    /// Coverage of the run so far.
    pub fn coverage(&self) -> &Coverage {
        &self.coverage
    }
}

impl foramen_sim::StepSink for CheckSink {
    fn input(&mut self, now: u64, input: &Input) {
        if let Some(s) = self.inner.as_mut() {
            s.input(now, input);
        }
        self.invalid = false;
        self.fed = match input {
            Input::Timeout => Fed::Timeout,
            Input::Event(Event::Robot(s)) => {
                let finite = s.q.iter().chain(&s.qd).all(|x| x.is_finite());
                let newer = self.last_robot_time.is_none_or(|l| s.time_ns > l);
                self.invalid = !finite || !newer;
                if !self.invalid {
                    self.last_robot_time = Some(s.time_ns);
                    // H8: the robot's own stops. An e-stop is a SafeStop (zero velocity now, no
                    // motion until an operator Retract); a protective stop in a motion phase
                    // is a Hold (zero velocity now).
                    let moving = matches!(
                        self.model.phase,
                        PhaseKind::Approach | PhaseKind::Insert | PhaseKind::Retract
                    );
                    match s.mode {
                        RobotMode::EmergencyStop => {
                            self.model.estopped = true;
                            if self.model.motion_enabled && self.model.expect_stop.is_none() {
                                self.model.expect_stop = Some("H8 (robot e-stop)");
                            }
                        }
                        RobotMode::ProtectiveStop
                            if moving && self.model.motion_enabled && self.model.expect_stop.is_none() =>
                        {
                            self.model.expect_stop = Some("H8 (protective stop)");
                        }
                        _ => {}
                    }
                }
                Fed::Robot(s.clone())
            }
            Input::Event(Event::Tracker(s)) => {
                if let Some(p) = s.patient_marker {
                    let p = Vector3::new(p.translation[0], p.translation[1], p.translation[2]);
                    if self.take_reference {
                        self.patient_reference = Some(p);
                        self.take_reference = false;
                    } else if let Some(r) = self.patient_reference {
                        if (p - r).norm() > 2.0 && self.model.moved_at.is_none() {
                            self.model.moved_at = Some(s.time_ns);
                        }
                    }
                }
                Fed::Tracker {
                    visible_at: s.device_marker.map(|_| s.time_ns),
                }
            }
            Input::Event(Event::Injector(_)) => Fed::Injector,
            Input::Event(Event::Image(_) | Event::Registration(_)) => Fed::Scripted,
            Input::Event(Event::Operator(o)) => {
                if matches!(o, Operator::EStop | Operator::Abort) {
                    self.model.estopped = true;
                    self.model.expect_stop = Some("H8");
                }
                Fed::Operator(*o)
            }
            Input::Event(Event::LoadPlan(_)) => Fed::Other,
        };
    }

    fn outputs(
        &mut self,
        now: u64,
        commands: &[Command],
        traces: &[Trace],
        controller: &foramen_controller::Controller,
    ) {
        if let Some(s) = self.inner.as_mut() {
            s.outputs(now, commands, traces, controller);
        }
        self.checked += 1;
        if traces.iter().any(|t| matches!(t, Trace::RegistrationVerified { .. })) {
            self.take_reference = true;
            self.patient_reference = None;
        }
        if self.error.is_some() {
            return;
        }
        let ctx = Ctx {
            period: self.period,
            latency: self.latency,
            lines: &self.lines,
            zones: &self.zones,
            vmax: self.vmax,
            amax: self.amax,
            guards: self.guards.clone(),
        };
        let step = Step {
            t: now,
            fed: &self.fed,
            commands,
            traces,
            actual: controller.phase().kind(),
            active_target: controller.active_geometry().map(|(t, _)| t),
            invalid: self.invalid,
        };
        if let Err(e) = check_step(&mut self.model, &mut self.coverage, &ctx, &step, &|| None) {
            self.error = Some(e);
        }
    }
}
