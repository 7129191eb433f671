//! The Combined API's ASCII layer: the CRC, commands (encoding for the host, parsing for an
//! emulator), the reply framer (ASCII and BX binary replies on one byte stream) and the
//! `ERRORxx` codes.

use std::fmt::Write as _;

/// CRC-16/ARC (poly 0x8005 reflected, init 0, no final xor): the Combined API's CRC over
/// commands, ASCII replies and the two parts of a BX reply.
pub const CRC16: crc::Crc<u16> = crc::Crc::<u16>::new(&crc::CRC_16_ARC);

/// The CRC-16/ARC of `bytes`.
#[must_use]
pub fn crc16(bytes: &[u8]) -> u16 {
    CRC16.checksum(bytes)
}

/// Longest ASCII reply the framer accepts before its `\r` (a full `PHSR` reply is ~1.3 kB).
pub const MAX_ASCII_REPLY: usize = 4096;
/// Longest BX reply body the framer accepts (24 handles with every option fit in ~3 kB).
pub const MAX_BINARY_BODY: usize = 16384;
/// Longest command line an emulator accepts (a `PVWR` is 140 bytes).
pub const MAX_COMMAND: usize = 1024;

/// The first two bytes of a BX reply (`0xA5C4` little-endian).
pub const BX_START: [u8; 2] = [0xC4, 0xA5];

/// An error of the ASCII layer: a malformed command or reply, or the device's `ERRORxx`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum CodecError {
    /// The 4 characters before the `\r` are not a hexadecimal CRC.
    #[error("NDI {what}: the CRC field {field:?} is not 4 hexadecimal digits")]
    CrcField {
        /// Which kind of message.
        what: &'static str,
        /// The characters found.
        field: String,
    },
    /// The message's CRC does not match its bytes.
    #[error("NDI {what}: CRC mismatch (computed {computed:04X}, the message says {stated:04X})")]
    BadCrc {
        /// Which kind of message (command, reply, BX header, BX body).
        what: &'static str,
        /// The CRC of the received bytes.
        computed: u16,
        /// The CRC the message carries.
        stated: u16,
    },
    /// A reply is too short to hold its CRC.
    #[error("NDI reply of {len} byte(s) is too short to hold a 4-digit CRC")]
    ReplyTooShort {
        /// Bytes before the `\r`.
        len: usize,
    },
    /// No `\r` within the length cap: the stream is not Combined API replies.
    #[error("NDI ASCII reply exceeds {max} bytes without a terminating CR")]
    ReplyTooLong {
        /// The cap.
        max: usize,
    },
    /// A BX header announces a body longer than the cap.
    #[error("NDI BX reply_length {len} exceeds the cap of {max} bytes")]
    BinaryTooLong {
        /// The announced body length.
        len: usize,
        /// The cap.
        max: usize,
    },
    /// A reply holds a byte that is not printable ASCII (nor CR/LF).
    #[error("NDI {what}: byte {byte:#04x} at offset {offset} is not printable ASCII")]
    NotAscii {
        /// Which kind of message.
        what: &'static str,
        /// The byte.
        byte: u8,
        /// Its offset.
        offset: usize,
    },
    /// The device answered `ERRORxx`.
    #[error("NDI device error {code:#04X}: {}", error_meaning(*code))]
    Device {
        /// The error code (`xx`).
        code: u8,
    },
    /// An `ERROR` reply whose code is not 2 hex digits.
    #[error("NDI ERROR reply with a malformed code {text:?}")]
    BadErrorCode {
        /// The reply text.
        text: String,
    },
    /// A command line with no command name.
    #[error("NDI command {line:?}: no command name before ':' or ' '")]
    NoCommandName {
        /// The line received.
        line: String,
    },
    /// A command line longer than [`MAX_COMMAND`].
    #[error("NDI command of {len} bytes exceeds the cap of {max}")]
    CommandTooLong {
        /// Its length.
        len: usize,
        /// The cap.
        max: usize,
    },
    /// A command's arguments do not fit its syntax.
    #[error("NDI command {name}: bad arguments {args:?} ({why})")]
    BadArguments {
        /// The command name.
        name: String,
        /// The argument text.
        args: String,
        /// What is wrong.
        why: &'static str,
    },
    /// A reply's text does not fit the command it answers.
    #[error("NDI reply to {command}: {text:?} is malformed ({why})")]
    BadReply {
        /// The command answered.
        command: &'static str,
        /// The reply text.
        text: String,
        /// What is wrong.
        why: &'static str,
    },
}

