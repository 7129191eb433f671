//! The NDI tracker emulator: the Combined API over loopback TCP (a Vega) or a serial link (a
//! Spectra/Vicra, tested on a pty), serving tracking frames from the simulated OR's tracker
//! model ([`foramen_sim::Scenario::tracker_sample`]: its markers, its seeded noise, occlusion).
//! Any [`FrameSource`] can stand in for it: [`NdiEmulator::start_with_source`] builds one in
//! the model thread, e.g. an `Arc<Mutex<SimDevices>>` that another emulator (the UR-10's)
//! shares, so the poses served follow that one world. (A [`Scenario`] itself is not `Send`,
//! its step sink is a `Box<dyn StepSink>`, so it cannot be shared across threads.)
//!
//! One device, one model: the model thread measures one frame per 1/60 s of wall time (the
//! frame counter) whatever the number of connections, and every connection reads the latest
//! frame; the port handles, their ROMs and the tracking state are the device's, shared by all
//! connections. Tools get their role (device marker, patient reference) in the order they are
//! requested with `PHRQ` ([`NdiEmulatorConfig::roles`]).
//!
//! A tool is MISSING in BX when the model does not see its marker (occluded) or when the
//! marker is outside the measurement volume ([`MeasurementVolume`]; its port status then
//! carries the out-of-volume bit 0x40); a tool disabled with `PDIS` is not listed.
//!
//! Serial ([`NdiEmulator::serve_serial`]): the link starts at the Combined API's 9600 8N1;
//! `COMM` is answered `OKAY` at the old rate and then the emulator's end of the link switches
//! to the new one (as the real unit does), [`NdiEmulator::serial_baud`] reports it. Over TCP
//! `COMM` is answered `OKAY` and changes nothing.
//!
//! Fault switches ([`NdiFaults`]): drop the connection at the next command, delay every
//! reply, corrupt the CRC of the next replies, force a handle missing (hide a tool) or
//! disabled, raise the too-much-infrared system status bit.
//!
//! Not emulated: TX (answered `ERROR01`), BX options other than 0x0001/0x0800 (`ERROR23`;
//! 0x0800 changes nothing: out-of-volume tools are always MISSING), BX2, a serial break/reset,
//! the timing of real baud rates (a pty carries bytes at any speed), active tools.

use std::collections::VecDeque;
use std::io::{self, Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver, Sender};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use foramen_controller::event::TrackerSample;
use foramen_drivers::ndi::bx::{
    BxHandle, BxReply, HandleStatus, OPT_TRANSFORMS, SUPPORTED_OPTIONS, SystemStatus, port,
};
use foramen_drivers::ndi::codec::{
    Command, MAX_COMMAND, PVWR_CHUNK, PortHandle, ROM_SIZE, baud_of_code, encode_error, encode_reply, format_phsr,
};
use foramen_drivers::ndi::driver::BaudRate;
use foramen_drivers::ndi::{ToolRole, Transform};
use foramen_sim::{Scenario, ScenarioConfig, SimDevices};

/// Most port handles the emulated device allocates.
pub const MAX_TOOLS: usize = 24;
/// How long a connection thread waits in one read before checking for shutdown.
const POLL: Duration = Duration::from_millis(20);

/// Where the emulator's frames come from: the simulated OR's tracker.
pub trait FrameSource {
    /// The tracker frame measured at `measured_at_ns` (the emulator's clock: frame tick ×
    /// 1/rate since the emulator started).
    fn measure(&mut self, measured_at_ns: u64) -> TrackerSample;

    /// Hides the device marker until measurement time `until_ns` (someone in the line of
    /// sight); a source that cannot be told ignores it.
    fn occlude_device_marker_until(&mut self, until_ns: u64) {
        let _ = until_ns;
    }
}

impl FrameSource for Scenario {
    fn measure(&mut self, measured_at_ns: u64) -> TrackerSample {
        self.tracker_sample(measured_at_ns)
    }

    fn occlude_device_marker_until(&mut self, until_ns: u64) {
        self.occlude_until(until_ns);
    }
}

