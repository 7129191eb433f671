//! What a procedure log contains: channels, record types and their schema.
//!
//! Every payload is postcard (1.x, a stable wire format). postcard is not self-describing, so the
//! schema record of each channel carries an exact description of the bytes: the Rust source of
//! the record types (the wire format is the postcard encoding of those definitions, fields in
//! declaration order, enums by variant index), under encoding [`SCHEMA_ENCODING`]. A SHA-256
//! fingerprint of that text is stored in the channel metadata and in the provenance metadata;
//! replay refuses a log whose fingerprint differs from the one compiled in, rather than
//! decoding bytes under the wrong definitions. (postcard-schema's derive was not used: it
//! covers neither the frame-typed geometry, which serialises through hand-written impls, nor
//! nalgebra 0.35.)

use foramen_controller::config::{ControllerConfig, Plan};
use foramen_controller::event::{Input, RegistrationResult};
use foramen_controller::output::{Command, Trace};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// MCAP header profile of Foramen procedure logs.
pub const PROFILE: &str = "foramen-procedure";
/// Version of the log layout (channels and record types). Bump on any incompatible change.
pub const LOG_VERSION: u32 = 1;
/// MCAP schema encoding used for the Rust-source schema description.
pub const SCHEMA_ENCODING: &str = "foramen-rust-source/1";
/// Name of the one schema record (its data is [`SCHEMA_SOURCE`]).
pub const SCHEMA_NAME: &str = "foramen.ProcedureLog.v1";
/// MCAP message encoding of every evidence channel.
pub const MESSAGE_ENCODING: &str = "postcard";

/// The evidence channels, in the order their ids are assigned (ids are 1-based in this order).
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
pub enum Channel {
    /// The controller configuration the procedure ran with ([`ControllerConfig`]), once, first.
    Config,
    /// Every controller input, in execution order ([`InputRecord`]).
    Input,
    /// X-ray pixels, losslessly ([`ImageRecord`]).
    Image,
    /// Every command the controller produced ([`CommandRecord`]).
    Command,
    /// Every trace record ([`TraceRecord`]).
    Trace,
    /// The controller's state digest after inputs ([`DigestRecord`]).
    Digest,
    /// Hash-chain checkpoints over the input channels ([`ChainCheckpoint`]).
    Chain,
}

impl Channel {
    /// Every channel.
    pub const ALL: [Channel; 7] = [
        Channel::Config,
        Channel::Input,
        Channel::Image,
        Channel::Command,
        Channel::Trace,
        Channel::Digest,
        Channel::Chain,
    ];

    /// The MCAP topic.
    #[must_use]
    pub fn topic(self) -> &'static str {
        match self {
            Channel::Config => "/in/config",
            Channel::Input => "/in/input",
            Channel::Image => "/in/image",
            Channel::Command => "/out/command",
            Channel::Trace => "/out/trace",
            Channel::Digest => "/out/digest",
            Channel::Chain => "/chain/checkpoint",
        }
    }

    /// The schema name of its record type.
    #[must_use]
    pub fn schema_name(self) -> &'static str {
        match self {
            Channel::Config => "foramen.ControllerConfig",
            Channel::Input => "foramen.InputRecord",
            Channel::Image => "foramen.ImageRecord",
            Channel::Command => "foramen.CommandRecord",
            Channel::Trace => "foramen.TraceRecord",
            Channel::Digest => "foramen.DigestRecord",
            Channel::Chain => "foramen.ChainCheckpoint",
        }
    }

    /// The channel for a topic.
    #[must_use]
    pub fn from_topic(topic: &str) -> Option<Channel> {
        Channel::ALL.into_iter().find(|c| c.topic() == topic)
    }

    /// True for the channels whose records are inputs (covered by the hash chain).
    #[must_use]
    pub fn is_input(self) -> bool {
        matches!(self, Channel::Config | Channel::Input | Channel::Image)
    }
}

/// One controller input (`handle_event` or `handle_timeout`); `now` is the MCAP `log_time`.
///
/// The controller's [`Input`], with the plan and the registration result boxed: the same bytes
/// as the inline form (serde encodes a box as its content), but a decoded input is a hundred-odd
/// bytes instead of five kilobytes, which is what a log of a whole procedure holds per input.
pub type LoggedInput = Input<Box<Plan>, Box<RegistrationResult>>;

/// The logged form of a controller input (boxes the plan or registration result it carries).
#[must_use]
pub fn logged_input(input: &Input) -> LoggedInput {
    input.convert(|p| Box::new(p.clone()), |r| Box::new(r.clone()))
}

