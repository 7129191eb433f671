//! A Universal Robots controller on loopback: the RTDE server (TCP 30004), the script ports
//! (primary/secondary 30002 and realtime 30003: they take uploaded URScript text) and the
//! Dashboard Server (29999), around ONE physics model, the simulated OR's UR ([`SimDevices`]).
//!
//! * The physics thread ticks once per controller cycle (the model's period: 2 ms for a UR10e,
//!   e-Series, 500 Hz; 8 ms for a UR10, CB3, 125 Hz) whatever the number of clients: it runs
//!   the loaded program's cycle (our `foramen_speedj` URScript program, recognised by its
//!   marker line [`SCRIPT_MARKER`]), then integrates the joints once through the model
//!   ([`SimDevices::tick`]) and publishes one state snapshot that every RTDE connection packs
//!   into its own output recipe.
//! * RTDE: protocol versions 1 and 2, the controller version (`v`, major 3 for CB3, 5 for
//!   e-Series), output recipes of any of the controller's fields (`NOT_FOUND` for an unknown
//!   name; a requested frequency is clamped to the controller's maximum and served by
//!   decimation), input recipes numbered 1, 2, … per connection (`IN_USE` for a register
//!   another connection writes), start and pause.
//! * The program: the register protocol of [`foramen_drivers::ur::SCRIPT`] (command, counter,
//!   `qd`, hold time, acceleration; the counter echoed on `output_int_register_24`), the
//!   `speedj` timeout (the velocity holds for the hold time only) and the RTDE watchdog (the
//!   program stops when the counter register is not written at [`WATCHDOG_HZ`]). Any other
//!   program text is recorded ([`UrEmulator::stats`]) and not run.
//! * Fault switches: [`UrEmulator::drop_connections`], [`UrEmulator::set_delay`],
//!   [`UrEmulator::corrupt_next_package`], [`UrEmulator::protective_stop`].
//!
//! The speedj acceleration argument is taken but not modelled: the velocity steps, as in the
//! simulated OR, so that the emulator and the simulated OR integrate the same joints.

use std::collections::{BTreeMap, VecDeque};
use std::io::{self, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex, MutexGuard, PoisonError};
use std::thread::{self, JoinHandle};
use std::time::{Duration, Instant};

use foramen_drivers::Robot;
use foramen_drivers::ur::rtde::{
    ClientMessage, ControllerMessage, Decoder, Direction, FieldType, RecipeField, TextMessage, Value, decode_values,
    encode_values, field_type,
};
use foramen_drivers::ur::{
    CMD_SPEEDJ, CMD_STOP, REG_ACCEL, REG_ACK, REG_COMMAND, REG_COUNTER, REG_HOLD, REG_QD, ROBOT_MODE_RUNNING,
    RUNTIME_PLAYING, RUNTIME_STOPPED, SAFETY_BIT_PROTECTIVE, SAFETY_MODE_NORMAL, SAFETY_MODE_PROTECTIVE_STOP,
    SAFETY_MODE_REDUCED, SCRIPT_MARKER, WATCHDOG_HZ, robot_mode_name, safety_mode_name,
};
use foramen_sim::SimDevices;
use thiserror::Error;

/// RTDE `robot_mode` POWER_OFF.
pub const ROBOT_MODE_POWER_OFF: i32 = 3;
/// RTDE `robot_mode` IDLE (powered, brakes engaged).
pub const ROBOT_MODE_IDLE: i32 = 5;
/// RTDE `runtime_state` PAUSED.
pub const RUNTIME_PAUSED: u32 = 4;

/// The standard UR ports.
pub mod ports {
    /// Dashboard Server.
    pub const DASHBOARD: u16 = 29999;
    /// Primary interface (10 Hz state + URScript).
    pub const PRIMARY: u16 = 30001;
    /// Secondary interface (URScript).
    pub const SECONDARY: u16 = 30002;
    /// Realtime interface (URScript; the emulator streams no realtime state).
    pub const REALTIME: u16 = 30003;
    /// RTDE.
    pub const RTDE: u16 = 30004;
}

/// The number of general-purpose int and double registers per direction.
const REGISTERS: usize = 48;
/// The number of bit registers (64..127 are the general-purpose ones).
const BIT_REGISTERS: usize = 128;
/// Snapshots kept for writers that wake late (they send every tick in order).
const RING: usize = 64;
/// How often blocked threads look at the stop flag.
const POLL: Duration = Duration::from_millis(20);
/// The longest Dashboard line or buffered script accepted (bytes).
const MAX_LINE: usize = 4096;
const MAX_SCRIPT: usize = 1 << 20;

/// An error starting the emulator.
#[derive(Debug, Error)]
pub enum UrEmulatorError {
    /// A listening socket could not be bound.
    #[error("UR emulator: binding the {port} port on {addr}: {source}")]
    Bind {
        /// Which port (RTDE, Dashboard, secondary, realtime).
        port: &'static str,
        /// The address asked for.
        addr: SocketAddr,
        /// The bind error.
        source: io::Error,
    },
    /// A thread could not be started or a socket configured.
    #[error("UR emulator: {what}: {source}")]
    Setup {
        /// What was being done.
        what: &'static str,
        /// The error.
        source: io::Error,
    },
}

/// Why a stepped cycle ([`UrEmulator::step`]) did not run.
#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum StepError {
    /// The emulator has its own physics thread ([`UrEmulator::start`]): it is not stepped.
    #[error("UR emulator: stepped, but it runs on its own clock")]
    NotStepped,
    /// The host's last write had not been applied when the wait ran out.
    #[error("UR emulator: {applied} input packages applied, {expected} expected, after {waited:?}")]
    InputsNotApplied {
        /// The packages expected.
        expected: u64,
        /// The packages applied.
        applied: u64,
        /// How long it waited.
        waited: Duration,
    },
}

/// Where the emulator listens and which controller it claims to be.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UrEmulatorConfig {
    /// RTDE (30004).
    pub rtde: SocketAddr,
    /// Dashboard Server (29999).
    pub dashboard: SocketAddr,
    /// Secondary interface (30002): takes URScript.
    pub secondary: SocketAddr,
    /// Realtime interface (30003): takes URScript.
    pub realtime: SocketAddr,
    /// The controller version (major, minor, bugfix, build); `None`: from the model's period
    /// (5.12.0 e-Series at 2 ms, 3.15.7 CB3 otherwise).
    pub version: Option<[u32; 4]>,
}

impl UrEmulatorConfig {
    /// Every port on `127.0.0.1:0` (tests: the OS picks free ports).
    #[must_use]
    pub fn loopback() -> Self {
        let any = SocketAddr::from(([127, 0, 0, 1], 0));
        Self {
            rtde: any,
            dashboard: any,
            secondary: any,
            realtime: any,
            version: None,
        }
    }

    /// The standard ports (30004, 29999, 30002, 30003) on `127.0.0.1` (for clients that hard-code
    /// them, such as the Python `ur-rtde`).
    #[must_use]
    pub fn standard_ports() -> Self {
        let at = |p| SocketAddr::from(([127, 0, 0, 1], p));
        Self {
            rtde: at(ports::RTDE),
            dashboard: at(ports::DASHBOARD),
            secondary: at(ports::SECONDARY),
            realtime: at(ports::REALTIME),
            version: None,
        }
    }
}

/// The emulated controller's state, as its last tick published it.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct UrEmulatorState {
    /// Ticks since start.
    pub tick: u64,
    /// Controller time (s): `tick × period`.
    pub timestamp: f64,
    /// Joint positions (rad).
    pub q: [f64; 6],
    /// Joint velocities (rad/s).
    pub qd: [f64; 6],
    /// Flange pose: x, y, z (m), rotation vector (rad), in the model's robot base.
    pub tcp_pose: [f64; 6],
    /// `robot_mode`.
    pub robot_mode: i32,
    /// `safety_mode`.
    pub safety_mode: i32,
    /// `runtime_state`.
    pub runtime_state: u32,
    /// `output_int_register_24` (the counter the program last took).
    pub ack: i32,
}

/// Counters of what the emulator saw.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct UrEmulatorStats {
    /// Physics ticks run.
    pub ticks: u64,
    /// Ticks that started more than one period late (the deadline was reset).
    pub overruns: u64,
    /// Times the RTDE watchdog stopped the program.
    pub watchdog_trips: u64,
    /// Programs started (ours).
    pub programs_started: u64,
    /// Program texts received that are not ours (not run).
    pub programs_unsupported: u64,
    /// Programs refused (robot not running or in a safety stop).
    pub programs_refused: u64,
    /// RTDE connections accepted.
    pub rtde_connections: u64,
    /// RTDE input data packages applied.
    pub inputs_applied: u64,
    /// Client packages rejected (unknown recipe, wrong length, malformed).
    pub client_errors: u64,
}

