//! The OpenIGTLink wire format, sans I/O: the 58-byte header, the header-version-2 extended
//! header and metadata, and the bodies of TRANSFORM, POINT, IMAGE, STRING and STATUS. Any other
//! type (POSITION, the `GET_`/`STT_`/`STP_`/`RTS_` queries, …) decodes as [`Content::Raw`].
//!
//! Every number on the wire is big-endian (IMAGE pixels say their own byte order). The header:
//!
//! | bytes | field |
//! |---|---|
//! | 0..2 | `u16` header version (1, or 2 with the extended header) |
//! | 2..14 | `char[12]` type name, NUL-padded |
//! | 14..34 | `char[20]` device name, NUL-padded |
//! | 34..42 | `u64` timestamp: `u32` seconds, `u32` fraction of a second in units of 2⁻³² s |
//! | 42..50 | `u64` body size |
//! | 50..58 | `u64` CRC-64/ECMA-182 of the body |
//!
//! With header version 2 the body is the extended header (`u16` its size, 12; `u16` metadata
//! header size; `u32` metadata size; `u32` message id), then the content, then the metadata
//! header (`u16` count, then per entry `u16` key size, `u16` value encoding, `u32` value
//! size) and the metadata (keys and values, in entry order).

use super::crc64::crc64;

/// Size of the fixed message header.
pub const HEADER_SIZE: usize = 58;
/// Size of the header-version-2 extended header.
pub const EXTENDED_HEADER_SIZE: usize = 12;
/// The largest body [`decode`] and [`FrameDecoder`] accept (256 MiB): a header announcing more
/// is rejected before anything is allocated for it.
pub const MAX_BODY_SIZE: u64 = 256 * 1024 * 1024;
/// Size of one POINT element.
pub const POINT_ELEMENT_SIZE: usize = 136;
/// Size of the IMAGE header that precedes the pixels.
pub const IMAGE_HEADER_SIZE: usize = 72;
/// Size of a TRANSFORM body (12 `f32`).
pub const TRANSFORM_SIZE: usize = 48;
/// IANA character set of US-ASCII (STRING encoding, metadata value encoding).
pub const ENCODING_ASCII: u16 = 3;
/// IANA character set of UTF-8.
pub const ENCODING_UTF8: u16 = 106;

/// Why bytes did not decode as an OpenIGTLink message.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DecodeError {
    /// Fewer bytes than the message needs (the rest has not arrived, or never will).
    #[error("truncated: the message needs {needed} byte(s), {have} are there")]
    Truncated {
        /// Bytes the message needs.
        needed: usize,
        /// Bytes available.
        have: usize,
    },
    /// The header version is neither 1 nor 2.
    #[error("header version {0} is not 1 or 2")]
    UnsupportedVersion(u16),
    /// The header announces a body larger than [`MAX_BODY_SIZE`].
    #[error("{type_name} from {device_name:?}: body of {size} byte(s) is larger than the {max} accepted")]
    BodyTooLarge {
        /// The message type.
        type_name: String,
        /// The device name.
        device_name: String,
        /// The announced body size.
        size: u64,
        /// The limit.
        max: u64,
    },
    /// The body's CRC-64 differs from the header's.
    #[error("{type_name} from {device_name:?}: body CRC-64 is {computed:#018x}, the header says {header:#018x}")]
    BadCrc {
        /// The message type.
        type_name: String,
        /// The device name.
        device_name: String,
        /// The CRC in the header.
        header: u64,
        /// The CRC of the body as received.
        computed: u64,
    },
    /// A text field is not UTF-8 (or not ASCII where the protocol wants ASCII).
    #[error("{field} is not valid text")]
    BadText {
        /// Which field.
        field: &'static str,
    },
    /// The extended header or metadata sizes do not fit the body.
    #[error("extended header: {0}")]
    BadExtendedHeader(String),
    /// A body's length does not fit its type.
    #[error("{type_name} body of {len} byte(s): {expected}")]
    BadBodyLength {
        /// The message type.
        type_name: &'static str,
        /// The content length found.
        len: usize,
        /// What the type needs.
        expected: String,
    },
    /// IMAGE: a header field holds a value the protocol does not define.
    #[error("IMAGE {field} is {value}, which the protocol does not define")]
    BadImageField {
        /// Which field (`"version"`, `"scalar type"`, `"endian"`, `"coordinate"`).
        field: &'static str,
        /// The value found.
        value: u16,
    },
    /// IMAGE: the sub-volume lies outside the volume.
    #[error("IMAGE sub-volume at {offset:?} of size {sub_size:?} is outside the volume {size:?}")]
    BadSubvolume {
        /// The volume size.
        size: [u16; 3],
        /// The sub-volume offset.
        offset: [u16; 3],
        /// The sub-volume size.
        sub_size: [u16; 3],
    },
    /// STRING: the encoding is not one this codec reads (US-ASCII 3 or UTF-8 106).
    #[error("STRING encoding {0} is not US-ASCII (3) or UTF-8 (106)")]
    UnsupportedEncoding(u16),
    /// A previous header did not decode, so where the next message starts is unknown: the
    /// connection must be dropped.
    #[error("the byte stream lost its framing after a bad header; reconnect")]
    Desynchronised,
}

/// Why a message could not be encoded.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum EncodeError {
    /// A text does not fit its fixed-size field.
    #[error("{field} {text:?} is {len} byte(s), longer than the {max} the field holds")]
    TooLong {
        /// Which field.
        field: &'static str,
        /// The text.
        text: String,
        /// Its length in bytes.
        len: usize,
        /// The field's size.
        max: usize,
    },
    /// A text for a NUL-padded field contains a NUL.
    #[error("{field} {text:?} contains a NUL byte")]
    ContainsNul {
        /// Which field.
        field: &'static str,
        /// The text.
        text: String,
    },
    /// A value to send is NaN or infinite.
    #[error("{what} is not finite")]
    NonFinite {
        /// Which value.
        what: &'static str,
    },
    /// The parts of a message disagree (IMAGE pixels and sizes, metadata sizes).
    #[error("{0}")]
    Inconsistent(String),
}

/// An OpenIGTLink timestamp: seconds and a fraction of a second in units of 2⁻³² s.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct Timestamp {
    /// Whole seconds.
    pub seconds: u32,
    /// Fraction of a second, in 2⁻³² s.
    pub fraction: u32,
}

