//! The simulated procedure's robot over the wire: our RTDE driver ([`UrRobot`] on a loopback
//! TCP socket) talking to a stepped UR emulator ([`UrEmulator::start_stepped`]) that runs our
//! uploaded `foramen_speedj` program and integrates the simulated OR's joints, so that
//! `foramen simulate --over-wire` drives the procedure through the real protocol bytes.
//!
//! Each controller cycle ([`RobotLink::cycle`]) the emulator waits for every register write
//! the host has made, runs the program's cycle on them, integrates the scenario's joints once
//! and sends the state package; the driver blocks (up to [`LINK_TIMEOUT`]) until that package
//! is in, maps its controller time onto the procedure clock and writes a keep-alive if the
//! controller commanded nothing since. RTDE carries IEEE-754 doubles as they are, so the states
//! the controller receives over the wire are the ones the in-process simulation gives, bit for
//! bit (`tests/over_wire.rs` proves it on whole procedures).
//!
//! When the link fails (a dropped connection, a timeout, malformed bytes) the robot runs on
//! without its host (the program's `speedj` hold and watchdog stop it), every cycle reports
//! the link down (the controller sees a stale robot stream and holds), and every
//! [`RECONNECT_EVERY_CYCLES`] cycles the link reconnects: a new RTDE session and, if the
//! watchdog stopped the program meanwhile, the program uploaded again.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use foramen_controller::event::RobotState;
use foramen_drivers::ur::{UrConfig, UrRobot, connect, upload_script};
use foramen_drivers::{DeviceError, ErrorKind, Nanos, Robot};
use foramen_sim::{LinkError, RobotLink, SimDevices};

use crate::ur::{StepError, UrEmulator, UrEmulatorConfig};

/// How long the link waits for a write to be applied, a package to arrive or the program to
/// start.
pub const LINK_TIMEOUT: Duration = Duration::from_secs(2);

/// Cycles between reconnection attempts while the link is down (1 s at 125 Hz).
pub const RECONNECT_EVERY_CYCLES: u64 = 125;

/// One RTDE session: the driver and the emulator's input count when it began.
struct Session {
    driver: UrRobot<TcpStream>,
    applied_base: u64,
}

/// The robot over RTDE to a stepped UR emulator on loopback (see the module docs).
pub struct WireRobot {
    emu: UrEmulator,
    period_ns: Nanos,
    session: Option<Session>,
    /// The controller version of the first session.
    version: (u32, u32, u32, u32),
    cycles: u64,
    /// The cycle the link went down at, while it is down.
    down_since: Option<u64>,
    /// Why it went down.
    down_why: String,
    failures: u64,
    reconnects: u64,
    uploads: u64,
    /// Fault: the emulator drops every connection after this cycle's package.
    drop_at: Option<u64>,
}

impl std::fmt::Debug for WireRobot {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WireRobot")
            .field("emu", &self.emu)
            .field("cycles", &self.cycles)
            .field("down_since", &self.down_since)
            .finish_non_exhaustive()
    }
}

fn link_error(kind: ErrorKind, message: String) -> LinkError {
    LinkError {
        device: "robot",
        kind,
        message,
    }
}

fn from_step(e: &StepError) -> LinkError {
    let kind = match e {
        StepError::NotStepped => ErrorKind::Other,
        StepError::InputsNotApplied { .. } => ErrorKind::Timeout,
    };
    link_error(kind, e.to_string())
}

fn from_driver<E: DeviceError>(what: &str, e: &E) -> LinkError {
    link_error(e.kind(), format!("{what}: {e}"))
}