#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Runtime {
    Stopped,
    Playing,
    Paused,
}

impl Runtime {
    fn wire(self) -> u32 {
        match self {
            Self::Stopped => RUNTIME_STOPPED,
            Self::Playing => RUNTIME_PLAYING,
            Self::Paused => RUNTIME_PAUSED,
        }
    }

    fn name(self) -> &'static str {
        match self {
            Self::Stopped => "STOPPED",
            Self::Playing => "PLAYING",
            Self::Paused => "PAUSED",
        }
    }
}

/// One input a recipe writes.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum InField {
    Int(usize),
    Double(usize),
    Bit(usize),
    /// A real input the emulator does not model (speed slider, digital outputs…).
    Ignored,
}

/// One output a recipe reads.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum OutField {
    Timestamp,
    ActualQ,
    ActualQd,
    TargetQ,
    TargetQd,
    Tcp,
    RobotMode,
    SafetyMode,
    SafetyStatusBits,
    RuntimeState,
    RobotStatusBits,
    One,
    JointMode,
    OutInt(usize),
    OutDouble(usize),
    OutBit(usize),
    InInt(usize),
    InDouble(usize),
    InBit(usize),
    Zero(FieldType),
}

/// `input_int_register_7` → (`true` input, "int", 7).
fn register(name: &str) -> Option<(bool, &str, usize)> {
    let (input, rest) = if let Some(r) = name.strip_prefix("input_") {
        (true, r)
    } else {
        (false, name.strip_prefix("output_")?)
    };
    let (kind, index) = rest.split_once("_register_")?;
    let i: usize = index.parse().ok()?;
    Some((input, kind, i))
}

fn resolve_output(name: &str) -> Option<(OutField, FieldType)> {
    let t = field_type(name, Direction::Output)?;
    let f = match name {
        "timestamp" => OutField::Timestamp,
        "actual_q" => OutField::ActualQ,
        "actual_qd" => OutField::ActualQd,
        "target_q" => OutField::TargetQ,
        "target_qd" => OutField::TargetQd,
        "actual_TCP_pose" | "target_TCP_pose" => OutField::Tcp,
        "robot_mode" => OutField::RobotMode,
        "safety_mode" | "safety_status" => OutField::SafetyMode,
        "safety_status_bits" => OutField::SafetyStatusBits,
        "runtime_state" => OutField::RuntimeState,
        "robot_status_bits" => OutField::RobotStatusBits,
        "speed_scaling" | "target_speed_fraction" => OutField::One,
        "joint_mode" => OutField::JointMode,
        _ => match register(name) {
            Some((false, "int", i)) if i < REGISTERS => OutField::OutInt(i),
            Some((false, "double", i)) if i < REGISTERS => OutField::OutDouble(i),
            Some((false, "bit", i)) if i < BIT_REGISTERS => OutField::OutBit(i),
            Some((true, "int", i)) if i < REGISTERS => OutField::InInt(i),
            Some((true, "double", i)) if i < REGISTERS => OutField::InDouble(i),
            Some((true, "bit", i)) if i < BIT_REGISTERS => OutField::InBit(i),
            _ => OutField::Zero(t),
        },
    };
    Some((f, t))
}

fn resolve_input(name: &str) -> Option<(InField, FieldType)> {
    let t = field_type(name, Direction::Input)?;
    let f = match register(name) {
        Some((true, "int", i)) if i < REGISTERS => InField::Int(i),
        Some((true, "double", i)) if i < REGISTERS => InField::Double(i),
        Some((true, "bit", i)) if i < BIT_REGISTERS => InField::Bit(i),
        _ => InField::Ignored,
    };
    Some((f, t))
}

/// The general-purpose registers.
#[derive(Copy, Clone, Debug, PartialEq)]
struct Registers {
    int_in: [i32; REGISTERS],
    dbl_in: [f64; REGISTERS],
    bit_in: [bool; BIT_REGISTERS],
    int_out: [i32; REGISTERS],
    dbl_out: [f64; REGISTERS],
    bit_out: [bool; BIT_REGISTERS],
}

impl Default for Registers {
    fn default() -> Self {
        Self {
            int_in: [0; REGISTERS],
            dbl_in: [0.0; REGISTERS],
            bit_in: [false; BIT_REGISTERS],
            int_out: [0; REGISTERS],
            dbl_out: [0.0; REGISTERS],
            bit_out: [false; BIT_REGISTERS],
        }
    }
}

/// What one tick published.
#[derive(Copy, Clone, Debug, PartialEq)]
struct Snapshot {
    tick: u64,
    timestamp: f64,
    q: [f64; 6],
    qd: [f64; 6],
    tcp: [f64; 6],
    robot_mode: i32,
    safety_mode: i32,
    runtime: Runtime,
    regs: Registers,
}

impl Snapshot {
    fn safety_status_bits(&self) -> u32 {
        match self.safety_mode {
            SAFETY_MODE_NORMAL => 1,
            SAFETY_MODE_REDUCED => 1 << 1,
            SAFETY_MODE_PROTECTIVE_STOP => SAFETY_BIT_PROTECTIVE | (1 << 10),
            _ => 1 << 10,
        }
    }

    fn robot_status_bits(&self) -> u32 {
        let powered = (4..=7).contains(&self.robot_mode);
        u32::from(powered) | (u32::from(self.runtime == Runtime::Playing) << 1)
    }

    fn value(&self, f: OutField) -> Value {
        let r = &self.regs;
        match f {
            OutField::Timestamp => Value::Double(self.timestamp),
            OutField::ActualQ | OutField::TargetQ => Value::Vector6d(self.q),
            OutField::ActualQd | OutField::TargetQd => Value::Vector6d(self.qd),
            OutField::Tcp => Value::Vector6d(self.tcp),
            OutField::RobotMode => Value::Int32(self.robot_mode),
            OutField::SafetyMode => Value::Int32(self.safety_mode),
            OutField::SafetyStatusBits => Value::Uint32(self.safety_status_bits()),
            OutField::RuntimeState => Value::Uint32(self.runtime.wire()),
            OutField::RobotStatusBits => Value::Uint32(self.robot_status_bits()),
            OutField::One => Value::Double(1.0),
            // 253 JOINT_RUNNING_MODE, 239 JOINT_IDLE_MODE, 236 JOINT_POWER_OFF_MODE.
            OutField::JointMode => Value::Vector6Int32(
                [match self.robot_mode {
                    ROBOT_MODE_RUNNING => 253,
                    4..=6 => 239,
                    _ => 236,
                }; 6],
            ),
            OutField::OutInt(i) => Value::Int32(r.int_out[i]),
            OutField::OutDouble(i) => Value::Double(r.dbl_out[i]),
            OutField::OutBit(i) => Value::Bool(r.bit_out[i]),
            OutField::InInt(i) => Value::Int32(r.int_in[i]),
            OutField::InDouble(i) => Value::Double(r.dbl_in[i]),
            OutField::InBit(i) => Value::Bool(r.bit_in[i]),
            OutField::Zero(t) => Value::zero(t),
        }
    }

    fn public(&self) -> UrEmulatorState {
        UrEmulatorState {
            tick: self.tick,
            timestamp: self.timestamp,
            q: self.q,
            qd: self.qd,
            tcp_pose: self.tcp,
            robot_mode: self.robot_mode,
            safety_mode: self.safety_mode,
            runtime_state: self.runtime.wire(),
            ack: self.regs.int_out[REG_ACK],
        }
    }
}

/// Which program is loaded.
#[derive(Clone, Debug, PartialEq, Eq)]
enum Program {
    /// `foramen_speedj` (the driver's [`foramen_drivers::ur::SCRIPT`]).
    Foramen,
    /// A single-line `speedj(…)` or `stopj(…)` sent as a program (sawUniversalRobot's way).
    Line,
    /// ur_rtde's `rtde_control` script (its register protocol, realtime `speedJ` and a few
    /// commands only: see [`UR_RTDE_COMMANDS`]).
    UrRtde,
}