impl Timestamp {
    /// The timestamp of `nanos` ns (seconds saturate at `u32::MAX`). The fraction is computed
    /// with the OpenIGTLink library's `igtl_nanosec_to_frac` (as pyigtl does), so the bytes
    /// are those the reference implementation writes.
    #[must_use]
    pub fn from_nanos(nanos: u64) -> Self {
        let seconds = u32::try_from(nanos / 1_000_000_000).unwrap_or(u32::MAX);
        // Below 10⁹: fits a u32.
        let sub = (nanos % 1_000_000_000) as u32;
        Self {
            seconds,
            fraction: nanosec_to_frac(sub),
        }
    }

    /// The time in ns (the fraction through `igtl_frac_to_nanosec`).
    #[must_use]
    pub fn to_nanos(self) -> u64 {
        u64::from(self.seconds) * 1_000_000_000 + u64::from(frac_to_nanosec(self.fraction))
    }

    fn to_u64(self) -> u64 {
        (u64::from(self.seconds) << 32) | u64::from(self.fraction)
    }

    fn from_u64(v: u64) -> Self {
        Self {
            seconds: (v >> 32) as u32,
            fraction: (v & 0xFFFF_FFFF) as u32,
        }
    }
}

/// `igtl_nanosec_to_frac` of the OpenIGTLink C library (`igtl_util.c`).
fn nanosec_to_frac(mut nanosec: u32) -> u32 {
    let mut base: u32 = 1_000_000_000;
    let mut mask: u32 = 0x8000_0000;
    let mut r = 0;
    while mask != 0 {
        base = (base + 1) >> 1;
        if nanosec >= base {
            r |= mask;
            nanosec -= base;
        }
        mask >>= 1;
    }
    r
}

/// `igtl_frac_to_nanosec` of the OpenIGTLink C library.
fn frac_to_nanosec(frac: u32) -> u32 {
    let mut base: u32 = 1_000_000_000;
    let mut mask: u32 = 0x8000_0000;
    let mut r: u32 = 0;
    while mask != 0 {
        base = (base + 1) >> 1;
        if frac & mask != 0 {
            r += base;
        }
        mask >>= 1;
    }
    r
}

/// A decoded message header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    /// Header version: 1, or 2 (extended header and metadata in the body).
    pub version: u16,
    /// The message type (`"TRANSFORM"`, …).
    pub type_name: String,
    /// The device name (in Slicer: the MRML node's name).
    pub device_name: String,
    /// When the data was generated.
    pub timestamp: Timestamp,
    /// Body size in bytes.
    pub body_size: u64,
    /// CRC-64/ECMA-182 of the body.
    pub crc: u64,
}

impl Header {
    /// Decodes the header at the start of `bytes` (which may hold more).
    ///
    /// # Errors
    /// [`DecodeError::Truncated`] under 58 bytes; a version other than 1 or 2; a type or
    /// device name that is not text; a body size over [`MAX_BODY_SIZE`].
    pub fn decode(bytes: &[u8]) -> Result<Self, DecodeError> {
        let h = bytes.get(..HEADER_SIZE).ok_or(DecodeError::Truncated {
            needed: HEADER_SIZE,
            have: bytes.len(),
        })?;
        let mut r = Reader::new(h);
        let version = r.u16()?;
        if version != 1 && version != 2 {
            return Err(DecodeError::UnsupportedVersion(version));
        }
        let type_name = fixed_text(r.take(12)?, "header type name")?;
        let device_name = fixed_text(r.take(20)?, "header device name")?;
        let timestamp = Timestamp::from_u64(r.u64()?);
        let body_size = r.u64()?;
        let crc = r.u64()?;
        if body_size > MAX_BODY_SIZE {
            return Err(DecodeError::BodyTooLarge {
                type_name,
                device_name,
                size: body_size,
                max: MAX_BODY_SIZE,
            });
        }
        Ok(Self {
            version,
            type_name,
            device_name,
            timestamp,
            body_size,
            crc,
        })
    }

    /// Header plus body size in bytes (fits `usize`: the body is at most [`MAX_BODY_SIZE`]).
    #[must_use]
    pub fn message_size(&self) -> usize {
        HEADER_SIZE + usize::try_from(self.body_size).unwrap_or(usize::MAX - HEADER_SIZE)
    }
}

/// One metadata entry of a header-version-2 message.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct MetaEntry {
    /// The key.
    pub key: String,
    /// The value's IANA character set ([`ENCODING_ASCII`], [`ENCODING_UTF8`], …).
    pub encoding: u16,
    /// The value.
    pub value: String,
}

/// What header version 2 adds: the message id and the metadata.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct Extended {
    /// The message id.
    pub message_id: u32,
    /// Metadata entries, in wire order.
    pub metadata: Vec<MetaEntry>,
}

/// One OpenIGTLink message.
#[derive(Clone, Debug, PartialEq)]
pub struct Message {
    /// The device name (at most 20 bytes).
    pub device_name: String,
    /// When the data was generated.
    pub timestamp: Timestamp,
    /// `None`: header version 1; `Some`: header version 2 with its extended header.
    pub extended: Option<Extended>,
    /// The content.
    pub content: Content,
}

/// A TRANSFORM: the 3×4 matrix `[R | t]` held row-major (`rows[r][c]`), translation in mm. On
/// the wire it goes column by column as the spec orders it: R11 R21 R31 R12 R22 R32 R13 R23 R33
/// TX TY TZ (the transformed x, y and z axes, then the origin).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Transform {
    /// Row-major `[R | t]`.
    pub rows: [[f32; 4]; 3],
}

impl Transform {
    /// The identity.
    #[must_use]
    pub fn identity() -> Self {
        Self {
            rows: [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]],
        }
    }

    /// A pure translation (mm).
    #[must_use]
    pub fn translation(t: [f32; 3]) -> Self {
        let mut m = Self::identity();
        for (row, v) in m.rows.iter_mut().zip(t) {
            row[3] = v;
        }
        m
    }

    /// The 12 values in wire order.
    #[must_use]
    pub fn to_wire_order(&self) -> [f32; 12] {
        let mut out = [0.0; 12];
        for c in 0..4 {
            for r in 0..3 {
                out[c * 3 + r] = self.rows[r][c];
            }
        }
        out
    }

    /// From the 12 values in wire order.
    #[must_use]
    pub fn from_wire_order(v: [f32; 12]) -> Self {
        let mut rows = [[0.0; 4]; 3];
        for c in 0..4 {
            for (r, row) in rows.iter_mut().enumerate() {
                row[c] = v[c * 3 + r];
            }
        }
        Self { rows }
    }

    /// Whether every value is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.rows.iter().flatten().all(|v| v.is_finite())
    }

    /// The same transform with both of its frames mirrored between LPS and RAS (x and y
    /// negated): `S · M · S` with `S = diag(-1, -1, 1)`. The flip is its own inverse.
    #[must_use]
    pub fn lps_ras_flipped(&self) -> Self {
        const S: [f32; 3] = [-1.0, -1.0, 1.0];
        let mut rows = self.rows;
        for (r, row) in rows.iter_mut().enumerate() {
            for (c, v) in row.iter_mut().enumerate() {
                let sc = if c < 3 { S[c] } else { 1.0 };
                // `+ 0.0` turns the -0.0 of a negated zero into 0.0, the bytes other
                // implementations write for a zero.
                *v = *v * S[r] * sc + 0.0;
            }
        }
        Self { rows }
    }
}

