//! The RTDE codec (Universal Robots Real-Time Data Exchange, TCP 30004), sans-I/O.
//!
//! Every package is `u16 size` (the whole package, header included) + `u8 type` + payload, all
//! big-endian. [`Decoder`] splits a byte stream into [`RawPackage`]s (partial and coalesced
//! reads alike); [`ClientMessage::parse`] and [`ControllerMessage::parse`] give them their
//! typed meaning for each direction; data package payloads are packed and unpacked in recipe
//! order with [`encode_values`] / [`decode_values`]. Field names and types are the controller's
//! ([`field_type`]).

use thiserror::Error;

/// The RTDE protocol version this codec speaks (v2: text messages with a source, outputs
/// with a frequency).
pub const PROTOCOL_VERSION: u16 = 2;

/// The largest package the size field can describe (bytes).
pub const MAX_PACKAGE: usize = u16::MAX as usize;

/// The longest recipe accepted (fields): far above any real recipe, a cap on allocation.
pub const MAX_RECIPE_FIELDS: usize = 2048;

/// The header length (bytes): `u16 size` + `u8 type`.
pub const HEADER_LEN: usize = 3;

/// Package types (the ASCII code is the wire byte).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum PackageType {
    /// `V`: request protocol version.
    RequestProtocolVersion = b'V',
    /// `v`: get the controller's software version.
    GetUrcontrolVersion = b'v',
    /// `M`: text message.
    TextMessage = b'M',
    /// `U`: data package (outputs from the controller, inputs to it).
    DataPackage = b'U',
    /// `O`: set up the output recipe.
    SetupOutputs = b'O',
    /// `I`: set up an input recipe.
    SetupInputs = b'I',
    /// `S`: start streaming.
    Start = b'S',
    /// `P`: pause streaming.
    Pause = b'P',
}

impl PackageType {
    /// The type of a wire byte.
    ///
    /// # Errors
    /// [`RtdeError::UnknownType`] for a byte that is no RTDE package type.
    pub fn from_byte(b: u8) -> Result<Self, RtdeError> {
        Ok(match b {
            b'V' => Self::RequestProtocolVersion,
            b'v' => Self::GetUrcontrolVersion,
            b'M' => Self::TextMessage,
            b'U' => Self::DataPackage,
            b'O' => Self::SetupOutputs,
            b'I' => Self::SetupInputs,
            b'S' => Self::Start,
            b'P' => Self::Pause,
            _ => return Err(RtdeError::UnknownType(b)),
        })
    }
}

/// An RTDE codec error.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum RtdeError {
    /// The header's size field is below the header's own length.
    #[error("RTDE header: size field {0} is below the 3-byte header")]
    BadSize(u16),
    /// The type byte is no RTDE package type.
    #[error("RTDE header: type byte {0:#04x} is no RTDE package type")]
    UnknownType(u8),
    /// A payload is shorter or longer than its package type requires.
    #[error("RTDE {package}: payload is {got} bytes, expected {expected}")]
    PayloadLength {
        /// The package type.
        package: &'static str,
        /// The payload length received.
        got: usize,
        /// What the type requires (a description).
        expected: &'static str,
    },
    /// A text field is not UTF-8.
    #[error("RTDE {package}: {field} is not UTF-8")]
    NotUtf8 {
        /// The package type.
        package: &'static str,
        /// The field.
        field: &'static str,
    },
    /// A recipe's type name is unknown.
    #[error("RTDE recipe: field type {0:?} is not an RTDE type")]
    UnknownFieldType(String),
    /// A recipe has more fields than [`MAX_RECIPE_FIELDS`].
    #[error("RTDE recipe: {0} fields, more than the cap of {MAX_RECIPE_FIELDS}")]
    RecipeTooLong(usize),
    /// A data package's length does not match its recipe.
    #[error("RTDE data package (recipe {recipe}): payload is {got} bytes, the recipe packs {expected}")]
    DataLength {
        /// The recipe id.
        recipe: u8,
        /// The payload bytes after the recipe id.
        got: usize,
        /// What the recipe packs.
        expected: usize,
    },
    /// A value to encode does not match its recipe field's type.
    #[error("RTDE data package: value {index} is a {got}, the recipe field is {expected}")]
    ValueType {
        /// The field index.
        index: usize,
        /// The value's type.
        got: &'static str,
        /// The recipe field's type.
        expected: &'static str,
    },
    /// A package does not fit the 16-bit size field.
    #[error("RTDE package: {0} bytes do not fit the 16-bit size field")]
    TooLarge(usize),
}

