//! The simulated procedure's devices over the wire, so that `foramen simulate --over-wire`
//! drives the procedure through the real protocol bytes:
//! * the robot ([`WireRobot`]): our RTDE driver ([`UrRobot`] on a loopback TCP socket) talking
//!   to a stepped UR emulator ([`UrEmulator::start_stepped`]) that runs our uploaded
//!   `foramen_speedj` program and integrates the simulated OR's joints;
//! * the tracker ([`WireTracker`]): our Combined API driver ([`NdiTracker`] over TCP, as to a
//!   Polaris Vega) polling `BX` from a stepped NDI emulator
//!   ([`NdiEmulator::start_stepped`]) that serves the simulated OR's tracker frames;
//! * the C-arm ([`WireCarm`]): the C-arm emulator ([`CarmEmulator`], a DICOM Storage SCU)
//!   pushing each image the simulated OR takes, as an XA object, by C-STORE to our Storage SCP
//!   ([`StorageScp`]), whose images answer the controller's requests through our push C-arm
//!   driver ([`PushCarm`]); the registration then works on the pixels the SCP decoded.
//!
//! Each controller cycle ([`RobotLink::cycle`]) the emulator waits for every register write
//! the host has made, runs the program's cycle on them, integrates the scenario's joints once
//! and sends the state package; the driver blocks (up to [`LINK_TIMEOUT`]) until that package
//! is in, maps its controller time onto the procedure clock and writes a keep-alive if the
//! controller commanded nothing since. RTDE carries IEEE-754 doubles as they are, so the states
//! the controller receives over the wire are the ones the in-process simulation gives, bit for
//! bit (`tests/over_wire.rs` proves it on whole procedures).
//!
//! When a link fails (a dropped connection, a timeout, malformed bytes) every cycle or frame
//! reports it down with the driver's `ErrorKind` (the controller sees a stale stream and
//! holds) and it reconnects after a second: the robot runs on without its host (the program's
//! `speedj` hold and watchdog stop it) and every [`RECONNECT_EVERY_CYCLES`] cycles the link
//! opens a new RTDE session and, if the watchdog stopped the program meanwhile, uploads it
//! again; the tracker goes on measuring and every [`TRACKER_RECONNECT_EVERY_FRAMES`] frames
//! the link re-attaches to it (its tools are still loaded and enabled: `TSTOP`, `PHSR:04`,
//! `TSTART` without a frame reset, so frame numbers go on).

use std::net::TcpStream;
use std::time::{Duration, Instant};

use foramen_controller::event::{RobotState, TrackerSample};
use foramen_drivers::ndi::codec::Priority;
use foramen_drivers::ndi::{NdiConfig, NdiTracker, ToolRole, connect_tcp};
use foramen_drivers::ur::{UrConfig, UrRobot, connect, upload_script};
use foramen_drivers::{DeviceError, ErrorKind, Nanos, Robot, Tracker};
use foramen_sim::{LinkError, RobotLink, ScenarioConfig, SimDevices, TrackerLink};

use foramen_drivers::dicom::push::{CarmPrompt, PushCarm};
use foramen_drivers::dicom::scp::{ScpConfig, StorageScp};
use foramen_drivers::{Carm, ImageRequest, XrayImage};
use foramen_sim::CarmLink;
use foramen_sim::carm::CarmSettings;

use crate::carm::{CarmEmulator, CarmEmulatorConfig, SimCarm};
use crate::ndi::{NdiEmulator, NdiEmulatorConfig};
use crate::ur::{StepError, UrEmulator, UrEmulatorConfig};

/// How long (wall clock) the link waits for a write to be applied, a package or an image to
/// arrive, or the program to start. The procedure's clock is the loop's, so a wait costs no
/// procedure time; it is long enough that a loaded 2-core machine never trips it on a
/// working link (a cycle takes about 43 µs idle).
pub const LINK_TIMEOUT: Duration = Duration::from_secs(5);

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