/// One POINT element (136 bytes on the wire).
#[derive(Clone, Debug, PartialEq)]
pub struct PointItem {
    /// Name (at most 64 bytes), e.g. `Target_1`.
    pub name: String,
    /// Group (at most 32 bytes), e.g. `Labeled`, `Landmark`, `Fiducial`.
    pub group: String,
    /// Colour, red, green, blue, alpha.
    pub rgba: [u8; 4],
    /// Position (mm).
    pub position: [f32; 3],
    /// Diameter (mm).
    pub diameter: f32,
    /// Device name of the IMAGE the point belongs to (at most 20 bytes), or empty.
    pub owner: String,
}

/// IMAGE scalar types.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ScalarType {
    /// `i8` (2).
    I8,
    /// `u8` (3).
    U8,
    /// `i16` (4).
    I16,
    /// `u16` (5).
    U16,
    /// `i32` (6).
    I32,
    /// `u32` (7).
    U32,
    /// `f32` (10).
    F32,
    /// `f64` (11).
    F64,
}

impl ScalarType {
    /// The wire code.
    #[must_use]
    pub fn code(self) -> u8 {
        match self {
            ScalarType::I8 => 2,
            ScalarType::U8 => 3,
            ScalarType::I16 => 4,
            ScalarType::U16 => 5,
            ScalarType::I32 => 6,
            ScalarType::U32 => 7,
            ScalarType::F32 => 10,
            ScalarType::F64 => 11,
        }
    }

    /// The type of a wire code, if the protocol defines it.
    #[must_use]
    pub fn from_code(code: u8) -> Option<Self> {
        Some(match code {
            2 => ScalarType::I8,
            3 => ScalarType::U8,
            4 => ScalarType::I16,
            5 => ScalarType::U16,
            6 => ScalarType::I32,
            7 => ScalarType::U32,
            10 => ScalarType::F32,
            11 => ScalarType::F64,
            _ => return None,
        })
    }

    /// Bytes per scalar.
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            ScalarType::I8 | ScalarType::U8 => 1,
            ScalarType::I16 | ScalarType::U16 => 2,
            ScalarType::I32 | ScalarType::U32 | ScalarType::F32 => 4,
            ScalarType::F64 => 8,
        }
    }
}

/// Byte order of IMAGE pixels.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Endian {
    /// Big-endian (1).
    Big,
    /// Little-endian (2).
    Little,
}

/// The world frame an IMAGE's matrix is expressed in.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Coordinates {
    /// Right-anterior-superior (1): Slicer's world.
    Ras,
    /// Left-posterior-superior (2): DICOM patient coordinates.
    Lps,
}

/// An IMAGE body (image header version 1, then the pixels of the sub-volume).
#[derive(Clone, Debug, PartialEq)]
pub struct ImageBody {
    /// Components per pixel (1 scalar, more for vectors, interleaved).
    pub components: u8,
    /// Scalar type.
    pub scalar: ScalarType,
    /// Pixel byte order.
    pub endian: Endian,
    /// The frame of `matrix`.
    pub coordinates: Coordinates,
    /// Volume size `(i, j, k)`: columns, rows, slices.
    pub size: [u16; 3],
    /// `tx ty tz sx sy sz nx ny nz px py pz`: the i, j and k axes scaled by the spacing (mm),
    /// then the position of the volume's centre (mm).
    pub matrix: [f32; 12],
    /// Sub-volume start index.
    pub sub_offset: [u16; 3],
    /// Sub-volume size (the pixels sent).
    pub sub_size: [u16; 3],
    /// Pixel bytes of the sub-volume, i fastest, in `endian` order.
    pub pixels: Vec<u8>,
}

impl ImageBody {
    /// Pixel bytes the header announces.
    #[must_use]
    pub fn expected_pixel_bytes(&self) -> u64 {
        self.sub_size.iter().map(|&s| u64::from(s)).product::<u64>()
            * u64::from(self.components)
            * self.scalar.size() as u64
    }

    fn subvolume_fits(&self) -> bool {
        (0..3).all(|a| u32::from(self.sub_offset[a]) + u32::from(self.sub_size[a]) <= u32::from(self.size[a]))
    }
}

/// A STRING body.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StringBody {
    /// IANA character set ([`ENCODING_ASCII`] or [`ENCODING_UTF8`]).
    pub encoding: u16,
    /// The text.
    pub text: String,
}

/// A STATUS body.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StatusBody {
    /// Status code (1 OK, 0 invalid, 2 unknown error, … per the spec).
    pub code: u16,
    /// Device-specific sub-code.
    pub subcode: i64,
    /// Error name (at most 20 bytes).
    pub error_name: String,
    /// Status message.
    pub message: String,
}

/// A message's content.
#[derive(Clone, Debug, PartialEq)]
pub enum Content {
    /// TRANSFORM.
    Transform(Transform),
    /// POINT: any number of elements.
    Point(Vec<PointItem>),
    /// IMAGE.
    Image(ImageBody),
    /// STRING.
    String(StringBody),
    /// STATUS.
    Status(StatusBody),
    /// A type this codec does not interpret, with its content bytes.
    Raw {
        /// The type name.
        type_name: String,
        /// The content (without extended header and metadata).
        content: Vec<u8>,
    },
}

impl Content {
    /// The type name on the wire.
    #[must_use]
    pub fn type_name(&self) -> &str {
        match self {
            Content::Transform(_) => "TRANSFORM",
            Content::Point(_) => "POINT",
            Content::Image(_) => "IMAGE",
            Content::String(_) => "STRING",
            Content::Status(_) => "STATUS",
            Content::Raw { type_name, .. } => type_name,
        }
    }