/// The type of a recipe field.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum FieldType {
    /// `DOUBLE`: f64.
    Double,
    /// `VECTOR6D`: 6 × f64.
    Vector6d,
    /// `VECTOR3D`: 3 × f64.
    Vector3d,
    /// `UINT32`.
    Uint32,
    /// `INT32`.
    Int32,
    /// `UINT64`.
    Uint64,
    /// `VECTOR6INT32`: 6 × i32.
    Vector6Int32,
    /// `VECTOR6UINT32`: 6 × u32.
    Vector6Uint32,
    /// `UINT8`.
    Uint8,
    /// `BOOL` (one byte).
    Bool,
}

impl FieldType {
    /// The type's wire name.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Double => "DOUBLE",
            Self::Vector6d => "VECTOR6D",
            Self::Vector3d => "VECTOR3D",
            Self::Uint32 => "UINT32",
            Self::Int32 => "INT32",
            Self::Uint64 => "UINT64",
            Self::Vector6Int32 => "VECTOR6INT32",
            Self::Vector6Uint32 => "VECTOR6UINT32",
            Self::Uint8 => "UINT8",
            Self::Bool => "BOOL",
        }
    }

    /// The type of a wire name.
    #[must_use]
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name {
            "DOUBLE" => Self::Double,
            "VECTOR6D" => Self::Vector6d,
            "VECTOR3D" => Self::Vector3d,
            "UINT32" => Self::Uint32,
            "INT32" => Self::Int32,
            "UINT64" => Self::Uint64,
            "VECTOR6INT32" => Self::Vector6Int32,
            "VECTOR6UINT32" => Self::Vector6Uint32,
            "UINT8" => Self::Uint8,
            "BOOL" => Self::Bool,
            _ => return None,
        })
    }

    /// The packed size (bytes).
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::Double | Self::Uint64 => 8,
            Self::Vector6d => 48,
            Self::Vector3d => 24,
            Self::Uint32 | Self::Int32 => 4,
            Self::Vector6Int32 | Self::Vector6Uint32 => 24,
            Self::Uint8 | Self::Bool => 1,
        }
    }
}

/// One recipe field in the controller's answer to a setup request.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum RecipeField {
    /// The field exists, with this type.
    Type(FieldType),
    /// `NOT_FOUND`: the controller has no field of that name.
    NotFound,
    /// `IN_USE`: another client already writes that input.
    InUse,
}

impl RecipeField {
    fn wire(self) -> &'static str {
        match self {
            Self::Type(t) => t.name(),
            Self::NotFound => "NOT_FOUND",
            Self::InUse => "IN_USE",
        }
    }
}

/// Which way a field flows.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
pub enum Direction {
    /// Controller → client (the output recipe).
    Output,
    /// Client → controller (input recipes).
    Input,
}