impl CodecError {
    /// The `ERRORxx` code an emulator answers this command error with.
    #[must_use]
    pub fn device_code(&self) -> u8 {
        match self {
            CodecError::BadCrc { .. } | CodecError::CrcField { .. } => 0x04,
            CodecError::CommandTooLong { .. } => 0x02,
            CodecError::BadArguments { .. } => 0x07,
            _ => 0x01,
        }
    }
}

/// What an `ERRORxx` code means (NDI's table as the `ndicapi` 3.7.6 wheel's `ndiErrorString`
/// prints it for 0x01–0x42).
#[must_use]
pub fn error_meaning(code: u8) -> &'static str {
    match code {
        0x01 => "Invalid command",
        0x02 => "Command too long",
        0x03 => "Command too short",
        0x04 => "Invalid CRC calculated for command",
        0x05 => "Time-out on command execution",
        0x06 => "Unable to set up new communication parameters",
        0x07 => "Incorrect number of command parameters",
        0x08 => "Invalid port handle selected",
        0x09 => "Invalid tracking priority selected (must be S, D or B)",
        0x0A => "Invalid LED selected",
        0x0B => "Invalid LED state selected (must be B, F or S)",
        0x0C => "Command is invalid while in the current mode",
        0x0D => "No tool assigned to the selected port handle",
        0x0E => "Selected port handle not initialized",
        0x0F => "Selected port handle not enabled",
        0x10 => "System not initialized",
        0x11 => "Unable to stop tracking",
        0x12 => "Unable to start tracking",
        0x13 => "Unable to initialize Tool-in-Port",
        0x14 => "Invalid Position Sensor or Field Generator characterization parameters",
        0x15 => "Unable to initialize the Measurement System",
        0x16 => "Unable to start diagnostic mode",
        0x17 => "Unable to stop diagnostic mode",
        0x18 => "Unable to determine environmental infrared or magnetic interference",
        0x19 => "Unable to read device's firmware version information",
        0x1A => "Internal Measurement System error",
        0x1B => "Unable to initialize for environmental infrared diagnostics",
        0x1C => "Unable to set marker firing signature",
        0x1D => "Unable to search for SROM IDs",
        0x1E => "Unable to read SROM data",
        0x1F => "Unable to write SROM data",
        0x20 => "Unable to select SROM",
        0x21 => "Unable to perform tool current test",
        0x22 => "Unable to find camera parameters for the wavelength of a tool enabled for tracking",
        0x23 => "Command parameter out of range",
        0x24 => "Unable to select parameters by volume",
        0x25 => "Unable to determine Measurement System supported features list",
        0x28 => "Too many tools are enabled, or this tool type is not supported",
        0x29 => "Main processor firmware corrupt",
        0x2A => "No memory available for dynamic allocation (heap is full)",
        0x2B => "Requested handle has not been allocated",
        0x2C => "Requested handle has become unoccupied",
        0x2D => "All handles have been allocated",
        0x2E => "Incompatible firmware versions",
        0x2F => "Invalid port description",
        0x30 => "Requested port already assigned to a port handle",
        0x32 => "Invalid operation for the device associated with the specified port handle",
        0x33 => "Feature not available",
        0x34 => "User parameter does not exist",
        0x35 => "Invalid value type",
        0x36 => "User parameter value set is out of valid range",
        0x37 => "User parameter array index is out of valid range",
        0x38 => "User parameter size is incorrect",
        0x39 => "Permission denied",
        0x3B => "File not found",
        0x3C => "Error writing to file",
        0x3D => "Error reading from file",
        0x40 => "Tool Definition File Error (CRC failed or invalid format)",
        0x41 => "Tool characteristics not supported",
        0x42 => "Device not present",
        _ => "Reserved / unrecognized error",
    }
}

/// Tracking priority of an enabled tool (`PENA`).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Priority {
    /// `S`: static (a reference that does not move).
    Static,
    /// `D`: dynamic (a moving tool).
    Dynamic,
    /// `B`: button box.
    ButtonBox,
}

impl Priority {
    fn letter(self) -> char {
        match self {
            Priority::Static => 'S',
            Priority::Dynamic => 'D',
            Priority::ButtonBox => 'B',
        }
    }
}

/// Serial baud rates of `COMM` (code, bits per second).
pub const BAUD_RATES: [(u8, u32); 9] = [
    (0, 9600),
    (1, 14400),
    (2, 19200),
    (3, 38400),
    (4, 57600),
    (5, 115_200),
    (6, 921_600),
    (7, 1_228_739),
    (0xA, 230_400),
];

/// The bits per second of a `COMM` baud code, if it is one.
#[must_use]
pub fn baud_of_code(code: u8) -> Option<u32> {
    BAUD_RATES.iter().find(|(c, _)| *c == code).map(|(_, b)| *b)
}