    /// Decodes the content of a message of type `type_name` (the body without extended header
    /// and metadata). Unknown types come back as [`Content::Raw`].
    ///
    /// # Errors
    /// A length that does not fit the type, a field value the protocol does not define, text
    /// that is not text.
    pub fn decode(type_name: &str, content: &[u8]) -> Result<Self, DecodeError> {
        match type_name {
            "TRANSFORM" => decode_transform(content).map(Content::Transform),
            "POINT" => decode_points(content).map(Content::Point),
            "IMAGE" => decode_image(content).map(Content::Image),
            "STRING" => decode_string(content).map(Content::String),
            "STATUS" => decode_status(content).map(Content::Status),
            other => Ok(Content::Raw {
                type_name: other.to_owned(),
                content: content.to_vec(),
            }),
        }
    }

    /// Appends the content's bytes to `out`.
    ///
    /// # Errors
    /// A text too long for its field, IMAGE pixels that disagree with its sizes.
    pub fn encode_into(&self, out: &mut Vec<u8>) -> Result<(), EncodeError> {
        match self {
            Content::Transform(t) => {
                for v in t.to_wire_order() {
                    out.extend_from_slice(&v.to_be_bytes());
                }
            }
            Content::Point(items) => {
                for p in items {
                    put_fixed(out, &p.name, 64, "POINT name")?;
                    put_fixed(out, &p.group, 32, "POINT group")?;
                    out.extend_from_slice(&p.rgba);
                    for v in p.position {
                        out.extend_from_slice(&v.to_be_bytes());
                    }
                    out.extend_from_slice(&p.diameter.to_be_bytes());
                    put_fixed(out, &p.owner, 20, "POINT owner")?;
                }
            }
            Content::Image(im) => {
                if im.expected_pixel_bytes() != im.pixels.len() as u64 {
                    return Err(EncodeError::Inconsistent(format!(
                        "IMAGE: {} pixel byte(s) for a sub-volume of {:?} × {} component(s) of {} byte(s)",
                        im.pixels.len(),
                        im.sub_size,
                        im.components,
                        im.scalar.size()
                    )));
                }
                if !im.subvolume_fits() {
                    return Err(EncodeError::Inconsistent(format!(
                        "IMAGE: sub-volume at {:?} of size {:?} is outside the volume {:?}",
                        im.sub_offset, im.sub_size, im.size
                    )));
                }
                out.extend_from_slice(&1u16.to_be_bytes());
                out.push(im.components);
                out.push(im.scalar.code());
                out.push(match im.endian {
                    Endian::Big => 1,
                    Endian::Little => 2,
                });
                out.push(match im.coordinates {
                    Coordinates::Ras => 1,
                    Coordinates::Lps => 2,
                });
                for s in im.size {
                    out.extend_from_slice(&s.to_be_bytes());
                }
                for v in im.matrix {
                    out.extend_from_slice(&v.to_be_bytes());
                }
                for s in im.sub_offset.iter().chain(&im.sub_size) {
                    out.extend_from_slice(&s.to_be_bytes());
                }
                out.extend_from_slice(&im.pixels);
            }
            Content::String(s) => {
                let len = u16::try_from(s.text.len()).map_err(|_| EncodeError::TooLong {
                    field: "STRING text",
                    text: s.text.chars().take(32).collect(),
                    len: s.text.len(),
                    max: usize::from(u16::MAX),
                })?;
                out.extend_from_slice(&s.encoding.to_be_bytes());
                out.extend_from_slice(&len.to_be_bytes());
                out.extend_from_slice(s.text.as_bytes());
            }
            Content::Status(s) => {
                out.extend_from_slice(&s.code.to_be_bytes());
                out.extend_from_slice(&s.subcode.to_be_bytes());
                put_fixed(out, &s.error_name, 20, "STATUS error name")?;
                if s.message.contains('\0') {
                    return Err(EncodeError::ContainsNul {
                        field: "STATUS message",
                        text: s.message.clone(),
                    });
                }
                out.extend_from_slice(s.message.as_bytes());
                out.push(0);
            }
            Content::Raw { content, .. } => out.extend_from_slice(content),
        }
        Ok(())
    }
}

/// Encodes a message: header, then body (with the extended header and metadata for header
/// version 2).
///
/// # Errors
/// A name or text too long for its field, content whose parts disagree.
pub fn encode(msg: &Message) -> Result<Vec<u8>, EncodeError> {
    let mut content = Vec::new();
    msg.content.encode_into(&mut content)?;
    let (version, body) = match &msg.extended {
        None => (1u16, content),
        Some(ext) => {
            let (meta_header, meta_body) = encode_metadata(&ext.metadata)?;
            let meta_header_size = u16::try_from(meta_header.len()).map_err(|_| {
                EncodeError::Inconsistent(format!("{} metadata entries are too many", ext.metadata.len()))
            })?;
            let meta_size = u32::try_from(meta_body.len()).map_err(|_| {
                EncodeError::Inconsistent(format!("{} byte(s) of metadata are too many", meta_body.len()))
            })?;
            let mut body =
                Vec::with_capacity(EXTENDED_HEADER_SIZE + content.len() + meta_header.len() + meta_body.len());
            body.extend_from_slice(&(EXTENDED_HEADER_SIZE as u16).to_be_bytes());
            body.extend_from_slice(&meta_header_size.to_be_bytes());
            body.extend_from_slice(&meta_size.to_be_bytes());
            body.extend_from_slice(&ext.message_id.to_be_bytes());
            body.extend_from_slice(&content);
            body.extend_from_slice(&meta_header);
            body.extend_from_slice(&meta_body);
            (2u16, body)
        }
    };
    let mut out = Vec::with_capacity(HEADER_SIZE + body.len());
    out.extend_from_slice(&version.to_be_bytes());
    put_fixed(&mut out, msg.content.type_name(), 12, "type name")?;
    put_fixed(&mut out, &msg.device_name, 20, "device name")?;
    out.extend_from_slice(&msg.timestamp.to_u64().to_be_bytes());
    out.extend_from_slice(&(body.len() as u64).to_be_bytes());
    out.extend_from_slice(&crc64(&body).to_be_bytes());
    out.extend_from_slice(&body);
    Ok(out)
}

