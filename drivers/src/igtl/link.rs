//! The link to 3D Slicer: an OpenIGTLink server that Slicer's OpenIGTLinkIF connector
//! (`vtkMRMLIGTLConnectorNode`, client mode) connects to.
//!
//! [`SlicerLink`] is the session over one connection, generic over its byte transport: it
//! sends the live needle pose (TRANSFORM [`NEEDLE_DEVICE`]), the plan (POINT [`PLAN_DEVICE`]:
//! `Entry_N` and `Target_N` per planned line, the planner's markup names) and the latest X-ray
//! (IMAGE [`XRAY_DEVICE`]), and receives TRANSFORM and STRING messages from Slicer.
//! [`SlicerServer`] listens on TCP (port [`DEFAULT_PORT`], 18944, by default; 0 in tests) and
//! turns each accepted connection into a `SlicerLink<TcpStream>`.
//!
//! Frames: the project's poses and points are in the CT frame, LPS millimetres (DICOM patient
//! coordinates); Slicer's world is RAS. The link converts (x and y negated) in both
//! directions, so Slicer shows the needle and the plan over the CT it loaded, and a TRANSFORM
//! from Slicer comes back as a CT (LPS) pose through [`FromSlicer::pose_in_ct`].
//!
//! Timestamps are the procedure clock (ns since the procedure's start) in OpenIGTLink's
//! seconds + 2⁻³²-fraction format.
//!
//! Writes never block the caller's loop: bytes a non-blocking socket does not take yet wait in
//! the link and go out on the next send, [`SlicerLink::flush`] or [`SlicerLink::poll`]; when
//! more than [`SlicerLink::max_backlog`] bytes wait (Slicer is not reading) a send fails with
//! [`IgtlError::Backlog`].

use std::io::{self, ErrorKind as IoKind};
use std::net::{SocketAddr, TcpListener, TcpStream, ToSocketAddrs};