impl FrameSource for SimDevices {
    fn measure(&mut self, measured_at_ns: u64) -> TrackerSample {
        SimDevices::measure(self, measured_at_ns)
    }
}

/// A source shared with other users of the same world (another emulator, a test).
impl<S: FrameSource> FrameSource for Arc<Mutex<S>> {
    fn measure(&mut self, measured_at_ns: u64) -> TrackerSample {
        lock(self).measure(measured_at_ns)
    }

    fn occlude_device_marker_until(&mut self, until_ns: u64) {
        lock(self).occlude_device_marker_until(until_ns);
    }
}

/// The emulator's settings.
#[derive(Clone, Debug)]
pub struct NdiEmulatorConfig {
    /// The simulated OR whose tracker model is served (seed, noise, frame rate); with
    /// [`NdiEmulator::start_with_source`] only its frame rate and noise (the RMS error
    /// reported) are used.
    pub scenario: ScenarioConfig,
    /// Roles of the tools in `PHRQ` order (a tool beyond the list is always missing).
    pub roles: Vec<ToolRole>,
    /// How many past frames [`NdiEmulator::sample_for_frame`] keeps.
    pub history: usize,
    /// Where the tracker can measure a marker (outside it, a tool is MISSING).
    pub volume: MeasurementVolume,
}

/// The measurement volume, as a shell of distances from the tracker's origin (a stand-in for
/// the Polaris pyramid, independent of where the simulated OR points the camera).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct MeasurementVolume {
    /// Nearest measurable distance (mm).
    pub min_distance_mm: f64,
    /// Farthest measurable distance (mm).
    pub max_distance_mm: f64,
}

impl MeasurementVolume {
    /// A Polaris Vega's range: 950 mm to 3 m from the position sensor.
    pub const POLARIS: MeasurementVolume = MeasurementVolume {
        min_distance_mm: 950.0,
        max_distance_mm: 3000.0,
    };

    /// Whether a marker at `p` (mm, tracker frame) is inside.
    #[must_use]
    pub fn contains(&self, p: [f64; 3]) -> bool {
        let d = (p[0] * p[0] + p[1] * p[1] + p[2] * p[2]).sqrt();
        d >= self.min_distance_mm && d <= self.max_distance_mm
    }
}

impl Default for NdiEmulatorConfig {
    fn default() -> Self {
        Self {
            scenario: ScenarioConfig::default(),
            roles: vec![ToolRole::DeviceMarker, ToolRole::PatientRef],
            history: 1200,
            volume: MeasurementVolume::POLARIS,
        }
    }
}

/// Fault switches (set with [`NdiEmulator::set_faults`]).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NdiFaults {
    /// Close the connection at the next command, without a reply (one-shot).
    pub drop_next: bool,
    /// Delay before every reply.
    pub delay: Duration,
    /// Corrupt the CRC of this many next replies (counts down).
    pub corrupt_crc: u32,
    /// Handles reported missing whatever the model sees (a hidden tool).
    pub missing: Vec<u8>,
    /// Handles reported disabled.
    pub disabled: Vec<u8>,
    /// Raise the too-much-infrared system status bit (0x02).
    pub too_much_ir: bool,
}

#[derive(Clone, Debug)]
struct Tool {
    handle: u8,
    role: Option<ToolRole>,
    rom: Vec<u8>,
    rom_written: bool,
    initialized: bool,
    enabled: bool,
}

#[derive(Debug, Default)]
struct Device {
    initialized: bool,
    tracking: bool,
    tools: Vec<Tool>,
    requested: usize,
    /// The model tick at the last `TSTART:80` (frame numbers count from it).
    frame_base: u64,
    /// The serial line speed (bits per second) of the emulator's end of a serial link.
    serial_baud: Option<u32>,
}

#[derive(Debug, Default)]
struct Model {
    /// Tick (1 per 1/60 s since start) and sample, oldest first.
    history: VecDeque<(u64, TrackerSample)>,
}

enum ModelCmd {
    OccludeUntil(u64),
}