fn encode_metadata(entries: &[MetaEntry]) -> Result<(Vec<u8>, Vec<u8>), EncodeError> {
    let count = u16::try_from(entries.len())
        .map_err(|_| EncodeError::Inconsistent(format!("{} metadata entries are too many", entries.len())))?;
    let mut header = count.to_be_bytes().to_vec();
    let mut body = Vec::new();
    for e in entries {
        let key_size = u16::try_from(e.key.len()).map_err(|_| EncodeError::TooLong {
            field: "metadata key",
            text: e.key.chars().take(32).collect(),
            len: e.key.len(),
            max: usize::from(u16::MAX),
        })?;
        let value_size = u32::try_from(e.value.len()).map_err(|_| EncodeError::TooLong {
            field: "metadata value",
            text: e.value.chars().take(32).collect(),
            len: e.value.len(),
            max: u32::MAX as usize,
        })?;
        header.extend_from_slice(&key_size.to_be_bytes());
        header.extend_from_slice(&e.encoding.to_be_bytes());
        header.extend_from_slice(&value_size.to_be_bytes());
        body.extend_from_slice(e.key.as_bytes());
        body.extend_from_slice(e.value.as_bytes());
    }
    Ok((header, body))
}

/// Decodes one message at the start of `bytes`; returns it and the bytes it took.
///
/// # Errors
/// [`DecodeError::Truncated`] if the whole message is not there yet; otherwise what
/// [`Header::decode`] and [`decode_body`] report.
pub fn decode(bytes: &[u8]) -> Result<(Message, usize), DecodeError> {
    let header = Header::decode(bytes)?;
    let total = header.message_size();
    let body = bytes.get(HEADER_SIZE..total).ok_or(DecodeError::Truncated {
        needed: total,
        have: bytes.len(),
    })?;
    Ok((decode_body(&header, body)?, total))
}

/// Decodes a body under its (already decoded) header: checks the CRC, splits off the extended
/// header and metadata (header version 2) and decodes the content.
///
/// # Errors
/// A body whose size differs from the header's, a bad CRC, extended-header sizes that do not
/// fit, metadata or content that does not decode.
pub fn decode_body(header: &Header, body: &[u8]) -> Result<Message, DecodeError> {
    if body.len() as u64 != header.body_size {
        return Err(DecodeError::Truncated {
            needed: header.message_size(),
            have: HEADER_SIZE + body.len(),
        });
    }
    let computed = crc64(body);
    if computed != header.crc {
        return Err(DecodeError::BadCrc {
            type_name: header.type_name.clone(),
            device_name: header.device_name.clone(),
            header: header.crc,
            computed,
        });
    }
    let (content, extended) = if header.version == 2 {
        let (content, ext) = split_extended(body)?;
        (content, Some(ext))
    } else {
        (body, None)
    };
    Ok(Message {
        device_name: header.device_name.clone(),
        timestamp: header.timestamp,
        extended,
        content: Content::decode(&header.type_name, content)?,
    })
}

fn split_extended(body: &[u8]) -> Result<(&[u8], Extended), DecodeError> {
    let mut r = Reader::new(body);
    let bad = |what: String| DecodeError::BadExtendedHeader(what);
    if body.len() < EXTENDED_HEADER_SIZE {
        return Err(bad(format!(
            "the body of {} byte(s) is shorter than the {EXTENDED_HEADER_SIZE}-byte extended header",
            body.len()
        )));
    }
    let ext_size = usize::from(r.u16()?);
    let meta_header_size = usize::from(r.u16()?);
    let meta_size = r.u32()? as usize;
    let message_id = r.u32()?;
    if ext_size < EXTENDED_HEADER_SIZE || ext_size > body.len() {
        return Err(bad(format!(
            "its size {ext_size} is not between {EXTENDED_HEADER_SIZE} and the body's {}",
            body.len()
        )));
    }
    let meta_total = meta_header_size
        .checked_add(meta_size)
        .filter(|&m| m <= body.len() - ext_size)
        .ok_or_else(|| {
            bad(format!(
                "metadata header {meta_header_size} + metadata {meta_size} byte(s) do not fit the {} byte(s) after it",
                body.len() - ext_size
            ))
        })?;
    let content_end = body.len() - meta_total;
    let content = &body[ext_size..content_end];
    let metadata = decode_metadata(
        &body[content_end..content_end + meta_header_size],
        &body[content_end + meta_header_size..],
    )?;
    Ok((content, Extended { message_id, metadata }))
}

fn decode_metadata(header: &[u8], body: &[u8]) -> Result<Vec<MetaEntry>, DecodeError> {
    if header.is_empty() {
        return Ok(Vec::new());
    }
    let bad = |what: String| DecodeError::BadExtendedHeader(what);
    let mut h = Reader::new(header);
    let count = usize::from(h.u16()?);
    if header.len() != 2 + 8 * count {
        return Err(bad(format!(
            "metadata header of {} byte(s) does not hold {count} entries ({} byte(s))",
            header.len(),
            2 + 8 * count
        )));
    }
    let mut b = Reader::new(body);
    let mut entries = Vec::with_capacity(count);
    for _ in 0..count {
        let key_size = usize::from(h.u16()?);
        let encoding = h.u16()?;
        let value_size = h.u32()? as usize;
        let key = b
            .take(key_size)
            .map_err(|_| bad(format!("metadata key of {key_size} byte(s) runs past the metadata")))?;
        let value = b
            .take(value_size)
            .map_err(|_| bad(format!("metadata value of {value_size} byte(s) runs past the metadata")))?;
        entries.push(MetaEntry {
            key: utf8(key, "metadata key")?,
            encoding,
            value: utf8(value, "metadata value")?,
        });
    }
    if b.remaining() != 0 {
        return Err(bad(format!(
            "{} byte(s) of metadata follow the last entry",
            b.remaining()
        )));
    }
    Ok(entries)
}

fn decode_transform(content: &[u8]) -> Result<Transform, DecodeError> {
    if content.len() != TRANSFORM_SIZE {
        return Err(DecodeError::BadBodyLength {
            type_name: "TRANSFORM",
            len: content.len(),
            expected: format!("{TRANSFORM_SIZE} bytes"),
        });
    }
    let mut r = Reader::new(content);
    let mut v = [0.0f32; 12];
    for x in &mut v {
        *x = r.f32()?;
    }
    Ok(Transform::from_wire_order(v))
}

fn decode_points(content: &[u8]) -> Result<Vec<PointItem>, DecodeError> {
    if !content.len().is_multiple_of(POINT_ELEMENT_SIZE) {
        return Err(DecodeError::BadBodyLength {
            type_name: "POINT",
            len: content.len(),
            expected: format!("a multiple of {POINT_ELEMENT_SIZE} bytes"),
        });
    }
    content
        .chunks_exact(POINT_ELEMENT_SIZE)
        .map(|c| {
            let mut r = Reader::new(c);
            let name = fixed_text(r.take(64)?, "POINT name")?;
            let group = fixed_text(r.take(32)?, "POINT group")?;
            let mut rgba = [0u8; 4];
            rgba.copy_from_slice(r.take(4)?);
            let position = [r.f32()?, r.f32()?, r.f32()?];
            let diameter = r.f32()?;
            let owner = fixed_text(r.take(20)?, "POINT owner")?;
            Ok(PointItem {
                name,
                group,
                rgba,
                position,
                diameter,
                owner,
            })
        })
        .collect()
}