/// Bytes of SROM data one `PVWR` carries.
pub const PVWR_CHUNK: usize = 64;
/// Bytes of a tool definition `ndiPVWRFromFile` writes (zero-padded), in [`PVWR_CHUNK`]s.
pub const ROM_SIZE: usize = 1024;

/// A Combined API command.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Command {
    /// `INIT:` initialise the system.
    Init,
    /// `APIREV:` the API revision.
    Apirev,
    /// `VER:n` firmware version of processor `n`.
    Ver(u8),
    /// `COMM:` serial parameters: baud code (see [`BAUD_RATES`]), 8N1, handshake.
    Comm {
        /// The baud code.
        baud_code: u8,
        /// Hardware handshake.
        handshake: bool,
    },
    /// `PHSR:xx` port handles matching a filter (00 all, 01 to free, 02 to initialise, 03 to
    /// enable, 04 enabled).
    Phsr(u8),
    /// `PHF:hh` free a port handle.
    Phf(u8),
    /// `PHRQ:` request a port handle; the 14-character port description (`*` = any).
    Phrq(String),
    /// `PVWR:hhaaaa` + 64 bytes of tool definition at address `aaaa`.
    Pvwr {
        /// The port handle.
        handle: u8,
        /// The SROM address.
        address: u16,
        /// The 64 bytes.
        data: Box<[u8; PVWR_CHUNK]>,
    },
    /// `PINIT:hh` initialise a port handle.
    Pinit(u8),
    /// `PENA:hhP` enable a port handle with a priority.
    Pena {
        /// The port handle.
        handle: u8,
        /// Its tracking priority.
        priority: Priority,
    },
    /// `PDIS:hh` disable a port handle.
    Pdis(u8),
    /// `TSTART:` (`TSTART:80` resets the frame counter).
    Tstart {
        /// Reset the frame counter.
        reset_frame: bool,
    },
    /// `TSTOP:`.
    Tstop,
    /// `BX:oooo` binary tracking data with reply options.
    Bx(u16),
    /// `TX:oooo` ASCII tracking data with reply options.
    Tx(u16),
    /// `BEEP:n` beep `n` times (1–9).
    Beep(u8),
    /// Any other command (an emulator answers `ERROR01`).
    Other {
        /// The name.
        name: String,
        /// The argument text.
        args: String,
    },
}

impl Command {
    /// The command's name as sent.
    #[must_use]
    pub fn name(&self) -> &str {
        match self {
            Command::Init => "INIT",
            Command::Apirev => "APIREV",
            Command::Ver(_) => "VER",
            Command::Comm { .. } => "COMM",
            Command::Phsr(_) => "PHSR",
            Command::Phf(_) => "PHF",
            Command::Phrq(_) => "PHRQ",
            Command::Pvwr { .. } => "PVWR",
            Command::Pinit(_) => "PINIT",
            Command::Pena { .. } => "PENA",
            Command::Pdis(_) => "PDIS",
            Command::Tstart { .. } => "TSTART",
            Command::Tstop => "TSTOP",
            Command::Bx(_) => "BX",
            Command::Tx(_) => "TX",
            Command::Beep(_) => "BEEP",
            Command::Other { name, .. } => name,
        }
    }

    /// The argument text (after the `:`).
    #[must_use]
    pub fn args(&self) -> String {
        match self {
            Command::Init | Command::Apirev | Command::Tstop => String::new(),
            Command::Ver(n) | Command::Beep(n) => format!("{n}"),
            Command::Comm { baud_code, handshake } => format!("{baud_code:X}000{}", u8::from(*handshake)),
            Command::Phsr(h) | Command::Phf(h) | Command::Pinit(h) | Command::Pdis(h) => format!("{h:02X}"),
            Command::Phrq(d) => d.clone(),
            Command::Pvwr { handle, address, data } => {
                let mut s = format!("{handle:02X}{address:04X}");
                for b in data.iter() {
                    let _ = write!(s, "{b:02X}");
                }
                s
            }
            Command::Pena { handle, priority } => format!("{handle:02X}{}", priority.letter()),
            Command::Tstart { reset_frame } => if *reset_frame { "80" } else { "" }.to_string(),
            Command::Bx(o) | Command::Tx(o) => format!("{o:04X}"),
            Command::Other { args, .. } => args.clone(),
        }
    }

    /// Appends the command in its CRC form, `NAME:args` + 4-hex CRC-16/ARC + `\r`, to `out`.
    pub fn encode(&self, out: &mut Vec<u8>) {
        let start = out.len();
        out.extend_from_slice(self.name().as_bytes());
        out.push(b':');
        out.extend_from_slice(self.args().as_bytes());
        let crc = crc16(&out[start..]);
        out.extend_from_slice(format!("{crc:04X}").as_bytes());
        out.push(b'\r');
    }