use foramen_geometry::{Carm, Ct, Frame, Line, NeedleTip, Point, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::image::Image;

use super::codec::{
    Content, Coordinates, DecodeError, EncodeError, Endian, FrameDecoder, ImageBody, Message, PointItem, ScalarType,
    StringBody, Timestamp, Transform, encode,
};
use super::convert::PoseConversionError;
use crate::Nanos;
use crate::error::{DeviceError, ErrorKind};
use crate::transport::Transport;

/// OpenIGTLink's registered TCP port, where Slicer's connector looks by default.
pub const DEFAULT_PORT: u16 = 18944;
/// Device name of the live needle pose, `T^CT_Tip` (the planner's `needle` transform node).
pub const NEEDLE_DEVICE: &str = "needle";
/// Device name of the plan's POINT message.
pub const PLAN_DEVICE: &str = "plan";
/// Device name of the latest X-ray's IMAGE message.
pub const XRAY_DEVICE: &str = "xray";
/// Group name of the plan's points.
pub const PLAN_GROUP: &str = "plan";
/// Colour of the plan's entry points (green).
pub const ENTRY_RGBA: [u8; 4] = [0, 200, 0, 255];
/// Colour of the plan's target points (red).
pub const TARGET_RGBA: [u8; 4] = [220, 0, 0, 255];
/// Diameter of the plan's points (mm).
pub const PLAN_POINT_DIAMETER_MM: f32 = 2.0;
/// Default for [`SlicerLink::max_backlog`]: 64 MiB, seven full-size 1536² `f32` X-rays.
pub const DEFAULT_MAX_BACKLOG: usize = 64 * 1024 * 1024;

/// An error of the link to 3D Slicer.
#[derive(Debug, thiserror::Error)]
pub enum IgtlError {
    /// Bytes from Slicer did not decode.
    #[error("OpenIGTLink message from 3D Slicer: {0}")]
    Decode(#[from] DecodeError),
    /// A message for Slicer could not be encoded.
    #[error("OpenIGTLink message to 3D Slicer: {0}")]
    Encode(#[from] EncodeError),
    /// Slicer closed the connection.
    #[error("3D Slicer closed the OpenIGTLink connection ({buffered} byte(s) of an unfinished message were left)")]
    Disconnected {
        /// Bytes of a message that had begun to arrive.
        buffered: usize,
    },
    /// The socket failed.
    #[error("OpenIGTLink {op}: {source}")]
    Io {
        /// What was being done (`"read"`, `"write"`, `"accept"`, `"bind"`, …).
        op: &'static str,
        /// The error.
        source: io::Error,
    },
    /// Slicer is not reading: too many bytes wait to be sent.
    #[error("3D Slicer is not reading: {pending} byte(s) would wait to be sent, more than the {max} allowed")]
    Backlog {
        /// Bytes that would wait.
        pending: usize,
        /// The limit.
        max: usize,
    },
    /// An X-ray to send lacks its pixels or its geometry, or is too large for IMAGE.
    #[error("X-ray image {image_id}: {problem}, not sent to 3D Slicer")]
    BadXray {
        /// The image's id.
        image_id: u32,
        /// What is wrong.
        problem: String,
    },
}

impl IgtlError {
    fn io(op: &'static str, source: io::Error) -> Self {
        IgtlError::Io { op, source }
    }
}

impl DeviceError for IgtlError {
    fn kind(&self) -> ErrorKind {
        match self {
            IgtlError::Decode(_) => ErrorKind::Protocol,
            IgtlError::Disconnected { .. } => ErrorKind::Disconnected,
            IgtlError::Backlog { .. } => ErrorKind::Timeout,
            IgtlError::Io { source, .. } => match source.kind() {
                IoKind::BrokenPipe
                | IoKind::ConnectionReset
                | IoKind::ConnectionAborted
                | IoKind::NotConnected
                | IoKind::UnexpectedEof
                | IoKind::WriteZero => ErrorKind::Disconnected,
                IoKind::TimedOut => ErrorKind::Timeout,
                _ => ErrorKind::Other,
            },
            IgtlError::Encode(_) | IgtlError::BadXray { .. } => ErrorKind::Other,
        }
    }
}

/// A message from Slicer, as the runtime sees it.
#[derive(Clone, Debug, PartialEq)]
pub enum FromSlicer {
    /// A TRANSFORM (e.g. a target moved in Slicer), as sent: in Slicer's RAS world.
    Transform {
        /// The device (node) name.
        device_name: String,
        /// Slicer's timestamp.
        timestamp: Timestamp,
        /// The matrix, RAS.
        ras: Transform,
    },
    /// A STRING (an operator command or note typed in Slicer).
    String {
        /// The device (node) name.
        device_name: String,
        /// Slicer's timestamp.
        timestamp: Timestamp,
        /// The text.
        text: String,
    },
    /// Any other message (STATUS, POINT, IMAGE, the `GET_` queries, …): decoded, not used.
    Other {
        /// The device (node) name.
        device_name: String,
        /// The message type.
        type_name: String,
    },
}

impl FromSlicer {
    /// For a TRANSFORM: the pose it describes in the CT frame (LPS), `T^CT_F` for the frame `F`
    /// the caller knows the node stands for; `None` for other messages.
    ///
    /// # Errors
    /// A matrix that is not a rigid transform.
    pub fn pose_in_ct<F: Frame>(&self) -> Option<Result<Pose<Ct, F>, PoseConversionError>> {
        match self {
            FromSlicer::Transform { ras, .. } => Some(ras.lps_ras_flipped().to_pose()),
            _ => None,
        }
    }
}

impl From<Message> for FromSlicer {
    /// Classifies a decoded message (the extended header and metadata are dropped; use
    /// [`SlicerLink::poll_message`] to keep them).
    fn from(msg: Message) -> Self {
        let Message {
            device_name,
            timestamp,
            content,
            ..
        } = msg;
        match content {
            Content::Transform(ras) => FromSlicer::Transform {
                device_name,
                timestamp,
                ras,
            },
            Content::String(s) => FromSlicer::String {
                device_name,
                timestamp,
                text: s.text,
            },
            other => FromSlicer::Other {
                device_name,
                type_name: other.type_name().to_owned(),
            },
        }
    }
}

/// An LPS point or vector as Slicer's RAS, `f32` (a zero as 0.0, never -0.0).
fn lps_to_ras(v: [f64; 3]) -> [f32; 3] {
    [-v[0] as f32 + 0.0, -v[1] as f32 + 0.0, v[2] as f32 + 0.0]
}

fn ras(p: &Point<Ct>) -> [f32; 3] {
    lps_to_ras(p.to_array())
}

/// The POINT elements of a plan: `Entry_N` then `Target_N` for each line, N from 1, in RAS.
#[must_use]
pub fn plan_points(lines: &[Line<Ct>]) -> Vec<PointItem> {
    let mut items = Vec::with_capacity(2 * lines.len());
    for (i, line) in lines.iter().enumerate() {
        let n = i + 1;
        for (name, p, rgba) in [
            (format!("Entry_{n}"), &line.entry, ENTRY_RGBA),
            (format!("Target_{n}"), &line.target, TARGET_RGBA),
        ] {
            items.push(PointItem {
                name,
                group: PLAN_GROUP.to_owned(),
                rgba,
                position: ras(p),
                diameter: PLAN_POINT_DIAMETER_MM,
                owner: String::new(),
            });
        }
    }
    items
}

/// The IMAGE of an X-ray: one slice of `width × height` big-endian `f32` pixels (i along the
/// columns, j along the rows), placed where the detector is: spacing `pixel_mm`, centre at the
/// detector point of the image centre, axes the C-arm's `x` and `y`, all in RAS through
/// `ct_from_carm` (the C-arm pose in the CT frame, e.g. from the registration).
///
/// # Errors
/// A pixel count that does not match the size, a size over 65535, a non-finite pose.
pub fn xray_image(
    image: &Image,
    geometry: &CarmGeometry,
    ct_from_carm: &Pose<Ct, Carm>,
) -> Result<ImageBody, EncodeError> {
    if image.pixels.len() != image.width * image.height {
        return Err(EncodeError::Inconsistent(format!(
            "X-ray of {} × {} with {} pixel(s)",
            image.width,
            image.height,
            image.pixels.len()
        )));
    }
    let too_big = |what: &str, n: usize| EncodeError::Inconsistent(format!("X-ray {what} {n} is over IMAGE's 65535"));
    let w = u16::try_from(image.width).map_err(|_| too_big("width", image.width))?;
    let h = u16::try_from(image.height).map_err(|_| too_big("height", image.height))?;
    if !ct_from_carm.is_finite() || !geometry.pixel_mm.is_finite() || !geometry.sdd_mm.is_finite() {
        return Err(EncodeError::NonFinite {
            what: "the X-ray's placement (C-arm pose or detector geometry)",
        });
    }
    let rot = ct_from_carm.rotation().to_rotation_matrix();
    let flip = lps_to_ras;
    let axis = |j: usize, scale: f64| flip([rot[(0, j)] * scale, rot[(1, j)] * scale, rot[(2, j)] * scale]);
    let centre_carm: Point<Carm> = Point::new(
        ((image.width as f64 - 1.0) / 2.0 - geometry.cu) * geometry.pixel_mm,
        ((image.height as f64 - 1.0) / 2.0 - geometry.cv) * geometry.pixel_mm,
        geometry.sdd_mm,
    );
    let centre = flip((*ct_from_carm * centre_carm).to_array());
    let [tx, ty, tz] = axis(0, geometry.pixel_mm);
    let [sx, sy, sz] = axis(1, geometry.pixel_mm);
    let [nx, ny, nz] = axis(2, 1.0);
    let mut pixels = Vec::with_capacity(4 * image.pixels.len());
    for p in &image.pixels {
        pixels.extend_from_slice(&p.to_be_bytes());
    }
    Ok(ImageBody {
        components: 1,
        scalar: ScalarType::F32,
        endian: Endian::Big,
        coordinates: Coordinates::Ras,
        size: [w, h, 1],
        matrix: [tx, ty, tz, sx, sy, sz, nx, ny, nz, centre[0], centre[1], centre[2]],
        sub_offset: [0, 0, 0],
        sub_size: [w, h, 1],
        pixels,
    })
}

/// The session with Slicer over one connection (see the module docs).
#[derive(Debug)]
pub struct SlicerLink<T: Transport> {
    transport: T,
    decoder: FrameDecoder,
    outgoing: Vec<u8>,
    scratch: Vec<u8>,
    max_backlog: usize,
    closed: bool,
}

impl<T: Transport> SlicerLink<T> {
    /// A session over `transport` (for a socket: non-blocking, or with a short read timeout,
    /// so that [`SlicerLink::poll`] returns when nothing has arrived).
    #[must_use]
    pub fn new(transport: T) -> Self {
        Self {
            transport,
            decoder: FrameDecoder::new(),
            outgoing: Vec::new(),
            scratch: vec![0; 64 * 1024],
            max_backlog: DEFAULT_MAX_BACKLOG,
            closed: false,
        }
    }

    /// The most bytes that may wait to be sent (default [`DEFAULT_MAX_BACKLOG`]).
    #[must_use]
    pub fn max_backlog(&self) -> usize {
        self.max_backlog
    }

    /// Sets [`SlicerLink::max_backlog`].
    pub fn set_max_backlog(&mut self, bytes: usize) {
        self.max_backlog = bytes;
    }

    /// Bytes waiting to be sent.
    #[must_use]
    pub fn pending(&self) -> usize {
        self.outgoing.len()
    }

    /// The transport.
    #[must_use]
    pub fn transport(&self) -> &T {
        &self.transport
    }

    /// The transport, mutably.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.transport
    }

    /// Consumes the link, returning its transport.
    pub fn into_inner(self) -> T {
        self.transport
    }

    /// Sends any message.
    ///
    /// # Errors
    /// The message does not encode; [`IgtlError::Backlog`]; the write fails.
    pub fn send(&mut self, msg: &Message) -> Result<(), IgtlError> {
        let bytes = encode(msg)?;
        let pending = self.outgoing.len() + bytes.len();
        if pending > self.max_backlog {
            return Err(IgtlError::Backlog {
                pending,
                max: self.max_backlog,
            });
        }
        self.outgoing.extend_from_slice(&bytes);
        self.flush().map(|_| ())
    }

    /// Sends a TRANSFORM named `device_name` of the CT-frame pose `ct_from_frame`, in RAS.
    ///
    /// # Errors
    /// A non-finite pose; as [`SlicerLink::send`].
    pub fn send_pose<F: Frame>(
        &mut self,
        now: Nanos,
        device_name: &str,
        ct_from_frame: &Pose<Ct, F>,
    ) -> Result<(), IgtlError> {
        if !ct_from_frame.is_finite() {
            return Err(EncodeError::NonFinite { what: "the pose" }.into());
        }
        self.send(&Message {
            device_name: device_name.to_owned(),
            timestamp: Timestamp::from_nanos(now),
            extended: None,
            content: Content::Transform(Transform::from_pose(ct_from_frame).lps_ras_flipped()),
        })
    }

    /// Sends the live needle pose `T^CT_Tip` (TRANSFORM [`NEEDLE_DEVICE`]).
    ///
    /// # Errors
    /// As [`SlicerLink::send_pose`].
    pub fn send_needle_pose(&mut self, now: Nanos, ct_from_tip: &Pose<Ct, NeedleTip>) -> Result<(), IgtlError> {
        self.send_pose(now, NEEDLE_DEVICE, ct_from_tip)
    }

    /// Sends the plan (POINT [`PLAN_DEVICE`], see [`plan_points`]).
    ///
    /// # Errors
    /// A non-finite point; as [`SlicerLink::send`].
    pub fn send_plan(&mut self, now: Nanos, lines: &[Line<Ct>]) -> Result<(), IgtlError> {
        if !lines.iter().all(|l| l.entry.is_finite() && l.target.is_finite()) {
            return Err(EncodeError::NonFinite {
                what: "a planned point",
            }
            .into());
        }
        self.send(&Message {
            device_name: PLAN_DEVICE.to_owned(),
            timestamp: Timestamp::from_nanos(now),
            extended: None,
            content: Content::Point(plan_points(lines)),
        })
    }

    /// Sends the latest X-ray (IMAGE [`XRAY_DEVICE`], see [`xray_image`]) with its pixels and
    /// detector geometry, placed by `ct_from_carm`.
    ///
    /// # Errors
    /// [`IgtlError::BadXray`] when the image has no pixels or geometry or does not fit IMAGE;
    /// as [`SlicerLink::send`].
    pub fn send_xray(
        &mut self,
        now: Nanos,
        xray: &crate::XrayImage,
        ct_from_carm: &Pose<Ct, Carm>,
    ) -> Result<(), IgtlError> {
        let image_id = xray.arrived.image_id;
        let bad = |problem: String| IgtlError::BadXray { image_id, problem };
        let pixels = xray
            .pixels
            .as_ref()
            .ok_or_else(|| bad("the C-arm sent no pixels".to_owned()))?;
        let geometry = xray
            .geometry
            .as_ref()
            .ok_or_else(|| bad("it has no detector geometry".to_owned()))?;
        let body = xray_image(pixels, geometry, ct_from_carm).map_err(|e| bad(e.to_string()))?;
        self.send(&Message {
            device_name: XRAY_DEVICE.to_owned(),
            timestamp: Timestamp::from_nanos(now),
            extended: None,
            content: Content::Image(body),
        })
    }

    /// Sends a STRING (UTF-8) named `device_name`.
    ///
    /// # Errors
    /// As [`SlicerLink::send`].
    pub fn send_text(&mut self, now: Nanos, device_name: &str, text: &str) -> Result<(), IgtlError> {
        self.send(&Message {
            device_name: device_name.to_owned(),
            timestamp: Timestamp::from_nanos(now),
            extended: None,
            content: Content::String(StringBody {
                encoding: super::codec::ENCODING_UTF8,
                text: text.to_owned(),
            }),
        })
    }

    /// Writes what waits to be sent, as far as the transport takes it now; `true` when nothing
    /// is left.
    ///
    /// # Errors
    /// The write fails (a transport that takes nothing is [`IgtlError::Disconnected`]).
    pub fn flush(&mut self) -> Result<bool, IgtlError> {
        while !self.outgoing.is_empty() {
            match self.transport.write(&self.outgoing) {
                Ok(0) => return Err(IgtlError::Disconnected { buffered: 0 }),
                Ok(n) => {
                    self.outgoing.drain(..n.min(self.outgoing.len()));
                }
                Err(e) if e.kind() == IoKind::WouldBlock => return Ok(false),
                Err(e) if e.kind() == IoKind::Interrupted => {}
                Err(e) => return Err(IgtlError::io("write", e)),
            }
        }
        match self.transport.flush() {
            Ok(()) => Ok(true),
            Err(e) if e.kind() == IoKind::WouldBlock => Ok(true),
            Err(e) => Err(IgtlError::io("flush", e)),
        }
    }

    /// The next message from Slicer, `None` when no whole one has arrived. Sends what waits to
    /// be sent first.
    ///
    /// # Errors
    /// A message that does not decode ([`IgtlError::Decode`]; after a bad CRC the next message
    /// still decodes, after a bad header [`DecodeError::Desynchronised`] stays until a new
    /// connection); Slicer closed the connection; the socket fails.
    pub fn poll(&mut self) -> Result<Option<FromSlicer>, IgtlError> {
        Ok(self.poll_message()?.map(FromSlicer::from))
    }

    /// As [`SlicerLink::poll`], the whole decoded message (header version 2's message id and
    /// metadata included).
    ///
    /// # Errors
    /// As [`SlicerLink::poll`].
    pub fn poll_message(&mut self) -> Result<Option<Message>, IgtlError> {
        self.flush()?;
        loop {
            if let Some(result) = self.decoder.next_message() {
                return Ok(Some(result?));
            }
            if self.closed {
                return Err(IgtlError::Disconnected {
                    buffered: self.decoder.buffered(),
                });
            }
            match self.transport.read(&mut self.scratch) {
                Ok(0) => self.closed = true,
                Ok(n) => self.decoder.push(&self.scratch[..n.min(self.scratch.len())]),
                Err(e) if matches!(e.kind(), IoKind::WouldBlock | IoKind::TimedOut) => return Ok(None),
                Err(e) if e.kind() == IoKind::Interrupted => {}
                Err(e) => return Err(IgtlError::io("read", e)),
            }
        }
    }
}

/// The TCP server Slicer connects to.
#[derive(Debug)]
pub struct SlicerServer {
    listener: TcpListener,
}

impl SlicerServer {
    /// Listens on `addr` (e.g. `("0.0.0.0", DEFAULT_PORT)`, or `"127.0.0.1:0"` in tests).
    ///
    /// # Errors
    /// The address does not bind.
    pub fn bind(addr: impl ToSocketAddrs) -> Result<Self, IgtlError> {
        let listener = TcpListener::bind(addr).map_err(|e| IgtlError::io("bind", e))?;
        Ok(Self { listener })
    }

    /// The address it listens on (the port chosen for port 0).
    ///
    /// # Errors
    /// The socket cannot say.
    pub fn local_addr(&self) -> Result<SocketAddr, IgtlError> {
        self.listener
            .local_addr()
            .map_err(|e| IgtlError::io("local address", e))
    }

    /// Waits for Slicer to connect.
    ///
    /// # Errors
    /// The accept or the socket setup fails.
    pub fn accept(&self) -> Result<SlicerLink<TcpStream>, IgtlError> {
        self.listener
            .set_nonblocking(false)
            .map_err(|e| IgtlError::io("accept", e))?;
        let (stream, _) = self.listener.accept().map_err(|e| IgtlError::io("accept", e))?;
        Self::link(stream)
    }

    /// Accepts a connection if one is waiting.
    ///
    /// # Errors
    /// The accept or the socket setup fails.
    pub fn try_accept(&self) -> Result<Option<SlicerLink<TcpStream>>, IgtlError> {
        self.listener
            .set_nonblocking(true)
            .map_err(|e| IgtlError::io("accept", e))?;
        match self.listener.accept() {
            Ok((stream, _)) => Self::link(stream).map(Some),
            Err(e) if e.kind() == IoKind::WouldBlock => Ok(None),
            Err(e) => Err(IgtlError::io("accept", e)),
        }
    }

    fn link(stream: TcpStream) -> Result<SlicerLink<TcpStream>, IgtlError> {
        stream.set_nodelay(true).map_err(|e| IgtlError::io("socket setup", e))?;
        stream
            .set_nonblocking(true)
            .map_err(|e| IgtlError::io("socket setup", e))?;
        Ok(SlicerLink::new(stream))
    }
}

#[cfg(test)]
mod tests {
    use std::io::Read;

    use foramen_controller::event::{ImageArrived, ImageKind};
    use foramen_geometry::nalgebra::{Quaternion, UnitQuaternion, Vector3};
    use foramen_geometry::{Carm, Ct, Line, NeedleTip, Point, Pose};
    use foramen_imaging::camera::CarmGeometry;
    use foramen_imaging::image::Image;

    use super::{FromSlicer, IgtlError, SlicerLink, SlicerServer};
    use crate::XrayImage;
    use crate::error::{DeviceError, ErrorKind};
    use crate::igtl::codec::{self, Content, Coordinates, DecodeError, Message, Timestamp, Transform, decode, encode};
    use crate::transport::{Step, Transcript};

    fn message(device_name: &str, t_ns: u64, content: Content) -> Vec<u8> {
        encode(&Message {
            device_name: device_name.to_owned(),
            timestamp: Timestamp::from_nanos(t_ns),
            extended: None,
            content,
        })
        .unwrap()
    }

    /// A TRANSFORM the way Slicer sends one, written out by hand: `robot_ee_target`, t = 2 s,
    /// a translation of (1, 2, 3) mm in RAS.
    fn slicer_transform_bytes() -> Vec<u8> {
        let body: Vec<u8> = [1.0f32, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 2.0, 3.0]
            .iter()
            .flat_map(|v| v.to_be_bytes())
            .collect();
        let mut b = vec![0, 1];
        b.extend_from_slice(b"TRANSFORM\0\0\0");
        b.extend_from_slice(b"robot_ee_target\0\0\0\0\0");
        b.extend_from_slice(&[0, 0, 0, 2, 0, 0, 0, 0]);
        b.extend_from_slice(&48u64.to_be_bytes());
        b.extend_from_slice(&crate::igtl::crc64(&body).to_be_bytes());
        b.extend_from_slice(&body);
        b
    }

    #[test]
    fn transcript_the_golden_transform_goes_out_byte_for_byte() {
        // The golden TRANSFORM (notes/drivers.md §4.1, verified with pyigtl): a pose in RAS
        // (10, -20.5, 300.25) is (-10, 20.5, 300.25) in the CT's LPS.
        let golden = codec::tests::golden_transform_bytes();
        let mut link = SlicerLink::new(Transcript::new([Step::Expect(golden)]));
        let pose: Pose<Ct, NeedleTip> = Pose::from_parts(Vector3::new(-10.0, 20.5, 300.25), UnitQuaternion::identity());
        link.send_pose(1_500_000_000, "robot_ee_target", &pose).unwrap();
        assert_eq!(link.pending(), 0);
        assert!(link.transport().is_done());
    }

    #[test]
    fn transcript_needle_plan_and_xray_out_and_slicer_commands_in() {
        let ct_from_tip: Pose<Ct, NeedleTip> = Pose::from_parts(
            Vector3::new(12.5, -30.0, 250.0),
            // Half a turn about x (an exact matrix, diag(1, -1, -1); the LPS/RAS flip of a
            // rotation is checked in codec's and convert's tests and against pyigtl).
            UnitQuaternion::new_unchecked(Quaternion::new(0.0, 1.0, 0.0, 0.0)),
        );
        let lines = [Line::new(Point::new(1.0, 2.0, 3.0), Point::new(4.0, 5.0, 60.0), 1.0).unwrap()];
        let image = Image::from_pixels(2, 2, vec![0.0, 1.0, 2.0, 3.0]).unwrap();
        let geometry = CarmGeometry::centred(2, 2, 0.5, 1000.0);
        let xray = XrayImage {
            arrived: ImageArrived {
                request_id: 1,
                image_id: 9,
                view: 0,
                kind: ImageKind::Spine,
            },
            pixels: Some(image.clone()),
            geometry: Some(geometry),
        };
        let ct_from_carm: Pose<Ct, Carm> = Pose::identity_between();

        // What must go out, built from hand-written values (RAS = LPS with x, y negated).
        let needle = message(
            "needle",
            5_000_000_000,
            Content::Transform(Transform {
                rows: [[1.0, 0.0, 0.0, -12.5], [0.0, -1.0, 0.0, 30.0], [0.0, 0.0, -1.0, 250.0]],
            }),
        );
        let plan = {
            let bytes = message("plan", 5_000_000_000, Content::Point(super::plan_points(&lines)));
            let (msg, _) = decode(&bytes).unwrap();
            let Content::Point(items) = &msg.content else { panic!() };
            assert_eq!(items.len(), 2);
            assert_eq!(
                (items[0].name.as_str(), items[0].position),
                ("Entry_1", [-1.0, -2.0, 3.0])
            );
            assert_eq!(
                (items[1].name.as_str(), items[1].position),
                ("Target_1", [-4.0, -5.0, 60.0])
            );
            bytes
        };
        let xray_bytes = {
            let body = super::xray_image(&image, &geometry, &ct_from_carm).unwrap();
            assert_eq!(body.coordinates, Coordinates::Ras);
            assert_eq!(body.size, [2, 2, 1]);
            // i axis 0.5 mm along -x (RAS of the C-arm's +x), j along -y, centre on the axis.
            assert_eq!(
                body.matrix,
                [-0.5, 0.0, 0.0, 0.0, -0.5, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 1000.0]
            );
            assert_eq!(&body.pixels[4..8], &1.0f32.to_be_bytes());
            message("xray", 6_000_000_000, Content::Image(body))
        };
        let text = message(
            "cmd",
            0,
            Content::String(codec::StringBody {
                encoding: codec::ENCODING_ASCII,
                text: "PAUSE".to_owned(),
            }),
        );
        let mut link = SlicerLink::new(Transcript::new([
            Step::Expect(needle),
            Step::Expect(plan),
            Step::Expect(xray_bytes),
            Step::Reply(slicer_transform_bytes()),
            Step::Reply(text),
        ]));
        assert!(
            link.poll().unwrap().is_none(),
            "nothing from Slicer before our messages"
        );
        link.send_needle_pose(5_000_000_000, &ct_from_tip).unwrap();
        link.send_plan(5_000_000_000, &lines).unwrap();
        link.send_xray(6_000_000_000, &xray, &ct_from_carm).unwrap();

        let moved = link.poll().unwrap().unwrap();
        let FromSlicer::Transform {
            device_name,
            timestamp,
            ras,
        } = &moved
        else {
            panic!("{moved:?}")
        };
        assert_eq!(
            (device_name.as_str(), timestamp.to_nanos()),
            ("robot_ee_target", 2_000_000_000)
        );
        assert_eq!(ras.rows[2][3], 3.0);
        let in_ct: Pose<Ct, NeedleTip> = moved.pose_in_ct().unwrap().unwrap();
        assert_eq!(in_ct.translation(), Vector3::new(-1.0, -2.0, 3.0));
        assert_eq!(
            link.poll().unwrap().unwrap(),
            FromSlicer::String {
                device_name: "cmd".to_owned(),
                timestamp: Timestamp::default(),
                text: "PAUSE".to_owned(),
            }
        );
        // The transcript has ended: Slicer closed the connection.
        let err = link.poll().unwrap_err();
        assert!(matches!(err, IgtlError::Disconnected { buffered: 0 }), "{err}");
        assert_eq!(err.kind(), ErrorKind::Disconnected);
        assert!(link.transport().is_done());
    }

    #[test]
    fn transcript_malformed_input_is_a_typed_stale_error_never_a_panic() {
        let good = slicer_transform_bytes();
        let mut bad_crc = good.clone();
        bad_crc[70] ^= 0x01;
        let mut link = SlicerLink::new(Transcript::new([
            Step::Reply(bad_crc),
            Step::Reply(good.clone()),
            Step::Reply(good[..80].to_vec()),
        ]));
        let err = link.poll().unwrap_err();
        assert!(matches!(err, IgtlError::Decode(DecodeError::BadCrc { .. })), "{err}");
        assert_eq!(err.kind(), ErrorKind::Protocol);
        assert!(err.kind().is_stale_stream());
        // The framing survived the bad body.
        assert!(matches!(link.poll().unwrap(), Some(FromSlicer::Transform { .. })));
        // A message cut off by the connection closing.
        let err = link.poll().unwrap_err();
        assert!(matches!(err, IgtlError::Disconnected { buffered: 80 }), "{err}");
        assert!(err.to_string().contains("80 byte(s) of an unfinished message"), "{err}");

        // A bad header: the stream is unreadable from then on.
        let mut garbage = good.clone();
        garbage[1] = 7;
        let mut link = SlicerLink::new(Transcript::new([Step::Reply(garbage), Step::Reply(good)]));
        assert!(matches!(
            link.poll().unwrap_err(),
            IgtlError::Decode(DecodeError::UnsupportedVersion(7))
        ));
        assert!(matches!(
            link.poll().unwrap_err(),
            IgtlError::Decode(DecodeError::Desynchronised)
        ));
    }

    #[test]
    fn an_xray_without_pixels_and_a_nan_pose_are_refused_before_any_byte_goes_out() {
        let mut link = SlicerLink::new(Transcript::new([]));
        let xray = XrayImage {
            arrived: ImageArrived {
                request_id: 1,
                image_id: 4,
                view: 1,
                kind: ImageKind::Spine,
            },
            pixels: None,
            geometry: None,
        };
        let err = link.send_xray(0, &xray, &Pose::identity_between()).unwrap_err();
        assert_eq!(
            err.to_string(),
            "X-ray image 4: the C-arm sent no pixels, not sent to 3D Slicer"
        );
        let nan: Pose<Ct, NeedleTip> = Pose::from_parts(Vector3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
        assert!(matches!(link.send_needle_pose(0, &nan), Err(IgtlError::Encode(_))));
        link.set_max_backlog(10);
        assert!(matches!(
            link.send_text(0, "cmd", "hello"),
            Err(IgtlError::Backlog { max: 10, .. })
        ));
        assert_eq!(link.pending(), 0);
    }

    #[test]
    fn the_server_accepts_on_loopback_and_streams_both_ways() {
        let server = SlicerServer::bind("127.0.0.1:0").unwrap();
        assert!(server.try_accept().unwrap().is_none());
        let addr = server.local_addr().unwrap();
        let mut slicer = std::net::TcpStream::connect(addr).unwrap();
        let mut link = server.accept().unwrap();
        let pose: Pose<Ct, NeedleTip> = Pose::identity_between();
        link.send_needle_pose(1, &pose).unwrap();
        assert!(link.flush().unwrap());
        let mut got = vec![0u8; 106];
        slicer.read_exact(&mut got).unwrap();
        let (msg, _) = decode(&got).unwrap();
        assert_eq!(msg.device_name, "needle");
        std::io::Write::write_all(&mut slicer, &slicer_transform_bytes()).unwrap();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        let received = loop {
            if let Some(m) = link.poll().unwrap() {
                break m;
            }
            assert!(std::time::Instant::now() < deadline, "nothing from the client");
            std::thread::sleep(std::time::Duration::from_millis(1));
        };
        assert!(matches!(received, FromSlicer::Transform { .. }));
        drop(slicer);
        let err = loop {
            match link.poll() {
                Ok(None) => std::thread::sleep(std::time::Duration::from_millis(1)),
                Ok(Some(m)) => panic!("{m:?}"),
                Err(e) => break e,
            }
        };
        assert_eq!(err.kind(), ErrorKind::Disconnected);
    }
}
