//! The NDI tracker driver: the Combined API over any [`Transport`] (TCP to a Vega, a serial
//! port to a Spectra/Vicra, a [`Transcript`](crate::transport::Transcript) in tests).

use std::io;
use std::net::{SocketAddr, TcpStream};
use std::time::{Duration, Instant};

use foramen_controller::event::TrackerSample;
use foramen_geometry::RawPose;

use super::bx::{BxError, BxHandle, BxReply, HandleStatus, SystemStatus};
use super::codec::{
    CodecError, Command, Frame, PVWR_CHUNK, Priority, ROM_SIZE, ReplyDecoder, baud_of_code, check_ascii_reply,
    parse_phrq, parse_phsr,
};
use crate::{DeviceError, ErrorKind, Nanos, Tracker, transport::Transport};

/// The default Vega port.
pub const VEGA_PORT: u16 = 8765;

/// The port description `PHRQ` sends for a passive (wireless) tool: any hardware, system,
/// port, channel; tool type 1.
pub const PASSIVE_TOOL: &str = "*********1****";

/// A driver error.
#[derive(Debug, thiserror::Error)]
pub enum NdiError {
    /// The transport failed.
    #[error("NDI {during}: transport error: {source}")]
    Io {
        /// What the driver was doing.
        during: String,
        /// The I/O error.
        source: io::Error,
    },
    /// The device closed the connection.
    #[error("NDI {during}: the device closed the connection")]
    Closed {
        /// What the driver was doing.
        during: String,
    },
    /// No whole reply within the reply timeout.
    #[error("NDI {command}: no reply within {timeout_ms} ms")]
    Timeout {
        /// The command sent.
        command: String,
        /// The timeout.
        timeout_ms: u128,
    },
    /// A reply that does not parse (bad CRC, malformed), or the device's `ERRORxx`.
    #[error("NDI {command}: {source}")]
    Codec {
        /// The command sent.
        command: String,
        /// The codec error.
        source: CodecError,
    },
    /// A BX body that does not parse.
    #[error("NDI {command}: {source}")]
    Bx {
        /// The command sent.
        command: String,
        /// The BX error.
        source: BxError,
    },
    /// A binary reply to an ASCII command or the reverse, or `OKAY` expected and not got.
    #[error("NDI {command}: unexpected reply {got:?}")]
    UnexpectedReply {
        /// The command sent.
        command: String,
        /// What came back (text, or "a BX binary reply").
        got: String,
    },
    /// A frame number lower than the last one (out of order).
    #[error("NDI BX frame number {got} is before the last frame {last} (out of order)")]
    FrameOutOfOrder {
        /// The last frame number accepted.
        last: u32,
        /// The one received.
        got: u32,
    },
    /// A BX reply without a frame number (every handle disabled, or option 0x0001 missing).
    #[error("NDI BX reply has no frame number (every listed handle is disabled)")]
    NoFrameNumber,
    /// A tool definition larger than the 1024 bytes `PVWR` writes.
    #[error("NDI tool definition of {len} bytes exceeds the {max}-byte SROM")]
    RomTooLarge {
        /// Its length.
        len: usize,
        /// The maximum.
        max: usize,
    },
    /// A frame was polled while the tracker is not tracking.
    #[error("NDI: not tracking (call start_tracking first)")]
    NotTracking,
    /// An unknown `COMM` baud code.
    #[error("NDI COMM: unknown baud code {code:#x}")]
    BadBaudCode {
        /// The code.
        code: u8,
    },
}

impl DeviceError for NdiError {
    fn kind(&self) -> ErrorKind {
        match self {
            NdiError::Io { .. } | NdiError::Closed { .. } => ErrorKind::Disconnected,
            NdiError::Timeout { .. } => ErrorKind::Timeout,
            NdiError::Codec {
                source: CodecError::Device { .. },
                ..
            }
            | NdiError::RomTooLarge { .. }
            | NdiError::NotTracking
            | NdiError::BadBaudCode { .. } => ErrorKind::Refused,
            NdiError::Codec { .. }
            | NdiError::Bx { .. }
            | NdiError::UnexpectedReply { .. }
            | NdiError::FrameOutOfOrder { .. }
            | NdiError::NoFrameNumber => ErrorKind::Protocol,
        }
    }
}