/// The controller's type of field `name` in `direction`, or `None` if it has no such field.
///
/// The table holds the fields of the controller's RTDE interface as its own client library
/// lists them (state, I/O and the general-purpose registers).
#[must_use]
pub fn field_type(name: &str, direction: Direction) -> Option<FieldType> {
    use FieldType::{Double, Int32, Uint32, Uint64, Vector3d, Vector6Int32, Vector6d};
    if let Some(t) = register_type(name, direction) {
        return Some(t);
    }
    match direction {
        Direction::Output => Some(match name {
            "timestamp"
            | "actual_execution_time"
            | "speed_scaling"
            | "target_speed_fraction"
            | "actual_momentum"
            | "actual_main_voltage"
            | "actual_robot_voltage"
            | "actual_robot_current"
            | "standard_analog_input0"
            | "standard_analog_input1"
            | "standard_analog_output0"
            | "standard_analog_output1"
            | "io_current"
            | "euromap67_24V_voltage"
            | "euromap67_24V_current"
            | "tool_analog_input0"
            | "tool_analog_input1"
            | "tool_output_current"
            | "tool_temperature"
            | "tcp_force_scalar"
            | "payload" => Double,
            "target_q"
            | "target_qd"
            | "target_qdd"
            | "target_current"
            | "target_moment"
            | "actual_q"
            | "actual_qd"
            | "actual_current"
            | "actual_current_window"
            | "joint_control_output"
            | "actual_TCP_pose"
            | "actual_TCP_speed"
            | "actual_TCP_force"
            | "target_TCP_pose"
            | "target_TCP_speed"
            | "joint_temperatures"
            | "actual_joint_voltage"
            | "ft_raw_wrench"
            | "payload_inertia" => Vector6d,
            "actual_digital_input_bits" | "actual_digital_output_bits" => Uint64,
            "robot_mode" | "safety_mode" | "safety_status" | "tool_output_voltage" => Int32,
            "joint_mode" => Vector6Int32,
            "actual_tool_accelerometer" | "elbow_position" | "elbow_velocity" | "payload_cog" => Vector3d,
            "runtime_state"
            | "robot_status_bits"
            | "safety_status_bits"
            | "analog_io_types"
            | "euromap67_input_bits"
            | "euromap67_output_bits"
            | "tool_mode"
            | "tool_analog_input_types"
            | "output_bit_registers0_to_31"
            | "output_bit_registers32_to_63"
            | "input_bit_registers0_to_31"
            | "input_bit_registers32_to_63"
            | "script_control_line" => Uint32,
            "tool_output_mode" | "tool_digital_output0_mode" | "tool_digital_output1_mode" => FieldType::Uint8,
            _ => return None,
        }),
        Direction::Input => Some(match name {
            "speed_slider_mask"
            | "standard_digital_output_mask"
            | "configurable_digital_output_mask"
            | "tool_digital_output_mask"
            | "standard_analog_output_mask"
            | "input_bit_registers0_to_31"
            | "input_bit_registers32_to_63" => Uint32,
            "speed_slider_fraction" | "standard_analog_output_0" | "standard_analog_output_1" => Double,
            "standard_digital_output"
            | "configurable_digital_output"
            | "tool_digital_output"
            | "standard_analog_output_type" => FieldType::Uint8,
            "external_force_torque" => Vector6d,
            _ => return None,
        }),
    }
}

/// The type of a general-purpose register name (`input_int_register_7`, `output_double_register_30`,
/// `input_bit_register_64`…): outputs may name both, inputs only the input registers.
fn register_type(name: &str, direction: Direction) -> Option<FieldType> {
    let (side, rest) = if let Some(r) = name.strip_prefix("input_") {
        (Direction::Input, r)
    } else if let Some(r) = name.strip_prefix("output_") {
        (Direction::Output, r)
    } else {
        return None;
    };
    if direction == Direction::Input && side == Direction::Output {
        return None;
    }
    let (kind, index) = rest.split_once("_register_")?;
    if index.is_empty() || !index.bytes().all(|b| b.is_ascii_digit()) || index.len() > 3 {
        return None;
    }
    let i: u32 = index.parse().ok()?;
    match kind {
        "int" if i < 48 => Some(FieldType::Int32),
        "double" if i < 48 => Some(FieldType::Double),
        "bit" if i < 128 => Some(FieldType::Bool),
        _ => None,
    }
}

/// One field's value.
#[derive(Copy, Clone, Debug, PartialEq)]
pub enum Value {
    /// `DOUBLE`.
    Double(f64),
    /// `VECTOR6D`.
    Vector6d([f64; 6]),
    /// `VECTOR3D`.
    Vector3d([f64; 3]),
    /// `UINT32`.
    Uint32(u32),
    /// `INT32`.
    Int32(i32),
    /// `UINT64`.
    Uint64(u64),
    /// `VECTOR6INT32`.
    Vector6Int32([i32; 6]),
    /// `VECTOR6UINT32`.
    Vector6Uint32([u32; 6]),
    /// `UINT8`.
    Uint8(u8),
    /// `BOOL`.
    Bool(bool),
}