/// The ur_rtde `rtde_control` commands (`input_int_register_0`) the emulator carries out:
/// 9 SPEEDJ (realtime: `input_double_register_0..5` held until the next command), 15
/// SPEED_STOP, 255 STOP_SCRIPT; others are never answered (the client times out).
pub const UR_RTDE_COMMANDS: [i32; 3] = [UR_RTDE_SPEEDJ, UR_RTDE_SPEED_STOP, UR_RTDE_STOP_SCRIPT];
const UR_RTDE_SPEEDJ: i32 = 9;
const UR_RTDE_SPEED_STOP: i32 = 15;
const UR_RTDE_STOP_SCRIPT: i32 = 255;
/// `output_int_register_0` of the ur_rtde script: ready for a command, done with one.
const UR_RTDE_READY: i32 = 1;
const UR_RTDE_DONE: i32 = 2;

/// The state of the `foramen_speedj` loop.
#[derive(Copy, Clone, Debug, Default, PartialEq)]
struct SpeedjLoop {
    last: i32,
    qd: [f64; 6],
    hold_ticks: u64,
    acc: f64,
}

/// `rtde_set_watchdog(register, min_hz, "stop")`.
#[derive(Copy, Clone, Debug, PartialEq)]
struct Watchdog {
    field: InField,
    min_hz: f64,
    last_write_tick: u64,
}

/// The controller: the one physics model and everything the programs and clients change.
struct State {
    /// The joints the emulator owns ([`UrEmulator::start`]); `None` when it is stepped around
    /// the caller's ([`UrEmulator::start_stepped`]).
    dev: Option<SimDevices>,
    tick: u64,
    robot_mode: i32,
    safety_mode: i32,
    runtime: Runtime,
    program: Option<Program>,
    speedj: SpeedjLoop,
    watchdog: Option<Watchdog>,
    regs: Registers,
    /// Input registers owned by an RTDE connection (name → connection id).
    input_owner: BTreeMap<String, u64>,
    stats: UrEmulatorStats,
}

impl State {
    fn can_run(&self) -> bool {
        self.robot_mode == ROBOT_MODE_RUNNING && matches!(self.safety_mode, SAFETY_MODE_NORMAL | SAFETY_MODE_REDUCED)
    }

    /// Starts (or restarts) a program from its beginning.
    fn start_program(&mut self, p: Program) -> bool {
        let ur_rtde = p == Program::UrRtde;
        self.program = Some(p);
        if !self.can_run() {
            self.runtime = Runtime::Stopped;
            self.stats.programs_refused += 1;
            return false;
        }
        self.runtime = Runtime::Playing;
        if ur_rtde {
            self.speedj = SpeedjLoop::default();
            self.watchdog = None;
            self.regs.int_out[0] = UR_RTDE_READY;
            self.stats.programs_started += 1;
            return true;
        }
        self.speedj = SpeedjLoop {
            last: self.regs.int_in[REG_COUNTER],
            acc: 2.0,
            ..SpeedjLoop::default()
        };
        self.regs.int_out[REG_ACK] = 0;
        self.watchdog = Some(Watchdog {
            field: InField::Int(REG_COUNTER),
            min_hz: WATCHDOG_HZ,
            last_write_tick: self.tick,
        });
        self.stats.programs_started += 1;
        true
    }

    /// Runs a single-line command as a program (it replaces the running one).
    fn start_line(&mut self, line: ScriptLine, period_ns: u64) {
        self.program = Some(Program::Line);
        self.watchdog = None;
        if !self.can_run() {
            self.runtime = Runtime::Stopped;
            self.stats.programs_refused += 1;
            return;
        }
        self.runtime = Runtime::Playing;
        let dt = period_ns as f64 * 1e-9;
        self.speedj = match line {
            ScriptLine::Speedj { qd, a, t } => SpeedjLoop {
                last: self.speedj.last,
                qd,
                hold_ticks: hold_ticks(t, dt).max(1),
                acc: a,
            },
            ScriptLine::Stopj { a } => SpeedjLoop {
                last: self.speedj.last,
                acc: a,
                ..SpeedjLoop::default()
            },
        };
        self.stats.programs_started += 1;
    }

    fn stop_program(&mut self) {
        self.runtime = Runtime::Stopped;
        self.watchdog = None;
        self.speedj.hold_ticks = 0;
    }

    /// One controller cycle of the emulator's own joints, on its own clock (`None` when it
    /// has none: a stepped emulator).
    fn step(&mut self, period_ns: u64) -> Option<Snapshot> {
        let mut dev = self.dev.take()?;
        let now = (self.tick + 1).saturating_mul(period_ns);
        let snap = self.step_with(period_ns, now, &mut dev);
        self.dev = Some(dev);
        Some(snap)
    }

    /// One controller cycle at `now` (ns) integrating `dev`'s joints: the watchdog, the
    /// program's cycle, the physics.
    fn step_with(&mut self, period_ns: u64, now: u64, dev: &mut SimDevices) -> Snapshot {
        self.tick += 1;
        self.stats.ticks += 1;
        let dt = period_ns as f64 * 1e-9;
        if self.runtime == Runtime::Playing {
            if let Some(w) = self.watchdog {
                let quiet_s = self.tick.saturating_sub(w.last_write_tick) as f64 * dt;
                if quiet_s > 1.0 / w.min_hz {
                    self.stop_program();
                    self.stats.watchdog_trips += 1;
                }
            }
            if !self.can_run() {
                self.runtime = Runtime::Paused;
            }
        }
        let mut qd = [0.0; 6];
        if self.runtime == Runtime::Playing && self.program == Some(Program::Line) {
            // `speedj(qd, a, t)` returns after t, and the one-line program ends: zero velocity.
            if self.speedj.hold_ticks > 0 {
                qd = self.speedj.qd;
                self.speedj.hold_ticks -= 1;
            } else {
                self.stop_program();
            }
        }
        if self.runtime == Runtime::Playing && self.program == Some(Program::UrRtde) {
            match self.regs.int_in[0] {
                UR_RTDE_SPEEDJ => {
                    let mut v = [0.0; 6];
                    v.copy_from_slice(&self.regs.dbl_in[0..6]);
                    if v.iter().all(|x| x.is_finite()) {
                        self.speedj.qd = v;
                        self.speedj.hold_ticks = 1;
                    }
                    self.regs.int_out[0] = UR_RTDE_READY;
                }
                UR_RTDE_SPEED_STOP => {
                    self.speedj.qd = [0.0; 6];
                    self.regs.int_out[0] = UR_RTDE_DONE;
                }
                UR_RTDE_STOP_SCRIPT => {
                    self.regs.int_out[0] = UR_RTDE_DONE;
                    self.stop_program();
                }
                0 if self.regs.int_out[0] == UR_RTDE_DONE => self.regs.int_out[0] = UR_RTDE_READY,
                _ => {}
            }
            // The script's speed thread runs speedj with the latest target until a stop.
            qd = self.speedj.qd;
        }
        if self.runtime == Runtime::Playing && self.program == Some(Program::Foramen) {
            let cnt = self.regs.int_in[REG_COUNTER];
            if cnt != self.speedj.last {
                self.speedj.last = cnt;
                match self.regs.int_in[REG_COMMAND] {
                    CMD_SPEEDJ => {
                        let mut v = [0.0; 6];
                        v.copy_from_slice(&self.regs.dbl_in[REG_QD..REG_QD + 6]);
                        self.speedj.qd = v;
                        self.speedj.hold_ticks = hold_ticks(self.regs.dbl_in[REG_HOLD], dt);
                        self.speedj.acc = self.regs.dbl_in[REG_ACCEL];
                    }
                    CMD_STOP => self.speedj.hold_ticks = 0,
                    _ => {}
                }
                self.regs.int_out[REG_ACK] = cnt;
            }
            if self.speedj.hold_ticks > 0 {
                if self.speedj.qd.iter().all(|v| v.is_finite()) {
                    qd = self.speedj.qd;
                    self.speedj.hold_ticks -= 1;
                } else {
                    // URScript raises on a non-finite speed: the program stops.
                    self.stop_program();
                }
            }
        }
        let _ = Robot::command_joint_velocity(dev, now, &qd, period_ns);
        let rs = dev.tick(now);
        let flange = dev.true_flange_pose();
        let t = flange.translation() * 1e-3;
        let r = flange.rotation().scaled_axis();
        Snapshot {
            tick: self.tick,
            timestamp: now as f64 * 1e-9,
            q: rs.q,
            qd: rs.qd,
            tcp: [t.x, t.y, t.z, r.x, r.y, r.z],
            robot_mode: self.robot_mode,
            safety_mode: self.safety_mode,
            runtime: self.runtime,
            regs: self.regs,
        }
    }
}

/// The cycles a `speedj` hold time (s) lasts: the script runs `speedj` while `hold > 0` and
/// takes `dt` off per cycle.
fn hold_ticks(hold_s: f64, dt: f64) -> u64 {
    if !(hold_s.is_finite() && hold_s > 0.0) {
        return 0;
    }
    let n = (hold_s / dt - 1e-9).ceil();
    if n >= 1e12 {
        1_000_000_000_000
    } else {
        n.max(1.0) as u64
    }
}