/// Which marker of the procedure a tool is.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ToolRole {
    /// The injector's marker (`DF`).
    DeviceMarker,
    /// The patient reference (`SF`).
    PatientRef,
}

/// Driver settings.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct NdiConfig {
    /// How long a reply may take.
    pub reply_timeout: Duration,
    /// The tracker's frame rate (Hz): 60 for Polaris (frame numbers count 60 Hz frames).
    pub frame_rate_hz: u32,
    /// Subtracted from the clock mapping (ns): the tracker's measurement-to-reply latency
    /// beyond the fastest round trip seen (0: a frame is stamped at its earliest possible
    /// arrival).
    pub latency_ns: u64,
    /// The BX reply option polled (0x0801: transforms + status + frame numbers, and tools
    /// out of volume as scikit-surgerynditracker does).
    pub bx_option: u16,
}

impl Default for NdiConfig {
    fn default() -> Self {
        Self {
            reply_timeout: Duration::from_secs(2),
            frame_rate_hz: 60,
            latency_ns: 0,
            bx_option: 0x0801,
        }
    }
}

/// A transport whose line speed can be changed (a serial port), for `COMM`.
pub trait BaudRate {
    /// Sets the local line speed (bits per second).
    ///
    /// # Errors
    /// The port's error.
    fn set_baud(&mut self, bps: u32) -> io::Result<()>;
}

#[cfg(unix)]
impl BaudRate for serialport::TTYPort {
    fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        serialport::SerialPort::set_baud_rate(self, bps).map_err(io::Error::from)
    }
}

impl BaudRate for Box<dyn serialport::SerialPort> {
    fn set_baud(&mut self, bps: u32) -> io::Result<()> {
        self.set_baud_rate(bps).map_err(io::Error::from)
    }
}

/// Connects to a Vega (or an emulator) over TCP with a short read timeout, so that the
/// driver's reply timeout governs.
///
/// # Errors
/// The connection's error.
pub fn connect_tcp(addr: SocketAddr, timeout: Duration) -> io::Result<TcpStream> {
    let s = TcpStream::connect_timeout(&addr, timeout)?;
    s.set_read_timeout(Some(Duration::from_millis(50)))?;
    s.set_write_timeout(Some(timeout))?;
    s.set_nodelay(true)?;
    Ok(s)
}

#[cfg(unix)]
/// Opens a serial port at the Combined API's power-up 9600 8N1, with a short read timeout.
///
/// # Errors
/// The port's error.
pub fn open_serial(path: &str) -> io::Result<serialport::TTYPort> {
    serialport::new(path, 9600)
        .timeout(Duration::from_millis(50))
        .open_native()
        .map_err(io::Error::from)
}

/// The NDI Combined API driver.
///
/// Set-up: [`init`](Self::init), [`load_tool`](Self::load_tool) per ROM (PHRQ, 16 × PVWR,
/// PINIT, PENA), [`assign`](Self::assign) the handles to roles, [`start_tracking`](
/// Self::start_tracking); then [`Tracker::poll_frame`] sends `BX` and turns the reply into a
/// [`TrackerSample`].
///
/// Frames: a frame number equal to the last one (polled faster than 60 Hz) is dropped
/// (`Ok(None)`); a lower one is [`NdiError::FrameOutOfOrder`]. The clock: frame `f` is stamped
/// `f / rate + offset - latency_ns` where `offset` is the smallest `arrival - f / rate` seen
/// (the procedure time `now` passed to `poll_frame` is the arrival): stamps advance at the
/// tracker's 60 Hz, never exceed the arrival and never go backwards. `TSTART:80` resets the
/// frame counter and with it the mapping.
///
/// After a reply timeout the connection may hold a late reply; reconnect (a new driver).
pub struct NdiTracker<T: Transport> {
    io: T,
    dec: ReplyDecoder,
    cfg: NdiConfig,
    out: Vec<u8>,
    device_handle: Option<u8>,
    patient_handle: Option<u8>,
    tracking: bool,
    last_frame: Option<u32>,
    offset: Option<i128>,
    system_status: SystemStatus,
    last_reply: Option<BxReply>,
}