impl Value {
    /// The value's field type.
    #[must_use]
    pub fn field_type(&self) -> FieldType {
        match self {
            Self::Double(_) => FieldType::Double,
            Self::Vector6d(_) => FieldType::Vector6d,
            Self::Vector3d(_) => FieldType::Vector3d,
            Self::Uint32(_) => FieldType::Uint32,
            Self::Int32(_) => FieldType::Int32,
            Self::Uint64(_) => FieldType::Uint64,
            Self::Vector6Int32(_) => FieldType::Vector6Int32,
            Self::Vector6Uint32(_) => FieldType::Vector6Uint32,
            Self::Uint8(_) => FieldType::Uint8,
            Self::Bool(_) => FieldType::Bool,
        }
    }

    /// The zero value of a type.
    #[must_use]
    pub fn zero(t: FieldType) -> Self {
        match t {
            FieldType::Double => Self::Double(0.0),
            FieldType::Vector6d => Self::Vector6d([0.0; 6]),
            FieldType::Vector3d => Self::Vector3d([0.0; 3]),
            FieldType::Uint32 => Self::Uint32(0),
            FieldType::Int32 => Self::Int32(0),
            FieldType::Uint64 => Self::Uint64(0),
            FieldType::Vector6Int32 => Self::Vector6Int32([0; 6]),
            FieldType::Vector6Uint32 => Self::Vector6Uint32([0; 6]),
            FieldType::Uint8 => Self::Uint8(0),
            FieldType::Bool => Self::Bool(false),
        }
    }