/// A new RTDE session on `emu`, checked against the procedure's cycle.
fn open_session(emu: &UrEmulator, period_ns: Nanos) -> Result<Session, LinkError> {
    let applied_base = emu.stats().inputs_applied;
    let stream = connect(emu.rtde_addr(), LINK_TIMEOUT)
        .map_err(|e| link_error(ErrorKind::Disconnected, format!("connecting to RTDE: {e}")))?;
    let driver = UrRobot::new(stream, UrConfig::default()).map_err(|e| from_driver("RTDE set-up", &e))?;
    if driver.period_ns() != period_ns {
        return Err(link_error(
            ErrorKind::Refused,
            format!(
                "the controller's version {:?} gives a {} ns cycle, the procedure's robot has {period_ns} ns",
                driver.controller_version(),
                driver.period_ns()
            ),
        ));
    }
    Ok(Session { driver, applied_base })
}

/// Uploads our program on the secondary interface and waits until it plays.
fn upload_program(emu: &UrEmulator) -> Result<(), LinkError> {
    let mut script = connect(emu.secondary_addr(), LINK_TIMEOUT).map_err(|e| {
        link_error(
            ErrorKind::Disconnected,
            format!("connecting to the secondary interface: {e}"),
        )
    })?;
    upload_script(&mut script)
        .map_err(|e| link_error(ErrorKind::Disconnected, format!("uploading the program: {e}")))?;
    let t0 = Instant::now();
    while !emu.program_playing() {
        if t0.elapsed() > LINK_TIMEOUT {
            return Err(link_error(
                ErrorKind::Timeout,
                format!("the uploaded program did not start within {LINK_TIMEOUT:?}"),
            ));
        }
        std::thread::sleep(Duration::from_millis(1));
    }
    Ok(())
}

impl WireRobot {
    /// Starts a stepped UR emulator on `127.0.0.1` (ports picked by the OS) cycling every
    /// `period_ns` (8 ms: a CB3 UR10 at 125 Hz; 2 ms: an e-Series at 500 Hz), connects our
    /// RTDE driver, uploads our program on the secondary interface and waits until it plays.
    ///
    /// # Errors
    /// A port that cannot be bound, a refused RTDE set-up, or a program that does not start
    /// within [`LINK_TIMEOUT`].
    pub fn start(period_ns: Nanos) -> Result<Self, LinkError> {
        let emu = UrEmulator::start_stepped(period_ns, &UrEmulatorConfig::loopback())
            .map_err(|e| link_error(ErrorKind::Disconnected, e.to_string()))?;
        let session = open_session(&emu, period_ns)?;
        upload_program(&emu)?;
        Ok(Self {
            version: session.driver.controller_version(),
            emu,
            period_ns,
            session: Some(session),
            cycles: 0,
            down_since: None,
            down_why: String::new(),
            failures: 0,
            reconnects: 0,
            uploads: 1,
            drop_at: None,
        })
    }

    /// Fault: the emulator drops every connection right after cycle `n` (1-based) has been
    /// read; the link then reconnects as after any failure.
    #[must_use]
    pub fn dropping_connections_at_cycle(mut self, n: u64) -> Self {
        self.drop_at = Some(n);
        self
    }

    /// The emulator (its counters and fault switches).
    #[must_use]
    pub fn emulator(&self) -> &UrEmulator {
        &self.emu
    }

    /// Times the link went down.
    #[must_use]
    pub fn failures(&self) -> u64 {
        self.failures
    }

    /// Times it reconnected.
    #[must_use]
    pub fn reconnects(&self) -> u64 {
        self.reconnects
    }

    /// The link goes down: the session is closed and the error returned.
    fn fail(&mut self, e: LinkError) -> LinkError {
        self.session = None;
        self.down_since = Some(self.cycles);
        self.down_why = e.to_string();
        self.failures += 1;
        e
    }