#[derive(Debug, Default)]
struct Faults {
    delay: Duration,
    corrupt_next: bool,
}

/// The published snapshots, newest last.
struct Published {
    ring: VecDeque<Snapshot>,
}

struct Shared {
    state: Mutex<State>,
    published: Mutex<Published>,
    ticked: Condvar,
    /// Notified when an RTDE input package has been applied to the registers.
    applied: Condvar,
    faults: Mutex<Faults>,
    conns: Mutex<BTreeMap<u64, TcpStream>>,
    next_conn: AtomicU64,
    stop: AtomicBool,
    period_ns: u64,
    version: [u32; 4],
    max_hz: f64,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(PoisonError::into_inner)
}

impl Shared {
    fn stopping(&self) -> bool {
        self.stop.load(Ordering::Relaxed)
    }

    fn register_conn(&self, s: &TcpStream) -> u64 {
        let id = self.next_conn.fetch_add(1, Ordering::Relaxed);
        if let Ok(c) = s.try_clone() {
            lock(&self.conns).insert(id, c);
        }
        id
    }

    fn unregister_conn(&self, id: u64) {
        if let Some(s) = lock(&self.conns).remove(&id) {
            let _ = s.shutdown(Shutdown::Both);
        }
    }

    fn latest(&self) -> Option<Snapshot> {
        lock(&self.published).ring.back().copied()
    }
}

/// A running UR controller emulator (see the module docs). Dropping it stops every thread and
/// closes every connection.
pub struct UrEmulator {
    shared: Arc<Shared>,
    rtde: SocketAddr,
    dashboard: SocketAddr,
    secondary: SocketAddr,
    realtime: SocketAddr,
    threads: Vec<JoinHandle<()>>,
}

impl std::fmt::Debug for UrEmulator {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UrEmulator")
            .field("rtde", &self.rtde)
            .field("dashboard", &self.dashboard)
            .field("secondary", &self.secondary)
            .field("realtime", &self.realtime)
            .finish_non_exhaustive()
    }
}

fn bind(port: &'static str, addr: SocketAddr) -> Result<(TcpListener, SocketAddr), UrEmulatorError> {
    let l = TcpListener::bind(addr).map_err(|source| UrEmulatorError::Bind { port, addr, source })?;
    let local = l
        .local_addr()
        .map_err(|source| UrEmulatorError::Bind { port, addr, source })?;
    l.set_nonblocking(true)
        .map_err(|source| UrEmulatorError::Bind { port, addr, source })?;
    Ok((l, local))
}

#[derive(Copy, Clone)]
enum Service {
    Rtde,
    Dashboard,
    Script,
}

impl UrEmulator {
    /// Starts the emulator around `dev` (its joints, kinematics and period), powered on with the
    /// brakes released (robot mode RUNNING, safety NORMAL), no program running.
    ///
    /// # Errors
    /// A port that cannot be bound, or a thread that cannot be started.
    pub fn start(dev: SimDevices, config: &UrEmulatorConfig) -> Result<Self, UrEmulatorError> {
        let period_ns = Robot::period_ns(&dev).max(1);
        Self::launch(Some(dev), period_ns, config)
    }

    /// Starts the emulator with no joints and no clock of its own: each controller cycle is
    /// one [`UrEmulator::step`] by the caller, which integrates the caller's devices (the
    /// simulated OR's, so that the procedure over the wire has one physics model and stays
    /// deterministic). Powered on, brakes released, no program running; nothing is published
    /// before the first step.
    ///
    /// # Errors
    /// As [`UrEmulator::start`].
    pub fn start_stepped(period_ns: u64, config: &UrEmulatorConfig) -> Result<Self, UrEmulatorError> {
        Self::launch(None, period_ns.max(1), config)
    }

    fn launch(dev: Option<SimDevices>, period_ns: u64, config: &UrEmulatorConfig) -> Result<Self, UrEmulatorError> {
        let owned = dev.is_some();
        let e_series = period_ns <= 2_000_000;
        let version = config.version.unwrap_or(if e_series {
            [5, 12, 0, 1_101_534]
        } else {
            [3, 15, 7, 106_331]
        });
        let max_hz = if version[0] > 3 { 500.0 } else { 125.0 };
        let (l_rtde, rtde) = bind("RTDE", config.rtde)?;
        let (l_dash, dashboard) = bind("Dashboard", config.dashboard)?;
        let (l_sec, secondary) = bind("secondary", config.secondary)?;
        let (l_rt, realtime) = bind("realtime", config.realtime)?;
        let mut state = State {
            dev,
            tick: 0,
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SAFETY_MODE_NORMAL,
            runtime: Runtime::Stopped,
            program: None,
            speedj: SpeedjLoop::default(),
            watchdog: None,
            regs: Registers::default(),
            input_owner: BTreeMap::new(),
            stats: UrEmulatorStats::default(),
        };
        // Tick 0: the state before the first cycle (no motion: nothing is commanded).
        let first = state.step(period_ns);
        let shared = Arc::new(Shared {
            state: Mutex::new(state),
            published: Mutex::new(Published {
                ring: first.into_iter().collect(),
            }),
            ticked: Condvar::new(),
            applied: Condvar::new(),
            faults: Mutex::new(Faults::default()),
            conns: Mutex::new(BTreeMap::new()),
            next_conn: AtomicU64::new(1),
            stop: AtomicBool::new(false),
            period_ns,
            version,
            max_hz,
        });
        let mut emu = Self {
            shared: Arc::clone(&shared),
            rtde,
            dashboard,
            secondary,
            realtime,
            threads: Vec::new(),
        };
        let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
            thread::Builder::new()
                .name(name.to_string())
                .spawn(f)
                .map_err(|source| UrEmulatorError::Setup {
                    what: "starting a thread",
                    source,
                })
        };
        if owned {
            let s = Arc::clone(&shared);
            emu.threads.push(spawn("ur-physics", Box::new(move || physics(&s)))?);
        }
        for (name, l, service) in [
            ("ur-rtde-accept", l_rtde, Service::Rtde),
            ("ur-dashboard-accept", l_dash, Service::Dashboard),
            ("ur-secondary-accept", l_sec, Service::Script),
            ("ur-realtime-accept", l_rt, Service::Script),
        ] {
            let s = Arc::clone(&shared);
            emu.threads
                .push(spawn(name, Box::new(move || accept(&s, &l, service)))?);
        }
        Ok(emu)
    }

    /// The RTDE address.
    #[must_use]
    pub fn rtde_addr(&self) -> SocketAddr {
        self.rtde
    }

    /// The Dashboard Server address.
    #[must_use]
    pub fn dashboard_addr(&self) -> SocketAddr {
        self.dashboard
    }

    /// The secondary interface address (URScript).
    #[must_use]
    pub fn secondary_addr(&self) -> SocketAddr {
        self.secondary
    }

    /// The realtime interface address (URScript).
    #[must_use]
    pub fn realtime_addr(&self) -> SocketAddr {
        self.realtime
    }

    /// The controller cycle (ns).
    #[must_use]
    pub fn period_ns(&self) -> u64 {
        self.shared.period_ns
    }

    /// The controller version it reports.
    #[must_use]
    pub fn version(&self) -> [u32; 4] {
        self.shared.version
    }

    /// The state the last tick published.
    #[must_use]
    pub fn state(&self) -> UrEmulatorState {
        self.shared.latest().map(|s| s.public()).unwrap_or(UrEmulatorState {
            tick: 0,
            timestamp: 0.0,
            q: [0.0; 6],
            qd: [0.0; 6],
            tcp_pose: [0.0; 6],
            robot_mode: ROBOT_MODE_RUNNING,
            safety_mode: SAFETY_MODE_NORMAL,
            runtime_state: RUNTIME_STOPPED,
            ack: 0,
        })
    }

    /// The counters.
    #[must_use]
    pub fn stats(&self) -> UrEmulatorStats {
        lock(&self.shared.state).stats
    }

    /// One controller cycle of a stepped emulator ([`UrEmulator::start_stepped`]) at `now`
    /// (ns, the caller's clock; the state's `timestamp` is `now` in seconds), integrating
    /// `plant`'s joints, published to every RTDE connection like a tick of the physics thread.
    ///
    /// With `applied: Some(n)` it first waits, up to `timeout`, until `n` RTDE input packages
    /// have been applied since the emulator started ([`UrEmulatorStats::inputs_applied`]: the
    /// host counts what it wrote), so that the cycle takes exactly what the host wrote before
    /// it, as a real controller does when the host keeps to its cycle; `None`: no host to wait
    /// for (the robot runs on without one).
    ///
    /// # Errors
    /// [`StepError::NotStepped`] for an emulator with a physics thread;
    /// [`StepError::InputsNotApplied`] when the writes did not arrive in time.
    pub fn step(
        &self,
        now: u64,
        plant: &mut SimDevices,
        applied: Option<u64>,
        timeout: Duration,
    ) -> Result<u64, StepError> {
        let deadline = Instant::now() + timeout;
        let snap = {
            let mut st = lock(&self.shared.state);
            if st.dev.is_some() {
                return Err(StepError::NotStepped);
            }
            while let Some(expected) = applied
                && st.stats.inputs_applied < expected
            {
                let left = deadline.saturating_duration_since(Instant::now());
                if left.is_zero() || self.shared.stopping() {
                    return Err(StepError::InputsNotApplied {
                        expected,
                        applied: st.stats.inputs_applied,
                        waited: timeout,
                    });
                }
                st = self
                    .shared
                    .applied
                    .wait_timeout(st, left.min(POLL))
                    .unwrap_or_else(PoisonError::into_inner)
                    .0;
            }
            st.step_with(self.shared.period_ns, now, plant)
        };
        let tick = snap.tick;
        {
            let mut p = lock(&self.shared.published);
            if p.ring.len() >= RING {
                p.ring.pop_front();
            }
            p.ring.push_back(snap);
        }
        self.shared.ticked.notify_all();
        Ok(tick)
    }

    /// Whether a program is playing (the uploaded `foramen_speedj` program, once the script
    /// port has taken it).
    #[must_use]
    pub fn program_playing(&self) -> bool {
        lock(&self.shared.state).runtime == Runtime::Playing
    }

    /// Fault: closes every open connection (RTDE, Dashboard, script) now; new ones are accepted.
    pub fn drop_connections(&self) {
        let conns = lock(&self.shared.conns);
        for s in conns.values() {
            let _ = s.shutdown(Shutdown::Both);
        }
        // The dropped connections' input registers are free for the next client at once.
        lock(&self.shared.state)
            .input_owner
            .retain(|_, owner| !conns.contains_key(owner));
    }

    /// Fault: every RTDE data package from now on is sent `delay` after its tick (zero: on time).
    pub fn set_delay(&self, delay: Duration) {
        lock(&self.shared.faults).delay = delay;
    }

    /// Fault: the next RTDE data package goes out with a corrupt type byte (RTDE has no frame
    /// marker, so the client's stream cannot recover: it must report a protocol error).
    pub fn corrupt_next_package(&self) {
        lock(&self.shared.faults).corrupt_next = true;
    }

    /// Fault: a protective stop (safety mode PROTECTIVE_STOP, the program paused, the joints
    /// stopped); the Dashboard's `unlock protective stop` clears it and `play` resumes.
    pub fn protective_stop(&self) {
        let mut s = lock(&self.shared.state);
        s.safety_mode = SAFETY_MODE_PROTECTIVE_STOP;
        s.speedj.hold_ticks = 0;
        if s.runtime == Runtime::Playing {
            s.runtime = Runtime::Paused;
        }
    }
}