fn tracker_error(kind: ErrorKind, message: String) -> LinkError {
    LinkError {
        device: "tracker",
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

/// Frames between reconnection attempts while the tracker's link is down (1 s at 60 Hz).
pub const TRACKER_RECONNECT_EVERY_FRAMES: u64 = 60;

/// The tool definition loaded for a role (`PVWR`): the emulator, like a real tracker with
/// passive tools, takes any definition of at most 1024 bytes; a real system loads the
/// marker's `.rom` file from its manufacturer.
fn tool_definition(role: ToolRole) -> Vec<u8> {
    let name: &[u8] = match role {
        ToolRole::DeviceMarker => b"foramen injection-device marker (passive, 4 spheres)",
        ToolRole::PatientRef => b"foramen patient reference (passive, 4 spheres)",
    };
    let mut rom = vec![0u8; 752];
    rom[..name.len()].copy_from_slice(name);
    rom
}

/// The tracker over the NDI Combined API to a stepped NDI emulator on loopback (see the
/// module docs).
///
/// Each frame the simulated tracker measures is published to the emulator when it arrives
/// (after the tracker's latency) and polled with one `BX`; the driver stamps it from its frame
/// number (60 Hz frames since `TSTART:80`) and the fastest arrival seen, less the tracker's
/// configured latency, which gives back the measurement time exactly. BX carries the poses as
/// IEEE-754 single floats, so the controller sees the simulated markers rounded to `f32`
/// (about 0.1 µm at 1.5 m), the one difference from the in-process run.
pub struct WireTracker {
    emu: NdiEmulator,
    config: NdiConfig,
    driver: Option<NdiTracker<TcpStream>>,
    /// The tools' handles (device marker, patient reference).
    handles: [u8; 2],
    frames: u64,
    down_since: Option<u64>,
    down_why: String,
    failures: u64,
    reconnects: u64,
    /// Fault: the link is dropped after this frame.
    drop_at: Option<u64>,
}

impl std::fmt::Debug for WireTracker {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WireTracker")
            .field("addr", &self.emu.local_addr())
            .field("frames", &self.frames)
            .field("down_since", &self.down_since)
            .finish_non_exhaustive()
    }
}

/// Connects a driver to `emu` and sets it up as a host does with a Vega: `INIT`, free stale
/// handles, the two passive tools (`PHRQ`, `PVWR` × 16, `PINIT`, `PENA`), `TSTART:80` (frame
/// numbers from 0); returns the driver and the tools' handles (device marker, patient).
fn open_tracker(emu: &NdiEmulator, config: NdiConfig) -> Result<(NdiTracker<TcpStream>, [u8; 2]), LinkError> {
    let mut d = connect_tracker(emu, config)?;
    let set_up = |d: &mut NdiTracker<TcpStream>| -> Result<[u8; 2], foramen_drivers::ndi::NdiError> {
        d.init()?;
        d.free_stale_handles()?;
        let dev = d.load_tool(&tool_definition(ToolRole::DeviceMarker), Priority::Dynamic)?;
        let pat = d.load_tool(&tool_definition(ToolRole::PatientRef), Priority::Static)?;
        d.assign(ToolRole::DeviceMarker, dev);
        d.assign(ToolRole::PatientRef, pat);
        d.start_tracking(true)?;
        Ok([dev, pat])
    };
    let handles = set_up(&mut d).map_err(|e| tracker_error(e.kind(), format!("set-up: {e}")))?;
    Ok((d, handles))
}

fn connect_tracker(emu: &NdiEmulator, config: NdiConfig) -> Result<NdiTracker<TcpStream>, LinkError> {
    let stream = connect_tcp(emu.local_addr(), LINK_TIMEOUT)
        .map_err(|e| tracker_error(ErrorKind::Disconnected, format!("connecting to the Combined API: {e}")))?;
    Ok(NdiTracker::new(stream, config))
}

/// Re-attaches to a tracker that kept its tools after the host's connection dropped:
/// `TSTOP`, `PHSR:04` (both tools still enabled), `TSTART` without a frame reset, so the
/// frame numbers go on and the controller never sees one go back.
fn reattach_tracker(
    emu: &NdiEmulator,
    config: NdiConfig,
    [dev, pat]: [u8; 2],
) -> Result<NdiTracker<TcpStream>, LinkError> {
    let mut d = connect_tracker(emu, config)?;
    let attach = |d: &mut NdiTracker<TcpStream>| -> Result<bool, foramen_drivers::ndi::NdiError> {
        d.stop_tracking()?;
        let enabled = d.port_handles(0x04)?;
        if !(enabled.iter().any(|h| h.handle == dev) && enabled.iter().any(|h| h.handle == pat)) {
            return Ok(false);
        }
        d.assign(ToolRole::DeviceMarker, dev);
        d.assign(ToolRole::PatientRef, pat);
        d.start_tracking(false)?;
        Ok(true)
    };
    match attach(&mut d) {
        Ok(true) => Ok(d),
        Ok(false) => Err(tracker_error(
            ErrorKind::Refused,
            format!("re-attaching: tools {dev:02X} and {pat:02X} are no longer enabled"),
        )),
        Err(e) => Err(tracker_error(e.kind(), format!("re-attaching: {e}"))),
    }
}

impl WireTracker {
    /// Starts a stepped NDI emulator on `127.0.0.1` (a port picked by the OS) for the tracker
    /// of `cfg` (its frame rate, noise and latency), connects our driver and sets it up.
    ///
    /// # Errors
    /// A port that cannot be bound, a frame rate that is not a whole number of Hz, or a refused
    /// set-up command.
    pub fn start(cfg: &ScenarioConfig) -> Result<Self, LinkError> {
        let rate = cfg.tracker_rate_hz;
        if !(rate.is_finite() && rate >= 1.0 && rate.fract() == 0.0 && rate <= 1000.0) {
            return Err(tracker_error(
                ErrorKind::Refused,
                format!("tracker_rate_hz {rate}: a Combined API tracker counts frames at a whole 1–1000 Hz"),
            ));
        }
        let emu = NdiEmulator::start_stepped(
            std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
            &NdiEmulatorConfig {
                scenario: cfg.clone(),
                ..NdiEmulatorConfig::default()
            },
        )
        .map_err(|e| tracker_error(ErrorKind::Disconnected, format!("starting the NDI emulator: {e}")))?;
        let config = NdiConfig {
            reply_timeout: LINK_TIMEOUT,
            frame_rate_hz: rate as u32,
            latency_ns: cfg.tracker_latency_ns,
            ..NdiConfig::default()
        };
        let (driver, handles) = open_tracker(&emu, config)?;
        Ok(Self {
            emu,
            config,
            driver: Some(driver),
            handles,
            frames: 0,
            down_since: None,
            down_why: String::new(),
            failures: 0,
            reconnects: 0,
            drop_at: None,
        })
    }

    /// Fault: the connection is closed right after frame `n` (1-based) has been read; the
    /// link then reconnects as after any failure.
    #[must_use]
    pub fn dropping_connection_at_frame(mut self, n: u64) -> Self {
        self.drop_at = Some(n);
        self
    }

    /// The emulator.
    #[must_use]
    pub fn emulator(&self) -> &NdiEmulator {
        &self.emu
    }

    fn fail(&mut self, e: LinkError) -> LinkError {
        if let Some(d) = self.driver.take() {
            let _ = d.transport().shutdown(std::net::Shutdown::Both);
        }
        self.down_since = Some(self.frames);
        self.down_why = e.to_string();
        self.failures += 1;
        e
    }
}

impl TrackerLink for WireTracker {
    fn describe(&self) -> String {
        format!(
            "NDI Combined API over loopback TCP to the NDI emulator ({}): {} frames, {} commands, \
             {} link failures, {} reconnections",
            self.emu.local_addr(),
            self.frames,
            self.emu.commands_seen().len(),
            self.failures,
            self.reconnects
        )
    }

    fn frames(&self) -> u64 {
        self.frames
    }

    fn deliver(&mut self, measured: TrackerSample, now: Nanos) -> Result<Option<TrackerSample>, LinkError> {
        self.frames += 1;
        self.emu.publish(measured);
        let Some(driver) = self.driver.as_mut() else {
            let since = self.down_since.unwrap_or(self.frames);
            let down = tracker_error(
                ErrorKind::Disconnected,
                format!("link down since frame {since} ({})", self.down_why),
            );
            if (self.frames - since).is_multiple_of(TRACKER_RECONNECT_EVERY_FRAMES)
                && let Ok(d) = reattach_tracker(&self.emu, self.config, self.handles)
            {
                self.driver = Some(d);
                self.down_since = None;
                self.reconnects += 1;
            }
            return Err(down);
        };
        let r = driver
            .poll_frame(now)
            .map_err(|e| tracker_error(e.kind(), format!("BX: {e}")));
        if self.drop_at == Some(self.frames) {
            let _ = self.fail(tracker_error(
                ErrorKind::Disconnected,
                format!("the connection closed after frame {} (fault)", self.frames),
            ));
            return r;
        }
        r.map_err(|e| self.fail(e))
    }
}

fn carm_error(kind: ErrorKind, message: String) -> LinkError {
    LinkError {
        device: "C-arm",
        kind,
        message,
    }
}

/// The C-arm over DICOM on loopback (see the module docs): our Storage SCP and push C-arm
/// driver, and the C-arm emulator pushing the simulated OR's images to it.
///
/// The emulator pushes the image the simulated OR rendered (its 16-bit counts and detector
/// geometry, with the view's positioner angle); a simulated OR that renders no image (a
/// procedure with the perfect registration) has the emulator's own light phantom pushed in
/// its place, so that every request is still answered over the wire. The driver answers the
/// controller's requests in order with its own image ids.
pub struct WireCarm {
    scp: StorageScp,
    receiver: PushCarm,
    prompts: std::sync::mpsc::Receiver<CarmPrompt>,
    emu: CarmEmulator<SimCarm>,
    images: u64,
    phantoms: u64,
    prompts_seen: u64,
    pushes: u64,
    /// Rendered images whose pixels came back from the SCP bit for bit.
    exact: u64,
    /// Fault: the push with this number (1-based) carries a corrupt geometry tag.
    corrupt_push: Option<u64>,
}

impl std::fmt::Debug for WireCarm {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WireCarm")
            .field("scp", &self.scp.local_addr())
            .field("images", &self.images)
            .finish_non_exhaustive()
    }
}