    fn write(&self, out: &mut Vec<u8>) {
        match self {
            Self::Double(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Vector6d(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector3d(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Uint32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Int32(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Uint64(v) => out.extend_from_slice(&v.to_be_bytes()),
            Self::Vector6Int32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Vector6Uint32(v) => v.iter().for_each(|x| out.extend_from_slice(&x.to_be_bytes())),
            Self::Uint8(v) => out.push(*v),
            Self::Bool(v) => out.push(u8::from(*v)),
        }
    }

    /// Reads a value of type `t` from exactly `t.size()` bytes.
    fn read(t: FieldType, b: &[u8]) -> Self {
        let f = |i: usize| f64::from_be_bytes(take8(&b[8 * i..]));
        let i32_at = |i: usize| i32::from_be_bytes(take4(&b[4 * i..]));
        let u32_at = |i: usize| u32::from_be_bytes(take4(&b[4 * i..]));
        match t {
            FieldType::Double => Self::Double(f(0)),
            FieldType::Vector6d => Self::Vector6d(core::array::from_fn(f)),
            FieldType::Vector3d => Self::Vector3d(core::array::from_fn(f)),
            FieldType::Uint32 => Self::Uint32(u32_at(0)),
            FieldType::Int32 => Self::Int32(i32_at(0)),
            FieldType::Uint64 => Self::Uint64(u64::from_be_bytes(take8(b))),
            FieldType::Vector6Int32 => Self::Vector6Int32(core::array::from_fn(i32_at)),
            FieldType::Vector6Uint32 => Self::Vector6Uint32(core::array::from_fn(u32_at)),
            FieldType::Uint8 => Self::Uint8(b[0]),
            FieldType::Bool => Self::Bool(b[0] != 0),
        }
    }
}

fn take8(b: &[u8]) -> [u8; 8] {
    let mut a = [0u8; 8];
    a.copy_from_slice(&b[..8]);
    a
}

fn take4(b: &[u8]) -> [u8; 4] {
    let mut a = [0u8; 4];
    a.copy_from_slice(&b[..4]);
    a
}

/// Packs `values` in recipe order (no padding) after nothing: the caller writes the recipe id.
///
/// # Errors
/// [`RtdeError::ValueType`] if a value's type differs from its recipe field's, and
/// [`RtdeError::DataLength`] if the counts differ.
pub fn encode_values(recipe: u8, types: &[FieldType], values: &[Value], out: &mut Vec<u8>) -> Result<(), RtdeError> {
    if types.len() != values.len() {
        return Err(RtdeError::DataLength {
            recipe,
            got: values.iter().map(|v| v.field_type().size()).sum(),
            expected: types.iter().map(|t| t.size()).sum(),
        });
    }
    for (index, (t, v)) in types.iter().zip(values).enumerate() {
        if v.field_type() != *t {
            return Err(RtdeError::ValueType {
                index,
                got: v.field_type().name(),
                expected: t.name(),
            });
        }
        v.write(out);
    }
    Ok(())
}

/// Unpacks a data package's fields (the bytes after the recipe id) in recipe order.
///
/// # Errors
/// [`RtdeError::DataLength`] if the bytes are not exactly what the recipe packs.
pub fn decode_values(recipe: u8, types: &[FieldType], bytes: &[u8]) -> Result<Vec<Value>, RtdeError> {
    let expected: usize = types.iter().map(|t| t.size()).sum();
    if bytes.len() != expected {
        return Err(RtdeError::DataLength {
            recipe,
            got: bytes.len(),
            expected,
        });
    }
    let mut at = 0;
    Ok(types
        .iter()
        .map(|t| {
            let v = Value::read(*t, &bytes[at..at + t.size()]);
            at += t.size();
            v
        })
        .collect())
}

/// One framed package: its type byte and payload, not yet interpreted.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RawPackage {
    /// The package type.
    pub kind: PackageType,
    /// The payload (after the 3-byte header).
    pub payload: Vec<u8>,
}

/// The incremental framer: feed it bytes as they arrive, take whole packages out.
#[derive(Clone, Debug, Default)]
pub struct Decoder {
    buf: Vec<u8>,
    start: usize,
}

impl Decoder {
    /// An empty decoder.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes.
    pub fn feed(&mut self, bytes: &[u8]) {
        if self.start > 0 && self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        }
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes buffered but not yet framed.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.buf.len() - self.start
    }

    /// The next whole package, `None` if more bytes are needed.
    ///
    /// # Errors
    /// [`RtdeError::BadSize`] or [`RtdeError::UnknownType`] for a corrupt header; the stream
    /// cannot be resynchronised after one (RTDE has no frame marker), so the connection is lost.
    pub fn next_frame(&mut self) -> Result<Option<RawPackage>, RtdeError> {
        let b = &self.buf[self.start..];
        if b.len() < HEADER_LEN {
            return Ok(None);
        }
        let size = u16::from_be_bytes([b[0], b[1]]);
        if usize::from(size) < HEADER_LEN {
            return Err(RtdeError::BadSize(size));
        }
        let kind = PackageType::from_byte(b[2])?;
        let size = usize::from(size);
        if b.len() < size {
            return Ok(None);
        }
        let payload = b[HEADER_LEN..size].to_vec();
        self.start += size;
        if self.start > 4096 && self.start * 2 > self.buf.len() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
        Ok(Some(RawPackage { kind, payload }))
    }
}

/// Writes one package (header + payload) into `out`.
///
/// # Errors
/// [`RtdeError::TooLarge`] if the package exceeds the 16-bit size field.
pub fn encode_package(kind: PackageType, payload: &[u8], out: &mut Vec<u8>) -> Result<(), RtdeError> {
    let size = payload.len() + HEADER_LEN;
    let size16 = u16::try_from(size).map_err(|_| RtdeError::TooLarge(size))?;
    out.extend_from_slice(&size16.to_be_bytes());
    out.push(kind as u8);
    out.extend_from_slice(payload);
    Ok(())
}

/// A text message (`M`, protocol v2 layout).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct TextMessage {
    /// 0 exception, 1 error, 2 warning, 3 info.
    pub level: u8,
    /// The message.
    pub message: String,
    /// Its source.
    pub source: String,
}

/// A package from the client to the controller.
#[derive(Clone, Debug, PartialEq)]
pub enum ClientMessage {
    /// `V`: the protocol version the client asks for.
    RequestProtocolVersion(u16),
    /// `v`: asks for the controller's version.
    GetUrcontrolVersion,
    /// `O`: the output recipe (v2 with a frequency, v1 without).
    SetupOutputs {
        /// Requested frequency (Hz), v2 only.
        frequency: Option<f64>,
        /// Field names, in order.
        names: Vec<String>,
    },
    /// `I`: an input recipe.
    SetupInputs {
        /// Field names, in order.
        names: Vec<String>,
    },
    /// `S`: start.
    Start,
    /// `P`: pause.
    Pause,
    /// `U`: an input data package (fields still packed).
    DataPackage {
        /// The input recipe id.
        recipe: u8,
        /// The packed fields.
        data: Vec<u8>,
    },
    /// `M`: a text message to the controller's log.
    TextMessage(TextMessage),
}

/// A package from the controller to the client.
#[derive(Clone, Debug, PartialEq)]
pub enum ControllerMessage {
    /// `V`: whether the requested protocol version was accepted.
    ProtocolVersion {
        /// Accepted.
        accepted: bool,
    },
    /// `v`: the controller's software version (major 3 = CB3, 5 = e-Series).
    UrcontrolVersion {
        /// Major.
        major: u32,
        /// Minor.
        minor: u32,
        /// Bugfix.
        bugfix: u32,
        /// Build.
        build: u32,
    },
    /// `O`: the output recipe id and the type of each requested name.
    OutputSetup {
        /// The recipe id.
        recipe: u8,
        /// The types, in request order.
        fields: Vec<RecipeField>,
    },
    /// `I`: the input recipe id and the type of each requested name.
    InputSetup {
        /// The recipe id.
        recipe: u8,
        /// The types, in request order.
        fields: Vec<RecipeField>,
    },
    /// `S`: whether streaming started.
    Start {
        /// Accepted.
        accepted: bool,
    },
    /// `P`: whether streaming paused.
    Pause {
        /// Accepted.
        accepted: bool,
    },
    /// `U`: an output data package (fields still packed).
    DataPackage {
        /// The output recipe id.
        recipe: u8,
        /// The packed fields.
        data: Vec<u8>,
    },
    /// `M`: a text message.
    TextMessage(TextMessage),
}

fn names_csv(names: &[String], out: &mut Vec<u8>) {
    out.extend_from_slice(names.join(",").as_bytes());
}

/// Splits a name or type list; a trailing comma (ur-rtde appends one) does not make an empty
/// last name.
fn split_csv(package: &'static str, field: &'static str, bytes: &[u8]) -> Result<Vec<String>, RtdeError> {
    let s = core::str::from_utf8(bytes).map_err(|_| RtdeError::NotUtf8 { package, field })?;
    let s = s.trim_end_matches(',');
    if s.is_empty() {
        return Ok(Vec::new());
    }
    let n = s.split(',').count();
    if n > MAX_RECIPE_FIELDS {
        return Err(RtdeError::RecipeTooLong(n));
    }
    Ok(s.split(',').map(|x| x.trim().to_string()).collect())
}

fn one_byte(package: &'static str, p: &[u8]) -> Result<u8, RtdeError> {
    match p {
        [b] => Ok(*b),
        _ => Err(RtdeError::PayloadLength {
            package,
            got: p.len(),
            expected: "1 (u8 accepted)",
        }),
    }
}

impl TextMessage {
    fn encode(&self, out: &mut Vec<u8>) {
        let m = &self.message.as_bytes()[..self.message.len().min(255)];
        let s = &self.source.as_bytes()[..self.source.len().min(255)];
        out.push(m.len() as u8);
        out.extend_from_slice(m);
        out.push(s.len() as u8);
        out.extend_from_slice(s);
        out.push(self.level);
    }