impl Drop for UrEmulator {
    fn drop(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        self.drop_connections();
        self.shared.ticked.notify_all();
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

/// The physics thread: one tick per period, published to every connection.
fn physics(shared: &Shared) {
    let period = Duration::from_nanos(shared.period_ns);
    let mut next = Instant::now() + period;
    while !shared.stopping() {
        let now = Instant::now();
        if next > now {
            thread::sleep(next - now);
        }
        let snap = {
            let mut st = lock(&shared.state);
            let Some(snap) = st.step(shared.period_ns) else { return };
            let late = Instant::now().saturating_duration_since(next);
            if late > period {
                st.stats.overruns += 1;
                next = Instant::now();
            }
            snap
        };
        next += period;
        {
            let mut p = lock(&shared.published);
            if p.ring.len() >= RING {
                p.ring.pop_front();
            }
            p.ring.push_back(snap);
        }
        shared.ticked.notify_all();
    }
}

fn accept(shared: &Arc<Shared>, l: &TcpListener, service: Service) {
    let mut workers: Vec<JoinHandle<()>> = Vec::new();
    while !shared.stopping() {
        match l.accept() {
            Ok((s, _)) => {
                if s.set_nonblocking(false).is_err() || s.set_nodelay(true).is_err() {
                    continue;
                }
                let sh = Arc::clone(shared);
                let h = thread::Builder::new()
                    .name("ur-conn".into())
                    .spawn(move || match service {
                        Service::Rtde => rtde_conn(&sh, s),
                        Service::Dashboard => dashboard_conn(&sh, s),
                        Service::Script => script_conn(&sh, s),
                    });
                if let Ok(h) = h {
                    workers.push(h);
                }
                workers.retain(|h| !h.is_finished());
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => thread::sleep(Duration::from_millis(2)),
            Err(_) => thread::sleep(Duration::from_millis(2)),
        }
    }
    for h in workers {
        let _ = h.join();
    }
}

// ---------------------------------------------------------------------------------------------
// RTDE

struct OutRecipe {
    id: u8,
    fields: Vec<OutField>,
    types: Vec<FieldType>,
    decimation: u64,
}

struct InRecipe {
    fields: Vec<InField>,
    types: Vec<FieldType>,
}

/// One RTDE connection's session (shared by its reader and writer threads).
struct RtdeSession {
    id: u64,
    protocol: u16,
    out: Option<OutRecipe>,
    inputs: Vec<InRecipe>,
    started: bool,
    stream: TcpStream,
    closed: bool,
}

impl RtdeSession {
    fn send(&mut self, m: &ControllerMessage) {
        let mut buf = Vec::new();
        if m.encode(&mut buf).is_err() || self.stream.write_all(&buf).is_err() {
            self.closed = true;
        }
    }

    fn text(&mut self, level: u8, message: String) {
        self.send(&ControllerMessage::TextMessage(TextMessage {
            level,
            message,
            source: "RTDE".into(),
        }));
    }
}

fn rtde_conn(shared: &Arc<Shared>, stream: TcpStream) {
    let id = shared.register_conn(&stream);
    lock(&shared.state).stats.rtde_connections += 1;
    let (Ok(reader), Ok(writer)) = (stream.try_clone(), stream.try_clone()) else {
        shared.unregister_conn(id);
        return;
    };
    let session = Arc::new(Mutex::new(RtdeSession {
        id,
        protocol: 1,
        out: None,
        inputs: Vec::new(),
        started: false,
        stream: writer,
        closed: false,
    }));
    let w = {
        let shared = Arc::clone(shared);
        let session = Arc::clone(&session);
        thread::Builder::new()
            .name("ur-rtde-writer".into())
            .spawn(move || rtde_writer(&shared, &session))
    };
    rtde_reader(shared, &session, reader);
    lock(&session).closed = true;
    // The inputs are free as soon as the connection is gone (a client may reconnect at once).
    lock(&shared.state).input_owner.retain(|_, owner| *owner != id);
    shared.ticked.notify_all();
    if let Ok(w) = w {
        let _ = w.join();
    }
    shared.unregister_conn(id);
}

fn rtde_reader(shared: &Shared, session: &Mutex<RtdeSession>, mut stream: TcpStream) {
    if stream.set_read_timeout(Some(POLL)).is_err() {
        return;
    }
    let mut dec = Decoder::new();
    let mut chunk = [0u8; 4096];
    while !shared.stopping() && !lock(session).closed {
        match stream.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => dec.feed(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) =>
            {
                continue;
            }
            Err(_) => return,
        }
        loop {
            match dec.next_frame() {
                Ok(Some(raw)) => {
                    let protocol = lock(session).protocol;
                    match ClientMessage::parse(&raw, protocol) {
                        Ok(m) => handle_client(shared, session, m),
                        Err(e) => {
                            lock(&shared.state).stats.client_errors += 1;
                            lock(session).text(1, format!("{e}"));
                        }
                    }
                }
                Ok(None) => break,
                Err(e) => {
                    // A corrupt header: RTDE cannot resynchronise, the controller drops the client.
                    lock(&shared.state).stats.client_errors += 1;
                    lock(session).text(1, format!("{e}; closing the connection"));
                    return;
                }
            }
        }
    }
}

fn handle_client(shared: &Shared, session: &Mutex<RtdeSession>, m: ClientMessage) {
    match m {
        ClientMessage::RequestProtocolVersion(v) => {
            let mut s = lock(session);
            let accepted = matches!(v, 1 | 2) && !s.started;
            if accepted {
                s.protocol = v;
            }
            s.send(&ControllerMessage::ProtocolVersion { accepted });
        }
        ClientMessage::GetUrcontrolVersion => {
            let [major, minor, bugfix, build] = shared.version;
            lock(session).send(&ControllerMessage::UrcontrolVersion {
                major,
                minor,
                bugfix,
                build,
            });
        }
        ClientMessage::SetupOutputs { frequency, names } => {
            let resolved: Vec<Option<(OutField, FieldType)>> = names.iter().map(|n| resolve_output(n)).collect();
            let fields: Vec<RecipeField> = resolved
                .iter()
                .map(|r| r.map_or(RecipeField::NotFound, |(_, t)| RecipeField::Type(t)))
                .collect();
            let mut s = lock(session);
            if s.started {
                s.text(1, "output recipe set up while streaming: pause first".into());
                s.send(&ControllerMessage::OutputSetup { recipe: 0, fields });
                return;
            }
            let ok = !names.is_empty() && resolved.iter().all(Option::is_some);
            let hz = frequency
                .filter(|f| f.is_finite() && *f > 0.0)
                .unwrap_or(shared.max_hz)
                .min(shared.max_hz);
            let decimation = (shared.max_hz / hz).round().max(1.0) as u64;
            let recipe = if ok { 1 } else { 0 };
            s.out = ok.then(|| OutRecipe {
                id: recipe,
                fields: resolved.iter().flatten().map(|(f, _)| *f).collect(),
                types: resolved.iter().flatten().map(|(_, t)| *t).collect(),
                decimation,
            });
            s.send(&ControllerMessage::OutputSetup { recipe, fields });
        }
        ClientMessage::SetupInputs { names } => {
            let mut s = lock(session);
            let id = s.id;
            let mut st = lock(&shared.state);
            let resolved: Vec<Option<(InField, FieldType)>> = names.iter().map(|n| resolve_input(n)).collect();
            let fields: Vec<RecipeField> = names
                .iter()
                .zip(&resolved)
                .map(|(n, r)| match r {
                    None => RecipeField::NotFound,
                    Some(_) if st.input_owner.get(n).is_some_and(|o| *o != id) => RecipeField::InUse,
                    Some((_, t)) => RecipeField::Type(*t),
                })
                .collect();
            let ok = !names.is_empty()
                && fields.iter().all(|f| matches!(f, RecipeField::Type(_)))
                && s.inputs.len() < usize::from(u8::MAX);
            if !ok {
                drop(st);
                s.send(&ControllerMessage::InputSetup { recipe: 0, fields });
                return;
            }
            for n in &names {
                st.input_owner.insert(n.clone(), id);
            }
            drop(st);
            s.inputs.push(InRecipe {
                fields: resolved.iter().flatten().map(|(f, _)| *f).collect(),
                types: resolved.iter().flatten().map(|(_, t)| *t).collect(),
            });
            let recipe = u8::try_from(s.inputs.len()).unwrap_or(u8::MAX);
            s.send(&ControllerMessage::InputSetup { recipe, fields });
        }
        ClientMessage::Start => {
            let mut s = lock(session);
            let accepted = s.out.is_some() || !s.inputs.is_empty();
            s.started = s.started || accepted;
            s.send(&ControllerMessage::Start { accepted });
        }
        ClientMessage::Pause => {
            let mut s = lock(session);
            s.started = false;
            s.send(&ControllerMessage::Pause { accepted: true });
        }
        ClientMessage::DataPackage { recipe, data } => {
            let s = lock(session);
            let Some(r) = usize::from(recipe).checked_sub(1).and_then(|i| s.inputs.get(i)) else {
                drop(s);
                lock(&shared.state).stats.client_errors += 1;
                lock(session).text(
                    1,
                    format!("data package for input recipe {recipe}, which is not set up"),
                );
                return;
            };
            match decode_values(recipe, &r.types, &data) {
                Ok(values) => {
                    let mut st = lock(&shared.state);
                    let tick = st.tick;
                    for (f, v) in r.fields.iter().zip(values) {
                        match (f, v) {
                            (InField::Int(i), Value::Int32(x)) => st.regs.int_in[*i] = x,
                            (InField::Double(i), Value::Double(x)) => st.regs.dbl_in[*i] = x,
                            (InField::Bit(i), Value::Bool(x)) => st.regs.bit_in[*i] = x,
                            _ => {}
                        }
                        if let Some(w) = st.watchdog.as_mut()
                            && w.field == *f
                        {
                            w.last_write_tick = tick;
                        }
                    }
                    st.stats.inputs_applied += 1;
                    drop(st);
                    shared.applied.notify_all();
                }
                Err(e) => {
                    drop(s);
                    lock(&shared.state).stats.client_errors += 1;
                    lock(session).text(1, format!("{e}"));
                }
            }
        }
        ClientMessage::TextMessage(_) => {}
    }
}

/// Packs one snapshot in the recipe's order (`None` if the recipe's types do not match, which
/// cannot happen for a resolved recipe).
fn pack(snap: &Snapshot, r: &OutRecipe) -> Option<Vec<u8>> {
    let values: Vec<Value> = r.fields.iter().map(|f| snap.value(*f)).collect();
    let mut data = Vec::with_capacity(256);
    encode_values(r.id, &r.types, &values, &mut data).ok()?;
    let mut out = Vec::with_capacity(data.len() + 4);
    ControllerMessage::DataPackage { recipe: r.id, data }
        .encode(&mut out)
        .ok()?;
    Some(out)
}

fn rtde_writer(shared: &Shared, session: &Mutex<RtdeSession>) {
    let mut last_tick = shared.latest().map_or(0, |s| s.tick);
    let mut queue: VecDeque<(Instant, Vec<u8>)> = VecDeque::new();
    loop {
        if shared.stopping() || lock(session).closed {
            return;
        }
        // Wait for a new tick, or for the next delayed package to fall due.
        let wait = queue
            .front()
            .map_or(POLL, |(due, _)| due.saturating_duration_since(Instant::now()).min(POLL));
        let fresh: Vec<Snapshot> = {
            let p = lock(&shared.published);
            let p = if p.ring.back().is_some_and(|s| s.tick > last_tick) || wait.is_zero() {
                p
            } else {
                shared
                    .ticked
                    .wait_timeout(p, wait)
                    .unwrap_or_else(PoisonError::into_inner)
                    .0
            };
            p.ring.iter().filter(|s| s.tick > last_tick).copied().collect()
        };
        if let Some(s) = fresh.last() {
            last_tick = s.tick;
        }
        if !fresh.is_empty() {
            let s = lock(session);
            if let (true, Some(r)) = (s.started, s.out.as_ref()) {
                let mut faults = lock(&shared.faults);
                for snap in fresh.iter().filter(|x| x.tick % r.decimation == 0) {
                    if let Some(mut bytes) = pack(snap, r) {
                        if faults.corrupt_next {
                            faults.corrupt_next = false;
                            if let Some(kind) = bytes.get_mut(2) {
                                *kind = 0;
                            }
                        }
                        queue.push_back((Instant::now() + faults.delay, bytes));
                    }
                }
            }
        }
        let now = Instant::now();
        while queue.front().is_some_and(|(due, _)| *due <= now) {
            let Some((_, bytes)) = queue.pop_front() else { break };
            let mut s = lock(session);
            if s.stream.write_all(&bytes).is_err() {
                s.closed = true;
                let _ = s.stream.shutdown(Shutdown::Both);
                return;
            }
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Dashboard

/// A Dashboard Server request, parsed from one line (case-insensitive, surrounding spaces
/// ignored).
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum DashboardCommand {
    /// `power on`.
    PowerOn,
    /// `power off`.
    PowerOff,
    /// `brake release`.
    BrakeRelease,
    /// `play`.
    Play,
    /// `stop`.
    Stop,
    /// `pause`.
    Pause,
    /// `unlock protective stop`.
    UnlockProtectiveStop,
    /// `close safety popup`.
    CloseSafetyPopup,
    /// `robotmode`.
    RobotMode,
    /// `safetymode`.
    SafetyMode,
    /// `safetystatus`.
    SafetyStatus,
    /// `programstate`.
    ProgramState,
    /// `running`.
    Running,
    /// `get loaded program`.
    LoadedProgram,
    /// `polyscopeversion`.
    PolyscopeVersion,
    /// `version`.
    Version,
    /// `get serial number`.
    SerialNumber,
    /// `get robot model`.
    RobotModel,
    /// `is in remote control`.
    IsInRemoteControl,
    /// `quit`.
    Quit,
    /// `shutdown`.
    Shutdown,
    /// Anything else (the line).
    Unknown(String),
}

impl DashboardCommand {
    /// Parses one request line (without its line break).
    #[must_use]
    pub fn parse(line: &str) -> Self {
        let l = line.trim().to_ascii_lowercase();
        let words: Vec<&str> = l.split_whitespace().collect();
        match words.as_slice() {
            ["power", "on"] => Self::PowerOn,
            ["power", "off"] => Self::PowerOff,
            ["brake", "release"] => Self::BrakeRelease,
            ["play"] => Self::Play,
            ["stop"] => Self::Stop,
            ["pause"] => Self::Pause,
            ["unlock", "protective", "stop"] => Self::UnlockProtectiveStop,
            ["close", "safety", "popup"] => Self::CloseSafetyPopup,
            ["robotmode"] => Self::RobotMode,
            ["safetymode"] => Self::SafetyMode,
            ["safetystatus"] => Self::SafetyStatus,
            ["programstate"] => Self::ProgramState,
            ["running"] => Self::Running,
            ["get", "loaded", "program"] => Self::LoadedProgram,
            ["polyscopeversion"] => Self::PolyscopeVersion,
            ["version"] => Self::Version,
            ["get", "serial", "number"] => Self::SerialNumber,
            ["get", "robot", "model"] => Self::RobotModel,
            ["is", "in", "remote", "control"] => Self::IsInRemoteControl,
            ["quit"] => Self::Quit,
            ["shutdown"] => Self::Shutdown,
            _ => Self::Unknown(line.trim().to_string()),
        }
    }
}

/// The program's name as the Dashboard shows it.
fn program_name(p: Option<&Program>) -> &'static str {
    match p {
        Some(Program::Foramen) => "foramen_speedj",
        Some(Program::Line) => "<single line>",
        Some(Program::UrRtde) => "rtde_control",
        None => "<unnamed>",
    }
}

/// Carries out one Dashboard request and returns the reply line.
fn dashboard_reply(shared: &Shared, cmd: &DashboardCommand) -> String {
    let [major, minor, bugfix, build] = shared.version;
    let mut st = lock(&shared.state);
    let failed = |what: &str| format!("Failed to execute: {what}");
    match cmd {
        DashboardCommand::PowerOn => {
            if st.robot_mode < ROBOT_MODE_IDLE {
                st.robot_mode = ROBOT_MODE_IDLE;
            }
            "Powering on".into()
        }
        DashboardCommand::PowerOff => {
            st.robot_mode = ROBOT_MODE_POWER_OFF;
            st.stop_program();
            "Powering off".into()
        }
        DashboardCommand::BrakeRelease => {
            st.robot_mode = ROBOT_MODE_RUNNING;
            "Brake releasing".into()
        }
        DashboardCommand::Play => match (st.program.clone(), st.runtime) {
            (Some(_), Runtime::Paused) if st.can_run() => {
                st.runtime = Runtime::Playing;
                let tick = st.tick;
                if let Some(w) = st.watchdog.as_mut() {
                    w.last_write_tick = tick;
                }
                "Starting program".into()
            }
            (Some(Program::Foramen), Runtime::Stopped) if st.can_run() => {
                st.start_program(Program::Foramen);
                "Starting program".into()
            }
            _ => failed("play"),
        },
        DashboardCommand::Stop => {
            if st.runtime == Runtime::Stopped {
                failed("stop")
            } else {
                st.stop_program();
                "Stopped".into()
            }
        }
        DashboardCommand::Pause => {
            if st.runtime == Runtime::Playing {
                st.runtime = Runtime::Paused;
                "Pausing program".into()
            } else {
                failed("pause")
            }
        }
        DashboardCommand::UnlockProtectiveStop => {
            if st.safety_mode == SAFETY_MODE_PROTECTIVE_STOP {
                st.safety_mode = SAFETY_MODE_NORMAL;
                "Protective stop releasing".into()
            } else {
                failed("unlock protective stop")
            }
        }
        DashboardCommand::CloseSafetyPopup => "closing safety popup".into(),
        DashboardCommand::RobotMode => format!("Robotmode: {}", robot_mode_name(st.robot_mode).unwrap_or("UNKNOWN")),
        DashboardCommand::SafetyMode => {
            format!(
                "Safetymode: {}",
                safety_mode_name(st.safety_mode).unwrap_or("UNDEFINED_SAFETY_MODE")
            )
        }
        DashboardCommand::SafetyStatus => {
            format!(
                "Safetystatus: {}",
                safety_mode_name(st.safety_mode).unwrap_or("UNDEFINED_SAFETY_MODE")
            )
        }
        DashboardCommand::ProgramState => format!("{} {}", st.runtime.name(), program_name(st.program.as_ref())),
        DashboardCommand::Running => format!("Program running: {}", st.runtime == Runtime::Playing),
        DashboardCommand::LoadedProgram => match st.program {
            Some(ref p) => format!("Loaded program: {}", program_name(Some(p))),
            None => "No program loaded".into(),
        },
        DashboardCommand::PolyscopeVersion => format!("URSoftware {major}.{minor}.{bugfix}.{build} (Jun 02 2022)"),
        DashboardCommand::Version => format!("{major}.{minor}.{bugfix}.{build}"),
        DashboardCommand::SerialNumber => "20205500001".into(),
        DashboardCommand::RobotModel => "UR10".into(),
        DashboardCommand::IsInRemoteControl => "true".into(),
        DashboardCommand::Quit => "Disconnected".into(),
        DashboardCommand::Shutdown => "Shutting down".into(),
        DashboardCommand::Unknown(line) => format!("could not understand: '{line}'"),
    }
}

fn dashboard_conn(shared: &Arc<Shared>, mut stream: TcpStream) {
    let id = shared.register_conn(&stream);
    let _ = serve_dashboard(shared, &mut stream);
    shared.unregister_conn(id);
}

fn serve_dashboard(shared: &Shared, stream: &mut TcpStream) -> io::Result<()> {
    stream.set_read_timeout(Some(POLL))?;
    stream.write_all(b"Connected: Universal Robots Dashboard Server\n")?;
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 512];
    while !shared.stopping() {
        while let Some(i) = buf.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = buf.drain(..=i).collect();
            let line = String::from_utf8_lossy(&line);
            let cmd = DashboardCommand::parse(line.trim_end_matches(['\n', '\r']));
            let mut reply = dashboard_reply(shared, &cmd);
            reply.push('\n');
            stream.write_all(reply.as_bytes())?;
            if cmd == DashboardCommand::Quit {
                return Ok(());
            }
        }
        if buf.len() > MAX_LINE {
            stream.write_all(b"could not understand: line too long\n")?;
            return Ok(());
        }
        match stream.read(&mut chunk) {
            Ok(0) => return Ok(()),
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Script ports

/// A single-line URScript command the script ports run as a one-line program.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum ScriptLine {
    /// `speedj([qd0, …, qd5], a, t)`: joint speeds (rad/s) for `t` s (one cycle if 0).
    Speedj {
        /// Joint speeds (rad/s).
        qd: [f64; 6],
        /// Acceleration (rad/s², not modelled).
        a: f64,
        /// Time before it returns (s).
        t: f64,
    },
    /// `stopj(a)`: stop.
    Stopj {
        /// Deceleration (rad/s², not modelled).
        a: f64,
    },
}

/// Parses a top-level `speedj([..6 numbers..], a[, t])` or `stopj(a)` line (finite numbers
/// only), `None` for anything else.
#[must_use]
pub fn parse_script_line(line: &str) -> Option<ScriptLine> {
    let l: String = line.chars().filter(|c| !c.is_whitespace()).collect();
    let nums = |s: &str| -> Option<Vec<f64>> {
        s.split(',')
            .map(|x| x.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect()
    };
    if let Some(args) = l.strip_prefix("speedj([").and_then(|r| r.strip_suffix(')')) {
        let (v, rest) = args.split_once(']')?;
        let qd: [f64; 6] = nums(v)?.try_into().ok()?;
        let rest = nums(rest.strip_prefix(',')?)?;
        let (a, t) = match rest.as_slice() {
            [a] => (*a, 0.0),
            [a, t] => (*a, *t),
            _ => return None,
        };
        return Some(ScriptLine::Speedj { qd, a, t });
    }
    let a = l.strip_prefix("stopj(")?.strip_suffix(')')?;
    match nums(a)?.as_slice() {
        [a] => Some(ScriptLine::Stopj { a: *a }),
        _ => None,
    }
}

/// What a script buffer holds so far.
#[derive(Clone, Debug, PartialEq)]
pub enum ScriptScan {
    /// No complete program yet; the first `discard` bytes (whole lines before any `def`) can be
    /// dropped.
    Incomplete {
        /// Bytes that belong to no program.
        discard: usize,
    },
    /// A complete top-level single-line command (before any `def`).
    Line {
        /// The command.
        command: ScriptLine,
        /// Bytes up to and including its line.
        consumed: usize,
    },
    /// A complete top-level program: `def name():` … a top-level `end` line.
    Program {
        /// The program's name.
        name: String,
        /// Whether it is ours (the text before its end holds [`SCRIPT_MARKER`]).
        foramen: bool,
        /// Bytes up to and including its `end` line.
        consumed: usize,
    },
}

/// Looks for a complete URScript program in `text` (a top-level `def name():` line and the
/// first later line that is exactly `end` at column 0: the convention every generated program,
/// ours and ur_rtde's, follows).
#[must_use]
pub fn scan_script(text: &str) -> ScriptScan {
    let mut at = 0;
    let mut def: Option<(usize, String)> = None;
    let mut discard = 0;
    for line in text.split_inclusive('\n') {
        let start = at;
        at += line.len();
        let complete = line.ends_with('\n');
        let body = line.trim_end_matches(['\n', '\r']);
        match &def {
            None => {
                if let Some(rest) = body.strip_prefix("def ") {
                    let name = rest.split('(').next().unwrap_or("").trim().to_string();
                    def = Some((start, name));
                } else if complete {
                    if let Some(command) = parse_script_line(body) {
                        return ScriptScan::Line { command, consumed: at };
                    }
                    discard = at;
                }
            }
            Some((_, name)) => {
                if body.trim_end() == "end" {
                    return ScriptScan::Program {
                        name: name.clone(),
                        foramen: text[..at].contains(SCRIPT_MARKER),
                        consumed: at,
                    };
                }
            }
        }
    }
    ScriptScan::Incomplete { discard }
}

fn script_conn(shared: &Arc<Shared>, mut stream: TcpStream) {
    let id = shared.register_conn(&stream);
    let _ = serve_script(shared, &mut stream);
    shared.unregister_conn(id);
}

fn serve_script(shared: &Shared, stream: &mut TcpStream) -> io::Result<()> {
    stream.set_read_timeout(Some(POLL))?;
    // URScript is ASCII; bytes that are not UTF-8 become U+FFFD (per chunk).
    let mut buf = String::new();
    let mut chunk = [0u8; 8192];
    while !shared.stopping() {
        match stream.read(&mut chunk) {
            Ok(0) => return Ok(()),
            Ok(n) => buf.push_str(&String::from_utf8_lossy(&chunk[..n])),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) =>
            {
                continue;
            }
            Err(e) => return Err(e),
        }
        loop {
            match scan_script(&buf) {
                ScriptScan::Program {
                    foramen,
                    consumed,
                    name,
                } => {
                    let mut st = lock(&shared.state);
                    if foramen {
                        st.start_program(Program::Foramen);
                    } else if name == "rtde_control" {
                        st.start_program(Program::UrRtde);
                    } else {
                        st.stats.programs_unsupported += 1;
                    }
                    drop(st);
                    buf.drain(..consumed);
                }
                ScriptScan::Line { command, consumed } => {
                    lock(&shared.state).start_line(command, shared.period_ns);
                    buf.drain(..consumed);
                }
                ScriptScan::Incomplete { discard } => {
                    buf.drain(..discard);
                    break;
                }
            }
        }
        if buf.len() > MAX_SCRIPT {
            buf.clear();
            lock(&shared.state).stats.programs_unsupported += 1;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn our_script_is_recognised_and_others_are_not() {
        let ScriptScan::Program {
            name,
            foramen,
            consumed,
        } = scan_script(foramen_drivers::ur::SCRIPT)
        else {
            panic!("our script is a complete program")
        };
        assert_eq!(name, "foramen_speedj");
        assert!(foramen);
        assert!(foramen_drivers::ur::SCRIPT[consumed..].trim() == "foramen_speedj()");
        let half = &foramen_drivers::ur::SCRIPT[..foramen_drivers::ur::SCRIPT.len() / 2];
        assert!(matches!(scan_script(half), ScriptScan::Incomplete { .. }));
        let other = "def rtde_control():\n  textmsg(\"x\")\nend\n";
        assert!(matches!(scan_script(other), ScriptScan::Program { foramen: false, .. }));
        assert_eq!(
            scan_script("foramen_speedj()\nspeedj([0,0,0,0,0,0], 1.0, 0.1)\n"),
            ScriptScan::Line {
                command: ScriptLine::Speedj {
                    qd: [0.0; 6],
                    a: 1.0,
                    t: 0.1
                },
                consumed: 49
            }
        );
        assert_eq!(
            scan_script("foramen_speedj()\ntextmsg(1)\n"),
            ScriptScan::Incomplete { discard: 28 }
        );
        assert_eq!(parse_script_line(" stopj( 2 ) "), Some(ScriptLine::Stopj { a: 2.0 }));
        assert_eq!(parse_script_line("speedj([0,0,0,0,0], 1.0, 0.1)"), None, "five speeds");
        assert_eq!(parse_script_line("speedj([nan,0,0,0,0,0], 1.0, 0.1)"), None);
    }

    #[test]
    fn dashboard_lines_parse_case_insensitively() {
        assert_eq!(DashboardCommand::parse("  Power On \r"), DashboardCommand::PowerOn);
        assert_eq!(
            DashboardCommand::parse("PolyscopeVersion"),
            DashboardCommand::PolyscopeVersion
        );
        assert_eq!(DashboardCommand::parse("fly"), DashboardCommand::Unknown("fly".into()));
    }

    #[test]
    fn hold_times_become_whole_cycles() {
        assert_eq!(hold_ticks(0.016, 0.002), 8);
        assert_eq!(hold_ticks(0.0161, 0.002), 9);
        assert_eq!(hold_ticks(0.0, 0.002), 0);
        assert_eq!(hold_ticks(f64::NAN, 0.002), 0);
        assert_eq!(hold_ticks(-1.0, 0.002), 0);
        assert_eq!(hold_ticks(1e300, 0.002), 1_000_000_000_000);
    }

    #[test]
    fn every_output_the_ur_rtde_receive_interface_asks_for_resolves() {
        // The 58 names ur-rtde 1.6.5's RTDEReceiveInterface sent (captured on loopback).
        let names = "timestamp,target_q,target_qd,target_qdd,target_current,target_moment,actual_q,actual_qd,actual_current,joint_control_output,actual_TCP_pose,actual_TCP_speed,actual_TCP_force,target_TCP_pose,target_TCP_speed,actual_digital_input_bits,joint_temperatures,actual_execution_time,robot_mode,joint_mode,safety_mode,actual_tool_accelerometer,speed_scaling,target_speed_fraction,actual_momentum,actual_main_voltage,actual_robot_voltage,actual_robot_current,actual_joint_voltage,actual_digital_output_bits,runtime_state,standard_analog_input0,standard_analog_input1,standard_analog_output0,standard_analog_output1,robot_status_bits,safety_status_bits,ft_raw_wrench,payload,payload_cog,payload_inertia,output_int_register_2,output_int_register_12,output_int_register_13,output_int_register_14,output_int_register_15,output_int_register_16,output_int_register_17,output_int_register_18,output_int_register_19,output_double_register_12,output_double_register_13,output_double_register_14,output_double_register_15,output_double_register_16,output_double_register_17,output_double_register_18,output_double_register_19";
        let names: Vec<&str> = names.split(',').collect();
        assert_eq!(names.len(), 58);
        for n in names {
            assert!(resolve_output(n).is_some(), "{n}");
        }
        assert_eq!(resolve_output("bogus"), None);
        assert_eq!(
            resolve_input("input_int_register_25"),
            Some((InField::Int(25), FieldType::Int32))
        );
        assert_eq!(resolve_input("output_int_register_25"), None);
    }

    proptest! {
        /// The script scanner and the Dashboard parser on arbitrary client text never panic.
        #[test]
        fn fuzz_script_and_dashboard_parsers_never_panic(data in proptest::collection::vec(any::<u8>(), 0..400)) {
            let text = String::from_utf8_lossy(&data);
            let _ = scan_script(&text);
            for line in text.split('\n') {
                let _ = parse_script_line(line);
            }
            for line in text.split('\n') {
                let _ = DashboardCommand::parse(line);
            }
        }
    }
}