impl WireCarm {
    /// Starts our Storage SCP on `127.0.0.1` (a port picked by the OS) and a C-arm emulator for
    /// the simulated C-arm `settings` (its source–isocentre distance and view angles; its
    /// detector for the phantom images).
    ///
    /// # Errors
    /// The SCP's port cannot be bound.
    pub fn start(settings: &CarmSettings) -> Result<Self, LinkError> {
        let (tx, rx) = std::sync::mpsc::channel();
        let scp = StorageScp::bind(
            std::net::SocketAddr::from(([127, 0, 0, 1], 0)),
            ScpConfig {
                read_timeout: LINK_TIMEOUT,
                ..ScpConfig::default()
            },
            tx,
        )
        .map_err(|e| carm_error(ErrorKind::Disconnected, format!("binding the Storage SCP: {e}")))?;
        let (ptx, prx) = std::sync::mpsc::channel();
        let config = CarmEmulatorConfig {
            timeout: LINK_TIMEOUT,
            ..CarmEmulatorConfig::for_settings(settings)
        };
        Ok(Self {
            scp,
            receiver: PushCarm::new(rx, ptx),
            prompts: prx,
            emu: CarmEmulator::new(SimCarm::new(settings.clone()), config),
            images: 0,
            phantoms: 0,
            prompts_seen: 0,
            pushes: 0,
            exact: 0,
            corrupt_push: None,
        })
    }