impl<T: Transport> NdiTracker<T> {
    /// A driver over `io`.
    pub fn new(io: T, cfg: NdiConfig) -> Self {
        Self {
            io,
            dec: ReplyDecoder::new(),
            cfg,
            out: Vec::new(),
            device_handle: None,
            patient_handle: None,
            tracking: false,
            last_frame: None,
            offset: None,
            system_status: SystemStatus::default(),
            last_reply: None,
        }
    }

    /// The transport.
    pub fn transport(&self) -> &T {
        &self.io
    }

    /// The transport, to end a test's transcript or reconfigure a port.
    pub fn into_transport(self) -> T {
        self.io
    }

    /// The last system status received.
    #[must_use]
    pub fn system_status(&self) -> SystemStatus {
        self.system_status
    }

    /// The last BX reply received (port status and every handle's entry).
    #[must_use]
    pub fn last_reply(&self) -> Option<&BxReply> {
        self.last_reply.as_ref()
    }

    fn send(&mut self, cmd: &Command) -> Result<(), NdiError> {
        self.out.clear();
        cmd.encode(&mut self.out);
        let during = cmd.name().to_string();
        self.io
            .write_all(&self.out)
            .and_then(|()| self.io.flush())
            .map_err(|source| NdiError::Io { during, source })
    }