    /// Parses one command line (without its `\r`): the CRC form `NAME:args` + CRC (checked),
    /// or the CRC-less space form `NAME args` (the form sawNDITracker sends over serial).
    ///
    /// # Errors
    /// A bad CRC, a line with no name, or arguments that do not fit the command.
    pub fn parse(line: &[u8]) -> Result<Command, CodecError> {
        if line.len() > MAX_COMMAND {
            return Err(CodecError::CommandTooLong {
                len: line.len(),
                max: MAX_COMMAND,
            });
        }
        if let Some((offset, &byte)) = line.iter().enumerate().find(|(_, b)| !(0x20..0x7F).contains(*b)) {
            return Err(CodecError::NotAscii {
                what: "command",
                byte,
                offset,
            });
        }
        // Only printable ASCII from here on.
        let text = String::from_utf8_lossy(line);
        let colon = text.find(':');
        let space = text.find(' ');
        let colon_first = match (colon, space) {
            (Some(c), Some(s)) => (c < s).then_some(c),
            (c, None) => c,
            (None, Some(_)) => None,
        };
        let (name, args) = match (colon_first, space) {
            (Some(c), _) => {
                let body = &text[c + 1..];
                if body.len() < 4 {
                    return Err(CodecError::CrcField {
                        what: "command",
                        field: body.to_string(),
                    });
                }
                let (args, crc_text) = body.split_at(body.len() - 4);
                let stated = parse_hex_u16(crc_text).ok_or_else(|| CodecError::CrcField {
                    what: "command",
                    field: crc_text.to_string(),
                })?;
                let computed = crc16(&line[..c + 1 + args.len()]);
                if computed != stated {
                    return Err(CodecError::BadCrc {
                        what: "command",
                        computed,
                        stated,
                    });
                }
                (&text[..c], args.to_string())
            }
            (_, Some(s)) => (&text[..s], text[s + 1..].trim_end().to_string()),
            (None, None) => (&text[..], String::new()),
        };
        if name.is_empty() {
            return Err(CodecError::NoCommandName {
                line: text.into_owned(),
            });
        }
        Command::from_parts(name, &args)
    }

    fn from_parts(name: &str, args: &str) -> Result<Command, CodecError> {
        let bad = |why: &'static str| CodecError::BadArguments {
            name: name.to_string(),
            args: args.to_string(),
            why,
        };
        let handle = |a: &str| -> Result<u8, CodecError> {
            a.get(..2)
                .and_then(parse_hex_u8)
                .ok_or_else(|| bad("expected a 2-digit hex port handle"))
        };
        let exact_handle = |a: &str| -> Result<u8, CodecError> {
            if a.len() == 2 {
                handle(a)
            } else {
                Err(bad("expected exactly a 2-digit hex port handle"))
            }
        };
        Ok(match name {
            "INIT" => Command::Init,
            "APIREV" => Command::Apirev,
            "TSTOP" => Command::Tstop,
            "VER" => Command::Ver(args.parse().map_err(|_| bad("expected a processor number"))?),
            "BEEP" => {
                let n: u8 = args.parse().map_err(|_| bad("expected 1-9"))?;
                if !(1..=9).contains(&n) {
                    return Err(bad("expected 1-9"));
                }
                Command::Beep(n)
            }
            "COMM" => {
                let b = args.as_bytes();
                if b.len() != 5 || !b.iter().all(u8::is_ascii_hexdigit) {
                    return Err(bad(
                        "expected 5 hex digits: baud, data bits, parity, stop bits, handshake",
                    ));
                }
                let baud_code = u8::from_str_radix(&args[..1], 16).map_err(|_| bad("baud code"))?;
                if baud_of_code(baud_code).is_none() {
                    return Err(bad("unknown baud code"));
                }
                Command::Comm {
                    baud_code,
                    handshake: b[4] == b'1',
                }
            }
            "PHSR" => {
                if args.is_empty() {
                    Command::Phsr(0)
                } else {
                    Command::Phsr(exact_handle(args)?)
                }
            }
            "PHF" => Command::Phf(exact_handle(args)?),
            "PINIT" => Command::Pinit(exact_handle(args)?),
            "PDIS" => Command::Pdis(exact_handle(args)?),
            "PHRQ" => {
                if args.len() != 14 {
                    return Err(bad("expected a 14-character port description"));
                }
                Command::Phrq(args.to_string())
            }
            "PENA" => {
                if args.len() != 3 {
                    return Err(bad("expected a handle and a priority letter"));
                }
                let priority = match &args[2..] {
                    "S" => Priority::Static,
                    "D" => Priority::Dynamic,
                    "B" => Priority::ButtonBox,
                    _ => return Err(bad("priority must be S, D or B")),
                };
                Command::Pena {
                    handle: handle(args)?,
                    priority,
                }
            }
            "PVWR" => {
                if args.len() != 6 + 2 * PVWR_CHUNK {
                    return Err(bad("expected handle, 4-digit address and 128 hex digits"));
                }
                let address = parse_hex_u16(&args[2..6]).ok_or_else(|| bad("address"))?;
                let mut data = Box::new([0u8; PVWR_CHUNK]);
                for (i, d) in data.iter_mut().enumerate() {
                    *d = parse_hex_u8(&args[6 + 2 * i..8 + 2 * i]).ok_or_else(|| bad("data is not hex"))?;
                }
                Command::Pvwr {
                    handle: handle(args)?,
                    address,
                    data,
                }
            }
            "TSTART" => match args {
                "" => Command::Tstart { reset_frame: false },
                "80" => Command::Tstart { reset_frame: true },
                _ => return Err(bad("expected nothing or 80")),
            },
            "BX" | "TX" => {
                let o = if args.is_empty() {
                    0x0001
                } else if args.len() == 4 {
                    parse_hex_u16(args).ok_or_else(|| bad("reply option is not hex"))?
                } else {
                    return Err(bad("expected a 4-digit hex reply option"));
                };
                if name == "BX" { Command::Bx(o) } else { Command::Tx(o) }
            }
            _ => Command::Other {
                name: name.to_string(),
                args: args.to_string(),
            },
        })
    }
}