    /// Fault: push number `n` (1-based) is sent with `DistanceSourceToDetector` corrupted
    /// ([`crate::carm::CarmFaults::corrupt_geometry`]): our SCP refuses it, and the request it
    /// answered is lost.
    #[must_use]
    pub fn corrupting_geometry_of_push(mut self, n: u64) -> Self {
        self.corrupt_push = Some(n);
        self
    }

    /// The emulator (its fault switches).
    pub fn emulator(&mut self) -> &mut CarmEmulator<SimCarm> {
        &mut self.emu
    }

    fn drain_prompts(&mut self) {
        while self.prompts.try_recv().is_ok() {
            self.prompts_seen += 1;
        }
    }
}

impl CarmLink for WireCarm {
    fn describe(&self) -> String {
        format!(
            "DICOM C-STORE over loopback TCP from the C-arm emulator to our Storage SCP ({}): {} images \
             ({} of them the emulator's phantom; {} rendered ones decoded bit for bit), {} operator prompts, \
             {} unsolicited",
            self.scp.local_addr(),
            self.images,
            self.phantoms,
            self.exact,
            self.prompts_seen,
            self.receiver.unsolicited()
        )
    }

    fn images(&self) -> u64 {
        self.images
    }

    fn position(&mut self, now: Nanos, view: u8) -> Result<(), LinkError> {
        self.receiver
            .position(now, view)
            .map_err(|e| from_carm("prompting the position", &e))?;
        self.emu
            .position(now, view)
            .map_err(|e| carm_error(ErrorKind::Other, format!("positioning the emulator: {e}")))?;
        self.drain_prompts();
        Ok(())
    }

    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), LinkError> {
        self.receiver
            .request_image(now, request)
            .map_err(|e| from_carm("opening the request", &e))?;
        self.drain_prompts();
        Ok(())
    }

    fn deliver(&mut self, taken: XrayImage, now: Nanos) -> Result<Option<XrayImage>, LinkError> {
        let addr = self.scp.local_addr();
        self.pushes += 1;
        self.emu.faults.corrupt_geometry = self.corrupt_push == Some(self.pushes);
        let pushed = match (&taken.pixels, &taken.geometry) {
            (Some(pixels), Some(geometry)) => {
                let angle = self
                    .emu
                    .config
                    .view_angles_deg
                    .get(usize::from(taken.arrived.view))
                    .copied()
                    .unwrap_or(0.0);
                self.emu.push(pixels, geometry, (angle, 0.0), addr)
            }
            _ => {
                self.phantoms += 1;
                let request = ImageRequest {
                    request_id: taken.arrived.request_id,
                    view: taken.arrived.view,
                    kind: taken.arrived.kind,
                };
                self.emu.acquire_and_push(now, &request, addr)
            }
        };
        // A failed push is answered by the SCP's event (a refusal or a broken association),
        // which the driver turns into its error below; only a push that never reached the SCP
        // is the emulator's own error.
        if let Err(e) = &pushed
            && matches!(e, crate::carm::CarmEmulatorError::Associate { .. })
        {
            return Err(carm_error(ErrorKind::Disconnected, format!("pushing: {e}")));
        }
        let t0 = Instant::now();
        loop {
            match self.receiver.poll_image(now) {
                Ok(Some(img)) => {
                    self.images += 1;
                    if let (Some(a), Some(b)) = (&taken.pixels, &img.pixels)
                        && a.width == b.width
                        && a.height == b.height
                        && a.pixels.iter().zip(&b.pixels).all(|(x, y)| x.to_bits() == y.to_bits())
                    {
                        self.exact += 1;
                    }
                    return Ok(Some(img));
                }
                Ok(None) if t0.elapsed() < LINK_TIMEOUT => std::thread::sleep(Duration::from_micros(200)),
                Ok(None) => {
                    return Err(carm_error(
                        ErrorKind::Timeout,
                        format!(
                            "no image from the SCP within {LINK_TIMEOUT:?} of the push for request {} ({:?})",
                            taken.arrived.request_id,
                            pushed.err().map(|e| e.to_string())
                        ),
                    ));
                }
                Err(e) => return Err(from_carm("receiving", &e)),
            }
        }
    }
}