    fn read_frame(&mut self, command: &str) -> Result<Frame, NdiError> {
        let deadline = Instant::now() + self.cfg.reply_timeout;
        let mut buf = [0u8; 2048];
        loop {
            match self.dec.next_frame() {
                Ok(Some(f)) => return Ok(f),
                Ok(None) => {}
                Err(source) => {
                    return Err(NdiError::Codec {
                        command: command.to_string(),
                        source,
                    });
                }
            }
            if Instant::now() >= deadline {
                return Err(NdiError::Timeout {
                    command: command.to_string(),
                    timeout_ms: self.cfg.reply_timeout.as_millis(),
                });
            }
            match self.io.read(&mut buf) {
                Ok(0) => {
                    return Err(NdiError::Closed {
                        during: command.to_string(),
                    });
                }
                Ok(n) => self.dec.feed(&buf[..n]),
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_micros(200)),
                Err(e) if matches!(e.kind(), io::ErrorKind::TimedOut | io::ErrorKind::Interrupted) => {}
                Err(source) => {
                    return Err(NdiError::Io {
                        during: command.to_string(),
                        source,
                    });
                }
            }
        }
    }

    /// Sends an ASCII-answered command and returns the reply's text (CRC checked).
    ///
    /// # Errors
    /// Transport, timeout, a malformed reply, a binary reply, or the device's `ERRORxx`.
    pub fn command(&mut self, cmd: &Command) -> Result<String, NdiError> {
        self.send(cmd)?;
        let name = cmd.name().to_string();
        match self.read_frame(&name)? {
            Frame::Ascii(line) => check_ascii_reply(&line).map_err(|source| NdiError::Codec { command: name, source }),
            Frame::Binary(_) => Err(NdiError::UnexpectedReply {
                command: name,
                got: "a BX binary reply".into(),
            }),
        }
    }

    fn okay(&mut self, cmd: &Command) -> Result<(), NdiError> {
        let text = self.command(cmd)?;
        if text == "OKAY" {
            Ok(())
        } else {
            Err(NdiError::UnexpectedReply {
                command: cmd.name().to_string(),
                got: text,
            })
        }
    }

    /// `INIT:`.
    ///
    /// # Errors
    /// As [`command`](Self::command), or a reply other than `OKAY`.
    pub fn init(&mut self) -> Result<(), NdiError> {
        self.okay(&Command::Init)
    }

    /// `PHSR:xx`: the port handles matching `filter`.
    ///
    /// # Errors
    /// As [`command`](Self::command), or a malformed reply.
    pub fn port_handles(&mut self, filter: u8) -> Result<Vec<super::codec::PortHandle>, NdiError> {
        let text = self.command(&Command::Phsr(filter))?;
        parse_phsr(&text).map_err(|source| NdiError::Codec {
            command: "PHSR".into(),
            source,
        })
    }

    /// Frees every handle the tracker reports as to be freed (`PHSR:01`, then `PHF` each).
    ///
    /// # Errors
    /// As [`command`](Self::command).
    pub fn free_stale_handles(&mut self) -> Result<usize, NdiError> {
        let hs = self.port_handles(0x01)?;
        for h in &hs {
            self.okay(&Command::Phf(h.handle))?;
        }
        Ok(hs.len())
    }

    /// Loads a passive tool's definition (`.rom`, at most 1024 bytes): `PHRQ`, 16 × `PVWR` of
    /// the zero-padded 1024 bytes in 64-byte chunks (as ndicapi's `ndiPVWRFromFile`),
    /// `PINIT`, `PENA` with `priority`; returns the handle.
    ///
    /// # Errors
    /// A definition over 1024 bytes, or any command's error.
    pub fn load_tool(&mut self, rom: &[u8], priority: Priority) -> Result<u8, NdiError> {
        if rom.len() > ROM_SIZE {
            return Err(NdiError::RomTooLarge {
                len: rom.len(),
                max: ROM_SIZE,
            });
        }
        let text = self.command(&Command::Phrq(PASSIVE_TOOL.into()))?;
        let handle = parse_phrq(&text).map_err(|source| NdiError::Codec {
            command: "PHRQ".into(),
            source,
        })?;
        let mut padded = [0u8; ROM_SIZE];
        padded[..rom.len()].copy_from_slice(rom);
        for (i, chunk) in padded.chunks(PVWR_CHUNK).enumerate() {
            let mut data = Box::new([0u8; PVWR_CHUNK]);
            data.copy_from_slice(chunk);
            self.okay(&Command::Pvwr {
                handle,
                address: u16::try_from(i * PVWR_CHUNK).unwrap_or(u16::MAX),
                data,
            })?;
        }
        self.okay(&Command::Pinit(handle))?;
        self.okay(&Command::Pena { handle, priority })?;
        Ok(handle)
    }

    /// Assigns a loaded tool's handle to a role (which marker of the sample it is).
    pub fn assign(&mut self, role: ToolRole, handle: u8) {
        match role {
            ToolRole::DeviceMarker => self.device_handle = Some(handle),
            ToolRole::PatientRef => self.patient_handle = Some(handle),
        }
    }

    /// `TSTART:` (`TSTART:80` with `reset_frame`, which also resets the clock mapping).
    ///
    /// # Errors
    /// As [`command`](Self::command).
    pub fn start_tracking(&mut self, reset_frame: bool) -> Result<(), NdiError> {
        self.okay(&Command::Tstart { reset_frame })?;
        self.tracking = true;
        if reset_frame {
            self.last_frame = None;
            self.offset = None;
        }
        Ok(())
    }

    /// `TSTOP:`.
    ///
    /// # Errors
    /// As [`command`](Self::command).
    pub fn stop_tracking(&mut self) -> Result<(), NdiError> {
        self.tracking = false;
        self.okay(&Command::Tstop)
    }

    /// `BX` with the configured option: one parsed reply (the system status is kept).
    ///
    /// # Errors
    /// Transport, timeout, bad CRCs, a malformed body, an ASCII reply (the device's
    /// `ERRORxx`, or anything else).
    pub fn bx(&mut self) -> Result<BxReply, NdiError> {
        let option = self.cfg.bx_option;
        self.send(&Command::Bx(option))?;
        match self.read_frame("BX")? {
            Frame::Binary(body) => {
                let r = BxReply::decode(&body, option).map_err(|source| NdiError::Bx {
                    command: "BX".into(),
                    source,
                })?;
                self.system_status = r.system_status;
                Ok(r)
            }
            Frame::Ascii(line) => match check_ascii_reply(&line) {
                Err(source) => Err(NdiError::Codec {
                    command: "BX".into(),
                    source,
                }),
                Ok(text) => Err(NdiError::UnexpectedReply {
                    command: "BX".into(),
                    got: text,
                }),
            },
        }
    }

    fn period_ns(&self) -> i128 {
        1_000_000_000 / i128::from(self.cfg.frame_rate_hz.max(1))
    }

    fn frame_ns(&self, frame: u32) -> i128 {
        i128::from(frame) * 1_000_000_000 / i128::from(self.cfg.frame_rate_hz.max(1))
    }

    /// The procedure time of `frame` under the current mapping.
    fn stamp(&self, frame: u32) -> Nanos {
        let t = self.frame_ns(frame) + self.offset.unwrap_or(0) - i128::from(self.cfg.latency_ns);
        u64::try_from(t.max(0)).unwrap_or(u64::MAX)
    }

    /// Turns a BX reply that arrived at `now` into a sample (or `None` for a repeated frame).
    ///
    /// # Errors
    /// A frame number before the last one, or none at all.
    pub fn sample_from(&mut self, r: &BxReply, now: Nanos) -> Result<Option<TrackerSample>, NdiError> {
        let frame = r
            .handles
            .iter()
            .filter_map(|h| h.frame)
            .max()
            .ok_or(NdiError::NoFrameNumber)?;
        if let Some(last) = self.last_frame {
            if frame == last {
                return Ok(None);
            }
            if frame < last {
                return Err(NdiError::FrameOutOfOrder { last, got: frame });
            }
        }
        let arrival_offset = i128::from(now) - self.frame_ns(frame);
        self.offset = Some(self.offset.map_or(arrival_offset, |o| o.min(arrival_offset)));
        self.last_frame = Some(frame);
        let find = |h: Option<u8>| -> Option<&BxHandle> { h.and_then(|h| r.handles.iter().find(|e| e.handle == h)) };
        let pose = |e: Option<&BxHandle>| {
            e.filter(|e| e.status == HandleStatus::Valid)
                .and_then(|e| e.transform)
                .map(|t| {
                    (
                        [f64::from(t.t[0]), f64::from(t.t[1]), f64::from(t.t[2])],
                        [
                            f64::from(t.q[0]),
                            f64::from(t.q[1]),
                            f64::from(t.q[2]),
                            f64::from(t.q[3]),
                        ],
                    )
                })
        };
        let device = pose(find(self.device_handle));
        let patient = pose(find(self.patient_handle));
        Ok(Some(TrackerSample {
            time_ns: self.stamp(frame),
            frame,
            device_marker: device.map(|(t, q)| RawPose::new(t, q)),
            patient_marker: patient.map(|(t, q)| RawPose::new(t, q)),
        }))
    }
}

