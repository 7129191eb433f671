//! The UR robot driver: RTDE state in, joint-velocity commands out through the input registers
//! our URScript program reads.

use std::io;
use std::net::{SocketAddr, TcpStream};
use std::time::Duration;

use foramen_controller::event::RobotState;
use thiserror::Error;

use super::rtde::{
    ClientMessage, ControllerMessage, Decoder, FieldType, PROTOCOL_VERSION, RecipeField, RtdeError, TextMessage, Value,
    decode_values, encode_values,
};
use super::{CMD_KEEP_ALIVE, CMD_SPEEDJ, CMD_STOP, REG_ACCEL, REG_COMMAND, REG_COUNTER, REG_HOLD, REG_QD};
use crate::transport::Transport;
use crate::{DeviceError, ErrorKind, Nanos, Robot};

/// How long (controller s) a keep-alive waits for the program to take the last command before
/// it overwrites it anyway: half the watchdog's period.
pub const KEEP_ALIVE_GRACE_S: f64 = 0.5 / super::WATCHDOG_HZ;

/// The output recipe the driver asks for, in order.
pub const OUTPUT_NAMES: [&str; 10] = [
    "timestamp",
    "actual_q",
    "actual_qd",
    "actual_TCP_pose",
    "robot_mode",
    "safety_mode",
    "safety_status_bits",
    "runtime_state",
    "robot_status_bits",
    "output_int_register_24",
];

const OUTPUT_TYPES: [FieldType; 10] = [
    FieldType::Double,
    FieldType::Vector6d,
    FieldType::Vector6d,
    FieldType::Vector6d,
    FieldType::Int32,
    FieldType::Int32,
    FieldType::Uint32,
    FieldType::Uint32,
    FieldType::Uint32,
    FieldType::Int32,
];

/// The input recipe the driver writes, in order: command, counter, qd[6], hold, acceleration.
#[must_use]
pub fn input_names() -> Vec<String> {
    let mut v = vec![
        format!("input_int_register_{REG_COMMAND}"),
        format!("input_int_register_{REG_COUNTER}"),
    ];
    v.extend((0..6).map(|i| format!("input_double_register_{}", REG_QD + i)));
    v.push(format!("input_double_register_{REG_HOLD}"));
    v.push(format!("input_double_register_{REG_ACCEL}"));
    v
}

fn input_types() -> Vec<FieldType> {
    let mut v = vec![FieldType::Int32, FieldType::Int32];
    v.extend([FieldType::Double; 8]);
    v
}

/// A UR driver error.
#[derive(Debug, Error)]
pub enum UrError {
    /// The transport failed.
    #[error("UR RTDE: {op}: {source}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The transport's error.
        source: io::Error,
    },
    /// The controller closed the connection.
    #[error("UR RTDE: the controller closed the connection while {op}")]
    Closed {
        /// What was being done.
        op: &'static str,
    },
    /// The controller's bytes do not parse.
    #[error("UR RTDE: {0}")]
    Codec(#[from] RtdeError),
    /// The controller sent a package that does not belong at this point.
    #[error("UR RTDE: expected {expected}, the controller sent {got}")]
    Unexpected {
        /// What was expected.
        expected: &'static str,
        /// What arrived (its type).
        got: String,
    },
    /// The controller refused the protocol version.
    #[error("UR RTDE: the controller refused protocol version {0}")]
    VersionRefused(u16),
    /// A requested field does not exist on this controller.
    #[error("UR RTDE: the controller has no field {0:?} (NOT_FOUND)")]
    NotFound(String),
    /// An input register is written by another client.
    #[error("UR RTDE: input {0:?} is in use by another client (IN_USE)")]
    InUse(String),
    /// A field's type differs from what the driver decodes it as.
    #[error("UR RTDE: field {name:?} is {got}, the driver expects {expected}")]
    FieldType {
        /// The field.
        name: String,
        /// The controller's type.
        got: &'static str,
        /// The driver's.
        expected: &'static str,
    },
    /// The recipe reply has a different number of fields than were requested.
    #[error("UR RTDE: {what} reply lists {got} fields for {asked} names")]
    RecipeLength {
        /// Output or input.
        what: &'static str,
        /// Fields in the reply.
        got: usize,
        /// Names requested.
        asked: usize,
    },
    /// The controller refused to start or pause streaming.
    #[error("UR RTDE: the controller refused to {0}")]
    Refused(&'static str),
    /// A command argument is not a finite number.
    #[error("UR: joint velocity {index} is {value}, not a finite number")]
    BadCommand {
        /// The joint.
        index: usize,
        /// Its value.
        value: f64,
    },
}

/// The `ErrorKind` of an I/O error.
pub(crate) fn io_kind(e: &io::Error) -> ErrorKind {
    match e.kind() {
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock => ErrorKind::Timeout,
        io::ErrorKind::InvalidData => ErrorKind::Protocol,
        io::ErrorKind::ConnectionReset
        | io::ErrorKind::ConnectionAborted
        | io::ErrorKind::ConnectionRefused
        | io::ErrorKind::NotConnected
        | io::ErrorKind::BrokenPipe
        | io::ErrorKind::UnexpectedEof => ErrorKind::Disconnected,
        _ => ErrorKind::Other,
    }
}

impl DeviceError for UrError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Io { source, .. } => io_kind(source),
            Self::Closed { .. } => ErrorKind::Disconnected,
            Self::Codec(_) | Self::Unexpected { .. } | Self::FieldType { .. } | Self::RecipeLength { .. } => {
                ErrorKind::Protocol
            }
            Self::VersionRefused(_)
            | Self::NotFound(_)
            | Self::InUse(_)
            | Self::Refused(_)
            | Self::BadCommand { .. } => ErrorKind::Refused,
        }
    }
}