/// Parses exactly 2 hex digits.
#[must_use]
pub fn parse_hex_u8(s: &str) -> Option<u8> {
    (s.len() == 2 && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .then(|| u8::from_str_radix(s, 16).ok())
        .flatten()
}

/// Parses exactly 4 hex digits.
#[must_use]
pub fn parse_hex_u16(s: &str) -> Option<u16> {
    (s.len() == 4 && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .then(|| u16::from_str_radix(s, 16).ok())
        .flatten()
}

/// Parses exactly 8 hex digits.
#[must_use]
pub fn parse_hex_u32(s: &str) -> Option<u32> {
    (s.len() == 8 && s.bytes().all(|b| b.is_ascii_hexdigit()))
        .then(|| u32::from_str_radix(s, 16).ok())
        .flatten()
}

/// Appends an ASCII reply, `text` + 4-hex CRC + `\r`, to `out` (the emulator's side).
pub fn encode_reply(text: &str, out: &mut Vec<u8>) {
    out.extend_from_slice(text.as_bytes());
    out.extend_from_slice(format!("{:04X}", crc16(text.as_bytes())).as_bytes());
    out.push(b'\r');
}

/// Appends an `ERRORxx` reply to `out`.
pub fn encode_error(code: u8, out: &mut Vec<u8>) {
    encode_reply(&format!("ERROR{code:02X}"), out);
}

/// Checks an ASCII reply's CRC (`line` without its `\r`) and returns its text; `ERRORxx`
/// becomes [`CodecError::Device`].
///
/// # Errors
/// A short reply, a non-ASCII byte, a bad CRC, or the device's error code.
pub fn check_ascii_reply(line: &[u8]) -> Result<String, CodecError> {
    if line.len() < 4 {
        return Err(CodecError::ReplyTooShort { len: line.len() });
    }
    if let Some((offset, &byte)) = line
        .iter()
        .enumerate()
        .find(|(_, b)| !((0x20..0x7F).contains(*b) || **b == b'\n'))
    {
        return Err(CodecError::NotAscii {
            what: "reply",
            byte,
            offset,
        });
    }
    let (text, crc_bytes) = line.split_at(line.len() - 4);
    let crc_text = String::from_utf8_lossy(crc_bytes);
    let stated = parse_hex_u16(&crc_text).ok_or_else(|| CodecError::CrcField {
        what: "reply",
        field: crc_text.to_string(),
    })?;
    let computed = crc16(text);
    if computed != stated {
        return Err(CodecError::BadCrc {
            what: "reply",
            computed,
            stated,
        });
    }
    let text = String::from_utf8_lossy(text).into_owned();
    if let Some(code) = text.strip_prefix("ERROR") {
        return Err(match parse_hex_u8(code) {
            Some(code) => CodecError::Device { code },
            None => CodecError::BadErrorCode { text },
        });
    }
    Ok(text)
}

/// One reply off the byte stream.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Frame {
    /// An ASCII reply's bytes before the `\r` (CRC not yet checked: see
    /// [`check_ascii_reply`]).
    Ascii(Vec<u8>),
    /// A BX reply: its body (between the header and the body CRC), both CRCs checked.
    Binary(Vec<u8>),
}

/// The incremental reply framer: feed it bytes as they arrive, take whole replies out. It
/// handles partial and coalesced reads; a reply starting `C4 A5` is binary (its length from
/// the header), any other ends at `\r`.
#[derive(Clone, Debug, Default)]
pub struct ReplyDecoder {
    buf: Vec<u8>,
}

impl ReplyDecoder {
    /// An empty framer.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes.
    pub fn feed(&mut self, bytes: &[u8]) {
        self.buf.extend_from_slice(bytes);
    }

    /// Bytes received and not yet framed.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// Drops every buffered byte (after an error that lost the framing).
    pub fn clear(&mut self) {
        self.buf.clear();
    }

    /// The next whole reply, if one has arrived.
    ///
    /// A bad BX header (CRC or length) loses the framing: the buffer is cleared. A bad BX
    /// body CRC consumes the reply (the framing holds).
    ///
    /// # Errors
    /// An ASCII reply over [`MAX_ASCII_REPLY`], a BX header with a bad CRC or a length over
    /// [`MAX_BINARY_BODY`], or a BX body with a bad CRC.
    pub fn next_frame(&mut self) -> Result<Option<Frame>, CodecError> {
        if self.buf.len() >= 2 && self.buf[..2] == BX_START {
            if self.buf.len() < 6 {
                return Ok(None);
            }
            let len = usize::from(u16::from_le_bytes([self.buf[2], self.buf[3]]));
            let stated = u16::from_le_bytes([self.buf[4], self.buf[5]]);
            let computed = crc16(&self.buf[..4]);
            if computed != stated {
                self.buf.clear();
                return Err(CodecError::BadCrc {
                    what: "BX header",
                    computed,
                    stated,
                });
            }
            if len > MAX_BINARY_BODY {
                self.buf.clear();
                return Err(CodecError::BinaryTooLong {
                    len,
                    max: MAX_BINARY_BODY,
                });
            }
            let total = 6 + len + 2;
            if self.buf.len() < total {
                return Ok(None);
            }
            let frame: Vec<u8> = self.buf.drain(..total).collect();
            let body = &frame[6..6 + len];
            let stated = u16::from_le_bytes([frame[6 + len], frame[7 + len]]);
            let computed = crc16(body);
            if computed != stated {
                return Err(CodecError::BadCrc {
                    what: "BX body",
                    computed,
                    stated,
                });
            }
            return Ok(Some(Frame::Binary(body.to_vec())));
        }
        if self.buf.len() == 1 && self.buf[0] == BX_START[0] {
            return Ok(None);
        }
        match self.buf.iter().position(|&b| b == b'\r') {
            Some(end) => {
                let line: Vec<u8> = self.buf[..end].to_vec();
                self.buf.drain(..=end);
                Ok(Some(Frame::Ascii(line)))
            }
            None if self.buf.len() > MAX_ASCII_REPLY => {
                self.buf.clear();
                Err(CodecError::ReplyTooLong { max: MAX_ASCII_REPLY })
            }
            None => Ok(None),
        }
    }
}

/// One port handle of a `PHSR` reply.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct PortHandle {
    /// The handle.
    pub handle: u8,
    /// Its 3-hex-digit port status (0x01 occupied, 0x10 initialised, 0x20 enabled, …).
    pub status: u16,
}