fn decode_image(content: &[u8]) -> Result<ImageBody, DecodeError> {
    if content.len() < IMAGE_HEADER_SIZE {
        return Err(DecodeError::BadBodyLength {
            type_name: "IMAGE",
            len: content.len(),
            expected: format!("at least the {IMAGE_HEADER_SIZE}-byte image header"),
        });
    }
    let mut r = Reader::new(content);
    let version = r.u16()?;
    if version != 1 {
        return Err(DecodeError::BadImageField {
            field: "version",
            value: version,
        });
    }
    let components = r.u8()?;
    let scalar_code = r.u8()?;
    let scalar = ScalarType::from_code(scalar_code).ok_or(DecodeError::BadImageField {
        field: "scalar type",
        value: u16::from(scalar_code),
    })?;
    let endian = match r.u8()? {
        1 => Endian::Big,
        2 => Endian::Little,
        other => {
            return Err(DecodeError::BadImageField {
                field: "endian",
                value: u16::from(other),
            });
        }
    };
    let coordinates = match r.u8()? {
        1 => Coordinates::Ras,
        2 => Coordinates::Lps,
        other => {
            return Err(DecodeError::BadImageField {
                field: "coordinate",
                value: u16::from(other),
            });
        }
    };
    let size = [r.u16()?, r.u16()?, r.u16()?];
    let mut matrix = [0.0f32; 12];
    for m in &mut matrix {
        *m = r.f32()?;
    }
    let sub_offset = [r.u16()?, r.u16()?, r.u16()?];
    let sub_size = [r.u16()?, r.u16()?, r.u16()?];
    let image = ImageBody {
        components,
        scalar,
        endian,
        coordinates,
        size,
        matrix,
        sub_offset,
        sub_size,
        pixels: Vec::new(),
    };
    if !image.subvolume_fits() {
        return Err(DecodeError::BadSubvolume {
            size,
            offset: sub_offset,
            sub_size,
        });
    }
    let pixels = r.rest();
    if image.expected_pixel_bytes() != pixels.len() as u64 {
        return Err(DecodeError::BadBodyLength {
            type_name: "IMAGE",
            len: content.len(),
            expected: format!(
                "the {IMAGE_HEADER_SIZE}-byte header + {} pixel byte(s) ({sub_size:?} × {components} × {} bytes)",
                image.expected_pixel_bytes(),
                scalar.size()
            ),
        });
    }
    Ok(ImageBody {
        pixels: pixels.to_vec(),
        ..image
    })
}

fn decode_string(content: &[u8]) -> Result<StringBody, DecodeError> {
    let mut r = Reader::new(content);
    let too_short = || DecodeError::BadBodyLength {
        type_name: "STRING",
        len: content.len(),
        expected: "at least 4 bytes (encoding, length)".to_owned(),
    };
    let encoding = r.u16().map_err(|_| too_short())?;
    let len = usize::from(r.u16().map_err(|_| too_short())?);
    if r.remaining() != len {
        return Err(DecodeError::BadBodyLength {
            type_name: "STRING",
            len: content.len(),
            expected: format!("4 + the {len} byte(s) its length field says"),
        });
    }
    let text = match encoding {
        ENCODING_ASCII => {
            let bytes = r.rest();
            if !bytes.is_ascii() {
                return Err(DecodeError::BadText { field: "STRING text" });
            }
            utf8(bytes, "STRING text")?
        }
        ENCODING_UTF8 => utf8(r.rest(), "STRING text")?,
        other => return Err(DecodeError::UnsupportedEncoding(other)),
    };
    Ok(StringBody { encoding, text })
}

fn decode_status(content: &[u8]) -> Result<StatusBody, DecodeError> {
    const FIXED: usize = 2 + 8 + 20;
    if content.len() < FIXED {
        return Err(DecodeError::BadBodyLength {
            type_name: "STATUS",
            len: content.len(),
            expected: format!("at least {FIXED} bytes (code, sub-code, error name)"),
        });
    }
    let mut r = Reader::new(content);
    let code = r.u16()?;
    let subcode = r.i64()?;
    let error_name = fixed_text(r.take(20)?, "STATUS error name")?;
    let message = fixed_text(r.rest(), "STATUS message")?;
    Ok(StatusBody {
        code,
        subcode,
        error_name,
        message,
    })
}

/// Text of a NUL-padded field: the bytes up to the first NUL, as UTF-8.
fn fixed_text(bytes: &[u8], field: &'static str) -> Result<String, DecodeError> {
    let end = bytes.iter().position(|&b| b == 0).unwrap_or(bytes.len());
    utf8(&bytes[..end], field)
}

fn utf8(bytes: &[u8], field: &'static str) -> Result<String, DecodeError> {
    String::from_utf8(bytes.to_vec()).map_err(|_| DecodeError::BadText { field })
}

fn put_fixed(out: &mut Vec<u8>, text: &str, size: usize, field: &'static str) -> Result<(), EncodeError> {
    if text.len() > size {
        return Err(EncodeError::TooLong {
            field,
            text: text.to_owned(),
            len: text.len(),
            max: size,
        });
    }
    if text.contains('\0') {
        return Err(EncodeError::ContainsNul {
            field,
            text: text.to_owned(),
        });
    }
    out.extend_from_slice(text.as_bytes());
    out.resize(out.len() + size - text.len(), 0);
    Ok(())
}

/// A big-endian reader over a slice that reports running out as [`DecodeError::Truncated`].
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn new(bytes: &'a [u8]) -> Self {
        Self { bytes, at: 0 }
    }

    fn remaining(&self) -> usize {
        self.bytes.len() - self.at
    }

    fn take(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self
            .at
            .checked_add(n)
            .filter(|&e| e <= self.bytes.len())
            .ok_or(DecodeError::Truncated {
                needed: self.at.saturating_add(n),
                have: self.bytes.len(),
            })?;
        let s = &self.bytes[self.at..end];
        self.at = end;
        Ok(s)
    }

    fn rest(&mut self) -> &'a [u8] {
        let s = &self.bytes[self.at..];
        self.at = self.bytes.len();
        s
    }

    fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N)?);
        Ok(a)
    }

    fn u8(&mut self) -> Result<u8, DecodeError> {
        Ok(self.array::<1>()?[0])
    }

    fn u16(&mut self) -> Result<u16, DecodeError> {
        self.array().map(u16::from_be_bytes)
    }

    fn u32(&mut self) -> Result<u32, DecodeError> {
        self.array().map(u32::from_be_bytes)
    }

    fn u64(&mut self) -> Result<u64, DecodeError> {
        self.array().map(u64::from_be_bytes)
    }

    fn i64(&mut self) -> Result<i64, DecodeError> {
        self.array().map(i64::from_be_bytes)
    }

    fn f32(&mut self) -> Result<f32, DecodeError> {
        self.array().map(f32::from_be_bytes)
    }
}