/// How the driver sets up the connection.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct UrConfig {
    /// The output frequency asked for (Hz); `None`: the controller's maximum (125 Hz CB3,
    /// 500 Hz e-Series, from the major version of its `v` reply).
    pub frequency_hz: Option<f64>,
    /// The joint acceleration passed to `speedj` (rad/s²).
    pub acceleration: f64,
}

impl Default for UrConfig {
    fn default() -> Self {
        Self {
            frequency_hz: None,
            acceleration: 2.5,
        }
    }
}

/// One decoded RTDE state package.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct UrStatus {
    /// Controller time (s since it started).
    pub timestamp: f64,
    /// Joint positions (rad).
    pub q: [f64; 6],
    /// Joint velocities (rad/s).
    pub qd: [f64; 6],
    /// TCP pose: x, y, z (m), rotation vector (rad).
    pub tcp_pose: [f64; 6],
    /// `robot_mode`.
    pub robot_mode: i32,
    /// `safety_mode`.
    pub safety_mode: i32,
    /// `safety_status_bits`.
    pub safety_status_bits: u32,
    /// `runtime_state`.
    pub runtime_state: u32,
    /// `robot_status_bits`.
    pub robot_status_bits: u32,
    /// The last command counter the program took (`output_int_register_24`).
    pub ack: i32,
}

impl UrStatus {
    fn from_values(v: &[Value]) -> Option<Self> {
        let [
            Value::Double(timestamp),
            Value::Vector6d(q),
            Value::Vector6d(qd),
            Value::Vector6d(tcp_pose),
            Value::Int32(robot_mode),
            Value::Int32(safety_mode),
            Value::Uint32(safety_status_bits),
            Value::Uint32(runtime_state),
            Value::Uint32(robot_status_bits),
            Value::Int32(ack),
        ] = v
        else {
            return None;
        };
        Some(Self {
            timestamp: *timestamp,
            q: *q,
            qd: *qd,
            tcp_pose: *tcp_pose,
            robot_mode: *robot_mode,
            safety_mode: *safety_mode,
            safety_status_bits: *safety_status_bits,
            runtime_state: *runtime_state,
            robot_status_bits: *robot_status_bits,
            ack: *ack,
        })
    }

    /// The controller's event mode of this status ([`super::robot_mode`]).
    #[must_use]
    pub fn mode(&self) -> foramen_controller::event::RobotMode {
        super::robot_mode(
            self.robot_mode,
            self.safety_mode,
            self.safety_status_bits,
            self.runtime_state,
        )
    }
}

/// Opens a TCP connection with the given read and write timeouts and `TCP_NODELAY` (the
/// driver writes one small package per cycle).
///
/// # Errors
/// The connect error.
pub fn connect(addr: SocketAddr, timeout: Duration) -> io::Result<TcpStream> {
    let s = TcpStream::connect_timeout(&addr, timeout)?;
    s.set_read_timeout(Some(timeout))?;
    s.set_write_timeout(Some(timeout))?;
    s.set_nodelay(true)?;
    Ok(s)
}