impl<T: Transport + BaudRate> NdiTracker<T> {
    /// `COMM:` (serial only): asks the tracker for `baud_code` 8N1 without handshake, then
    /// switches the local port once it answered `OKAY`.
    ///
    /// # Errors
    /// An unknown code, the command's error, or the port's.
    pub fn comm(&mut self, baud_code: u8) -> Result<(), NdiError> {
        let bps = baud_of_code(baud_code).ok_or(NdiError::BadBaudCode { code: baud_code })?;
        self.okay(&Command::Comm {
            baud_code,
            handshake: false,
        })?;
        self.io.set_baud(bps).map_err(|source| NdiError::Io {
            during: "COMM".into(),
            source,
        })
    }
}

impl<T: Transport> Tracker for NdiTracker<T> {
    type Error = NdiError;

    /// The predicted arrival of the next frame (one tracker period after the last one's
    /// stamp, plus the latency), once a frame has been received; a polled device, so before
    /// that `None`.
    fn next_due(&self) -> Option<Nanos> {
        let last = self.last_frame?;
        let t = self.frame_ns(last) + self.period_ns() + self.offset.unwrap_or(0);
        Some(u64::try_from(t.max(0)).unwrap_or(u64::MAX))
    }

    /// Polls one `BX` reply (blocking for at most the reply timeout) and returns its frame,
    /// or `None` when the tracker has not measured a new one since the last poll.
    fn poll_frame(&mut self, now: Nanos) -> Result<Option<TrackerSample>, NdiError> {
        if !self.tracking {
            return Err(NdiError::NotTracking);
        }
        let r = self.bx()?;
        let s = self.sample_from(&r, now);
        self.last_reply = Some(r);
        s
    }
}