    fn parse(p: &[u8]) -> Result<Self, RtdeError> {
        const PKG: &str = "text message";
        let short = || RtdeError::PayloadLength {
            package: PKG,
            got: p.len(),
            expected: "u8 length + message + u8 length + source + u8 level",
        };
        let (&ml, rest) = p.split_first().ok_or_else(short)?;
        let ml = usize::from(ml);
        if rest.len() < ml + 1 {
            return Err(short());
        }
        let (m, rest) = rest.split_at(ml);
        let (&sl, rest) = rest.split_first().ok_or_else(short)?;
        let sl = usize::from(sl);
        if rest.len() != sl + 1 {
            return Err(short());
        }
        let utf8 = |b: &[u8], field| {
            core::str::from_utf8(b)
                .map(str::to_string)
                .map_err(|_| RtdeError::NotUtf8 { package: PKG, field })
        };
        Ok(Self {
            message: utf8(m, "message")?,
            source: utf8(&rest[..sl], "source")?,
            level: rest[sl],
        })
    }
}

impl ClientMessage {
    /// Writes the package into `out`.
    ///
    /// # Errors
    /// [`RtdeError::TooLarge`] if it does not fit the size field.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), RtdeError> {
        let mut p = Vec::new();
        let kind = match self {
            Self::RequestProtocolVersion(v) => {
                p.extend_from_slice(&v.to_be_bytes());
                PackageType::RequestProtocolVersion
            }
            Self::GetUrcontrolVersion => PackageType::GetUrcontrolVersion,
            Self::SetupOutputs { frequency, names } => {
                if let Some(f) = frequency {
                    p.extend_from_slice(&f.to_be_bytes());
                }
                names_csv(names, &mut p);
                PackageType::SetupOutputs
            }
            Self::SetupInputs { names } => {
                names_csv(names, &mut p);
                PackageType::SetupInputs
            }
            Self::Start => PackageType::Start,
            Self::Pause => PackageType::Pause,
            Self::DataPackage { recipe, data } => {
                p.push(*recipe);
                p.extend_from_slice(data);
                PackageType::DataPackage
            }
            Self::TextMessage(t) => {
                t.encode(&mut p);
                PackageType::TextMessage
            }
        };
        encode_package(kind, &p, out)
    }