/// A UR robot over RTDE, generic over its byte transport.
///
/// [`UrRobot::new`] negotiates the protocol version, reads the controller version (its major
/// gives the rate), sets up the output recipe ([`OUTPUT_NAMES`]) and the input recipe
/// ([`input_names`]) and starts streaming; the program [`super::SCRIPT`] must be running on the
/// controller (upload it with [`super::upload_script`]) for commands to take effect, which the
/// reported mode shows (`NotReady` while no program plays).
#[derive(Debug)]
pub struct UrRobot<T> {
    io: T,
    dec: Decoder,
    out_recipe: u8,
    in_recipe: u8,
    in_types: Vec<FieldType>,
    version: (u32, u32, u32, u32),
    period_ns: Nanos,
    acceleration: f64,
    counter: i32,
    commanded_since_report: bool,
    /// The controller timestamp of the latest report when the driver last wrote the registers.
    write_ts: Option<f64>,
    /// (controller timestamp of the first report, host time it mapped to).
    clock: Option<(f64, Nanos)>,
    last_timestamp: Option<f64>,
    last_status: Option<UrStatus>,
    last_text: Option<TextMessage>,
    dropped_stale: u64,
    out: Vec<u8>,
}

impl<T: Transport> UrRobot<T> {
    /// Sets up the RTDE session on `io` (see the type's docs).
    ///
    /// # Errors
    /// A refused version, field or start ([`ErrorKind::Refused`]), malformed bytes
    /// ([`ErrorKind::Protocol`]) or the transport's error.
    pub fn new(io: T, config: UrConfig) -> Result<Self, UrError> {
        let mut r = Self {
            io,
            dec: Decoder::new(),
            out_recipe: 0,
            in_recipe: 0,
            in_types: input_types(),
            version: (0, 0, 0, 0),
            period_ns: 8_000_000,
            acceleration: config.acceleration,
            counter: 0,
            commanded_since_report: false,
            write_ts: None,
            clock: None,
            last_timestamp: None,
            last_status: None,
            last_text: None,
            dropped_stale: 0,
            out: Vec::with_capacity(128),
        };
        r.send(
            &ClientMessage::RequestProtocolVersion(PROTOCOL_VERSION),
            "requesting the protocol version",
        )?;
        match r.reply("the protocol version reply")? {
            ControllerMessage::ProtocolVersion { accepted: true } => {}
            ControllerMessage::ProtocolVersion { accepted: false } => {
                return Err(UrError::VersionRefused(PROTOCOL_VERSION));
            }
            other => return Err(unexpected("the protocol version reply", &other)),
        }
        r.send(&ClientMessage::GetUrcontrolVersion, "asking the controller version")?;
        match r.reply("the controller version")? {
            ControllerMessage::UrcontrolVersion {
                major,
                minor,
                bugfix,
                build,
            } => r.version = (major, minor, bugfix, build),
            other => return Err(unexpected("the controller version", &other)),
        }
        let max_hz = if r.version.0 > 3 { 500.0 } else { 125.0 };
        let hz = config.frequency_hz.unwrap_or(max_hz).clamp(1.0, max_hz);
        r.period_ns = (1e9 / hz).round() as Nanos;
        let names: Vec<String> = OUTPUT_NAMES.iter().map(|s| (*s).to_string()).collect();
        r.send(
            &ClientMessage::SetupOutputs {
                frequency: Some(hz),
                names: names.clone(),
            },
            "setting up the outputs",
        )?;
        match r.reply("the output recipe")? {
            ControllerMessage::OutputSetup { recipe, fields } => {
                check_recipe("output", &names, &fields, &OUTPUT_TYPES)?;
                r.out_recipe = recipe;
            }
            other => return Err(unexpected("the output recipe", &other)),
        }
        let names = input_names();
        r.send(
            &ClientMessage::SetupInputs { names: names.clone() },
            "setting up the inputs",
        )?;
        match r.reply("the input recipe")? {
            ControllerMessage::InputSetup { recipe, fields } => {
                check_recipe("input", &names, &fields, &r.in_types)?;
                r.in_recipe = recipe;
            }
            other => return Err(unexpected("the input recipe", &other)),
        }
        r.send(&ClientMessage::Start, "starting")?;
        match r.reply("the start reply")? {
            ControllerMessage::Start { accepted: true } => {}
            ControllerMessage::Start { accepted: false } => return Err(UrError::Refused("start streaming")),
            other => return Err(unexpected("the start reply", &other)),
        }
        Ok(r)
    }