fn from_carm<E: DeviceError>(what: &str, e: &E) -> LinkError {
    carm_error(e.kind(), format!("{what}: {e}"))
}

/// What the Slicer stand-in received over the procedure's OpenIGTLink link.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SlicerView {
    /// Plans (POINT `plan`) and the points of the last one, as sent (RAS).
    pub plans: u64,
    /// The last plan's points: name and RAS position.
    pub plan_points: Vec<(String, [f32; 3])>,
    /// Needle poses (TRANSFORM `needle`) and the last one, as sent (RAS).
    pub needle_poses: u64,
    /// The last needle pose.
    pub last_needle: Option<foramen_drivers::igtl::Transform>,
    /// X-rays (IMAGE `xray`): their sizes.
    pub xray_sizes: Vec<[u16; 3]>,
    /// Messages of any other kind or device name.
    pub other: u64,
}

/// 3D Slicer over the wire: the procedure's [`foramen_sim::SlicerDisplay`] (an OpenIGTLink
/// server on loopback) with the Slicer stand-in ([`crate::slicer::SlicerEmulator`]) connected
/// to it, collecting on its own thread everything the procedure sends.
pub struct WireSlicer {
    display: foramen_sim::SlicerDisplay,
    viewer: Option<std::thread::JoinHandle<Result<SlicerView, String>>>,
    received: std::sync::Arc<std::sync::Mutex<Option<SlicerView>>>,
}

