//! The sans-IO procedure controller.

use core::borrow::Borrow;
use foramen_geometry::{
    Device, DeviceMarker, Direction, Flange, NeedleTip, PatientRef, Point, Pose, RobotBase, Tracker, Vector,
};

use heapless::{Deque, Vec};
use nalgebra::{UnitQuaternion, Vector3, Vector6};
use serde::Serialize;

use crate::config::{ControllerConfig, MAX_CONFIGS, MAX_IMAGES, Plan};
use crate::digest::WordHash;
use crate::event::{
    Event, ImageArrived, ImageKind, InjectorState, Operator, RegistrationResult, RobotMode, RobotState, TrackerSample,
};
use crate::kinematics::{BalancedJacobian, JointLimits, Kinematics};
use crate::output::{
    Cause, Command, Decision, GuardRecord, Hazard, InputFault, PlanCheck, Quantity, RegistrationCheck, StopCause,
    TipSetpoint, Trace,
};
use crate::permit::{self, TargetGeometry, VerifiedRegistration, VerifyInputs};
use crate::phase::{AcquireStep, Interrupted, Phase, PhaseKind};

/// Capacity of the command queue. One input produces at most a handful of commands.
pub const COMMAND_CAPACITY: usize = 16;
/// Capacity of the trace buffer between drains.
pub const TRACE_CAPACITY: usize = 64;

/// The controller's timers, indexing a fixed table (quinn's `TimerTable`).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize)]
#[repr(u8)]
pub enum Timer {
    /// No robot state for `robot_max_missed_cycles` periods (H5).
    RobotWatchdog = 0,
    /// No tracker frame for `tracker_max_age_ns` (H5).
    TrackerWatchdog = 1,
    /// An image request is unanswered.
    Image = 2,
    /// The registration request is unanswered.
    Registration = 3,
    /// The needle release is unconfirmed.
    Detach = 4,
}

impl Timer {
    /// All timers, in table order.
    pub const ALL: [Timer; 5] = [
        Timer::RobotWatchdog,
        Timer::TrackerWatchdog,
        Timer::Image,
        Timer::Registration,
        Timer::Detach,
    ];
}

/// A validated tracker frame.
#[derive(Copy, Clone, Debug, PartialEq, Serialize)]
struct TrackerFix {
    time_ns: u64,
    marker: Option<Pose<Tracker, DeviceMarker>>,
    patient: Option<Pose<Tracker, PatientRef>>,
}

/// The calibration as typed poses.
#[derive(Copy, Clone, Debug, PartialEq, Serialize)]
struct Chain {
    rb_from_tracker: Pose<RobotBase, Tracker>,
    flange_from_marker: Pose<Flange, DeviceMarker>,
    marker_from_device: Pose<DeviceMarker, Device>,
    marker_from_tip: Pose<DeviceMarker, NeedleTip>,
    flange_from_tip: Pose<Flange, NeedleTip>,
}

/// The measured needle tip in the patient frame.
#[derive(Copy, Clone, Debug)]
struct TipEstimate {
    /// Filtered tip position.
    position: Point<PatientRef>,
    /// Measured needle axis (latest frame).
    axis: Direction<PatientRef>,
    /// `T^RB_SF` at the latest frame (rotation used to map velocities into the base).
    rb_from_sf: Pose<RobotBase, PatientRef>,
}

/// Result of one motion-law evaluation.
enum Motion {
    /// Command these joint velocities.
    Move([f64; 6], Option<TipSetpoint>),
    /// Stop and hold for this hazard.
    Hold,
}

/// The deterministic, sans-IO procedure controller.
///
/// It never performs I/O, never reads a clock and never allocates: time arrives as the `now`
/// argument (ns of a monotonic procedure clock) and every device reading as an [`Event`].
///
/// # Using it (the polling contract, after quinn-proto)
/// 1. Feed one input: [`Controller::handle_event`] or, when the time returned by
///    [`Controller::poll_timeout`] has come, [`Controller::handle_timeout`].
/// 2. Drain [`Controller::poll_command`] until `None` and execute the commands in order.
/// 3. Drain [`Controller::poll_trace`] until `None` and record the traces.
/// 4. Ask [`Controller::poll_timeout`] for the next deadline.
///
/// `now` must never decrease; an input with an earlier `now` is rejected (H11) and recorded.
/// Inputs with different instants must not be interleaved out of order. Spurious extra
/// `handle_timeout` calls are harmless.
///
/// The same sequence of inputs always produces the same commands and traces, bit for bit, on
/// every platform: this is what makes the procedure log replayable.
#[derive(Clone, Debug)]
pub struct Controller {
    config: ControllerConfig,
    kin: Kinematics,
    soft_limits: JointLimits,
    chain: Option<Chain>,
    plan: Option<Plan>,
    phase: Phase,
    now: u64,
    robot: Option<RobotState>,
    last_control_ns: Option<u64>,
    last_qd: [f64; 6],
    tracker: Option<TrackerFix>,
    tip_filter: Option<Point<PatientRef>>,
    injector: Option<InjectorState>,
    sf_reference: Option<Pose<Tracker, PatientRef>>,
    marker_in_sf: Vec<Pose<PatientRef, DeviceMarker>, MAX_CONFIGS>,
    images: Vec<u32, MAX_IMAGES>,
    next_request_id: u32,
    permit: Option<VerifiedRegistration>,
    geometry: Option<(u8, TargetGeometry)>,
    next_target: u8,
    measure_sum: ([f64; 3], [f64; 4]),
    timers: [Option<u64>; Timer::ALL.len()],
    commands: Deque<Command, COMMAND_CAPACITY>,
    traces: Deque<Trace, TRACE_CAPACITY>,
    dropped: u32,
    guard_last: [Decision; Hazard::ALL.len() + 1],
    #[cfg(feature = "guard-switches")]
    disabled: u16,
}

/// The setpoint never runs more than this ahead of the tip estimate along the line (mm).
const SETPOINT_LEAD_MM: f64 = 1.0;

/// An event without its data, for the routing table.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum EventKind {
    /// [`Event::LoadPlan`].
    LoadPlan,
    /// [`Event::Tracker`].
    Tracker,
    /// [`Event::Robot`].
    Robot,
    /// [`Event::Injector`].
    Injector,
    /// [`Event::Image`].
    Image,
    /// [`Event::Registration`].
    Registration,
    /// [`Operator::ConfirmView`].
    ConfirmView,
    /// [`Operator::Pause`].
    Pause,
    /// [`Operator::Resume`].
    Resume,
    /// [`Operator::Retract`].
    Retract,
    /// [`Operator::Abort`].
    Abort,
    /// [`Operator::EStop`].
    EStop,
}

impl EventKind {
    /// The kind of `e`.
    #[must_use]
    pub fn of<P, R>(e: &Event<P, R>) -> Self {
        match e {
            Event::LoadPlan(_) => EventKind::LoadPlan,
            Event::Tracker(_) => EventKind::Tracker,
            Event::Robot(_) => EventKind::Robot,
            Event::Injector(_) => EventKind::Injector,
            Event::Image(_) => EventKind::Image,
            Event::Registration(_) => EventKind::Registration,
            Event::Operator(Operator::ConfirmView(_)) => EventKind::ConfirmView,
            Event::Operator(Operator::Pause) => EventKind::Pause,
            Event::Operator(Operator::Resume) => EventKind::Resume,
            Event::Operator(Operator::Retract) => EventKind::Retract,
            Event::Operator(Operator::Abort) => EventKind::Abort,
            Event::Operator(Operator::EStop) => EventKind::EStop,
        }
    }
}

/// What the controller does with an event in a phase.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Route {
    /// Pass it to its handler (which may still reject it on its content, e.g. a wrong id).
    Handle,
    /// Reject it (H11 `UnexpectedInPhase`, recorded).
    Reject,
    /// Drop it silently (device data after a Fault: recording each would flood the log).
    Ignore,
}

/// The controller's routing table: every (phase, event) pair, written out with no wildcard
/// so that adding a phase or an event forces a reviewed decision for each pair.
///
/// Device data (tracker, robot, injector) is handled in every phase but Fault: guards and
/// watchdogs must see it whatever the procedure is doing. Abort and EStop are handled in every
/// phase but Fault (H8). Everything else is accepted only where the workflow expects it.
#[must_use]
pub const fn route(phase: PhaseKind, event: EventKind) -> Route {
    use EventKind as E;
    use PhaseKind as P;
    use Route::{Handle as H, Ignore as I, Reject as R};
    match phase {
        P::Fault => match event {
            E::Tracker | E::Robot | E::Injector => I,
            E::LoadPlan | E::Image | E::Registration | E::ConfirmView | E::Pause | E::Resume | E::Retract => R,
            E::Abort | E::EStop => I,
        },
        P::Idle => match event {
            E::LoadPlan | E::Tracker | E::Robot | E::Injector | E::Abort | E::EStop => H,
            E::Image | E::Registration | E::ConfirmView | E::Pause | E::Resume | E::Retract => R,
        },
        P::Acquire => match event {
            E::Tracker | E::Robot | E::Injector | E::Image | E::ConfirmView | E::Pause | E::Abort | E::EStop => H,
            E::LoadPlan | E::Registration | E::Resume | E::Retract => R,
        },
        P::Register => match event {
            E::Tracker | E::Robot | E::Injector | E::Registration | E::Abort | E::EStop => H,
            E::LoadPlan | E::Image | E::ConfirmView | E::Pause | E::Resume | E::Retract => R,
        },
        P::Approach | P::Insert | P::Detach | P::Retract => match event {
            E::Tracker | E::Robot | E::Injector | E::Pause | E::Abort | E::EStop => H,
            E::LoadPlan | E::Image | E::Registration | E::ConfirmView | E::Resume | E::Retract => R,
        },
        P::Hold => match event {
            E::Tracker | E::Robot | E::Injector | E::Resume | E::Retract | E::Abort | E::EStop => H,
            E::LoadPlan | E::Image | E::Registration | E::ConfirmView | E::Pause => R,
        },
        P::SafeStop => match event {
            E::Tracker | E::Robot | E::Injector | E::Retract | E::Abort | E::EStop => H,
            E::LoadPlan | E::Image | E::Registration | E::ConfirmView | E::Pause | E::Resume => R,
        },
        P::Done => match event {
            E::Tracker | E::Robot | E::Injector | E::Abort | E::EStop => H,
            E::LoadPlan | E::Image | E::Registration | E::ConfirmView | E::Pause | E::Resume | E::Retract => R,
        },
    }
}