    /// The controller's version (major, minor, bugfix, build).
    #[must_use]
    pub fn controller_version(&self) -> (u32, u32, u32, u32) {
        self.version
    }

    /// The latest state package received.
    #[must_use]
    pub fn last_status(&self) -> Option<&UrStatus> {
        self.last_status.as_ref()
    }

    /// The latest text message from the controller.
    #[must_use]
    pub fn last_text(&self) -> Option<&TextMessage> {
        self.last_text.as_ref()
    }

    /// How many state packages were dropped because their timestamp was not newer than the
    /// one before (a frozen or stale controller clock).
    #[must_use]
    pub fn dropped_stale(&self) -> u64 {
        self.dropped_stale
    }

    /// The last command counter written.
    #[must_use]
    pub fn counter(&self) -> i32 {
        self.counter
    }

    /// The transport.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.io
    }

    fn send(&mut self, m: &ClientMessage, op: &'static str) -> Result<(), UrError> {
        self.out.clear();
        m.encode(&mut self.out)?;
        self.io
            .write_all(&self.out)
            .and_then(|()| self.io.flush())
            .map_err(|source| UrError::Io { op, source })
    }

    /// Reads one package, `Ok(None)` if the transport has nothing now (timeout / would block).
    fn read_package(&mut self, op: &'static str) -> Result<Option<ControllerMessage>, UrError> {
        loop {
            if let Some(raw) = self.dec.next_frame()? {
                return Ok(Some(ControllerMessage::parse(&raw)?));
            }
            let mut chunk = [0u8; 2048];
            match self.io.read(&mut chunk) {
                Ok(0) => return Err(UrError::Closed { op }),
                Ok(n) => self.dec.feed(&chunk[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) if matches!(e.kind(), io::ErrorKind::WouldBlock | io::ErrorKind::TimedOut) => return Ok(None),
                Err(source) => return Err(UrError::Io { op, source }),
            }
        }
    }

    /// The next reply during setup (text messages are kept aside).
    fn reply(&mut self, op: &'static str) -> Result<ControllerMessage, UrError> {
        loop {
            match self.read_package(op)? {
                Some(ControllerMessage::TextMessage(t)) => self.last_text = Some(t),
                Some(m) => return Ok(m),
                None => {
                    return Err(UrError::Io {
                        op,
                        source: io::Error::new(io::ErrorKind::TimedOut, "no reply"),
                    });
                }
            }
        }
    }

    /// The next state package, `None` if none has arrived (stale ones are dropped).
    ///
    /// # Errors
    /// As [`Robot::poll_state`].
    pub fn next_status(&mut self) -> Result<Option<UrStatus>, UrError> {
        loop {
            match self.read_package("reading state")? {
                None => return Ok(None),
                Some(ControllerMessage::TextMessage(t)) => self.last_text = Some(t),
                Some(ControllerMessage::DataPackage { recipe, data }) if recipe == self.out_recipe => {
                    let values = decode_values(recipe, &OUTPUT_TYPES, &data)?;
                    let s = UrStatus::from_values(&values).ok_or(UrError::Unexpected {
                        expected: "the output recipe's fields",
                        got: "other fields".into(),
                    })?;
                    if self
                        .last_timestamp
                        .is_some_and(|t| s.timestamp.partial_cmp(&t) != Some(core::cmp::Ordering::Greater))
                    {
                        self.dropped_stale += 1;
                        continue;
                    }
                    self.last_timestamp = Some(s.timestamp);
                    self.last_status = Some(s);
                    return Ok(Some(s));
                }
                Some(other) => return Err(unexpected("a state data package", &other)),
            }
        }
    }

    fn write_inputs(&mut self, cmd: i32, qd: &[f64; 6], hold_s: f64) -> Result<(), UrError> {
        self.counter = self.counter.wrapping_add(1);
        self.write_ts = self.last_timestamp;
        let mut values = vec![Value::Int32(cmd), Value::Int32(self.counter)];
        values.extend(qd.iter().map(|v| Value::Double(*v)));
        values.push(Value::Double(hold_s));
        values.push(Value::Double(self.acceleration));
        let mut data = Vec::with_capacity(72);
        encode_values(self.in_recipe, &self.in_types, &values, &mut data)?;
        self.send(
            &ClientMessage::DataPackage {
                recipe: self.in_recipe,
                data,
            },
            "writing the command registers",
        )
    }

    /// Writes a keep-alive (feeds the program's watchdog without changing the command).
    ///
    /// # Errors
    /// The transport's error.
    pub fn keep_alive(&mut self) -> Result<(), UrError> {
        self.write_inputs(CMD_KEEP_ALIVE, &[0.0; 6], 0.0)
    }

    /// Pauses streaming (`P`) and waits for the reply (state packages still in flight are
    /// discarded).
    ///
    /// # Errors
    /// The transport's error or a refusal.
    pub fn pause(&mut self) -> Result<(), UrError> {
        self.send(&ClientMessage::Pause, "pausing")?;
        loop {
            match self.reply("the pause reply")? {
                ControllerMessage::Pause { accepted: true } => return Ok(()),
                ControllerMessage::Pause { accepted: false } => return Err(UrError::Refused("pause streaming")),
                ControllerMessage::DataPackage { .. } => {}
                other => return Err(unexpected("the pause reply", &other)),
            }
        }
    }
}