#[cfg(test)]
mod tests {
    use super::super::bx::{BxHandle, BxReply, HandleStatus, SystemStatus, Transform, port};
    use super::super::codec::{encode_error, encode_reply};
    use super::*;
    use crate::transport::{Step, Transcript};

    fn cmd(c: &Command) -> Step {
        let mut v = Vec::new();
        c.encode(&mut v);
        Step::Expect(v)
    }
    fn reply(text: &str) -> Step {
        let mut v = Vec::new();
        encode_reply(text, &mut v);
        Step::Reply(v)
    }
    fn fast() -> NdiConfig {
        NdiConfig {
            reply_timeout: Duration::from_millis(100),
            ..NdiConfig::default()
        }
    }
    fn bx_reply(frame: u32, device: HandleStatus, system: u16) -> BxReply {
        BxReply {
            handles: vec![
                BxHandle {
                    handle: 1,
                    status: device,
                    transform: (device == HandleStatus::Valid).then_some(Transform {
                        q: [0.0, 1.0, 0.0, 0.0],
                        t: [100.0, -50.5, -1800.25],
                        rms: 0.1,
                    }),
                    port_status: (device != HandleStatus::Disabled).then_some(0x31),
                    frame: (device != HandleStatus::Disabled).then_some(frame),
                },
                BxHandle {
                    handle: 2,
                    status: HandleStatus::Valid,
                    transform: Some(Transform {
                        q: [1.0, 0.0, 0.0, 0.0],
                        t: [-10.0, 20.0, -1500.0],
                        rms: 0.2,
                    }),
                    port_status: Some(port::OCCUPIED | port::INITIALIZED | port::ENABLED),
                    frame: Some(frame),
                },
            ],
            system_status: SystemStatus(system),
        }
    }