/// A streaming decoder: push bytes as they arrive, take whole messages out.
///
/// A message whose body does not decode (bad CRC, bad content) is reported and skipped, and
/// the next message decodes normally (the header said where it ends). A header that does not
/// decode loses the framing: the decoder then drops what it holds and reports
/// [`DecodeError::Desynchronised`] until it is replaced (a new connection).
#[derive(Debug, Default)]
pub struct FrameDecoder {
    buf: Vec<u8>,
    desynchronised: bool,
}

impl FrameDecoder {
    /// An empty decoder.
    #[must_use]
    pub fn new() -> Self {
        Self::default()
    }

    /// Appends received bytes.
    pub fn push(&mut self, bytes: &[u8]) {
        if !self.desynchronised {
            self.buf.extend_from_slice(bytes);
        }
    }

    /// Bytes held that do not yet make a whole message.
    #[must_use]
    pub fn buffered(&self) -> usize {
        self.buf.len()
    }

    /// Whether a bad header has made the stream unreadable.
    #[must_use]
    pub fn is_desynchronised(&self) -> bool {
        self.desynchronised
    }

    /// The next whole message, `None` if it has not all arrived.
    pub fn next_message(&mut self) -> Option<Result<Message, DecodeError>> {
        if self.desynchronised {
            return Some(Err(DecodeError::Desynchronised));
        }
        if self.buf.len() < HEADER_SIZE {
            return None;
        }
        let header = match Header::decode(&self.buf) {
            Ok(h) => h,
            Err(e) => {
                self.desynchronised = true;
                self.buf = Vec::new();
                return Some(Err(e));
            }
        };
        let total = header.message_size();
        if self.buf.len() < total {
            return None;
        }
        let result = decode_body(&header, &self.buf[HEADER_SIZE..total]);
        self.buf.drain(..total);
        Some(result)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// The golden TRANSFORM of notes/drivers.md §4.1 (verified there with pyigtl 0.3.4):
    /// `robot_ee_target`, t = 1.5 s, identity rotation, translation (10, −20.5, 300.25), written
    /// out byte by byte here, independently of the encoder.
    pub(crate) fn golden_transform_bytes() -> Vec<u8> {
        let mut b = Vec::new();
        b.extend_from_slice(&[0x00, 0x01]);
        b.extend_from_slice(b"TRANSFORM\0\0\0");
        b.extend_from_slice(b"robot_ee_target\0\0\0\0\0");
        b.extend_from_slice(&[0x00, 0x00, 0x00, 0x01, 0x80, 0x00, 0x00, 0x00]);
        b.extend_from_slice(&[0, 0, 0, 0, 0, 0, 0, 0x30]);
        b.extend_from_slice(&[0x97, 0xC8, 0x4A, 0x31, 0x09, 0x84, 0x24, 0x3C]);
        for word in [
            0x3F80_0000u32,
            0,
            0,
            0,
            0x3F80_0000,
            0,
            0,
            0,
            0x3F80_0000,
            0x4120_0000,
            0xC1A4_0000,
            0x4396_2000,
        ] {
            b.extend_from_slice(&word.to_be_bytes());
        }
        b
    }

    fn golden_transform() -> Message {
        Message {
            device_name: "robot_ee_target".to_owned(),
            timestamp: Timestamp::from_nanos(1_500_000_000),
            extended: None,
            content: Content::Transform(Transform::translation([10.0, -20.5, 300.25])),
        }
    }

    #[test]
    fn golden_transform_is_106_bytes_with_the_verified_crc() {
        let bytes = encode(&golden_transform()).unwrap();
        assert_eq!(bytes.len(), 106);
        assert_eq!(
            u64::from_be_bytes(bytes[50..58].try_into().unwrap()),
            0x97C8_4A31_0984_243C
        );
        assert_eq!(bytes, golden_transform_bytes());
        let (msg, used) = decode(&bytes).unwrap();
        assert_eq!(used, 106);
        assert_eq!(msg, golden_transform());
        assert_eq!(msg.timestamp.to_nanos(), 1_500_000_000);
    }

    #[test]
    fn timestamps_follow_the_reference_fraction() {
        assert_eq!(Timestamp::from_nanos(1_500_000_000).fraction, 0x8000_0000);
        assert_eq!(
            Timestamp::from_nanos(2_250_000_000),
            Timestamp {
                seconds: 2,
                fraction: 0x4000_0000
            }
        );
        for ns in [0u64, 1, 999, 123_456_789, 999_999_999, 7_000_000_001] {
            let back = Timestamp::from_nanos(ns).to_nanos();
            assert!(back.abs_diff(ns) <= 1, "{ns} -> {back}");
        }
    }

    #[test]
    fn transform_wire_order_is_column_by_column() {
        let t = Transform {
            rows: [[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0], [9.0, 10.0, 11.0, 12.0]],
        };
        assert_eq!(
            t.to_wire_order(),
            [1.0, 5.0, 9.0, 2.0, 6.0, 10.0, 3.0, 7.0, 11.0, 4.0, 8.0, 12.0]
        );
        assert_eq!(Transform::from_wire_order(t.to_wire_order()), t);
        let f = t.lps_ras_flipped();
        assert_eq!(f.rows[0], [1.0, 2.0, -3.0, -4.0]);
        assert_eq!(f.rows[2], [-9.0, -10.0, 11.0, 12.0]);
        assert_eq!(f.lps_ras_flipped(), t);
    }

    fn sample_messages() -> Vec<Message> {
        let points = vec![
            PointItem {
                name: "Entry_1".to_owned(),
                group: "plan".to_owned(),
                rgba: [0, 255, 0, 255],
                position: [1.0, -2.0, 3.5],
                diameter: 2.0,
                owner: String::new(),
            },
            PointItem {
                name: "Target_1".to_owned(),
                group: "plan".to_owned(),
                rgba: [255, 0, 0, 255],
                position: [4.0, 5.0, -6.25],
                diameter: 1.5,
                owner: "xray".to_owned(),
            },
        ];
        let image = ImageBody {
            components: 1,
            scalar: ScalarType::U16,
            endian: Endian::Little,
            coordinates: Coordinates::Lps,
            size: [3, 2, 1],
            matrix: [0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 0.0, 0.0, 1.0, 10.0, 20.0, 30.0],
            sub_offset: [0, 0, 0],
            sub_size: [3, 2, 1],
            pixels: (0..12).collect(),
        };
        vec![
            golden_transform(),
            Message {
                device_name: "plan".to_owned(),
                timestamp: Timestamp::from_nanos(42),
                extended: None,
                content: Content::Point(points),
            },
            Message {
                device_name: "xray".to_owned(),
                timestamp: Timestamp::from_nanos(3),
                extended: Some(Extended {
                    message_id: 7,
                    metadata: vec![MetaEntry {
                        key: "view".to_owned(),
                        encoding: ENCODING_ASCII,
                        value: "AP".to_owned(),
                    }],
                }),
                content: Content::Image(image),
            },
            Message {
                device_name: "cmd".to_owned(),
                timestamp: Timestamp::default(),
                extended: Some(Extended::default()),
                content: Content::String(StringBody {
                    encoding: ENCODING_UTF8,
                    text: "pause — now".to_owned(),
                }),
            },
            Message {
                device_name: "robot".to_owned(),
                timestamp: Timestamp::default(),
                extended: None,
                content: Content::Status(StatusBody {
                    code: 1,
                    subcode: -3,
                    error_name: "OK".to_owned(),
                    message: "ready".to_owned(),
                }),
            },
            Message {
                device_name: "Slicer".to_owned(),
                timestamp: Timestamp::default(),
                extended: None,
                content: Content::Raw {
                    type_name: "GET_CAPABIL".to_owned(),
                    content: Vec::new(),
                },
            },
        ]
    }

    #[test]
    fn every_type_round_trips_in_both_header_versions() {
        for msg in sample_messages() {
            let bytes = encode(&msg).unwrap();
            let (back, used) = decode(&bytes).unwrap();
            assert_eq!(used, bytes.len());
            assert_eq!(back, msg);
        }
    }

    #[test]
    fn malformed_messages_give_typed_errors() {
        let good = golden_transform_bytes();
        assert_eq!(
            decode(&good[..57]).unwrap_err(),
            DecodeError::Truncated { needed: 58, have: 57 }
        );
        assert_eq!(
            decode(&good[..100]).unwrap_err(),
            DecodeError::Truncated { needed: 106, have: 100 }
        );
        let mut bad = good.clone();
        bad[70] ^= 1;
        let err = decode(&bad).unwrap_err();
        assert!(
            matches!(
                err,
                DecodeError::BadCrc {
                    header: 0x97C8_4A31_0984_243C,
                    ..
                }
            ),
            "{err}"
        );
        assert!(err.to_string().contains("TRANSFORM from \"robot_ee_target\""), "{err}");
        let mut v3 = good.clone();
        v3[1] = 3;
        assert_eq!(decode(&v3).unwrap_err(), DecodeError::UnsupportedVersion(3));
        let mut huge = good.clone();
        huge[42..50].copy_from_slice(&u64::MAX.to_be_bytes());
        assert!(matches!(decode(&huge).unwrap_err(), DecodeError::BodyTooLarge { .. }));
        let mut name = good;
        name[14] = 0xFF;
        assert_eq!(
            decode(&name).unwrap_err(),
            DecodeError::BadText {
                field: "header device name"
            }
        );
        assert!(matches!(
            Content::decode("TRANSFORM", &[0; 47]),
            Err(DecodeError::BadBodyLength { len: 47, .. })
        ));
        assert!(matches!(
            Content::decode("POINT", &[0; 137]),
            Err(DecodeError::BadBodyLength { .. })
        ));
        assert!(matches!(
            Content::decode("STRING", &[0, 3, 0, 5, b'a']),
            Err(DecodeError::BadBodyLength { .. })
        ));
        assert_eq!(
            Content::decode("STRING", &[0, 4, 0, 1, b'a']),
            Err(DecodeError::UnsupportedEncoding(4))
        );
        let mut image = Vec::new();
        sample_messages()[2].content.encode_into(&mut image).unwrap();
        let mut wrong_scalar = image.clone();
        wrong_scalar[3] = 9;
        assert_eq!(
            Content::decode("IMAGE", &wrong_scalar),
            Err(DecodeError::BadImageField {
                field: "scalar type",
                value: 9
            })
        );
        assert!(matches!(
            Content::decode("IMAGE", &image[..image.len() - 1]),
            Err(DecodeError::BadBodyLength { .. })
        ));
        let mut outside = image;
        outside[60..62].copy_from_slice(&2u16.to_be_bytes());
        assert!(matches!(
            Content::decode("IMAGE", &outside),
            Err(DecodeError::BadSubvolume { .. })
        ));
    }

    #[test]
    fn names_that_do_not_fit_are_refused_when_encoding() {
        let mut msg = golden_transform();
        msg.device_name = "a_device_name_of_21_b".to_owned();
        assert!(matches!(
            encode(&msg),
            Err(EncodeError::TooLong {
                field: "device name",
                len: 21,
                max: 20,
                ..
            })
        ));
    }

    #[test]
    fn the_frame_decoder_skips_a_bad_body_and_stops_at_a_bad_header() {
        let good = golden_transform_bytes();
        let mut bad = good.clone();
        bad[60] ^= 0x40;
        let mut d = FrameDecoder::new();
        let mut stream = bad;
        stream.extend_from_slice(&good);
        for chunk in stream.chunks(7) {
            d.push(chunk);
        }
        assert!(matches!(d.next_message(), Some(Err(DecodeError::BadCrc { .. }))));
        assert_eq!(d.next_message().unwrap().unwrap(), golden_transform());
        assert!(d.next_message().is_none());
        d.push(&good[..30]);
        assert!(d.next_message().is_none());
        assert_eq!(d.buffered(), 30);
        let mut d = FrameDecoder::new();
        let mut garbage = vec![0xEEu8; 58];
        garbage[..2].copy_from_slice(&[0, 1]);
        d.push(&garbage);
        assert_eq!(
            d.next_message(),
            Some(Err(DecodeError::BadText {
                field: "header type name"
            }))
        );
        d.push(&good);
        assert_eq!(d.next_message(), Some(Err(DecodeError::Desynchronised)));
        assert!(d.is_desynchronised());
        assert_eq!(d.buffered(), 0);
    }
}