impl WireSlicer {
    /// Starts the display on a free loopback port and connects the stand-in.
    ///
    /// # Errors
    /// The server does not bind, or the stand-in does not connect.
    pub fn start() -> Result<Self, LinkError> {
        use foramen_drivers::igtl::Content;
        let mut display = foramen_sim::SlicerDisplay::bind("127.0.0.1:0")?;
        let addr = display.local_addr();
        let viewer = std::thread::Builder::new()
            .name("slicer-stand-in".into())
            .spawn(move || -> Result<SlicerView, String> {
                let mut slicer = crate::slicer::SlicerEmulator::connect(addr).map_err(|e| e.to_string())?;
                let mut view = SlicerView::default();
                loop {
                    match slicer.receive(Duration::from_millis(200)) {
                        Ok(Some(msg)) => match (msg.device_name.as_str(), msg.content) {
                            (foramen_drivers::igtl::link::PLAN_DEVICE, Content::Point(points)) => {
                                view.plans += 1;
                                view.plan_points = points.into_iter().map(|p| (p.name, p.position)).collect();
                            }
                            (foramen_drivers::igtl::link::NEEDLE_DEVICE, Content::Transform(t)) => {
                                view.needle_poses += 1;
                                view.last_needle = Some(t);
                            }
                            (foramen_drivers::igtl::link::XRAY_DEVICE, Content::Image(img)) => {
                                view.xray_sizes.push(img.size);
                            }
                            _ => view.other += 1,
                        },
                        Ok(None) => {}
                        Err(foramen_drivers::igtl::IgtlError::Disconnected { .. }) => return Ok(view),
                        Err(e) => return Err(e.to_string()),
                    }
                }
            })
            .map_err(|e| LinkError {
                device: "slicer",
                kind: ErrorKind::Other,
                message: format!("cannot start the Slicer stand-in: {e}"),
            })?;
        display.accept()?;
        Ok(Self {
            display,
            viewer: Some(viewer),
            received: std::sync::Arc::default(),
        })
    }

    /// Where [`WireSlicer::finish`] leaves what the stand-in received (a handle to keep when
    /// the link is handed to a scenario as a `Box<dyn DisplayLink>`).
    #[must_use]
    pub fn received(&self) -> std::sync::Arc<std::sync::Mutex<Option<SlicerView>>> {
        std::sync::Arc::clone(&self.received)
    }

    /// What the display sent.
    #[must_use]
    pub fn counts(&self) -> foramen_sim::DisplayCounts {
        self.display.counts
    }

    /// Sends what still waits, closes the connection and returns what the stand-in received.
    ///
    /// # Errors
    /// What waits cannot be sent within 5 s, or the stand-in failed (a message it could not
    /// decode).
    pub fn finish(&mut self) -> Result<SlicerView, LinkError> {
        let fail = |message: String| LinkError {
            device: "slicer",
            kind: ErrorKind::Other,
            message,
        };
        let drained = self.display.drain(5000)?;
        self.display.close();
        let viewer = self.viewer.take().ok_or_else(|| fail("already finished".into()))?;
        let view = viewer
            .join()
            .map_err(|_| fail("the Slicer stand-in panicked".into()))?
            .map_err(|e| fail(format!("the Slicer stand-in: {e}")))?;
        if let Ok(mut r) = self.received.lock() {
            *r = Some(view.clone());
        }
        if !drained {
            return Err(fail("the last messages did not leave within 5 s".into()));
        }
        Ok(view)
    }
}

impl foramen_sim::DisplayLink for WireSlicer {
    fn describe(&self) -> String {
        self.display.describe()
    }

    fn finish(&mut self) -> Result<String, LinkError> {
        let view = WireSlicer::finish(self)?;
        let sizes: Vec<String> = view.xray_sizes.iter().map(|s| format!("{}×{}", s[0], s[1])).collect();
        Ok(format!(
            "{}; the Slicer stand-in received {} plan(s) ({} points), {} needle pose(s), {} X-ray(s) ({})",
            self.display.describe(),
            view.plans,
            view.plan_points.len(),
            view.needle_poses,
            view.xray_sizes.len(),
            if sizes.is_empty() {
                "none".to_owned()
            } else {
                sizes.join(", ")
            }
        ))
    }

    fn plan(&mut self, now: Nanos, lines: &[foramen_geometry::Line<foramen_geometry::Ct>]) -> Result<(), LinkError> {
        self.display.plan(now, lines)
    }

    fn needle(
        &mut self,
        now: Nanos,
        ct_from_tip: &foramen_geometry::Pose<foramen_geometry::Ct, foramen_geometry::NeedleTip>,
    ) -> Result<(), LinkError> {
        self.display.needle(now, ct_from_tip)
    }

    fn xray(
        &mut self,
        now: Nanos,
        image: &foramen_imaging::image::Image,
        geometry: &foramen_imaging::camera::CarmGeometry,
        ct_from_carm: &foramen_geometry::Pose<foramen_geometry::Ct, foramen_geometry::Carm>,
    ) -> Result<(), LinkError> {
        self.display.xray(now, image, geometry, ct_from_carm)
    }
}