    #[test]
    fn the_setup_sequence_has_the_exact_bytes() {
        // The note's verified bytes: INIT:E3A5\r → OKAYA896\r.
        let rom: Vec<u8> = (0..100u8).collect();
        let mut steps = vec![
            Step::Expect(b"INIT:E3A5\r".to_vec()),
            Step::Reply(b"OKAYA896\r".to_vec()),
            cmd(&Command::Phsr(1)),
            reply("0103001"),
            cmd(&Command::Phf(3)),
            reply("OKAY"),
            Step::Expect(
                b"PHRQ:*********1****"
                    .iter()
                    .copied()
                    .chain(b"".iter().copied())
                    .collect(),
            ),
        ];
        // PHRQ's CRC and CR.
        let mut phrq = Vec::new();
        Command::Phrq(PASSIVE_TOOL.into()).encode(&mut phrq);
        steps.pop();
        steps.push(Step::Expect(phrq));
        steps.push(reply("01"));
        let mut padded = rom.clone();
        padded.resize(1024, 0);
        for (i, c) in padded.chunks(64).enumerate() {
            let mut data = Box::new([0u8; 64]);
            data.copy_from_slice(c);
            steps.push(cmd(&Command::Pvwr {
                handle: 1,
                address: (i * 64) as u16,
                data,
            }));
            steps.push(reply("OKAY"));
        }
        steps.extend([
            cmd(&Command::Pinit(1)),
            reply("OKAY"),
            cmd(&Command::Pena {
                handle: 1,
                priority: Priority::Dynamic,
            }),
            reply("OKAY"),
            cmd(&Command::Tstart { reset_frame: true }),
            reply("OKAY"),
        ]);
        let mut d = NdiTracker::new(Transcript::new(steps), fast());
        d.init().unwrap();
        assert_eq!(d.free_stale_handles().unwrap(), 1);
        assert_eq!(d.load_tool(&rom, Priority::Dynamic).unwrap(), 1);
        d.start_tracking(true).unwrap();
        assert!(d.into_transport().is_done());
        // The 1st PVWR as ndicapi writes it.
        let mut v = Vec::new();
        let mut data = Box::new([0u8; 64]);
        data.copy_from_slice(&padded[..64]);
        Command::Pvwr {
            handle: 1,
            address: 0,
            data,
        }
        .encode(&mut v);
        assert!(v.starts_with(b"PVWR:010000000102030405"));
        assert_eq!(v.len(), 5 + 2 + 4 + 128 + 4 + 1);
    }

    fn tracking_driver(replies: Vec<Step>) -> NdiTracker<Transcript> {
        let mut steps = vec![cmd(&Command::Tstart { reset_frame: false }), reply("OKAY")];
        steps.extend(replies);
        let mut d = NdiTracker::new(Transcript::new(steps), fast());
        d.assign(ToolRole::DeviceMarker, 1);
        d.assign(ToolRole::PatientRef, 2);
        d.start_tracking(false).unwrap();
        d
    }

    #[test]
    fn bx_frames_become_samples_with_missing_markers_and_a_60_hz_clock() {
        let bx = cmd(&Command::Bx(0x0801));
        let mut steps = Vec::new();
        for (f, s, sys) in [
            (600, HandleStatus::Valid, 0),
            (600, HandleStatus::Valid, 0),
            (603, HandleStatus::Missing, 0),
            (604, HandleStatus::Disabled, SystemStatus::TOO_MUCH_IR),
        ] {
            steps.push(bx.clone());
            steps.push(Step::Reply(bx_reply(f, s, sys).encode(0x0801)));
        }
        let mut d = tracking_driver(steps);
        let s = d.poll_frame(1_000_000_000).unwrap().unwrap();
        assert_eq!(s.frame, 600);
        assert_eq!(s.time_ns, 1_000_000_000);
        let m = s.device_marker.unwrap();
        assert_eq!(m.translation, [100.0, -50.5, -1800.25]);
        assert_eq!(m.rotation_wxyz, [0.0, 1.0, 0.0, 0.0]);
        assert_eq!(s.patient_marker.unwrap().translation, [-10.0, 20.0, -1500.0]);
        // The same frame again: dropped.
        assert_eq!(d.poll_frame(1_005_000_000).unwrap(), None);
        assert_eq!(d.next_due(), Some(1_016_666_666));
        // Three frames later, arriving late: stamped on the 60 Hz clock, device missing.
        let s = d.poll_frame(1_060_000_000).unwrap().unwrap();
        assert_eq!(s.frame, 603);
        assert_eq!(s.time_ns, 1_050_000_000);
        assert!(s.device_marker.is_none());
        assert!(s.patient_marker.is_some());
        // Disabled device tool, too much IR surfaced.
        let s = d.poll_frame(1_070_000_000).unwrap().unwrap();
        assert_eq!(s.time_ns, 1_066_666_666);
        assert!(s.device_marker.is_none());
        assert!(d.system_status().has(SystemStatus::TOO_MUCH_IR));
        assert!(d.into_transport().is_done());
    }