    /// Interprets a package sent by a client speaking `protocol` (1 or 2: whether
    /// `SetupOutputs` carries a frequency).
    ///
    /// # Errors
    /// A typed [`RtdeError`] naming the package and the problem.
    pub fn parse(raw: &RawPackage, protocol: u16) -> Result<Self, RtdeError> {
        let p = &raw.payload[..];
        let empty = |package: &'static str| {
            if p.is_empty() {
                Ok(())
            } else {
                Err(RtdeError::PayloadLength {
                    package,
                    got: p.len(),
                    expected: "0",
                })
            }
        };
        Ok(match raw.kind {
            PackageType::RequestProtocolVersion => match p {
                [a, b] => Self::RequestProtocolVersion(u16::from_be_bytes([*a, *b])),
                _ => {
                    return Err(RtdeError::PayloadLength {
                        package: "request protocol version",
                        got: p.len(),
                        expected: "2 (u16 version)",
                    });
                }
            },
            PackageType::GetUrcontrolVersion => {
                empty("get controller version")?;
                Self::GetUrcontrolVersion
            }
            PackageType::SetupOutputs => {
                if protocol >= 2 {
                    if p.len() < 8 {
                        return Err(RtdeError::PayloadLength {
                            package: "setup outputs",
                            got: p.len(),
                            expected: "at least 8 (f64 frequency + names)",
                        });
                    }
                    Self::SetupOutputs {
                        frequency: Some(f64::from_be_bytes(take8(p))),
                        names: split_csv("setup outputs", "variable names", &p[8..])?,
                    }
                } else {
                    Self::SetupOutputs {
                        frequency: None,
                        names: split_csv("setup outputs", "variable names", p)?,
                    }
                }
            }
            PackageType::SetupInputs => Self::SetupInputs {
                names: split_csv("setup inputs", "variable names", p)?,
            },
            PackageType::Start => {
                empty("start")?;
                Self::Start
            }
            PackageType::Pause => {
                empty("pause")?;
                Self::Pause
            }
            PackageType::DataPackage => match p.split_first() {
                Some((&recipe, data)) => Self::DataPackage {
                    recipe,
                    data: data.to_vec(),
                },
                None => {
                    return Err(RtdeError::PayloadLength {
                        package: "data package",
                        got: 0,
                        expected: "at least 1 (u8 recipe id)",
                    });
                }
            },
            PackageType::TextMessage => Self::TextMessage(TextMessage::parse(p)?),
        })
    }
}

fn recipe_csv(fields: &[RecipeField], out: &mut Vec<u8>) {
    let s: Vec<&str> = fields.iter().map(|f| f.wire()).collect();
    out.extend_from_slice(s.join(",").as_bytes());
}