/// Parses a `PHSR` reply: `NN` then `NN` × (`hh` + `sss`).
///
/// # Errors
/// A count that is not hex, or a length that does not match it.
pub fn parse_phsr(text: &str) -> Result<Vec<PortHandle>, CodecError> {
    let bad = |why| CodecError::BadReply {
        command: "PHSR",
        text: text.to_string(),
        why,
    };
    let n = text
        .get(..2)
        .and_then(parse_hex_u8)
        .ok_or_else(|| bad("no 2-digit count"))?;
    let n = usize::from(n);
    if text.len() != 2 + 5 * n {
        return Err(bad("length does not match the handle count"));
    }
    (0..n)
        .map(|i| {
            let e = &text[2 + 5 * i..7 + 5 * i];
            let handle = parse_hex_u8(&e[..2]).ok_or_else(|| bad("handle is not hex"))?;
            let status = u16::from_str_radix(&e[2..], 16).map_err(|_| bad("status is not hex"))?;
            if !e[2..].bytes().all(|b| b.is_ascii_hexdigit()) {
                return Err(bad("status is not hex"));
            }
            Ok(PortHandle { handle, status })
        })
        .collect()
}

/// Encodes a `PHSR` reply (the emulator's side).
#[must_use]
pub fn format_phsr(handles: &[PortHandle]) -> String {
    let mut s = format!("{:02X}", handles.len());
    for h in handles {
        let _ = write!(s, "{:02X}{:03X}", h.handle, h.status & 0xFFF);
    }
    s
}