/// How restrictive the resume rule after a Hold for `h` is (see [`Phase`]): retract only (H2,
/// H3) > re-register (H6, H1) > continue (everything else).
const fn resume_strictness(h: Hazard) -> u8 {
    match h {
        Hazard::H2Deviation | Hazard::H3Depth => 3,
        Hazard::H6PatientMotion => 2,
        Hazard::H1Registration => 1,
        Hazard::H4Speed
        | Hazard::H5Stale
        | Hazard::H7Force
        | Hazard::H8EStop
        | Hazard::H9Plan
        | Hazard::H10Joint
        | Hazard::H11Input => 0,
    }
}

const fn hazard_slot(h: Hazard) -> usize {
    h as usize
}

impl Controller {
    /// A controller in [`Phase::Idle`] with this configuration. The configuration is
    /// validated when the plan is loaded, so that a rejection is recorded like any other.
    #[must_use]
    pub fn new(config: ControllerConfig) -> Self {
        let kin = Kinematics::new(config.dh);
        let soft_limits = config.joint_limits.with_margin(config.guards.joint_margin_rad);
        let chain = Self::chain_from(&config);
        Self {
            config,
            kin,
            soft_limits,
            chain,
            plan: None,
            phase: Phase::Idle,
            now: 0,
            robot: None,
            last_control_ns: None,
            last_qd: [0.0; 6],
            tracker: None,
            tip_filter: None,
            injector: None,
            sf_reference: None,
            marker_in_sf: Vec::new(),
            images: Vec::new(),
            next_request_id: 1,
            permit: None,
            geometry: None,
            next_target: 0,
            measure_sum: ([0.0; 3], [0.0; 4]),
            timers: [None; Timer::ALL.len()],
            commands: Deque::new(),
            traces: Deque::new(),
            dropped: 0,
            guard_last: [Decision::Pass; Hazard::ALL.len() + 1],
            #[cfg(feature = "guard-switches")]
            disabled: 0,
        }
    }