fn parse_recipe(package: &'static str, p: &[u8]) -> Result<(u8, Vec<RecipeField>), RtdeError> {
    let (&recipe, rest) = p.split_first().ok_or(RtdeError::PayloadLength {
        package,
        got: 0,
        expected: "at least 1 (u8 recipe id + types)",
    })?;
    let fields = split_csv(package, "variable types", rest)?
        .into_iter()
        .map(|t| match t.as_str() {
            "NOT_FOUND" => Ok(RecipeField::NotFound),
            "IN_USE" => Ok(RecipeField::InUse),
            _ => FieldType::from_name(&t)
                .map(RecipeField::Type)
                .ok_or(RtdeError::UnknownFieldType(t)),
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok((recipe, fields))
}

impl ControllerMessage {
    /// Writes the package into `out`.
    ///
    /// # Errors
    /// [`RtdeError::TooLarge`] if it does not fit the size field.
    pub fn encode(&self, out: &mut Vec<u8>) -> Result<(), RtdeError> {
        let mut p = Vec::new();
        let kind = match self {
            Self::ProtocolVersion { accepted } => {
                p.push(u8::from(*accepted));
                PackageType::RequestProtocolVersion
            }
            Self::UrcontrolVersion {
                major,
                minor,
                bugfix,
                build,
            } => {
                for v in [major, minor, bugfix, build] {
                    p.extend_from_slice(&v.to_be_bytes());
                }
                PackageType::GetUrcontrolVersion
            }
            Self::OutputSetup { recipe, fields } => {
                p.push(*recipe);
                recipe_csv(fields, &mut p);
                PackageType::SetupOutputs
            }
            Self::InputSetup { recipe, fields } => {
                p.push(*recipe);
                recipe_csv(fields, &mut p);
                PackageType::SetupInputs
            }
            Self::Start { accepted } => {
                p.push(u8::from(*accepted));
                PackageType::Start
            }
            Self::Pause { accepted } => {
                p.push(u8::from(*accepted));
                PackageType::Pause
            }
            Self::DataPackage { recipe, data } => {
                p.push(*recipe);
                p.extend_from_slice(data);
                PackageType::DataPackage
            }
            Self::TextMessage(t) => {
                t.encode(&mut p);
                PackageType::TextMessage
            }
        };
        encode_package(kind, &p, out)
    }

    /// Interprets a package sent by the controller.
    ///
    /// # Errors
    /// A typed [`RtdeError`] naming the package and the problem.
    pub fn parse(raw: &RawPackage) -> Result<Self, RtdeError> {
        let p = &raw.payload[..];
        Ok(match raw.kind {
            PackageType::RequestProtocolVersion => Self::ProtocolVersion {
                accepted: one_byte("protocol version reply", p)? != 0,
            },
            PackageType::GetUrcontrolVersion => {
                if p.len() != 16 {
                    return Err(RtdeError::PayloadLength {
                        package: "controller version reply",
                        got: p.len(),
                        expected: "16 (4 × u32)",
                    });
                }
                let u = |i: usize| u32::from_be_bytes(take4(&p[4 * i..]));
                Self::UrcontrolVersion {
                    major: u(0),
                    minor: u(1),
                    bugfix: u(2),
                    build: u(3),
                }
            }
            PackageType::SetupOutputs => {
                let (recipe, fields) = parse_recipe("setup outputs reply", p)?;
                Self::OutputSetup { recipe, fields }
            }
            PackageType::SetupInputs => {
                let (recipe, fields) = parse_recipe("setup inputs reply", p)?;
                Self::InputSetup { recipe, fields }
            }
            PackageType::Start => Self::Start {
                accepted: one_byte("start reply", p)? != 0,
            },
            PackageType::Pause => Self::Pause {
                accepted: one_byte("pause reply", p)? != 0,
            },
            PackageType::DataPackage => match p.split_first() {
                Some((&recipe, data)) => Self::DataPackage {
                    recipe,
                    data: data.to_vec(),
                },
                None => {
                    return Err(RtdeError::PayloadLength {
                        package: "data package",
                        got: 0,
                        expected: "at least 1 (u8 recipe id)",
                    });
                }
            },
            PackageType::TextMessage => Self::TextMessage(TextMessage::parse(p)?),
        })
    }
}