    #[test]
    fn an_early_frame_moves_the_clock_back_never_past_arrival() {
        let bx = cmd(&Command::Bx(0x0801));
        let mut steps = Vec::new();
        for f in [60, 61] {
            steps.push(bx.clone());
            steps.push(Step::Reply(bx_reply(f, HandleStatus::Valid, 0).encode(0x0801)));
        }
        let mut d = tracking_driver(steps);
        // Frame 60 arrives 10 ms late (delayed), frame 61 on time.
        assert_eq!(d.poll_frame(2_010_000_000).unwrap().unwrap().time_ns, 2_010_000_000);
        let s = d.poll_frame(2_016_666_666).unwrap().unwrap();
        assert_eq!(s.time_ns, 2_016_666_666);
    }

    #[test]
    fn bad_replies_are_typed_errors_of_the_right_kind() {
        let bx = cmd(&Command::Bx(0x0801));
        let mut bad_crc = bx_reply(10, HandleStatus::Valid, 0).encode(0x0801);
        let n = bad_crc.len();
        bad_crc[n - 1] ^= 0x40;
        let mut err = Vec::new();
        encode_error(0x0C, &mut err);
        let steps = vec![
            bx.clone(),
            Step::Reply(bx_reply(10, HandleStatus::Valid, 0).encode(0x0801)),
            bx.clone(),
            Step::Reply(bx_reply(9, HandleStatus::Valid, 0).encode(0x0801)),
            bx.clone(),
            Step::Reply(bad_crc),
            bx.clone(),
            Step::Reply(err),
            bx.clone(),
            reply("OKAY"),
            bx.clone(),
            Step::Reply(b"OKAYA897\r".to_vec()),
            bx.clone(),
        ];
        let mut d = tracking_driver(steps);
        assert_eq!(d.poll_frame(0).unwrap().unwrap().frame, 10);
        let e = d.poll_frame(1).unwrap_err();
        assert!(matches!(e, NdiError::FrameOutOfOrder { last: 10, got: 9 }), "{e}");
        assert_eq!(e.kind(), ErrorKind::Protocol);
        let e = d.poll_frame(2).unwrap_err();
        assert!(e.to_string().contains("BX body: CRC mismatch"), "{e}");
        assert_eq!(e.kind(), ErrorKind::Protocol);
        let e = d.poll_frame(3).unwrap_err();
        assert_eq!(
            e.to_string(),
            "NDI BX: NDI device error 0x0C: Command is invalid while in the current mode"
        );
        assert_eq!(e.kind(), ErrorKind::Refused);
        let e = d.poll_frame(4).unwrap_err();
        assert!(matches!(e, NdiError::UnexpectedReply { .. }), "{e}");
        let e = d.poll_frame(5).unwrap_err();
        assert!(
            matches!(
                e,
                NdiError::Codec {
                    source: CodecError::BadCrc { .. },
                    ..
                }
            ),
            "{e}"
        );
        // No reply: the transcript holds the BX and then ends, a closed connection.
        let e = d.poll_frame(6).unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    }

    #[test]
    fn a_silent_device_times_out_and_polling_before_tstart_is_refused() {
        let mut d = NdiTracker::new(
            Transcript::new([Step::Expect(b"INIT:E3A5\r".to_vec()), Step::Expect(b"x".to_vec())]),
            fast(),
        );
        let e = d.init().unwrap_err();
        assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
        let mut d = NdiTracker::new(Transcript::new([]), fast());
        assert_eq!(d.poll_frame(0).unwrap_err().kind(), ErrorKind::Refused);
        let e = d.load_tool(&[0u8; 1025], Priority::Dynamic).unwrap_err();
        assert!(matches!(e, NdiError::RomTooLarge { len: 1025, .. }));
    }
}