/// Payload of `/in/input`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct InputRecord {
    /// 0-based index of this input in the procedure.
    pub index: u64,
    /// The input.
    pub input: LoggedInput,
}

/// Pixel layout of an [`ImageRecord`].
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum PixelFormat {
    /// Little-endian unsigned 16-bit intensities.
    U16Le,
    /// Little-endian IEEE f32 (e.g. line integrals).
    F32Le,
}

/// Payload of `/in/image`: one X-ray image, lossless.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ImageRecord {
    /// The id the controller's `ImageArrived` event names.
    pub image_id: u32,
    /// Columns.
    pub width: u32,
    /// Rows.
    pub height: u32,
    /// Pixel layout.
    pub format: PixelFormat,
    /// Geometry sidecar (JSON: intrinsics, extrinsics, positioner angles).
    pub geometry_json: String,
    /// Row-major pixels.
    pub pixels: Vec<u8>,
}

/// Payload of `/out/command`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CommandRecord {
    /// The input that produced it.
    pub input_index: u64,
    /// The command.
    pub command: Command,
}

/// Payload of `/out/trace`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TraceRecord {
    /// The input that produced it.
    pub input_index: u64,
    /// The trace.
    pub trace: Trace,
}

/// Payload of `/out/digest`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct DigestRecord {
    /// The input after which it was taken.
    pub input_index: u64,
    /// `Controller::state_digest()`.
    pub digest: u64,
}

/// Payload of `/chain/checkpoint`.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct ChainCheckpoint {
    /// Input records covered so far.
    pub count: u64,
    /// Chain head after them.
    pub head: [u8; 32],
}

/// The Rust source that defines every evidence payload's bytes (see the module docs).
pub const SCHEMA_SOURCE: &str = concat!(
    "// foramen-logs schema.rs\n",
    include_str!("schema.rs"),
    "\n// foramen-controller event.rs\n",
    include_str!("../../core/controller/src/event.rs"),
    "\n// foramen-controller output.rs\n",
    include_str!("../../core/controller/src/output.rs"),
    "\n// foramen-controller config.rs\n",
    include_str!("../../core/controller/src/config.rs"),
    "\n// foramen-controller phase.rs\n",
    include_str!("../../core/controller/src/phase.rs"),
    "\n// foramen-controller kinematics.rs\n",
    include_str!("../../core/controller/src/kinematics.rs"),
    "\n// foramen-geometry point.rs\n",
    include_str!("../../core/geometry/src/point.rs"),
    "\n// foramen-geometry pose.rs\n",
    include_str!("../../core/geometry/src/pose.rs"),
    "\n// foramen-geometry line.rs\n",
    include_str!("../../core/geometry/src/line.rs"),
    "\n// foramen-geometry zone.rs\n",
    include_str!("../../core/geometry/src/zone.rs"),
);

/// SHA-256 of [`SCHEMA_SOURCE`], hex.
#[must_use]
pub fn schema_fingerprint() -> String {
    hex(&Sha256::digest(SCHEMA_SOURCE.as_bytes()))
}

/// Lower-case hex of bytes.
#[must_use]
pub fn hex(bytes: &[u8]) -> String {
    let mut s = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        s.push_str(&format!("{b:02x}"));
    }
    s
}

/// Encodes a payload.
pub fn encode<T: Serialize>(value: &T) -> Vec<u8> {
    // Serialising to a Vec cannot fail for these types (no maps with non-string keys, no
    // unsupported serde features).
    postcard::to_stdvec(value).unwrap_or_default()
}

/// Why a payload was refused.
#[derive(Debug, thiserror::Error)]
pub enum DecodeError {
    /// The bytes are not a valid postcard encoding of the type.
    #[error("payload does not decode: {0}")]
    Postcard(#[from] postcard::Error),
    /// The bytes decode but are not the canonical encoding (postcard accepts over-long varints).
    #[error("payload is not canonical postcard (re-encoding gives {reencoded} bytes for {original})")]
    NotCanonical {
        /// Length of the payload.
        original: usize,
        /// Length of its canonical re-encoding.
        reencoded: usize,
    },
}

/// Decodes a payload and checks it is canonical: decode → re-encode must give the same bytes.
pub fn decode_canonical<T: Serialize + for<'de> Deserialize<'de>>(bytes: &[u8]) -> Result<T, DecodeError> {
    let value: T = postcard::from_bytes(bytes)?;
    if !crate::compare::encodes_to(&value, bytes) {
        return Err(DecodeError::NotCanonical {
            original: bytes.len(),
            reencoded: encode(&value).len(),
        });
    }
    Ok(value)
}

/// Payload type of the config channel (named for the schema description).
pub type ConfigRecord = ControllerConfig;