    fn chain_from(config: &ControllerConfig) -> Option<Chain> {
        let c = &config.calibration;
        let flange_from_marker = c.flange_from_marker.validate().ok()?;
        let marker_from_tip = c.marker_from_tip.validate().ok()?;
        Some(Chain {
            rb_from_tracker: c.rb_from_tracker.validate().ok()?,
            flange_from_marker,
            marker_from_device: c.marker_from_device.validate().ok()?,
            marker_from_tip,
            flange_from_tip: flange_from_marker * marker_from_tip,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &ControllerConfig {
        &self.config
    }

    /// The current phase.
    #[must_use]
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// The loaded plan, once accepted.
    #[must_use]
    pub fn plan(&self) -> Option<&Plan> {
        self.plan.as_ref()
    }

    /// The verified registration currently held, if any.
    #[must_use]
    pub fn permit(&self) -> Option<&VerifiedRegistration> {
        self.permit.as_ref()
    }

    /// The line and zone of the target currently being worked on, in `SF`.
    #[must_use]
    pub fn active_geometry(&self) -> Option<(u8, &TargetGeometry)> {
        self.geometry.as_ref().map(|(t, g)| (*t, g))
    }

    /// The robot kinematic model the controller uses.
    #[must_use]
    pub fn kinematics(&self) -> &Kinematics {
        &self.kin
    }

    /// A 64-bit digest (a word-wise multiply–xorshift hash of the postcard encoding, defined in
    /// `digest.rs`) of every part of the state that
    /// determines future behaviour: phase, clock, latest inputs, tip filter, acquisition
    /// records, permit, active geometry, timers, guard edges and request counters. The
    /// configuration and plan are constant after loading and are covered by the log's own
    /// records. Replay compares it step by step to locate the first divergent input.
    #[must_use]
    pub fn state_digest(&self) -> u64 {
        #[derive(Serialize)]
        struct View<'a> {
            phase: &'a Phase,
            now: u64,
            robot: &'a Option<RobotState>,
            last_control_ns: Option<u64>,
            last_qd: &'a [f64; 6],
            tracker: &'a Option<TrackerFix>,
            tip_filter: &'a Option<Point<PatientRef>>,
            injector: &'a Option<InjectorState>,
            sf_reference: &'a Option<Pose<Tracker, PatientRef>>,
            marker_in_sf: &'a [Pose<PatientRef, DeviceMarker>],
            images: &'a [u32],
            next_request_id: u32,
            permit: &'a Option<VerifiedRegistration>,
            geometry: &'a Option<(u8, TargetGeometry)>,
            next_target: u8,
            measure_sum: &'a ([f64; 3], [f64; 4]),
            timers: &'a [Option<u64>; Timer::ALL.len()],
            guard_last: &'a [Decision; Hazard::ALL.len() + 1],
            plan_loaded: bool,
            pending_commands: usize,
            pending_traces: usize,
            dropped: u32,
        }
        let view = View {
            phase: &self.phase,
            now: self.now,
            robot: &self.robot,
            last_control_ns: self.last_control_ns,
            last_qd: &self.last_qd,
            tracker: &self.tracker,
            tip_filter: &self.tip_filter,
            injector: &self.injector,
            sf_reference: &self.sf_reference,
            marker_in_sf: &self.marker_in_sf,
            images: &self.images,
            next_request_id: self.next_request_id,
            permit: &self.permit,
            geometry: &self.geometry,
            next_target: self.next_target,
            measure_sum: &self.measure_sum,
            timers: &self.timers,
            guard_last: &self.guard_last,
            plan_loaded: self.plan.is_some(),
            pending_commands: self.commands.len(),
            pending_traces: self.traces.len(),
            dropped: self.dropped,
        };
        let hasher = postcard::serialize_with_flavor(&view, WordHash::new());
        hasher.unwrap_or(0)
    }

    /// The next command to execute, in order.
    #[must_use]
    pub fn poll_command(&mut self) -> Option<Command> {
        self.commands.pop_front()
    }

    /// The next trace record, in order.
    #[must_use]
    pub fn poll_trace(&mut self) -> Option<Trace> {
        if let Some(t) = self.traces.pop_front() {
            return Some(t);
        }
        if self.dropped > 0 {
            let count = core::mem::take(&mut self.dropped);
            return Some(Trace::Dropped { count });
        }
        None
    }

    /// The earliest armed timer's deadline (ns), if any.
    #[must_use]
    pub fn poll_timeout(&self) -> Option<u64> {
        self.timers.iter().flatten().copied().min()
    }

    /// Test-only switch: disable one hazard's guard, to show the property suite catches it.
    #[cfg(feature = "guard-switches")]
    pub fn disable_guard(&mut self, h: Hazard) {
        self.disabled |= 1 << (h as u16);
    }

    #[cfg(feature = "guard-switches")]
    fn enabled(&self, h: Hazard) -> bool {
        self.disabled & (1 << (h as u16)) == 0
    }

    #[cfg(not(feature = "guard-switches"))]
    #[inline(always)]
    fn enabled(&self, _h: Hazard) -> bool {
        true
    }

    // ----------------------------------------------------------------------------------------
    // Output helpers

    fn push_command(&mut self, c: Command) {
        if self.commands.push_back(c).is_err() {
            // Cannot happen when the runtime drains after every input; if it does, the only
            // safe output is a stop.
            self.commands.clear();
            let _ = self.commands.push_back(Command::Stop {
                cause: StopCause::Fault,
            });
            self.phase = Phase::Fault;
        }
    }

    fn push_trace(&mut self, t: Trace) {
        if self.traces.push_back(t).is_err() {
            self.dropped = self.dropped.saturating_add(1);
        }
    }

    fn guard(&mut self, hazard: Hazard, quantity: Quantity, index: u8, value: f64, threshold: f64, decision: Decision) {
        let slot = hazard_slot(hazard);
        let last = self.guard_last[slot];
        self.guard_last[slot] = decision;
        let edge_only = matches!(decision, Decision::Pass | Decision::Warn | Decision::Limit);
        if edge_only && last == decision {
            return;
        }
        if decision == Decision::Pass && last == Decision::Pass {
            return;
        }
        let record = GuardRecord {
            hazard,
            quantity,
            index,
            value,
            threshold,
            decision,
        };
        self.push_trace(Trace::Guard {
            time_ns: self.now,
            record,
        });
    }

    /// H11: a device reading must be newer than the previous one from the same device;
    /// otherwise it is rejected (recorded) and this returns true.
    fn reject_if_stale(&mut self, previous_ns: Option<u64>, time_ns: u64) -> bool {
        let stale = previous_ns.is_some_and(|p| time_ns <= p) && self.enabled(Hazard::H11Input);
        if stale {
            self.reject_input(InputFault::StaleTimestamp);
        }
        stale
    }

    fn reject_input(&mut self, fault: InputFault) {
        let now = self.now;
        self.guard(
            Hazard::H11Input,
            Quantity::Check,
            fault as u8,
            0.0,
            0.0,
            Decision::Reject,
        );
        self.push_trace(Trace::InputRejected { time_ns: now, fault });
    }

    fn transition(&mut self, to: Phase, cause: Cause) {
        let from = self.phase.kind();
        self.phase = to;
        self.push_trace(Trace::Transition {
            time_ns: self.now,
            from,
            to: to.kind(),
            cause,
        });
    }

    fn stop(&mut self, cause: StopCause) {
        self.last_qd = [0.0; 6];
        self.push_command(Command::Stop { cause });
    }

    fn interrupted(&self) -> Interrupted {
        match self.phase {
            Phase::Acquire { view, step } => Interrupted::Acquire { view, step },
            Phase::Approach { target, .. } => Interrupted::Approach { target },
            Phase::Insert { target, .. } => Interrupted::Insert { target },
            Phase::Detach { target } => Interrupted::Detach { target },
            Phase::Retract { target, abort, .. } => Interrupted::Retract { target, abort },
            Phase::Hold { interrupted, .. } => interrupted,
            Phase::Idle | Phase::Register { .. } | Phase::SafeStop { .. } | Phase::Done { .. } | Phase::Fault => {
                Interrupted::None
            }
        }
    }

    /// Zero velocity and Hold, recording the guard's numbers.
    fn hold(&mut self, hazard: Hazard, quantity: Quantity, index: u8, value: f64, threshold: f64) {
        self.guard(hazard, quantity, index, value, threshold, Decision::Hold);
        self.stop(StopCause::Guard(hazard));
        self.push_command(Command::Alarm { hazard, warning: false });
        match self.phase {
            Phase::Hold { reason, interrupted } => {
                // A second cause while held: keep the one whose resume rule is stricter, so
                // that e.g. patient motion during a force hold still forces re-registration.
                if resume_strictness(hazard) > resume_strictness(reason) {
                    self.transition(
                        Phase::Hold {
                            reason: hazard,
                            interrupted,
                        },
                        Cause::Guard(hazard),
                    );
                }
            }
            Phase::SafeStop { .. } | Phase::Done { .. } | Phase::Fault => {}
            _ => {
                let interrupted = self.interrupted();
                self.transition(
                    Phase::Hold {
                        reason: hazard,
                        interrupted,
                    },
                    Cause::Guard(hazard),
                );
            }
        }
        self.timers[Timer::Image as usize] = None;
    }

    fn safe_stop(&mut self, cause: Cause) {
        self.stop(StopCause::Operator);
        self.push_command(Command::Alarm {
            hazard: Hazard::H8EStop,
            warning: false,
        });
        let target = self.geometry.as_ref().map(|(t, _)| *t);
        if !matches!(self.phase, Phase::SafeStop { .. } | Phase::Fault) {
            self.transition(Phase::SafeStop { target }, cause);
        }
        self.timers[Timer::Image as usize] = None;
        self.timers[Timer::Registration as usize] = None;
        self.timers[Timer::Detach as usize] = None;
    }

    fn next_request(&mut self) -> u32 {
        let id = self.next_request_id;
        self.next_request_id = self.next_request_id.wrapping_add(1).max(1);
        id
    }

    // ----------------------------------------------------------------------------------------
    // Inputs

    /// Feeds one input event at time `now` (ns). Never panics; invalid input is rejected and
    /// recorded (H11).
    pub fn handle_event(&mut self, now: u64, event: &Event) {
        self.dispatch(now, event);
    }

    /// [`Controller::handle_event`] for an event whose plan or registration result is held in
    /// any container (e.g. boxed, as the procedure log keeps them).
    fn dispatch<P: Borrow<Plan>, R: Borrow<RegistrationResult>>(&mut self, now: u64, event: &Event<P, R>) {
        if now < self.now {
            self.reject_input(InputFault::TimeBackwards);
            return;
        }
        self.now = now;
        match route(self.phase.kind(), EventKind::of(event)) {
            Route::Handle => {}
            Route::Ignore => return,
            Route::Reject => {
                self.reject_input(InputFault::UnexpectedInPhase);
                return;
            }
        }
        match event {
            Event::LoadPlan(plan) => self.on_load_plan(plan.borrow()),
            Event::Tracker(s) => self.on_tracker(s),
            Event::Robot(s) => self.on_robot(s),
            Event::Injector(s) => self.on_injector(s),
            Event::Image(i) => self.on_image(i),
            Event::Registration(r) => self.on_registration(r.borrow()),
            Event::Operator(o) => self.on_operator(*o),
        }
    }

    /// Feeds one recorded input (an event or a timeout) at `now`. The plan or registration
    /// result may be held in any container (see [`Event`]).
    pub fn handle<P: Borrow<Plan>, R: Borrow<RegistrationResult>>(
        &mut self,
        now: u64,
        input: &crate::event::Input<P, R>,
    ) {
        match input {
            crate::event::Input::Event(e) => self.dispatch(now, e),
            crate::event::Input::Timeout => self.handle_timeout(now),
        }
    }

    /// Fires every timer whose deadline is at or before `now`.
    pub fn handle_timeout(&mut self, now: u64) {
        if now < self.now {
            self.reject_input(InputFault::TimeBackwards);
            return;
        }
        self.now = now;
        if self.phase == Phase::Fault {
            return;
        }
        for timer in Timer::ALL {
            let slot = timer as usize;
            match self.timers[slot] {
                Some(deadline) if deadline <= now => {
                    self.timers[slot] = None;
                    self.on_timer(timer);
                }
                _ => {}
            }
        }
    }

    fn on_timer(&mut self, timer: Timer) {
        match timer {
            Timer::RobotWatchdog => {
                if self.phase.is_motion() && self.enabled(Hazard::H5Stale) {
                    let age = self
                        .robot
                        .as_ref()
                        .map_or(f64::INFINITY, |r| self.now.saturating_sub(r.time_ns) as f64);
                    let limit = self.robot_max_age() as f64;
                    self.hold(Hazard::H5Stale, Quantity::RobotAgeNs, 0, age, limit);
                }
            }
            Timer::TrackerWatchdog => {
                if self.phase.is_motion() && self.enabled(Hazard::H5Stale) {
                    let age = self
                        .tracker
                        .as_ref()
                        .map_or(f64::INFINITY, |t| self.now.saturating_sub(t.time_ns) as f64);
                    let limit = self.config.guards.tracker_max_age_ns as f64;
                    self.hold(Hazard::H5Stale, Quantity::TrackerAgeNs, 0, age, limit);
                }
            }
            Timer::Image => {
                if let Phase::Acquire { .. } = self.phase {
                    self.push_trace(Trace::InputRejected {
                        time_ns: self.now,
                        fault: InputFault::UnknownId,
                    });
                    self.hold(
                        Hazard::H5Stale,
                        Quantity::Check,
                        0,
                        self.config.acquisition.image_timeout_ns as f64,
                        0.0,
                    );
                }
            }
            Timer::Registration => {
                if let Phase::Register { .. } = self.phase {
                    self.push_trace(Trace::RegistrationRejected {
                        time_ns: self.now,
                        check: RegistrationCheck::Timeout,
                        index: 0,
                        value: self.config.registration.timeout_ns as f64,
                        threshold: self.config.registration.timeout_ns as f64,
                    });
                    self.hold(Hazard::H1Registration, Quantity::Check, 0, 0.0, 0.0);
                }
            }
            Timer::Detach => {
                if let Phase::Detach { .. } = self.phase {
                    self.hold(
                        Hazard::H5Stale,
                        Quantity::Check,
                        0,
                        self.config.detach_timeout_ns as f64,
                        0.0,
                    );
                }
            }
        }
    }

    fn robot_max_age(&self) -> u64 {
        u64::from(self.config.guards.robot_max_missed_cycles).saturating_mul(self.config.motion.control_period_ns)
    }

    // ---- plan --------------------------------------------------------------------------------

    /// Idle only: [`route`] rejects a plan in every other phase.
    fn on_load_plan(&mut self, plan: &Plan) {
        if let Err((target, check, value, threshold)) = self.validate(plan) {
            self.guard(
                Hazard::H9Plan,
                Quantity::Check,
                target,
                value,
                threshold,
                Decision::Reject,
            );
            self.push_trace(Trace::PlanRejected {
                time_ns: self.now,
                target,
                check,
                value,
                threshold,
            });
            return;
        }
        self.plan = Some(plan.clone());
        self.push_trace(Trace::PlanAccepted {
            time_ns: self.now,
            targets: plan.targets.len() as u8,
        });
        self.next_target = 0;
        self.start_acquisition(Cause::Completed);
    }

    /// Checks the configuration and the plan (H9). Returns the first failure.
    fn validate(&self, plan: &Plan) -> Result<(), (u8, PlanCheck, f64, f64)> {
        self.validate_config()
            .map_err(|which| (0, PlanCheck::BadConfig, f64::from(which), 0.0))?;
        if plan.targets.is_empty() {
            return Err((0, PlanCheck::NoTargets, 0.0, 1.0));
        }
        let g = &self.config.guards;
        let check_plan = self.enabled(Hazard::H9Plan);
        let rb_from_ct = plan
            .nominal_rb_from_ct
            .validate()
            .map_err(|_| (0, PlanCheck::BadConfig, 100.0, 0.0))?;
        for (i, t) in plan.targets.iter().enumerate() {
            let i8_ = i as u8;
            if foramen_geometry::Line::new(t.line.entry, t.line.target, 1.0).is_none() {
                return Err((i8_, PlanCheck::BadLine, t.line.length(), 1.0));
            }
            if t.zone.validate().is_err() {
                return Err((i8_, PlanCheck::BadZone, 0.0, 0.0));
            }
            if usize::from(t.vertebra) >= crate::config::MAX_TARGETS {
                return Err((
                    i8_,
                    PlanCheck::BadVertebra,
                    f64::from(t.vertebra),
                    crate::config::MAX_TARGETS as f64,
                ));
            }
            let offset = Vector3::from(t.tip_offset_mm).norm();
            if !(offset <= g.max_tip_offset_mm) {
                return Err((i8_, PlanCheck::TipOffset, offset, g.max_tip_offset_mm));
            }
            if !check_plan {
                continue;
            }
            let depth = t.zone.signed_depth(&t.line.target);
            if !(depth <= -g.zone_margin_mm) {
                return Err((i8_, PlanCheck::TargetOutsideZone, depth, -g.zone_margin_mm));
            }
            if !(t.bone_clearance_mm >= g.min_bone_clearance_mm) {
                return Err((
                    i8_,
                    PlanCheck::BoneClearance,
                    t.bone_clearance_mm,
                    g.min_bone_clearance_mm,
                ));
            }
            let need = t.line.length() + g.needle_length_margin_mm;
            if !(t.needle_length_mm >= need) {
                return Err((i8_, PlanCheck::NeedleLength, t.needle_length_mm, need));
            }
            let line = foramen_geometry::Line {
                entry: rb_from_ct * t.line.entry,
                target: rb_from_ct * t.line.target,
            };
            let seed = self.config.acquisition.configs.first().copied().unwrap_or([0.0; 6]);
            self.check_reachable(&line, &seed)
                .map_err(|(check, value)| (i8_, check, value, g.manipulability_min))?;
        }
        Ok(())
    }

    /// Sanity of the configuration; returns a code naming the first bad field.
    fn validate_config(&self) -> Result<(), u8> {
        let c = &self.config;
        let g = &c.guards;
        let m = &c.motion;
        let a = &c.acquisition;
        let pos = |x: f64| x.is_finite() && x > 0.0;
        let checks: [(bool, u8); 18] = [
            (self.chain.is_some(), 1),
            (
                usize::from(a.views) >= 1 && usize::from(a.views) <= crate::config::MAX_VIEWS,
                2,
            ),
            (!a.configs.is_empty(), 3),
            (a.configs.iter().all(|q| q.iter().all(|x| x.is_finite())), 4),
            (
                pos(g.lateral_warn_mm) && pos(g.lateral_stop_mm) && g.lateral_warn_mm < g.lateral_stop_mm,
                5,
            ),
            (pos(g.axis_stop_rad) && pos(g.overshoot_stop_mm), 6),
            (
                pos(g.tissue_speed_mm_s) && pos(g.final_speed_mm_s) && pos(g.free_speed_mm_s),
                7,
            ),
            (
                g.final_speed_mm_s <= g.tissue_speed_mm_s && g.tissue_speed_mm_s <= g.free_speed_mm_s,
                8,
            ),
            (g.tracker_max_age_ns > 0 && g.robot_max_missed_cycles > 0, 9),
            (
                pos(g.patient_motion_mm) && pos(g.patient_motion_rad) && pos(g.force_max_n),
                10,
            ),
            (
                m.control_period_ns > 0 && pos(m.position_gain) && pos(m.orientation_gain),
                11,
            ),
            (
                pos(m.insert_speed_mm_s) && m.insert_speed_mm_s <= g.tissue_speed_mm_s,
                12,
            ),
            (pos(m.final_speed_mm_s) && m.final_speed_mm_s <= g.final_speed_mm_s, 13),
            (
                pos(m.free_speed_mm_s) && m.free_speed_mm_s <= g.free_speed_mm_s && pos(m.retract_speed_mm_s),
                14,
            ),
            (
                m.tip_filter_alpha > 0.0 && m.tip_filter_alpha <= 1.0 && pos(m.standoff_mm),
                15,
            ),
            (
                m.retract_speed_mm_s <= g.tissue_speed_mm_s && pos(m.target_tolerance_mm),
                16,
            ),
            (g.skin_margin_mm >= 0.0 && g.skin_margin_mm < m.standoff_mm, 17),
            (g.max_tip_offset_mm.is_finite() && g.max_tip_offset_mm >= 0.0, 18),
        ];
        for (ok, code) in checks {
            if !ok {
                return Err(code);
            }
        }
        Ok(())
    }

    /// The tip pose that puts the needle on `line` (in `RB`) at depth `depth`, rolled as little
    /// as possible from the tip orientation at `seed`.
    fn tip_pose_on_line(
        &self,
        line: &foramen_geometry::Line<RobotBase>,
        depth: f64,
        seed: &[f64; 6],
    ) -> Option<Pose<RobotBase, Flange>> {
        let chain = self.chain.as_ref()?;
        let tip_seed = self.kin.forward(seed) * chain.flange_from_tip;
        let z_seed = tip_seed.rotation() * Vector3::z();
        let dir = line.direction().u.into_inner();
        let align = UnitQuaternion::rotation_between(&z_seed, &dir).unwrap_or_else(|| {
            // Antiparallel: rotate by π about any axis perpendicular to z_seed.
            let perp = if z_seed.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            UnitQuaternion::from_axis_angle(
                &nalgebra::Unit::new_normalize(z_seed.cross(&perp)),
                core::f64::consts::PI,
            )
        });
        let p = line.point_at(depth);
        let tip: Pose<RobotBase, NeedleTip> = Pose::from_parts(p.coords.coords, align * tip_seed.rotation());
        Some(tip * chain.flange_from_tip.inverse())
    }

    /// Checks that the start pose and the target pose of `line` (in `RB`) have inverse
    /// kinematics solutions within the software limits, away from singularities (H9/H10).
    fn check_reachable(
        &self,
        line: &foramen_geometry::Line<RobotBase>,
        seed: &[f64; 6],
    ) -> Result<(), (PlanCheck, f64)> {
        let chain = self.chain.as_ref().ok_or((PlanCheck::BadConfig, 1.0))?;
        let mut q = *seed;
        for (k, depth) in [-self.config.motion.standoff_mm, line.length()].into_iter().enumerate() {
            let flange = self
                .tip_pose_on_line(line, depth, &q)
                .ok_or((PlanCheck::Unreachable, k as f64))?;
            let sol = self
                .kin
                .inverse(&flange, &q, &self.soft_limits, 200, 1e-3, 1e-5)
                .ok_or((PlanCheck::Unreachable, k as f64))?;
            let w = Kinematics::manipulability(&self.kin.jacobian(&sol, &chain.flange_from_tip));
            if !(w >= self.config.guards.manipulability_min * 2.0) {
                return Err((PlanCheck::Singular, w));
            }
            q = sol;
        }
        Ok(())
    }

    // ---- acquisition ------------------------------------------------------------------------

    fn start_acquisition(&mut self, cause: Cause) {
        self.images.clear();
        self.marker_in_sf.clear();
        self.sf_reference = None;
        self.transition(
            Phase::Acquire {
                view: 0,
                step: AcquireStep::AwaitView,
            },
            cause,
        );
        self.push_command(Command::PositionCarm { view: 0 });
    }

    fn request_image(&mut self, view: u8, kind: ImageKind) -> u32 {
        let request_id = self.next_request();
        self.push_command(Command::AcquireImage { request_id, view, kind });
        self.timers[Timer::Image as usize] = Some(self.now.saturating_add(self.config.acquisition.image_timeout_ns));
        request_id
    }

    fn on_image(&mut self, img: &ImageArrived) {
        let Phase::Acquire { view, step } = self.phase else {
            self.reject_input(InputFault::UnexpectedInPhase);
            return;
        };
        let expected = match step {
            AcquireStep::SpineImage { request_id } => Some((request_id, ImageKind::Spine)),
            AcquireStep::DeviceImage { config, request_id } => Some((request_id, ImageKind::Device { config })),
            AcquireStep::AwaitView | AcquireStep::MoveToConfig { .. } | AcquireStep::Measure { .. } => None,
        };
        match expected {
            Some((rid, kind)) if rid == img.request_id && kind == img.kind && view == img.view => {}
            _ => {
                self.reject_input(InputFault::UnknownId);
                return;
            }
        }
        self.timers[Timer::Image as usize] = None;
        if self.images.push(img.image_id).is_err() {
            self.reject_input(InputFault::UnknownId);
            return;
        }
        let next_config = match step {
            AcquireStep::SpineImage { .. } => Some(0u8),
            AcquireStep::DeviceImage { config, .. } => Some(config + 1),
            AcquireStep::AwaitView | AcquireStep::MoveToConfig { .. } | AcquireStep::Measure { .. } => None,
        };
        let Some(next) = next_config else { return };
        if usize::from(next) < self.config.acquisition.configs.len() {
            self.transition(
                Phase::Acquire {
                    view,
                    step: AcquireStep::MoveToConfig { config: next },
                },
                Cause::Completed,
            );
        } else if view + 1 < self.config.acquisition.views {
            self.transition(
                Phase::Acquire {
                    view: view + 1,
                    step: AcquireStep::AwaitView,
                },
                Cause::Completed,
            );
            self.push_command(Command::PositionCarm { view: view + 1 });
        } else {
            let request_id = self.next_request();
            let mut marker_in_sf = Vec::new();
            for p in &self.marker_in_sf {
                let _ = marker_in_sf.push(p.to_raw());
            }
            self.push_command(Command::RequestRegistration {
                request_id,
                images: self.images.clone(),
                marker_in_sf,
            });
            self.timers[Timer::Registration as usize] =
                Some(self.now.saturating_add(self.config.registration.timeout_ns));
            self.transition(Phase::Register { request_id }, Cause::Completed);
        }
    }

    /// Called when the robot has settled at taught configuration `config` of `view`.
    fn at_config(&mut self, view: u8, config: u8) {
        self.stop(StopCause::Arrived);
        self.measure_sum = ([0.0; 3], [0.0; 4]);
        self.transition(
            Phase::Acquire {
                view,
                step: AcquireStep::Measure { config, samples: 0 },
            },
            Cause::Completed,
        );
    }

    /// One tracker frame while measuring at a configuration: accumulate the marker pose in `SF`
    /// and, after `measure_samples` frames, check repeatability and request the image.
    fn measure_frame(&mut self, view: u8, config: u8, samples: u8, in_sf: Pose<PatientRef, DeviceMarker>) {
        let t = in_sf.translation();
        let mut q = in_sf.rotation().into_inner().coords;
        let (ref mut st, ref mut sq) = self.measure_sum;
        // Quaternion averaging by summing in one hemisphere (valid for small spreads).
        let dot = q[0] * sq[0] + q[1] * sq[1] + q[2] * sq[2] + q[3] * sq[3];
        if dot < 0.0 {
            q = -q;
        }
        for i in 0..3 {
            st[i] += t[i];
        }
        for i in 0..4 {
            sq[i] += q[i];
        }
        let samples = samples + 1;
        if samples < self.config.acquisition.measure_samples.max(1) {
            self.phase = Phase::Acquire {
                view,
                step: AcquireStep::Measure { config, samples },
            };
            return;
        }
        let n = f64::from(samples);
        let (st, sq) = self.measure_sum;
        let mean_q = nalgebra::Quaternion::new(sq[3], sq[0], sq[1], sq[2]);
        let in_sf: Pose<PatientRef, DeviceMarker> = Pose::from_parts(
            Vector3::new(st[0] / n, st[1] / n, st[2] / n),
            UnitQuaternion::new_normalize(mean_q),
        );
        let j = usize::from(config);
        if view == 0 {
            if self.marker_in_sf.len() == j {
                let _ = self.marker_in_sf.push(in_sf);
            }
        } else if let Some(reference) = self.marker_in_sf.get(j).copied() {
            let (mm, rad) = reference.difference(&in_sf);
            let a = &self.config.acquisition;
            if (mm > a.repeat_tolerance_mm || rad > a.repeat_tolerance_rad) && self.enabled(Hazard::H1Registration) {
                let now = self.now;
                self.push_trace(Trace::ConfigNotRepeated {
                    time_ns: now,
                    view,
                    config,
                    mm,
                    rad,
                });
                self.hold(
                    Hazard::H1Registration,
                    Quantity::Check,
                    config,
                    mm,
                    self.config.acquisition.repeat_tolerance_mm,
                );
                return;
            }
        }
        let request_id = self.request_image(view, ImageKind::Device { config });
        self.transition(
            Phase::Acquire {
                view,
                step: AcquireStep::DeviceImage { config, request_id },
            },
            Cause::Completed,
        );
    }

    // ---- registration -----------------------------------------------------------------------

    fn on_registration(&mut self, result: &RegistrationResult) {
        let Phase::Register { request_id } = self.phase else {
            self.reject_input(InputFault::UnexpectedInPhase);
            return;
        };
        if result.request_id != request_id {
            self.reject_input(InputFault::UnknownId);
            return;
        }
        self.timers[Timer::Registration as usize] = None;
        let Some(plan) = self.plan.as_ref() else {
            self.fault();
            return;
        };
        let Some(chain) = self.chain else {
            self.fault();
            return;
        };
        let inputs = VerifyInputs {
            request_id,
            now_ns: self.now,
            plan,
            checks: &self.config.registration,
            views: usize::from(self.config.acquisition.views),
            marker_in_sf: &self.marker_in_sf,
            marker_from_device: chain.marker_from_device,
        };
        let verified = permit::verify(result, &inputs);
        let permit = match verified {
            Ok(p) => p,
            Err(r) if self.enabled(Hazard::H1Registration) => {
                let now = self.now;
                self.push_trace(Trace::RegistrationRejected {
                    time_ns: now,
                    check: r.check,
                    index: r.index,
                    value: r.value,
                    threshold: r.threshold,
                });
                self.hold(Hazard::H1Registration, Quantity::Check, r.index, r.value, r.threshold);
                return;
            }
            Err(_) => match permit::verify_unchecked_for_tests(result, self.now) {
                Some(p) => p,
                None => return,
            },
        };
        // Reachability of every registered line from the current configuration.
        if let (Some(fix), Some(robot)) = (self.tracker, self.robot.as_ref())
            && let Some(patient) = fix.patient
        {
            let rb_from_sf = chain.rb_from_tracker * patient;
            let q = robot.q;
            for i in 0..plan.targets.len() {
                let Some(g) = permit.target_geometry(plan, i as u8) else {
                    continue;
                };
                let line = foramen_geometry::Line {
                    entry: rb_from_sf * g.line.entry,
                    target: rb_from_sf * g.line.target,
                };
                if let Err((_, value)) = self.check_reachable(&line, &q)
                    && self.enabled(Hazard::H1Registration)
                {
                    let now = self.now;
                    self.push_trace(Trace::RegistrationRejected {
                        time_ns: now,
                        check: RegistrationCheck::Unreachable,
                        index: i as u8,
                        value,
                        threshold: 0.0,
                    });
                    self.hold(Hazard::H1Registration, Quantity::Check, i as u8, value, 0.0);
                    return;
                }
            }
        }
        let now = self.now;
        self.push_trace(Trace::RegistrationVerified {
            time_ns: now,
            request_id,
        });
        self.permit = Some(permit);
        self.begin_target(Cause::Completed);
    }

    /// Starts the approach to `self.next_target` with the held permit, or re-acquires.
    fn begin_target(&mut self, cause: Cause) {
        let Some(plan) = self.plan.as_ref() else {
            self.fault();
            return;
        };
        if usize::from(self.next_target) >= plan.targets.len() {
            self.geometry = None;
            self.transition(Phase::Done { aborted: false }, cause);
            return;
        }
        let target = self.next_target;
        let geometry = self.permit.as_ref().and_then(|p| p.target_geometry(plan, target));
        match geometry {
            Some(g) => {
                self.geometry = Some((target, g));
                self.transition(Phase::Approach { target, settled: 0 }, cause);
            }
            None => self.start_acquisition(cause),
        }
    }

    fn fault(&mut self) {
        self.stop(StopCause::Fault);
        self.transition(Phase::Fault, Cause::Internal);
        self.timers = [None; Timer::ALL.len()];
    }

    // ---- operator ---------------------------------------------------------------------------

    fn on_operator(&mut self, op: Operator) {
        match op {
            Operator::EStop | Operator::Abort => {
                if self.enabled(Hazard::H8EStop) {
                    self.guard(Hazard::H8EStop, Quantity::EStop, 0, 1.0, 0.0, Decision::SafeStop);
                    self.safe_stop(Cause::Operator);
                }
            }
            Operator::ConfirmView(k) => match self.phase {
                Phase::Acquire {
                    view,
                    step: AcquireStep::AwaitView,
                } if view == k => {
                    if view == 0 {
                        self.sf_reference = self.tracker.and_then(|t| t.patient);
                    }
                    let request_id = self.request_image(view, ImageKind::Spine);
                    self.transition(
                        Phase::Acquire {
                            view,
                            step: AcquireStep::SpineImage { request_id },
                        },
                        Cause::Operator,
                    );
                }
                _ => self.reject_input(InputFault::UnexpectedInPhase),
            },
            Operator::Pause => {
                if matches!(
                    self.phase,
                    Phase::Hold { .. } | Phase::SafeStop { .. } | Phase::Done { .. } | Phase::Idle
                ) {
                    self.reject_input(InputFault::UnexpectedInPhase);
                } else {
                    self.hold(Hazard::H8EStop, Quantity::EStop, 3, 1.0, 0.0);
                }
            }
            Operator::Resume => self.on_resume(),
            Operator::Retract => self.on_retract_request(),
        }
    }

    fn needle_inside(&self) -> bool {
        match (&self.geometry, self.tip_filter) {
            (Some((_, g)), Some(tip)) => g.line.depth_of(&tip) > -0.5 * self.config.motion.standoff_mm,
            _ => false,
        }
    }

    fn on_resume(&mut self) {
        let Phase::Hold { reason, interrupted } = self.phase else {
            self.reject_input(InputFault::UnexpectedInPhase);
            return;
        };
        match reason {
            Hazard::H2Deviation | Hazard::H3Depth => {
                self.reject_input(InputFault::UnexpectedInPhase);
            }
            Hazard::H6PatientMotion | Hazard::H1Registration => {
                if self.needle_inside() {
                    self.reject_input(InputFault::UnexpectedInPhase);
                } else {
                    self.permit = None;
                    self.geometry = None;
                    self.start_acquisition(Cause::Operator);
                }
            }
            Hazard::H4Speed
            | Hazard::H5Stale
            | Hazard::H7Force
            | Hazard::H8EStop
            | Hazard::H9Plan
            | Hazard::H10Joint
            | Hazard::H11Input => {
                let to = match interrupted {
                    Interrupted::Acquire { view, step } => match step {
                        // A lost image: ask again.
                        AcquireStep::SpineImage { .. } => {
                            let request_id = self.request_image(view, ImageKind::Spine);
                            Phase::Acquire {
                                view,
                                step: AcquireStep::SpineImage { request_id },
                            }
                        }
                        AcquireStep::DeviceImage { config, .. }
                        | AcquireStep::MoveToConfig { config }
                        | AcquireStep::Measure { config, .. } => Phase::Acquire {
                            view,
                            step: AcquireStep::MoveToConfig { config },
                        },
                        AcquireStep::AwaitView => Phase::Acquire { view, step },
                    },
                    Interrupted::Approach { target } => Phase::Approach { target, settled: 0 },
                    Interrupted::Insert { target } => {
                        let depth = self.current_depth().unwrap_or(-self.config.motion.standoff_mm);
                        Phase::Insert {
                            target,
                            depth,
                            settled: 0,
                        }
                    }
                    Interrupted::Detach { target } => {
                        self.push_command(Command::DetachNeedle);
                        self.timers[Timer::Detach as usize] =
                            Some(self.now.saturating_add(self.config.detach_timeout_ns));
                        Phase::Detach { target }
                    }
                    Interrupted::Retract { target, abort } => {
                        let depth = self.current_depth().unwrap_or(-self.config.motion.standoff_mm);
                        Phase::Retract {
                            target,
                            depth,
                            settled: 0,
                            abort,
                        }
                    }
                    Interrupted::None => {
                        self.reject_input(InputFault::UnexpectedInPhase);
                        return;
                    }
                };
                self.guard_last = [Decision::Pass; Hazard::ALL.len() + 1];
                self.transition(to, Cause::Operator);
            }
        }
    }

    /// Depth of the tip estimate along the active line (mm).
    fn current_depth(&self) -> Option<f64> {
        let (_, g) = self.geometry.as_ref()?;
        Some(g.line.depth_of(&self.tip_filter?))
    }

    fn on_retract_request(&mut self) {
        let abort = match self.phase {
            Phase::Hold { .. } => false,
            Phase::SafeStop { .. } => true,
            _ => {
                self.reject_input(InputFault::UnexpectedInPhase);
                return;
            }
        };
        let robot_ready = self.robot.as_ref().is_some_and(|r| r.mode == RobotMode::Normal);
        let (Some(target), Some(depth), true) = (
            self.geometry.as_ref().map(|(t, _)| *t),
            self.current_depth(),
            robot_ready,
        ) else {
            self.reject_input(InputFault::UnexpectedInPhase);
            return;
        };
        // Retract along the needle as it actually lies: after patient motion or a deviation the
        // planned line is no longer where the needle is, and pulling it out sideways toward the
        // old line would cut tissue. The retract line is re-anchored through the measured tip
        // along the measured axis, at the same depth.
        if depth > 0.0
            && let Some(est) = self.tip_estimate()
            && let Some((_, g)) = self.geometry.as_mut()
        {
            let target_point = est.position;
            let entry = target_point - est.axis * depth;
            g.line = foramen_geometry::Line {
                entry,
                target: target_point,
            };
        }
        let depth = self.current_depth().unwrap_or(depth);
        self.guard_last = [Decision::Pass; Hazard::ALL.len() + 1];
        self.transition(
            Phase::Retract {
                target,
                depth,
                settled: 0,
                abort,
            },
            Cause::Operator,
        );
    }

    // ---- injector ---------------------------------------------------------------------------

    fn on_injector(&mut self, s: &InjectorState) {
        if !s.force_n.is_finite() && self.enabled(Hazard::H11Input) {
            self.reject_input(InputFault::NonFinite);
            return;
        }
        if self.reject_if_stale(self.injector.as_ref().map(|p| p.time_ns), s.time_ns) {
            return;
        }
        let prev = self.injector.replace(s.clone());
        let g = &self.config.guards;
        let (force_max, drop_rate_max, drop_min) = (g.force_max_n, g.force_drop_rate_n_s, g.force_drop_min_n);
        let in_contact = matches!(
            self.phase,
            Phase::Insert { .. } | Phase::Retract { .. } | Phase::Approach { .. }
        );
        if in_contact && self.enabled(Hazard::H7Force) {
            if s.force_n > force_max {
                self.hold(Hazard::H7Force, Quantity::ForceN, 0, s.force_n, force_max);
                return;
            }
            if let Some(p) = prev {
                let dt = s.time_ns.saturating_sub(p.time_ns) as f64 * 1e-9;
                if dt > 0.0 && p.force_n > drop_min && matches!(self.phase, Phase::Insert { .. }) {
                    let rate = (p.force_n - s.force_n) / dt;
                    if rate > drop_rate_max {
                        self.hold(Hazard::H7Force, Quantity::ForceDropNS, 0, rate, drop_rate_max);
                        return;
                    }
                }
            }
        }
        if let Phase::Detach { target } = self.phase
            && !s.needle_attached
        {
            self.timers[Timer::Detach as usize] = None;
            let depth = self.current_depth().unwrap_or(0.0);
            self.transition(
                Phase::Retract {
                    target,
                    depth,
                    settled: 0,
                    abort: false,
                },
                Cause::Completed,
            );
        }
    }

    // ---- tracker ----------------------------------------------------------------------------

    fn on_tracker(&mut self, s: &TrackerSample) {
        let marker = match s.device_marker.map(|p| p.validate()).transpose() {
            Ok(m) => m,
            Err(e) => {
                self.reject_pose(e);
                return;
            }
        };
        let patient = match s.patient_marker.map(|p| p.validate()).transpose() {
            Ok(m) => m,
            Err(e) => {
                self.reject_pose(e);
                return;
            }
        };
        if self.reject_if_stale(self.tracker.as_ref().map(|p| p.time_ns), s.time_ns) {
            return;
        }
        let fix = TrackerFix {
            time_ns: s.time_ns,
            marker,
            patient,
        };
        self.tracker = Some(fix);
        let deadline = s
            .time_ns
            .max(self.now)
            .saturating_add(self.config.guards.tracker_max_age_ns);
        self.timers[Timer::TrackerWatchdog as usize] = Some(deadline);

        // Tip estimate.
        match (marker, patient, self.chain) {
            (Some(m), Some(p), Some(chain)) => {
                let tip = p.inverse() * m * chain.marker_from_tip * self.tip_offset();
                let alpha = self.config.motion.tip_filter_alpha;
                self.tip_filter = Some(match self.tip_filter {
                    Some(f) => f + (tip - f) * alpha,
                    None => tip,
                });
            }
            _ => self.tip_filter = None,
        }

        if let (
            Phase::Acquire {
                view,
                step: AcquireStep::Measure { config, samples },
            },
            Some(m),
            Some(p),
        ) = (self.phase, marker, patient)
        {
            self.measure_frame(view, config, samples, p.inverse() * m);
        }

        // H6: patient motion since the acquisition began.
        let watching = matches!(
            self.phase,
            Phase::Acquire { .. }
                | Phase::Hold { .. }
                | Phase::Register { .. }
                | Phase::Approach { .. }
                | Phase::Insert { .. }
                | Phase::Detach { .. }
                | Phase::Retract { .. }
        );
        if let (Some(reference), Some(p), true) = (self.sf_reference, patient, watching) {
            let (mm, rad) = reference.difference(&p);
            let g = &self.config.guards;
            let (lim_mm, lim_rad) = (g.patient_motion_mm, g.patient_motion_rad);
            if self.enabled(Hazard::H6PatientMotion) && (mm > lim_mm || rad > lim_rad) {
                // The reference is spent: it stays invalid until the next acquisition.
                self.sf_reference = None;
                self.permit = None;
                if mm > lim_mm {
                    self.hold(Hazard::H6PatientMotion, Quantity::PatientMm, 0, mm, lim_mm);
                } else {
                    self.hold(Hazard::H6PatientMotion, Quantity::PatientRad, 0, rad, lim_rad);
                }
            }
        }
    }

    fn reject_pose(&mut self, e: foramen_geometry::PoseError) {
        let fault = match e {
            foramen_geometry::PoseError::NonFinite => InputFault::NonFinite,
            foramen_geometry::PoseError::NonUnitQuaternion { .. } => InputFault::NonUnitQuaternion,
        };
        self.reject_input(fault);
        // A corrupt frame is as good as no frame: motion must not continue on old data.
        if self.phase.is_motion() && self.enabled(Hazard::H5Stale) {
            self.hold(Hazard::H5Stale, Quantity::MarkerMissing, 0, 1.0, 0.0);
        }
    }

    // ---- robot and the control cycle ----------------------------------------------------------

    fn on_robot(&mut self, s: &RobotState) {
        let finite = s.q.iter().chain(s.qd.iter()).all(|x| x.is_finite());
        if !finite && self.enabled(Hazard::H11Input) {
            self.reject_input(InputFault::NonFinite);
            if self.phase.is_motion() {
                self.hold(
                    Hazard::H5Stale,
                    Quantity::RobotAgeNs,
                    0,
                    f64::INFINITY,
                    self.robot_max_age() as f64,
                );
            }
            return;
        }
        if self.reject_if_stale(self.robot.as_ref().map(|p| p.time_ns), s.time_ns) {
            return;
        }
        self.robot = Some(s.clone());
        let period = self.config.motion.control_period_ns;
        let deadline = s
            .time_ns
            .max(self.now)
            .saturating_add(self.robot_max_age().saturating_add(period / 2));
        self.timers[Timer::RobotWatchdog as usize] = Some(deadline);

        // H8: the robot's own safety system.
        match s.mode {
            RobotMode::Normal => {}
            RobotMode::EmergencyStop => {
                if self.enabled(Hazard::H8EStop) && !matches!(self.phase, Phase::SafeStop { .. } | Phase::Done { .. }) {
                    self.guard(Hazard::H8EStop, Quantity::EStop, 1, 1.0, 0.0, Decision::SafeStop);
                    self.safe_stop(Cause::Guard(Hazard::H8EStop));
                }
                return;
            }
            RobotMode::ProtectiveStop | RobotMode::NotReady => {
                if self.phase.is_motion() && self.enabled(Hazard::H8EStop) {
                    self.hold(Hazard::H8EStop, Quantity::EStop, 2, 1.0, 0.0);
                }
                return;
            }
        }
        if !self.phase.is_motion() {
            self.last_control_ns = Some(self.now);
            return;
        }
        self.control_step(s);
    }

    fn control_step(&mut self, s: &RobotState) {
        let period = self.config.motion.control_period_ns;
        let dt_ns = match self.last_control_ns {
            Some(t) => self.now.saturating_sub(t).clamp(1, 2 * period),
            None => period,
        };
        self.last_control_ns = Some(self.now);
        let dt = dt_ns as f64 * 1e-9;

        // H5: freshness of every stream the loop uses.
        if self.enabled(Hazard::H5Stale) {
            let robot_age = self.now.saturating_sub(s.time_ns);
            if robot_age > self.robot_max_age() {
                self.hold(
                    Hazard::H5Stale,
                    Quantity::RobotAgeNs,
                    0,
                    robot_age as f64,
                    self.robot_max_age() as f64,
                );
                return;
            }
            let limit = self.config.guards.tracker_max_age_ns;
            match self.tracker {
                None => {
                    self.hold(Hazard::H5Stale, Quantity::TrackerAgeNs, 0, f64::INFINITY, limit as f64);
                    return;
                }
                Some(fix) => {
                    let age = self.now.saturating_sub(fix.time_ns);
                    if age > limit {
                        self.hold(Hazard::H5Stale, Quantity::TrackerAgeNs, 0, age as f64, limit as f64);
                        return;
                    }
                    if fix.marker.is_none() || fix.patient.is_none() || self.tip_filter.is_none() {
                        let which = if fix.marker.is_none() { 0 } else { 1 };
                        self.hold(Hazard::H5Stale, Quantity::MarkerMissing, which, 1.0, 0.0);
                        return;
                    }
                }
            }
        }
        let Some(est) = self.tip_estimate() else {
            self.hold(Hazard::H5Stale, Quantity::MarkerMissing, 0, 1.0, 0.0);
            return;
        };

        let motion = match self.phase {
            Phase::Acquire {
                view,
                step: AcquireStep::MoveToConfig { config },
            } => self.acquire_motion(s, &est, view, config, dt),
            Phase::Approach { target, settled } => self.approach_motion(s, &est, target, settled, dt),
            Phase::Insert { target, depth, settled } => self.insert_motion(s, &est, target, depth, settled, dt),
            Phase::Retract {
                target,
                depth,
                settled,
                abort,
            } => self.retract_motion(s, &est, target, depth, settled, abort, dt),
            Phase::Idle
            | Phase::Acquire { .. }
            | Phase::Register { .. }
            | Phase::Detach { .. }
            | Phase::Hold { .. }
            | Phase::SafeStop { .. }
            | Phase::Done { .. }
            | Phase::Fault => return,
        };
        match motion {
            Some(Motion::Move(qd, setpoint)) => {
                self.last_qd = qd;
                self.push_command(Command::JointVelocity { qd, setpoint });
            }
            Some(Motion::Hold) | None => {}
        }
    }

    /// The predicted tip of the needle now mounted (the current target's,
    /// [`crate::config::PlanTarget::tip_offset_mm`]) in the needle-tip frame: the origin for a
    /// straight needle or before a plan is loaded.
    fn tip_offset(&self) -> Point<NeedleTip> {
        let offset = self
            .plan
            .as_ref()
            .and_then(|p| p.targets.get(usize::from(self.next_target)))
            .map_or([0.0; 3], |t| t.tip_offset_mm);
        Point::new(offset[0], offset[1], offset[2])
    }

    fn tip_estimate(&self) -> Option<TipEstimate> {
        let chain = self.chain?;
        let fix = self.tracker?;
        let (m, p) = (fix.marker?, fix.patient?);
        let sf_from_tip = p.inverse() * m * chain.marker_from_tip;
        let axis = sf_from_tip.transform_direction(&Direction::from_unit(Vector3::z_axis()));
        Some(TipEstimate {
            position: self.tip_filter?,
            axis,
            rb_from_sf: chain.rb_from_tracker * p,
        })
    }

    /// Joint-space move to a taught configuration (before registration, H1: free-space speed,
    /// outside the approach zone).
    fn acquire_motion(&mut self, s: &RobotState, est: &TipEstimate, view: u8, config: u8, dt: f64) -> Option<Motion> {
        let goal = *self.config.acquisition.configs.get(usize::from(config))?;
        if let Some(zone) = &self.config.approach_zone {
            let depth = -zone.signed_depth(&est.position);
            if depth >= 0.0 && self.enabled(Hazard::H1Registration) {
                self.hold(Hazard::H1Registration, Quantity::ApproachZoneMm, 0, depth, 0.0);
                return Some(Motion::Hold);
            }
        }
        let a = &self.config.acquisition;
        let mut err_max = 0.0f64;
        let mut qd = [0.0; 6];
        for i in 0..6 {
            let e = goal[i] - s.q[i];
            err_max = err_max.max(libm::fabs(e));
            qd[i] = a.joint_gain * e;
        }
        let speed_max = s.qd.iter().fold(0.0f64, |m, v| m.max(libm::fabs(*v)));
        if err_max <= a.reach_tolerance_rad && speed_max <= a.settle_speed_rad_s {
            self.at_config(view, config);
            return None;
        }
        let chain = self.chain?;
        let j = self.kin.jacobian(&s.q, &chain.flange_from_tip);
        let limit = self.config.guards.free_speed_mm_s;
        let qd = self.shape_joint_move(&j, qd, limit, dt);
        self.limit_and_check(s, &j, qd, limit, dt)
            .map(|qd| Motion::Move(qd, None))
    }

    /// The joint-space move's own profile, inside H4's limits so that H4 only records a real
    /// excess: the proportional law's velocity `qd` scaled (its direction kept) to
    /// [`MOVE_LIMIT_FRACTION`] of the joint speed limits and of `tip_limit` by the model, then
    /// reached from the previous command at that fraction of the acceleration limits (a
    /// proportional law alone steps its velocity at the start of every move, which H4 then
    /// clipped at tens of rad/s² against 2.5).
    fn shape_joint_move(&self, j: &nalgebra::Matrix6<f64>, mut qd: [f64; 6], tip_limit: f64, dt: f64) -> [f64; 6] {
        let lim = &self.soft_limits;
        let f = MOVE_LIMIT_FRACTION;
        let mut scale = 1.0f64;
        for i in 0..6 {
            let v = libm::fabs(qd[i]);
            if v > f * lim.velocity_max[i] {
                scale = scale.min(f * lim.velocity_max[i] / v);
            }
        }
        let tip = (j.fixed_rows::<3>(0) * Vector6::from_column_slice(&qd)).norm() * scale;
        if tip > f * tip_limit {
            scale *= f * tip_limit / tip;
        }
        for x in &mut qd {
            *x *= scale;
        }
        let mut ramp = 1.0f64;
        for i in 0..6 {
            let dv = libm::fabs(qd[i] - self.last_qd[i]);
            let allowed = f * lim.acceleration_max[i] * dt;
            if dv > allowed {
                ramp = ramp.min(allowed / dv);
            }
        }
        if ramp < 1.0 {
            for i in 0..6 {
                qd[i] = self.last_qd[i] + (qd[i] - self.last_qd[i]) * ramp;
            }
        }
        qd
    }

    fn approach_motion(
        &mut self,
        s: &RobotState,
        est: &TipEstimate,
        target: u8,
        settled: u16,
        dt: f64,
    ) -> Option<Motion> {
        let (_, g) = self.geometry.as_ref()?;
        let line = g.line;
        let permit = self.permit.as_ref()?.clone();
        let m = &self.config.motion;
        let standoff = m.standoff_mm;
        let start = line.point_at(-standoff);
        let dir = line.direction();
        let err = start.distance(&est.position);
        let ang = est.axis.angle_to(&dir);
        let settled = if err <= m.arrive_tolerance_mm && ang <= m.arrive_tolerance_rad {
            settled + 1
        } else {
            0
        };
        if settled >= m.settle_cycles {
            self.transition(
                Phase::Insert {
                    target,
                    depth: -standoff,
                    settled: 0,
                },
                Cause::Completed,
            );
            return self.insert_motion(s, est, target, -standoff, 0, dt);
        }
        self.phase = Phase::Approach { target, settled };
        let limit = self.config.guards.free_speed_mm_s.min(m.free_speed_mm_s);
        let setpoint = TipSetpoint {
            target,
            position: start,
            depth_mm: -standoff,
        };
        self.line_motion(&permit, s, est, start, dir, Vector::zeros(), limit, dt)
            .map(|qd| Motion::Move(qd, Some(setpoint)))
            .or(Some(Motion::Hold))
    }

    /// The H4 speed limit for a tip at depth `depth` on a line of length `len`.
    fn tissue_limit(&self, depth: f64, len: f64) -> f64 {
        let g = &self.config.guards;
        if depth >= len - g.final_zone_mm {
            g.final_speed_mm_s
        } else if depth > -g.skin_margin_mm {
            g.tissue_speed_mm_s
        } else {
            g.free_speed_mm_s
        }
    }

    /// H2 and H3 on the tip estimate; returns false when a guard stopped the robot.
    fn line_guards(&mut self, est: &TipEstimate, line: &foramen_geometry::Line<PatientRef>) -> bool {
        let g = &self.config.guards;
        let (warn, stop, axis_stop, over) = (
            g.lateral_warn_mm,
            g.lateral_stop_mm,
            g.axis_stop_rad,
            g.overshoot_stop_mm,
        );
        let depth = line.depth_of(&est.position);
        if depth > 0.0 && self.enabled(Hazard::H2Deviation) {
            let lateral = line.lateral_distance(&est.position);
            if lateral >= stop {
                self.hold(Hazard::H2Deviation, Quantity::LateralMm, 0, lateral, stop);
                return false;
            }
            let ang = est.axis.angle_to(&line.direction());
            if ang >= axis_stop {
                self.hold(Hazard::H2Deviation, Quantity::AxisRad, 0, ang, axis_stop);
                return false;
            }
            if lateral >= warn {
                if self.guard_last[hazard_slot(Hazard::H2Deviation)] != Decision::Warn {
                    self.push_command(Command::Alarm {
                        hazard: Hazard::H2Deviation,
                        warning: true,
                    });
                }
                self.guard(
                    Hazard::H2Deviation,
                    Quantity::LateralMm,
                    0,
                    lateral,
                    warn,
                    Decision::Warn,
                );
            } else {
                self.guard(
                    Hazard::H2Deviation,
                    Quantity::LateralMm,
                    0,
                    lateral,
                    warn,
                    Decision::Pass,
                );
            }
        }
        let overshoot = depth - line.length();
        if overshoot > over && self.enabled(Hazard::H3Depth) {
            self.hold(Hazard::H3Depth, Quantity::OvershootMm, 0, overshoot, over);
            return false;
        }
        true
    }

    fn insert_motion(
        &mut self,
        s: &RobotState,
        est: &TipEstimate,
        target: u8,
        depth: f64,
        settled: u16,
        dt: f64,
    ) -> Option<Motion> {
        let (_, g) = self.geometry.as_ref()?;
        let (line, zone_ok) = (g.line, g.zone.signed_depth(&est.position) <= 0.0);
        let permit = self.permit.as_ref()?.clone();
        if !self.line_guards(est, &line) {
            return Some(Motion::Hold);
        }
        let m = &self.config.motion;
        let len = line.length();
        let est_depth = line.depth_of(&est.position);
        let lead = SETPOINT_LEAD_MM;
        // Slow to the final speed `lead` before the final zone, so that the tip is already slow
        // when the H4 limit drops (the limit follows the deeper of setpoint and estimate).
        let speed = if depth + lead >= len - self.config.guards.final_zone_mm {
            m.final_speed_mm_s
        } else {
            m.insert_speed_mm_s
        };
        let advanced = (depth + speed * dt).min(len);
        // H3: the setpoint never passes the target, and never runs more than `lead` ahead of the
        // tip.
        let mut new_depth = if advanced <= est_depth + lead { advanced } else { depth };
        if !self.enabled(Hazard::H3Depth) {
            new_depth = depth + speed * dt;
        }
        let setpoint_pos = line.point_at(new_depth);
        let err = est.position.distance(&line.target);
        let tol = m.target_tolerance_mm;
        let settle_cycles = m.settle_cycles;
        let settled = if new_depth >= len && err <= tol { settled + 1 } else { 0 };
        if settled >= settle_cycles {
            let now = self.now;
            self.push_trace(Trace::InsertionComplete {
                time_ns: now,
                target,
                tip: est.position,
                error_mm: err,
                in_zone: zone_ok,
            });
            self.stop(StopCause::Arrived);
            self.transition(Phase::Detach { target }, Cause::Completed);
            self.push_command(Command::DetachNeedle);
            self.timers[Timer::Detach as usize] = Some(self.now.saturating_add(self.config.detach_timeout_ns));
            return None;
        }
        self.phase = Phase::Insert {
            target,
            depth: new_depth,
            settled,
        };
        let v_ff = if new_depth < len {
            line.direction() * speed
        } else {
            Vector::zeros()
        };
        let limit = self.tissue_limit(new_depth.max(est_depth), len);
        let setpoint = TipSetpoint {
            target,
            position: setpoint_pos,
            depth_mm: new_depth,
        };
        self.line_motion(&permit, s, est, setpoint_pos, line.direction(), v_ff, limit, dt)
            .map(|qd| Motion::Move(qd, Some(setpoint)))
            .or(Some(Motion::Hold))
    }

    #[allow(clippy::too_many_arguments)]
    fn retract_motion(
        &mut self,
        s: &RobotState,
        est: &TipEstimate,
        target: u8,
        depth: f64,
        settled: u16,
        abort: bool,
        dt: f64,
    ) -> Option<Motion> {
        let (_, g) = self.geometry.as_ref()?;
        let line = g.line;
        if !self.line_guards(est, &line) {
            return Some(Motion::Hold);
        }
        let m = &self.config.motion;
        let standoff = m.standoff_mm;
        let len = line.length();
        let est_depth = line.depth_of(&est.position);
        let speed = if depth > -self.config.guards.skin_margin_mm {
            m.retract_speed_mm_s
        } else {
            m.free_speed_mm_s.min(m.retract_speed_mm_s * 5.0)
        };
        let lead = SETPOINT_LEAD_MM;
        let backed = (depth - speed * dt).max(-standoff);
        let new_depth = if backed >= est_depth - lead { backed } else { depth };
        let start = line.point_at(-standoff);
        let err = est.position.distance(&start);
        let settled = if new_depth <= -standoff && err <= m.arrive_tolerance_mm {
            settled + 1
        } else {
            0
        };
        if settled >= m.settle_cycles {
            self.stop(StopCause::Arrived);
            if abort {
                self.geometry = None;
                self.transition(Phase::Done { aborted: true }, Cause::Completed);
                return None;
            }
            self.next_target = target + 1;
            let fresh = self
                .permit
                .as_ref()
                .is_some_and(|p| self.now.saturating_sub(p.verified_at_ns()) <= self.config.registration.max_age_ns);
            if self.config.reregister_each_target || !fresh {
                self.permit = None;
            }
            self.begin_target(Cause::Completed);
            return None;
        }
        self.phase = Phase::Retract {
            target,
            depth: new_depth,
            settled,
            abort,
        };
        let setpoint_pos = line.point_at(new_depth);
        let v_ff = if new_depth > -standoff {
            line.direction() * -speed
        } else {
            Vector::zeros()
        };
        // Backing out, the limit follows the setpoint (the tip is at most `lead` deeper): it only
        // rises as the needle comes out, so estimate noise at the skin cannot make it drop.
        let limit = self.tissue_limit(new_depth + lead, len + self.config.guards.final_zone_mm + 1.0);
        let setpoint = TipSetpoint {
            target,
            position: setpoint_pos,
            depth_mm: new_depth,
        };
        // Backing out needs no permit (it moves away from the patient, e.g. after patient motion
        // invalidated the registration), so it calls the motion law directly.
        self.cartesian_motion(s, est, setpoint_pos, line.direction(), v_ff, limit, dt)
            .map(|qd| Motion::Move(qd, Some(setpoint)))
            .or(Some(Motion::Hold))
    }

    /// Motion along a planned line toward the patient: requires the permit (H1).
    #[allow(clippy::too_many_arguments)]
    fn line_motion(
        &mut self,
        _permit: &VerifiedRegistration,
        s: &RobotState,
        est: &TipEstimate,
        goal: Point<PatientRef>,
        axis: Direction<PatientRef>,
        v_ff: Vector<PatientRef>,
        speed_limit: f64,
        dt: f64,
    ) -> Option<[f64; 6]> {
        self.cartesian_motion(s, est, goal, axis, v_ff, speed_limit, dt)
    }

    /// The closed-loop motion law: v = v_ff + Kp·(goal − tip), ω = Kr·(axis_meas × axis_goal),
    /// both in `SF`, rotated into `RB`, then θ̇ = J⁻¹·[v; ω] by damped least squares.
    #[allow(clippy::too_many_arguments)]
    fn cartesian_motion(
        &mut self,
        s: &RobotState,
        est: &TipEstimate,
        goal: Point<PatientRef>,
        axis: Direction<PatientRef>,
        v_ff: Vector<PatientRef>,
        speed_limit: f64,
        dt: f64,
    ) -> Option<[f64; 6]> {
        let m = &self.config.motion;
        let commanded_limit = speed_limit * self.config.guards.model_speed_margin.clamp(0.0, 1.0);
        let mut v = v_ff + (goal - est.position) * m.position_gain;
        let speed = v.norm();
        if speed > commanded_limit {
            v = v * (commanded_limit / speed);
        }
        let mut w = est.axis.u.cross(&axis.u) * m.orientation_gain;
        let rate = w.norm();
        if rate > m.max_angular_rate {
            w *= m.max_angular_rate / rate;
        }
        let v_rb = est.rb_from_sf.transform_vector(&v);
        let w_rb = est.rb_from_sf.rotation() * w;
        let twist = Vector6::new(v_rb.v.x, v_rb.v.y, v_rb.v.z, w_rb.x, w_rb.y, w_rb.z);
        let chain = self.chain?;
        let j = self.kin.jacobian(&s.q, &chain.flange_from_tip);
        let balanced = BalancedJacobian::new(&j);
        let manip = balanced.manipulability();
        let manip_min = self.config.guards.manipulability_min;
        if manip < manip_min && self.enabled(Hazard::H10Joint) {
            self.hold(Hazard::H10Joint, Quantity::Manipulability, 0, manip, manip_min);
            return None;
        }
        let Some(qd) = balanced.dls_solve(&twist, &self.config.motion.dls) else {
            self.hold(Hazard::H10Joint, Quantity::Manipulability, 1, manip, manip_min);
            return None;
        };
        let qd = [qd[0], qd[1], qd[2], qd[3], qd[4], qd[5]];
        self.limit_and_check(s, &j, qd, speed_limit, dt)
    }

    /// H4 (joint speed and acceleration, tip speed) and H10 (joint limits) on a candidate
    /// joint velocity. Scaling preserves the direction of motion.
    fn limit_and_check(
        &mut self,
        s: &RobotState,
        j: &nalgebra::Matrix6<f64>,
        mut qd: [f64; 6],
        tip_limit: f64,
        dt: f64,
    ) -> Option<[f64; 6]> {
        if !qd.iter().all(|x| x.is_finite()) {
            self.fault();
            return None;
        }
        let lim = self.soft_limits;
        let h4 = self.enabled(Hazard::H4Speed);
        let mut limited: Option<(Quantity, u8, f64, f64)> = None;
        if h4 {
            // Joint speed.
            let mut scale = 1.0f64;
            for i in 0..6 {
                let v = libm::fabs(qd[i]);
                if v > lim.velocity_max[i] {
                    let s_i = lim.velocity_max[i] / v;
                    if s_i < scale {
                        scale = s_i;
                        limited = Some((Quantity::JointSpeed, i as u8, v, lim.velocity_max[i]));
                    }
                }
            }
            for x in &mut qd {
                *x *= scale;
            }
            // Joint acceleration relative to the previous command.
            let mut scale = 1.0f64;
            for i in 0..6 {
                let dv = libm::fabs(qd[i] - self.last_qd[i]);
                let allowed = lim.acceleration_max[i] * dt;
                if dv > allowed {
                    let s_i = allowed / dv;
                    if s_i < scale {
                        scale = s_i;
                        limited = Some((Quantity::JointAccel, i as u8, dv / dt, lim.acceleration_max[i]));
                    }
                }
            }
            if scale < 1.0 {
                for i in 0..6 {
                    qd[i] = self.last_qd[i] + (qd[i] - self.last_qd[i]) * scale;
                }
            }
            // Tip speed by the model.
            let qv = Vector6::from_column_slice(&qd);
            let tv = j.fixed_rows::<3>(0) * qv;
            let tip_speed = tv.norm();
            // A relative tolerance keeps rounding at an exactly-saturated command from being
            // reported as a limit.
            if tip_speed > tip_limit * (1.0 + 1e-9) {
                let sc = tip_limit / tip_speed;
                for x in &mut qd {
                    *x *= sc;
                }
                limited = Some((Quantity::TipSpeedMmS, 0, tip_speed, tip_limit));
                // The tip-speed limit wins over smooth deceleration; when both cannot hold in
                // this cycle (the limit dropped faster than the joints may slow down), stop:
                // a protective stop is the one motion that need not respect our ramp.
                for i in 0..6 {
                    let dv = libm::fabs(qd[i] - self.last_qd[i]);
                    let allowed = lim.acceleration_max[i] * dt;
                    if dv > allowed * (1.0 + 1e-9) {
                        self.hold(
                            Hazard::H4Speed,
                            Quantity::JointAccel,
                            i as u8,
                            dv / dt,
                            lim.acceleration_max[i],
                        );
                        return None;
                    }
                }
            }
        }
        match limited {
            Some((q, i, v, t)) => self.guard(Hazard::H4Speed, q, i, v, t, Decision::Limit),
            None => self.guard(
                Hazard::H4Speed,
                Quantity::TipSpeedMmS,
                0,
                0.0,
                tip_limit,
                Decision::Pass,
            ),
        }
        // H10: software joint limits, on the position reached after this cycle.
        if self.enabled(Hazard::H10Joint) {
            let mut next = s.q;
            for i in 0..6 {
                next[i] += qd[i] * dt;
            }
            let (joint, margin) = lim.position_margin(&next);
            if margin < 0.0 {
                // Allow motion that reduces the violation; stop anything else.
                let (_, now_margin) = lim.position_margin(&s.q);
                if margin < now_margin || now_margin >= 0.0 {
                    self.hold(Hazard::H10Joint, Quantity::JointMarginRad, joint as u8, margin, 0.0);
                    return None;
                }
            }
        }
        Some(qd)
    }
}

/// The share of H4's joint speed, acceleration and tip-speed limits that the acquisition's
/// joint-space moves plan to (the rest is margin for the model and rounding).
const MOVE_LIMIT_FRACTION: f64 = 0.9;

// Keeps `Device` in use for the docs' frame list without a dead import warning.
#[allow(dead_code)]
type DeviceFrame = Device;
