//! A 3D Slicer stand-in for the OpenIGTLink link: the client end of Slicer's OpenIGTLinkIF
//! connector, written with the drivers' own codec. It connects to a
//! [`SlicerServer`](foramen_drivers::igtl::SlicerServer), collects what the server sends and
//! sends TRANSFORM and STRING messages back, with fault switches ([`SlicerFaults`]): corrupt
//! the CRC of what it sends, delay every send, and drop the connection. The independent real
//! peer is pyigtl (`tests/peer_igtl.rs`); this one is for tests of the faults, which pyigtl
//! cannot inject.

use std::io::{ErrorKind as IoKind, Read, Write};
use std::net::{Shutdown, TcpStream, ToSocketAddrs};
use std::time::{Duration, Instant};

use foramen_drivers::igtl::{Content, FrameDecoder, IgtlError, Message, StringBody, Timestamp, Transform, encode};

/// Fault switches of the [`SlicerEmulator`].
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct SlicerFaults {
    /// Flip a bit of the header CRC of every message sent.
    pub corrupt_crc: bool,
    /// Wait this long before every send.
    pub delay: Option<Duration>,
}

/// The Slicer stand-in (see the module docs).
#[derive(Debug)]
pub struct SlicerEmulator {
    stream: TcpStream,
    decoder: FrameDecoder,
    /// Fault switches, read at every send.
    pub faults: SlicerFaults,
}

fn io(op: &'static str, source: std::io::Error) -> IgtlError {
    IgtlError::Io { op, source }
}

impl SlicerEmulator {
    /// Connects to the server at `addr`.
    ///
    /// # Errors
    /// The connection fails.
    pub fn connect(addr: impl ToSocketAddrs) -> Result<Self, IgtlError> {
        let stream = TcpStream::connect(addr).map_err(|e| io("connect", e))?;
        stream.set_nodelay(true).map_err(|e| io("socket setup", e))?;
        Ok(Self {
            stream,
            decoder: FrameDecoder::new(),
            faults: SlicerFaults::default(),
        })
    }

    /// Sends a message, with the faults switched on.
    ///
    /// # Errors
    /// It does not encode; the write fails.
    pub fn send(&mut self, msg: &Message) -> Result<(), IgtlError> {
        let mut bytes = encode(msg)?;
        if self.faults.corrupt_crc
            && let Some(b) = bytes.get_mut(57)
        {
            *b ^= 0x01;
        }
        if let Some(d) = self.faults.delay {
            std::thread::sleep(d);
        }
        self.stream.write_all(&bytes).map_err(|e| io("write", e))
    }

    /// Sends a TRANSFORM (RAS, as Slicer does).
    ///
    /// # Errors
    /// As [`SlicerEmulator::send`].
    pub fn send_transform(&mut self, now_ns: u64, device_name: &str, ras: Transform) -> Result<(), IgtlError> {
        self.send(&Message {
            device_name: device_name.to_owned(),
            timestamp: Timestamp::from_nanos(now_ns),
            extended: None,
            content: Content::Transform(ras),
        })
    }

    /// Sends a STRING (US-ASCII when it is, else UTF-8).
    ///
    /// # Errors
    /// As [`SlicerEmulator::send`].
    pub fn send_text(&mut self, now_ns: u64, device_name: &str, text: &str) -> Result<(), IgtlError> {
        let encoding = if text.is_ascii() {
            foramen_drivers::igtl::codec::ENCODING_ASCII
        } else {
            foramen_drivers::igtl::codec::ENCODING_UTF8
        };
        self.send(&Message {
            device_name: device_name.to_owned(),
            timestamp: Timestamp::from_nanos(now_ns),
            extended: None,
            content: Content::String(StringBody {
                encoding,
                text: text.to_owned(),
            }),
        })
    }

    /// The next message from the server, waiting up to `timeout`; `None` if none came.
    ///
    /// # Errors
    /// A message that does not decode; the server closed the connection; the read fails.
    pub fn receive(&mut self, timeout: Duration) -> Result<Option<Message>, IgtlError> {
        let deadline = Instant::now() + timeout;
        let mut chunk = vec![0u8; 64 * 1024];
        loop {
            if let Some(result) = self.decoder.next_message() {
                return Ok(Some(result?));
            }
            let left = deadline.saturating_duration_since(Instant::now());
            if left.is_zero() {
                return Ok(None);
            }
            self.stream
                .set_read_timeout(Some(left))
                .map_err(|e| io("socket setup", e))?;
            match self.stream.read(&mut chunk) {
                Ok(0) => {
                    return Err(IgtlError::Disconnected {
                        buffered: self.decoder.buffered(),
                    });
                }
                Ok(n) => self.decoder.push(&chunk[..n.min(chunk.len())]),
                Err(e) if matches!(e.kind(), IoKind::WouldBlock | IoKind::TimedOut | IoKind::Interrupted) => {}
                Err(e) => return Err(io("read", e)),
            }
        }
    }

    /// Drops the connection (both directions), as Slicer does when its connector is stopped.
    pub fn drop_connection(self) {
        let _ = self.stream.shutdown(Shutdown::Both);
    }
}