struct Shared {
    device: Mutex<Device>,
    model: Mutex<Model>,
    faults: Mutex<NdiFaults>,
    stop: AtomicBool,
    commands: Mutex<Vec<String>>,
    rms: f32,
    roles: Vec<ToolRole>,
    volume: MeasurementVolume,
}

impl Shared {
    fn new(cfg: &NdiEmulatorConfig) -> Self {
        Self {
            device: Mutex::new(Device::default()),
            model: Mutex::new(Model::default()),
            faults: Mutex::new(NdiFaults::default()),
            stop: AtomicBool::new(false),
            commands: Mutex::new(Vec::new()),
            rms: cfg.scenario.tracker_noise_mm as f32,
            roles: cfg.roles.clone(),
            volume: cfg.volume,
        }
    }
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    // A panicked connection thread must not take the emulator down with it.
    m.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

/// The running emulator; [`NdiEmulator::shutdown`] (or drop) stops and joins its threads.
pub struct NdiEmulator {
    shared: Arc<Shared>,
    addr: SocketAddr,
    model_tx: Mutex<Sender<ModelCmd>>,
    threads: Arc<Mutex<Vec<JoinHandle<()>>>>,
    main: Vec<JoinHandle<()>>,
    /// Frames kept ([`NdiEmulatorConfig::history`]).
    history: usize,
}

impl NdiEmulator {
    /// Starts the model (a [`Scenario`] built from `cfg.scenario`) and a TCP server on `addr`
    /// (`127.0.0.1:0` picks a port); returns once the first frame has been measured.
    ///
    /// # Errors
    /// Binding the listener, or a model thread that failed to start.
    pub fn start(addr: SocketAddr, cfg: NdiEmulatorConfig) -> io::Result<Self> {
        let scenario = cfg.scenario.clone();
        Self::start_with_source(addr, cfg, move || Scenario::new(scenario))
    }

    /// As [`start`](Self::start), serving the frames of the source `make` builds in the model
    /// thread (e.g. a clone of an `Arc<Mutex<SimDevices>>` shared with another emulator).
    ///
    /// # Errors
    /// Binding the listener, or a model thread that failed to start.
    pub fn start_with_source<S, F>(addr: SocketAddr, cfg: NdiEmulatorConfig, make: F) -> io::Result<Self>
    where
        S: FrameSource,
        F: FnOnce() -> S + Send + 'static,
    {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let history = cfg.history;
        let shared = Arc::new(Shared::new(&cfg));
        let (tx, rx) = mpsc::channel();
        let (ready_tx, ready_rx) = mpsc::channel();
        let s = Arc::clone(&shared);
        let model = std::thread::Builder::new()
            .name("ndi-model".into())
            .spawn(move || run_model(&s, &cfg, make(), &rx, &ready_tx))?;
        if ready_rx.recv_timeout(Duration::from_secs(10)).is_err() {
            shared.stop.store(true, Ordering::SeqCst);
            let _ = model.join();
            return Err(io::Error::other("NDI emulator: the model thread did not start"));
        }
        let (threads, accept) = spawn_accept(listener, &shared)?;
        Ok(Self {
            shared,
            addr,
            model_tx: Mutex::new(tx),
            threads,
            main: vec![model, accept],
            history: history.max(1),
        })
    }

    /// Starts the TCP server on `addr` with no model thread and no clock of its own: its
    /// frames are the ones the caller [`publish`](Self::publish)es, one per tracker frame of
    /// the caller's clock (the simulated OR's tracker, so that the procedure over the wire has
    /// one world and stays deterministic). No frame exists before the first publish.
    ///
    /// # Errors
    /// Binding the listener, or the accept thread that failed to start.
    pub fn start_stepped(addr: SocketAddr, cfg: &NdiEmulatorConfig) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        listener.set_nonblocking(true)?;
        let addr = listener.local_addr()?;
        let shared = Arc::new(Shared::new(cfg));
        let (tx, _rx) = mpsc::channel();
        let (threads, accept) = spawn_accept(listener, &shared)?;
        Ok(Self {
            shared,
            addr,
            model_tx: Mutex::new(tx),
            threads,
            main: vec![accept],
            history: cfg.history.max(1),
        })
    }