    /// A cycle with the link down: the robot runs on without its host, and every
    /// [`RECONNECT_EVERY_CYCLES`] the link tries to come back (for the next cycle).
    fn cycle_down(&mut self, plant: &mut SimDevices, now: Nanos, since: u64) -> LinkError {
        if let Err(e) = self.emu.step(now, plant, None, LINK_TIMEOUT) {
            return from_step(&e);
        }
        let down = link_error(
            ErrorKind::Disconnected,
            format!("link down since cycle {since} ({})", self.down_why),
        );
        if (self.cycles - since).is_multiple_of(RECONNECT_EVERY_CYCLES) {
            let reopened = open_session(&self.emu, self.period_ns).and_then(|s| {
                if !self.emu.program_playing() {
                    upload_program(&self.emu)?;
                    self.uploads += 1;
                }
                Ok(s)
            });
            if let Ok(s) = reopened {
                self.session = Some(s);
                self.down_since = None;
                self.reconnects += 1;
            }
        }
        down
    }
}

impl RobotLink for WireRobot {
    fn describe(&self) -> String {
        let st = self.emu.stats();
        let v = self.version;
        let dropped = self.session.as_ref().map_or(0, |s| s.driver.dropped_stale());
        format!(
            "UR RTDE over loopback TCP to the UR emulator (controller {}.{}.{}, RTDE {}, script {}): \
             {} cycles, {} register writes applied, {} program uploads, {} stale packages dropped, \
             {} watchdog trips, {} client errors, {} link failures, {} reconnections",
            v.0,
            v.1,
            v.2,
            self.emu.rtde_addr(),
            self.emu.secondary_addr(),
            st.ticks,
            st.inputs_applied,
            self.uploads,
            dropped,
            st.watchdog_trips,
            st.client_errors,
            self.failures,
            self.reconnects
        )
    }

    fn cycles(&self) -> u64 {
        self.cycles
    }

    fn cycle(&mut self, plant: &mut SimDevices, now: Nanos) -> Result<Option<RobotState>, LinkError> {
        self.cycles += 1;
        let Some(session) = self.session.as_mut() else {
            let since = self.down_since.unwrap_or(self.cycles);
            return Err(self.cycle_down(plant, now, since));
        };
        let written = u64::try_from(session.driver.counter()).unwrap_or(0);
        if let Err(e) = self
            .emu
            .step(now, plant, Some(session.applied_base + written), LINK_TIMEOUT)
        {
            // The host's writes are lost: the robot cycles on without them.
            let e = self.fail(from_step(&e));
            return Err(match self.emu.step(now, plant, None, LINK_TIMEOUT) {
                Ok(_) => e,
                Err(e2) => from_step(&e2),
            });
        }
        // The package of this cycle: the read blocks up to the socket's timeout (LINK_TIMEOUT).
        let r = match session.driver.poll_state(now) {
            Ok(Some(s)) => Ok(Some(s)),
            Ok(None) => Err(link_error(
                ErrorKind::Timeout,
                format!("no state package within {LINK_TIMEOUT:?} of cycle {}", self.cycles),
            )),
            Err(e) => Err(from_driver("reading state", &e)),
        };
        if self.drop_at == Some(self.cycles) {
            // The host notices at once (as a real driver does when its socket closes under it):
            // what it writes from now on is refused, not sent into a dead connection.
            self.emu.drop_connections();
            let e = link_error(
                ErrorKind::Disconnected,
                format!(
                    "the controller dropped the connection after cycle {} (fault)",
                    self.cycles
                ),
            );
            let _ = self.fail(e);
        }
        r.map_err(|e| self.fail(e))
    }

    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), LinkError> {
        let Some(s) = self.session.as_mut() else {
            return Err(link_error(ErrorKind::Disconnected, "speedj: the link is down".into()));
        };
        let r = s.driver.command_joint_velocity(now, qd, hold_ns);
        r.map_err(|e| self.fail(from_driver("writing speedj", &e)))
    }

    fn stop(&mut self, now: Nanos) -> Result<(), LinkError> {
        let Some(s) = self.session.as_mut() else {
            return Err(link_error(ErrorKind::Disconnected, "stop: the link is down".into()));
        };
        let r = Robot::stop(&mut s.driver, now);
        r.map_err(|e| self.fail(from_driver("writing stop", &e)))
    }
}