fn unexpected(expected: &'static str, got: &ControllerMessage) -> UrError {
    let got = match got {
        ControllerMessage::ProtocolVersion { .. } => "a protocol version reply",
        ControllerMessage::UrcontrolVersion { .. } => "a controller version",
        ControllerMessage::OutputSetup { .. } => "an output recipe",
        ControllerMessage::InputSetup { .. } => "an input recipe",
        ControllerMessage::Start { .. } => "a start reply",
        ControllerMessage::Pause { .. } => "a pause reply",
        ControllerMessage::DataPackage { .. } => "a data package of another recipe",
        ControllerMessage::TextMessage(_) => "a text message",
    };
    UrError::Unexpected {
        expected,
        got: got.to_string(),
    }
}

fn check_recipe(
    what: &'static str,
    names: &[String],
    fields: &[RecipeField],
    types: &[FieldType],
) -> Result<(), UrError> {
    if fields.len() != names.len() {
        return Err(UrError::RecipeLength {
            what,
            got: fields.len(),
            asked: names.len(),
        });
    }
    for ((name, f), t) in names.iter().zip(fields).zip(types) {
        match f {
            RecipeField::NotFound => return Err(UrError::NotFound(name.clone())),
            RecipeField::InUse => return Err(UrError::InUse(name.clone())),
            RecipeField::Type(got) if got != t => {
                return Err(UrError::FieldType {
                    name: name.clone(),
                    got: got.name(),
                    expected: t.name(),
                });
            }
            RecipeField::Type(_) => {}
        }
    }
    Ok(())
}

impl<T: Transport> Robot for UrRobot<T> {
    type Error = UrError;

    fn period_ns(&self) -> Nanos {
        self.period_ns
    }

    fn next_due(&self) -> Option<Nanos> {
        None
    }

    /// The next state package (at most one per call, oldest first), its controller time mapped
    /// onto the procedure clock by the offset at the first package. When no command was written
    /// since the last package, a keep-alive is written (the program's watchdog stops the robot
    /// if the host stops polling).
    fn poll_state(&mut self, now: Nanos) -> Result<Option<RobotState>, UrError> {
        let Some(s) = self.next_status()? else {
            return Ok(None);
        };
        let (t0, host0) = *self.clock.get_or_insert((s.timestamp, now));
        let dt_ns = ((s.timestamp - t0) * 1e9).round();
        let time_ns = if dt_ns >= 0.0 {
            host0.saturating_add(dt_ns as u64)
        } else {
            host0
        };
        // A keep-alive never overwrites a command the program has not taken yet (the registers
        // hold one value, the last write wins), unless it has waited half the watchdog's
        // period for it (a program that does not run takes nothing).
        if !self.commanded_since_report
            && (s.ack == self.counter || self.write_ts.is_none_or(|t| s.timestamp - t >= KEEP_ALIVE_GRACE_S))
        {
            self.keep_alive()?;
        }
        self.commanded_since_report = false;
        Ok(Some(RobotState {
            time_ns,
            q: s.q,
            qd: s.qd,
            mode: s.mode(),
        }))
    }

    fn command_joint_velocity(&mut self, _now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), UrError> {
        if let Some((index, &value)) = qd.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(UrError::BadCommand { index, value });
        }
        self.write_inputs(CMD_SPEEDJ, qd, hold_ns as f64 * 1e-9)?;
        self.commanded_since_report = true;
        Ok(())
    }

    fn stop(&mut self, _now: Nanos) -> Result<(), UrError> {
        self.write_inputs(CMD_STOP, &[0.0; 6], 0.0)?;
        self.commanded_since_report = true;
        Ok(())
    }
}