    /// Publishes the next frame of a stepped emulator ([`start_stepped`](Self::start_stepped)):
    /// `sample` (the caller's measurement: its markers, `None` for one the tracker does not
    /// see) becomes the newest frame, one model tick after the last; returns the tick. A
    /// `BX` from then on reports it (its frame number counts ticks since `TSTART:80`).
    pub fn publish(&self, sample: TrackerSample) -> u64 {
        let mut m = lock(&self.shared.model);
        let tick = m.history.back().map_or(0, |(t, _)| *t) + 1;
        m.history.push_back((tick, sample));
        while m.history.len() > self.history {
            m.history.pop_front();
        }
        tick
    }

    /// The address the TCP server listens on.
    #[must_use]
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Sets the fault switches.
    pub fn set_faults(&self, f: NdiFaults) {
        *lock(&self.shared.faults) = f;
    }

    /// The fault switches now (the one-shot ones count down).
    #[must_use]
    pub fn faults(&self) -> NdiFaults {
        lock(&self.shared.faults).clone()
    }

    /// Occludes the device marker in the model until measurement time `until_ns` (the
    /// model's clock: frame tick × 1/60 s).
    pub fn occlude_device_marker_until(&self, until_ns: u64) {
        let _ = lock(&self.model_tx).send(ModelCmd::OccludeUntil(until_ns));
    }

    /// The model's sample of `frame` (as BX reported it), if it is still in the history.
    #[must_use]
    pub fn sample_for_frame(&self, frame: u32) -> Option<TrackerSample> {
        let base = lock(&self.shared.device).frame_base;
        let tick = base + u64::from(frame);
        lock(&self.shared.model)
            .history
            .iter()
            .find(|(t, _)| *t == tick)
            .map(|(_, s)| s.clone())
    }

    /// The names of every command received so far, in order (all connections).
    #[must_use]
    pub fn commands_seen(&self) -> Vec<String> {
        lock(&self.shared.commands).clone()
    }

    /// Serves the Combined API on a serial link (e.g. the device end of a pty pair) in a
    /// thread of its own, starting at 9600 bit/s; `COMM` switches the link's speed after its
    /// `OKAY`. The link needs a read timeout (the emulator polls it for shutdown).
    ///
    /// # Errors
    /// Setting the link to 9600, or spawning the thread.
    pub fn serve_serial<S: Read + Write + BaudRate + Send + 'static>(&self, mut link: S) -> io::Result<()> {
        link.set_baud(9600)?;
        lock(&self.shared.device).serial_baud = Some(9600);
        let s = Arc::clone(&self.shared);
        let h = std::thread::Builder::new().name("ndi-serial".into()).spawn(move || {
            serve(link, &s, |link, bps| {
                link.set_baud(bps)?;
                lock(&s.device).serial_baud = Some(bps);
                Ok(())
            });
        })?;
        lock(&self.threads).push(h);
        Ok(())
    }

    /// The line speed of the serial link's emulator end (bits per second), once
    /// [`serve_serial`](Self::serve_serial) runs.
    #[must_use]
    pub fn serial_baud(&self) -> Option<u32> {
        lock(&self.shared.device).serial_baud
    }

    /// Stops the server and the model and joins every thread.
    pub fn shutdown(mut self) {
        self.stop();
    }

    fn stop(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        for h in self.main.drain(..) {
            let _ = h.join();
        }
        let hs: Vec<_> = lock(&self.threads).drain(..).collect();
        for h in hs {
            let _ = h.join();
        }
    }
}

impl Drop for NdiEmulator {
    fn drop(&mut self) {
        self.stop();
    }
}