/// Parses a `PHRQ` reply: the 2-hex-digit new handle.
///
/// # Errors
/// Anything but 2 hex digits.
pub fn parse_phrq(text: &str) -> Result<u8, CodecError> {
    parse_hex_u8(text).ok_or_else(|| CodecError::BadReply {
        command: "PHRQ",
        text: text.to_string(),
        why: "expected a 2-digit hex handle",
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn crc_matches_the_verified_vectors() {
        // VERIFIED against ndicapy 3.7.6 (shared notes §2.1).
        assert_eq!(crc16(b"INIT:"), 0xE3A5);
        assert_eq!(crc16(b"OKAY"), 0xA896);
        assert_eq!(crc16(b"RESET"), 0xBE6F);
        assert_eq!(crc16(b"BX:0801"), 0x00EC);
        assert_eq!(crc16(b"123456789"), 0xBB3D); // CRC-16/ARC check value
    }

    #[test]
    fn commands_encode_with_their_crc() {
        let mut out = Vec::new();
        Command::Init.encode(&mut out);
        assert_eq!(out, b"INIT:E3A5\r");
        out.clear();
        Command::Bx(0x0801).encode(&mut out);
        assert_eq!(out, b"BX:080100EC\r");
        out.clear();
        Command::Pena {
            handle: 0x0A,
            priority: Priority::Dynamic,
        }
        .encode(&mut out);
        assert!(out.starts_with(b"PENA:0AD"));
        assert_eq!(out.len(), 8 + 5);
        out.clear();
        Command::Comm {
            baud_code: 5,
            handshake: false,
        }
        .encode(&mut out);
        assert!(out.starts_with(b"COMM:50000"));
    }

    #[test]
    fn every_command_round_trips_through_the_emulator_parser() {
        let mut data = Box::new([0u8; PVWR_CHUNK]);
        for (i, d) in data.iter_mut().enumerate() {
            *d = i as u8 * 3;
        }
        let all = [
            Command::Init,
            Command::Apirev,
            Command::Ver(4),
            Command::Comm {
                baud_code: 0xA,
                handshake: true,
            },
            Command::Phsr(2),
            Command::Phf(0x0B),
            Command::Phrq("*********1****".into()),
            Command::Pvwr {
                handle: 1,
                address: 0x0040,
                data,
            },
            Command::Pinit(1),
            Command::Pena {
                handle: 1,
                priority: Priority::Static,
            },
            Command::Pdis(1),
            Command::Tstart { reset_frame: true },
            Command::Tstart { reset_frame: false },
            Command::Tstop,
            Command::Bx(0x0801),
            Command::Tx(0x1801),
            Command::Beep(3),
            Command::Other {
                name: "SFLIST".into(),
                args: "03".into(),
            },
        ];
        for c in all {
            let mut out = Vec::new();
            c.encode(&mut out);
            assert_eq!(out.last(), Some(&b'\r'));
            assert_eq!(
                Command::parse(&out[..out.len() - 1]).unwrap(),
                c,
                "{}",
                String::from_utf8_lossy(&out)
            );
        }
    }

    #[test]
    fn the_crc_less_space_form_parses() {
        assert_eq!(Command::parse(b"INIT ").unwrap(), Command::Init);
        assert_eq!(Command::parse(b"TX 0801").unwrap(), Command::Tx(0x0801));
        assert_eq!(
            Command::parse(b"TSTART 80").unwrap(),
            Command::Tstart { reset_frame: true }
        );
        assert_eq!(Command::parse(b"TSTOP").unwrap(), Command::Tstop);
    }

    #[test]
    fn malformed_commands_are_typed_errors_with_their_device_code() {
        let e = Command::parse(b"INIT:E3A6").unwrap_err();
        assert_eq!(
            e,
            CodecError::BadCrc {
                what: "command",
                computed: 0xE3A5,
                stated: 0xE3A6
            }
        );
        assert_eq!(e.device_code(), 0x04);
        let e = Command::parse(b"INIT:E3").unwrap_err();
        assert!(matches!(e, CodecError::CrcField { .. }), "{e}");
        let mut out = Vec::new();
        Command::Other {
            name: "PENA".into(),
            args: "01X".into(),
        }
        .encode(&mut out);
        let e = Command::parse(&out[..out.len() - 1]).unwrap_err();
        assert_eq!(e.device_code(), 0x07);
        assert!(e.to_string().contains("priority must be S, D or B"), "{e}");
        assert!(matches!(
            Command::parse(b" 1234"),
            Err(CodecError::NoCommandName { .. })
        ));
        assert!(matches!(
            Command::parse(b"INIT:\x01E3A5"),
            Err(CodecError::NotAscii { .. })
        ));
    }

    #[test]
    fn ascii_replies_are_checked_and_errors_carry_their_meaning() {
        assert_eq!(check_ascii_reply(b"OKAYA896").unwrap(), "OKAY");
        let e = check_ascii_reply(b"OKAYA897").unwrap_err();
        assert!(matches!(e, CodecError::BadCrc { what: "reply", .. }), "{e}");
        let mut out = Vec::new();
        encode_error(0x0C, &mut out);
        let e = check_ascii_reply(&out[..out.len() - 1]).unwrap_err();
        assert_eq!(e, CodecError::Device { code: 0x0C });
        assert_eq!(
            e.to_string(),
            "NDI device error 0x0C: Command is invalid while in the current mode"
        );
        let mut out = Vec::new();
        encode_reply("ERRORZZ", &mut out);
        assert!(matches!(
            check_ascii_reply(&out[..out.len() - 1]),
            Err(CodecError::BadErrorCode { .. })
        ));
        assert!(matches!(
            check_ascii_reply(b"OK"),
            Err(CodecError::ReplyTooShort { len: 2 })
        ));
    }

    #[test]
    fn the_framer_handles_partial_and_coalesced_replies() {
        let mut d = ReplyDecoder::new();
        d.feed(b"OKAY");
        assert_eq!(d.next_frame().unwrap(), None);
        d.feed(b"A896\rOKAYA896\r\xC4");
        assert_eq!(d.next_frame().unwrap(), Some(Frame::Ascii(b"OKAYA896".to_vec())));
        assert_eq!(d.next_frame().unwrap(), Some(Frame::Ascii(b"OKAYA896".to_vec())));
        assert_eq!(d.next_frame().unwrap(), None);
        // A binary frame with a 3-byte body, fed one byte at a time.
        let body = [1u8, 2, 3];
        let mut bin = vec![0xC4, 0xA5, 3, 0];
        let h = crc16(&bin);
        bin.extend_from_slice(&h.to_le_bytes());
        bin.extend_from_slice(&body);
        bin.extend_from_slice(&crc16(&body).to_le_bytes());
        let mut d = ReplyDecoder::new();
        for b in &bin[..bin.len() - 1] {
            d.feed(&[*b]);
            assert_eq!(d.next_frame().unwrap(), None);
        }
        d.feed(&bin[bin.len() - 1..]);
        assert_eq!(d.next_frame().unwrap(), Some(Frame::Binary(body.to_vec())));
        // Bad header CRC: the framing is lost and the buffer cleared.
        let mut bad = bin.clone();
        bad[4] ^= 1;
        d.feed(&bad);
        assert!(matches!(
            d.next_frame(),
            Err(CodecError::BadCrc { what: "BX header", .. })
        ));
        assert_eq!(d.buffered(), 0);
        // Bad body CRC: the frame is consumed, the next one still parses.
        let mut bad = bin.clone();
        bad[7] ^= 1;
        d.feed(&bad);
        d.feed(b"OKAYA896\r");
        assert!(matches!(
            d.next_frame(),
            Err(CodecError::BadCrc { what: "BX body", .. })
        ));
        assert_eq!(d.next_frame().unwrap(), Some(Frame::Ascii(b"OKAYA896".to_vec())));
        // A length over the cap is refused before any allocation.
        let mut big = vec![0xC4, 0xA5, 0xFF, 0xFF];
        let h = crc16(&big);
        big.extend_from_slice(&h.to_le_bytes());
        d.feed(&big);
        assert!(matches!(
            d.next_frame(),
            Err(CodecError::BinaryTooLong { len: 65535, .. })
        ));
        // Endless ASCII without CR.
        d.feed(&vec![b'A'; MAX_ASCII_REPLY + 1]);
        assert!(matches!(d.next_frame(), Err(CodecError::ReplyTooLong { .. })));
    }

    #[test]
    fn phsr_and_phrq_replies_parse() {
        let hs = [
            PortHandle {
                handle: 0x01,
                status: 0x031,
            },
            PortHandle {
                handle: 0x0B,
                status: 0x001,
            },
        ];
        let s = format_phsr(&hs);
        assert_eq!(s, "0201031".to_string() + "0B001");
        assert_eq!(parse_phsr(&s).unwrap(), hs);
        assert_eq!(parse_phsr("00").unwrap(), vec![]);
        assert!(parse_phsr("0201031").is_err());
        assert!(parse_phsr("01zz001").is_err());
        assert_eq!(parse_phrq("0A").unwrap(), 0x0A);
        assert!(parse_phrq("A").is_err());
    }
}