fn run_model<S: FrameSource>(
    shared: &Shared,
    cfg: &NdiEmulatorConfig,
    mut source: S,
    rx: &Receiver<ModelCmd>,
    ready: &Sender<()>,
) {
    let rate = cfg.scenario.tracker_rate_hz.max(1.0);
    let period = Duration::from_secs_f64(1.0 / rate);
    let start = Instant::now();
    let mut tick: u64 = 0;
    while !shared.stop.load(Ordering::SeqCst) {
        while let Ok(ModelCmd::OccludeUntil(t)) = rx.try_recv() {
            source.occlude_device_marker_until(t);
        }
        tick += 1;
        let t_ns = (tick as f64 * 1e9 / rate) as u64;
        let sample = source.measure(t_ns);
        {
            let mut m = lock(&shared.model);
            m.history.push_back((tick, sample));
            while m.history.len() > cfg.history.max(1) {
                m.history.pop_front();
            }
        }
        if tick == 1 {
            let _ = ready.send(());
        }
        let next = start + period.mul_f64(tick as f64);
        let now = Instant::now();
        if next > now {
            std::thread::sleep(next - now);
        }
    }
}

/// The connection threads an emulator joins when it stops.
type ConnThreads = Arc<Mutex<Vec<JoinHandle<()>>>>;

/// Starts the accept thread on `listener`; returns the list its connection threads join and
/// its handle.
fn spawn_accept(listener: TcpListener, shared: &Arc<Shared>) -> io::Result<(ConnThreads, JoinHandle<()>)> {
    let threads = Arc::new(Mutex::new(Vec::new()));
    let s = Arc::clone(shared);
    let t = Arc::clone(&threads);
    let accept = std::thread::Builder::new()
        .name("ndi-accept".into())
        .spawn(move || accept_loop(&listener, &s, &t))?;
    Ok((threads, accept))
}

fn accept_loop(listener: &TcpListener, shared: &Arc<Shared>, threads: &Mutex<Vec<JoinHandle<()>>>) {
    while !shared.stop.load(Ordering::SeqCst) {
        match listener.accept() {
            Ok((stream, _)) => {
                let s = Arc::clone(shared);
                let spawned = std::thread::Builder::new()
                    .name("ndi-conn".into())
                    .spawn(move || serve_tcp(stream, &s));
                if let Ok(h) = spawned {
                    lock(threads).push(h);
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(5)),
            Err(_) => std::thread::sleep(Duration::from_millis(20)),
        }
    }
}

fn serve_tcp(stream: TcpStream, shared: &Shared) {
    if stream.set_nonblocking(false).is_err() || stream.set_read_timeout(Some(POLL)).is_err() {
        return;
    }
    let _ = stream.set_nodelay(true);
    serve(stream, shared, |_, _| Ok(()));
}

/// Serves one connection until it closes, a fault drops it, or the emulator stops;
/// `set_baud` carries out an accepted `COMM` once its `OKAY` is written.
fn serve<S: Read + Write>(mut link: S, shared: &Shared, mut set_baud: impl FnMut(&mut S, u32) -> io::Result<()>) {
    let mut buf: Vec<u8> = Vec::new();
    let mut chunk = [0u8; 1024];
    while !shared.stop.load(Ordering::SeqCst) {
        match link.read(&mut chunk) {
            Ok(0) => return,
            Ok(n) => buf.extend_from_slice(&chunk[..n]),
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
        while let Some(end) = buf.iter().position(|&b| b == b'\r') {
            let line: Vec<u8> = buf.drain(..=end).collect();
            let line = &line[..line.len() - 1];
            // Bytes of an aborted line (a serial break, line noise) before a command name.
            let line = line.strip_prefix(b"\n").unwrap_or(line);
            let faults = lock(&shared.faults).clone();
            if faults.drop_next {
                lock(&shared.faults).drop_next = false;
                return;
            }
            let (mut reply, new_baud) = handle_line(line, shared);
            if !faults.delay.is_zero() {
                std::thread::sleep(faults.delay.min(Duration::from_secs(10)));
            }
            if faults.corrupt_crc > 0 {
                let mut f = lock(&shared.faults);
                f.corrupt_crc = f.corrupt_crc.saturating_sub(1);
                corrupt(&mut reply);
            }
            if link.write_all(&reply).and_then(|()| link.flush()).is_err() {
                return;
            }
            if let Some(bps) = new_baud {
                // Let the OKAY leave at the old speed before switching.
                std::thread::sleep(Duration::from_millis(5));
                if set_baud(&mut link, bps).is_err() {
                    return;
                }
            }
        }
        if buf.len() > MAX_COMMAND {
            buf.clear();
            let mut r = Vec::new();
            encode_error(0x02, &mut r);
            if link.write_all(&r).is_err() {
                return;
            }
        }
    }
}

/// Flips a bit of the reply's CRC (the last two bytes of a BX reply, the last hex digit of an
/// ASCII one).
fn corrupt(reply: &mut [u8]) {
    let n = reply.len();
    if reply.starts_with(&foramen_drivers::ndi::codec::BX_START) {
        if n >= 1 {
            reply[n - 1] ^= 0x01;
        }
    } else if n >= 2 {
        reply[n - 2] = if reply[n - 2] == b'0' { b'1' } else { b'0' };
    }
}

/// The reply to one command line, and the new line speed when it was an accepted `COMM`.
fn handle_line(line: &[u8], shared: &Shared) -> (Vec<u8>, Option<u32>) {
    let mut out = Vec::new();
    let cmd = match Command::parse(line) {
        Ok(c) => c,
        Err(e) => {
            lock(&shared.commands).push(format!("<{e}>"));
            encode_error(e.device_code(), &mut out);
            return (out, None);
        }
    };
    lock(&shared.commands).push(cmd.name().to_string());
    let mut new_baud = None;
    match respond(&cmd, shared) {
        Ok(Reply::Text(t)) => {
            if let Command::Comm { baud_code, .. } = cmd {
                new_baud = baud_of_code(baud_code);
            }
            encode_reply(&t, &mut out);
        }
        Ok(Reply::Binary(b)) => out = b,
        Err(code) => encode_error(code, &mut out),
    }
    (out, new_baud)
}

enum Reply {
    Text(String),
    Binary(Vec<u8>),
}

fn okay() -> Result<Reply, u8> {
    Ok(Reply::Text("OKAY".into()))
}

fn respond(cmd: &Command, shared: &Shared) -> Result<Reply, u8> {
    let mut dev = lock(&shared.device);
    let needs_init = !matches!(
        cmd,
        Command::Init | Command::Apirev | Command::Ver(_) | Command::Comm { .. } | Command::Beep(_)
    );
    if needs_init && !dev.initialized {
        return Err(0x10);
    }
    let tool = |dev: &mut Device, h: u8| dev.tools.iter().position(|t| t.handle == h).ok_or(0x08u8);
    match cmd {
        Command::Init => {
            dev.initialized = true;
            dev.tracking = false;
            okay()
        }
        Command::Apirev => Ok(Reply::Text("G.001.005".into())),
        Command::Ver(_) => Ok(Reply::Text(
            "Foramen NDI emulator\nFreeze Tag: Foramen Emulator 001\nFreeze Date: 01.01.2026\n".into(),
        )),
        Command::Comm { .. } => okay(),
        Command::Beep(_) => Ok(Reply::Text("1".into())),
        Command::Phsr(filter) => {
            let hs: Vec<PortHandle> = dev
                .tools
                .iter()
                .filter(|t| match filter {
                    0 => true,
                    2 => !t.initialized,
                    3 => t.initialized && !t.enabled,
                    4 => t.enabled,
                    _ => false, // 01: nothing to free in the emulator
                })
                .map(|t| PortHandle {
                    handle: t.handle,
                    status: u16::try_from(port_status(t)).unwrap_or(0),
                })
                .collect();
            Ok(Reply::Text(format_phsr(&hs)))
        }
        Command::Phf(h) => {
            let i = tool(&mut dev, *h)?;
            dev.tools.remove(i);
            okay()
        }
        Command::Phrq(_) => {
            if dev.tools.len() >= MAX_TOOLS {
                return Err(0x2D);
            }
            let handle = (1..=u8::MAX)
                .find(|h| dev.tools.iter().all(|t| t.handle != *h))
                .ok_or(0x2Du8)?;
            let role = shared.roles.get(dev.requested).copied();
            dev.requested += 1;
            dev.tools.push(Tool {
                handle,
                role,
                rom: vec![0; ROM_SIZE],
                rom_written: false,
                initialized: false,
                enabled: false,
            });
            Ok(Reply::Text(format!("{handle:02X}")))
        }
        Command::Pvwr { handle, address, data } => {
            let i = tool(&mut dev, *handle)?;
            let a = usize::from(*address);
            if a % PVWR_CHUNK != 0 || a + PVWR_CHUNK > ROM_SIZE {
                return Err(0x23);
            }
            let t = &mut dev.tools[i];
            t.rom[a..a + PVWR_CHUNK].copy_from_slice(&data[..]);
            t.rom_written = true;
            okay()
        }
        Command::Pinit(h) => {
            let i = tool(&mut dev, *h)?;
            if !dev.tools[i].rom_written {
                return Err(0x0D);
            }
            dev.tools[i].initialized = true;
            okay()
        }
        Command::Pena { handle, .. } => {
            let i = tool(&mut dev, *handle)?;
            if !dev.tools[i].initialized {
                return Err(0x0E);
            }
            dev.tools[i].enabled = true;
            okay()
        }
        Command::Pdis(h) => {
            let i = tool(&mut dev, *h)?;
            dev.tools[i].enabled = false;
            okay()
        }
        Command::Tstart { reset_frame } => {
            if *reset_frame {
                dev.frame_base = lock(&shared.model).history.back().map_or(0, |(t, _)| *t);
            }
            dev.tracking = true;
            okay()
        }
        Command::Tstop => {
            dev.tracking = false;
            okay()
        }
        Command::Bx(option) => {
            if !dev.tracking {
                return Err(0x0C);
            }
            if option & !SUPPORTED_OPTIONS != 0 {
                return Err(0x23);
            }
            Ok(Reply::Binary(bx_reply(&dev, shared, *option).encode(*option)))
        }
        Command::Tx(_) | Command::Other { .. } => Err(0x01),
    }
}

fn port_status(t: &Tool) -> u32 {
    let mut s = 0;
    if t.rom_written {
        s |= port::OCCUPIED;
    }
    if t.initialized {
        s |= port::INITIALIZED;
    }
    if t.enabled {
        s |= port::ENABLED;
    }
    s
}

fn bx_reply(dev: &Device, shared: &Shared, option: u16) -> BxReply {
    let (tick, sample) = lock(&shared.model).history.back().cloned().unzip();
    let frame = u32::try_from(tick.unwrap_or(0).saturating_sub(dev.frame_base) & u64::from(u32::MAX)).unwrap_or(0);
    let faults = lock(&shared.faults).clone();
    let handles = dev
        .tools
        .iter()
        .filter(|t| t.enabled)
        .map(|t| {
            let pose = sample.as_ref().and_then(|s| match t.role {
                Some(ToolRole::DeviceMarker) => s.device_marker.map(|p| (p.translation, p.rotation_wxyz)),
                Some(ToolRole::PatientRef) => s.patient_marker.map(|p| (p.translation, p.rotation_wxyz)),
                None => None,
            });
            let out_of_volume = pose.is_some_and(|(p, _)| !shared.volume.contains(p));
            let status = if faults.disabled.contains(&t.handle) {
                HandleStatus::Disabled
            } else if faults.missing.contains(&t.handle) || pose.is_none() || out_of_volume {
                HandleStatus::Missing
            } else {
                HandleStatus::Valid
            };
            let with_data = status != HandleStatus::Disabled && option & OPT_TRANSFORMS != 0;
            BxHandle {
                handle: t.handle,
                status,
                transform: pose.filter(|_| status == HandleStatus::Valid).map(|(p, q)| Transform {
                    q: q.map(|x| x as f32),
                    t: p.map(|x| x as f32),
                    rms: shared.rms,
                }),
                port_status: with_data.then(|| port_status(t) | if out_of_volume { port::OUT_OF_VOLUME } else { 0 }),
                frame: with_data.then_some(frame),
            }
        })
        .collect();
    let mut system = 0;
    if faults.too_much_ir {
        system |= SystemStatus::TOO_MUCH_IR;
    }
    BxReply {
        handles,
        system_status: SystemStatus(system),
    }
}
