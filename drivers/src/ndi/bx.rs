//! The BX binary reply: decoding (the host) and encoding (an emulator).
//!
//! Layout (little-endian; ndicapi `ndiBXHelper`): header `C4 A5`, `u16 reply_length`,
//! `u16 header_crc`; body `u8 n_handles`, per handle `u8 handle`, `u8 status` (0x01 valid,
//! 0x02 missing, 0x04 disabled) and, unless disabled, with option 0x0001: the transform if
//! valid (`f32 q0 qx qy qz tx ty tz rms`, 32 B), `u32 port_status`, `u32 frame_number`; then
//! `u16 system_status`; then `u16 body_crc`. [`ReplyDecoder`](super::codec::ReplyDecoder)
//! frames it and checks both CRCs; [`BxReply::decode`] parses the body.

use super::codec::{BX_START, crc16};

/// Reply option: transforms, port status and frame numbers.
pub const OPT_TRANSFORMS: u16 = 0x0001;
/// Reply option: also report tools that are out of volume (no layout change).
pub const OPT_NOT_NORMALLY_REPORTED: u16 = 0x0800;
/// The options [`BxReply::decode`] understands.
pub const SUPPORTED_OPTIONS: u16 = OPT_TRANSFORMS | OPT_NOT_NORMALLY_REPORTED;
/// Most handles one reply may list (ndicapi's `NDI_MAX_HANDLES`).
pub const MAX_HANDLES: usize = 24;

/// A BX body that does not parse.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum BxError {
    /// The body ends inside a field.
    #[error("NDI BX body truncated in {field} of handle #{index}: needs {need} more byte(s), {have} left")]
    Truncated {
        /// The field being read.
        field: &'static str,
        /// Index of the handle entry (or the count of entries, for trailing fields).
        index: usize,
        /// Bytes the field needs.
        need: usize,
        /// Bytes left.
        have: usize,
    },
    /// Bytes left after the system status.
    #[error("NDI BX body has {extra} byte(s) after the system status")]
    Trailing {
        /// How many.
        extra: usize,
    },
    /// A handle status that is none of valid, missing, disabled.
    #[error("NDI BX handle {handle:#04x}: status {status:#04x} is none of 0x01 valid, 0x02 missing, 0x04 disabled")]
    BadHandleStatus {
        /// The handle.
        handle: u8,
        /// The status byte.
        status: u8,
    },
    /// More handles than the protocol allows.
    #[error("NDI BX n_handles {n} exceeds {max}")]
    TooManyHandles {
        /// The count.
        n: usize,
        /// The maximum.
        max: usize,
    },
    /// The same handle twice in one reply.
    #[error("NDI BX handle {handle:#04x} is listed twice")]
    DuplicateHandle {
        /// The handle.
        handle: u8,
    },
    /// A transform field that is not finite.
    #[error("NDI BX handle {handle:#04x}: {field} is not finite")]
    NotFinite {
        /// The handle.
        handle: u8,
        /// The field.
        field: &'static str,
    },
    /// Reply options whose layout is not implemented.
    #[error("NDI BX reply option {option:#06x} has bits this decoder does not implement (only 0x0001 and 0x0800)")]
    UnsupportedOption {
        /// The option.
        option: u16,
    },
}

/// A handle's status in a BX reply.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum HandleStatus {
    /// 0x01: tracked, a transform follows.
    Valid,
    /// 0x02: not seen this frame (occluded, out of volume).
    Missing,
    /// 0x04: disabled (nothing more follows).
    Disabled,
}

impl HandleStatus {
    /// The status byte.
    #[must_use]
    pub fn byte(self) -> u8 {
        match self {
            HandleStatus::Valid => 0x01,
            HandleStatus::Missing => 0x02,
            HandleStatus::Disabled => 0x04,
        }
    }
}

/// A tool's pose as the tracker reports it: the tool frame in the tracker frame.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Transform {
    /// Unit quaternion `[q0, qx, qy, qz]`.
    pub q: [f32; 4],
    /// Translation (mm).
    pub t: [f32; 3],
    /// RMS fit error (mm).
    pub rms: f32,
}

/// Port status bits (a `u32` in BX).
pub mod port {
    /// A tool is in the port.
    pub const OCCUPIED: u32 = 0x01;
    /// The port handle is initialised.
    pub const INITIALIZED: u32 = 0x10;
    /// The port handle is enabled.
    pub const ENABLED: u32 = 0x20;
    /// The tool is out of the measurement volume.
    pub const OUT_OF_VOLUME: u32 = 0x40;
    /// The tool is partially in the volume.
    pub const PARTIALLY_IN_VOLUME: u32 = 0x80;
}

/// One handle's entry.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct BxHandle {
    /// The port handle.
    pub handle: u8,
    /// Its status.
    pub status: HandleStatus,
    /// The pose, when valid (and option 0x0001).
    pub transform: Option<Transform>,
    /// The port status (absent when disabled).
    pub port_status: Option<u32>,
    /// The frame number (absent when disabled).
    pub frame: Option<u32>,
}

/// The system status word.
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct SystemStatus(pub u16);

impl SystemStatus {
    /// 0x01: communication synchronisation error.
    pub const COMM_SYNC_ERROR: u16 = 0x01;
    /// 0x02: too much environmental infrared.
    pub const TOO_MUCH_IR: u16 = 0x02;
    /// 0x04: communication CRC error.
    pub const COMM_CRC_ERROR: u16 = 0x04;
    /// 0x08: recoverable system processing exception.
    pub const RECOVERABLE: u16 = 0x08;
    /// 0x10: hardware failure.
    pub const HARDWARE_FAILURE: u16 = 0x10;
    /// 0x20: hardware configuration change.
    pub const HARDWARE_CHANGE: u16 = 0x20;
    /// 0x40: a port became occupied.
    pub const PORT_OCCUPIED: u16 = 0x40;
    /// 0x80: a port became unoccupied.
    pub const PORT_UNOCCUPIED: u16 = 0x80;

    /// Whether a bit is set.
    #[must_use]
    pub fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }

    /// Names of the set bits (for logs).
    #[must_use]
    pub fn names(self) -> Vec<&'static str> {
        [
            (Self::COMM_SYNC_ERROR, "comm sync error"),
            (Self::TOO_MUCH_IR, "too much infrared"),
            (Self::COMM_CRC_ERROR, "comm CRC error"),
            (Self::RECOVERABLE, "recoverable exception"),
            (Self::HARDWARE_FAILURE, "hardware failure"),
            (Self::HARDWARE_CHANGE, "hardware change"),
            (Self::PORT_OCCUPIED, "port occupied"),
            (Self::PORT_UNOCCUPIED, "port unoccupied"),
        ]
        .into_iter()
        .filter(|(b, _)| self.has(*b))
        .map(|(_, n)| n)
        .collect()
    }
}

/// A parsed BX reply body.
#[derive(Clone, Debug, PartialEq)]
pub struct BxReply {
    /// The handles, in reply order.
    pub handles: Vec<BxHandle>,
    /// The system status.
    pub system_status: SystemStatus,
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize, field: &'static str, index: usize) -> Result<&[u8], BxError> {
        let have = self.b.len() - self.at;
        if have < n {
            return Err(BxError::Truncated {
                field,
                index,
                need: n,
                have,
            });
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, field: &'static str, index: usize) -> Result<u8, BxError> {
        Ok(self.take(1, field, index)?[0])
    }
    fn u16(&mut self, field: &'static str, index: usize) -> Result<u16, BxError> {
        let s = self.take(2, field, index)?;
        Ok(u16::from_le_bytes([s[0], s[1]]))
    }
    fn u32(&mut self, field: &'static str, index: usize) -> Result<u32, BxError> {
        let s = self.take(4, field, index)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn f32(&mut self, field: &'static str, index: usize) -> Result<f32, BxError> {
        Ok(f32::from_bits(self.u32(field, index)?))
    }
}

impl BxReply {
    /// Parses a BX body (as [`Frame::Binary`](super::codec::Frame::Binary) holds it) sent for
    /// reply `option`.
    ///
    /// # Errors
    /// Truncation, trailing bytes, an unknown handle status, a duplicate handle, a non-finite
    /// transform, too many handles, or an option whose layout is not implemented.
    pub fn decode(body: &[u8], option: u16) -> Result<BxReply, BxError> {
        if option & !SUPPORTED_OPTIONS != 0 {
            return Err(BxError::UnsupportedOption { option });
        }
        let mut r = Reader { b: body, at: 0 };
        let n = usize::from(r.u8("n_handles", 0)?);
        if n > MAX_HANDLES {
            return Err(BxError::TooManyHandles { n, max: MAX_HANDLES });
        }
        let mut handles: Vec<BxHandle> = Vec::with_capacity(n);
        for i in 0..n {
            let handle = r.u8("handle", i)?;
            if handles.iter().any(|h| h.handle == handle) {
                return Err(BxError::DuplicateHandle { handle });
            }
            let status_byte = r.u8("handle_status", i)?;
            let status = match status_byte {
                0x01 => HandleStatus::Valid,
                0x02 => HandleStatus::Missing,
                0x04 => HandleStatus::Disabled,
                status => return Err(BxError::BadHandleStatus { handle, status }),
            };
            let mut e = BxHandle {
                handle,
                status,
                transform: None,
                port_status: None,
                frame: None,
            };
            if status != HandleStatus::Disabled && option & OPT_TRANSFORMS != 0 {
                if status == HandleStatus::Valid {
                    let mut v = [0f32; 8];
                    const NAMES: [&str; 8] = ["q0", "qx", "qy", "qz", "tx", "ty", "tz", "rms error"];
                    for (k, x) in v.iter_mut().enumerate() {
                        *x = r.f32(NAMES[k], i)?;
                        if !x.is_finite() {
                            return Err(BxError::NotFinite {
                                handle,
                                field: NAMES[k],
                            });
                        }
                    }
                    e.transform = Some(Transform {
                        q: [v[0], v[1], v[2], v[3]],
                        t: [v[4], v[5], v[6]],
                        rms: v[7],
                    });
                }
                e.port_status = Some(r.u32("port_status", i)?);
                e.frame = Some(r.u32("frame_number", i)?);
            }
            handles.push(e);
        }
        let system_status = SystemStatus(r.u16("system_status", n)?);
        if r.at != body.len() {
            return Err(BxError::Trailing {
                extra: body.len() - r.at,
            });
        }
        Ok(BxReply { handles, system_status })
    }

    /// The body bytes for reply `option` (only [`OPT_TRANSFORMS`] changes the layout).
    #[must_use]
    pub fn encode_body(&self, option: u16) -> Vec<u8> {
        let mut b = Vec::with_capacity(1 + self.handles.len() * 42 + 2);
        b.push(u8::try_from(self.handles.len()).unwrap_or(u8::MAX));
        for h in self.handles.iter().take(usize::from(u8::MAX)) {
            b.push(h.handle);
            b.push(h.status.byte());
            if h.status != HandleStatus::Disabled && option & OPT_TRANSFORMS != 0 {
                if h.status == HandleStatus::Valid {
                    let t = h.transform.unwrap_or(Transform {
                        q: [1.0, 0.0, 0.0, 0.0],
                        t: [0.0; 3],
                        rms: 0.0,
                    });
                    for x in t.q.iter().chain(t.t.iter()).chain([t.rms].iter()) {
                        b.extend_from_slice(&x.to_le_bytes());
                    }
                }
                b.extend_from_slice(&h.port_status.unwrap_or(0).to_le_bytes());
                b.extend_from_slice(&h.frame.unwrap_or(0).to_le_bytes());
            }
        }
        b.extend_from_slice(&self.system_status.0.to_le_bytes());
        b
    }

    /// The whole reply (header, header CRC, body, body CRC) for reply `option`.
    #[must_use]
    pub fn encode(&self, option: u16) -> Vec<u8> {
        encode_binary_frame(&self.encode_body(option))
    }
}

/// Wraps a body in the BX header and CRCs.
#[must_use]
pub fn encode_binary_frame(body: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(body.len() + 8);
    out.extend_from_slice(&BX_START);
    out.extend_from_slice(&u16::try_from(body.len()).unwrap_or(u16::MAX).to_le_bytes());
    let h = crc16(&out);
    out.extend_from_slice(&h.to_le_bytes());
    out.extend_from_slice(body);
    out.extend_from_slice(&crc16(body).to_le_bytes());
    out
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// A reply with one valid, one missing and one disabled handle.
    pub(crate) fn sample() -> BxReply {
        BxReply {
            handles: vec![
                BxHandle {
                    handle: 0x01,
                    status: HandleStatus::Valid,
                    transform: Some(Transform {
                        q: [0.5, 0.5, -0.5, 0.5],
                        t: [10.25, -20.5, -1500.0],
                        rms: 0.125,
                    }),
                    port_status: Some(port::OCCUPIED | port::INITIALIZED | port::ENABLED),
                    frame: Some(1234),
                },
                BxHandle {
                    handle: 0x02,
                    status: HandleStatus::Missing,
                    transform: None,
                    port_status: Some(0x31),
                    frame: Some(1234),
                },
                BxHandle {
                    handle: 0x03,
                    status: HandleStatus::Disabled,
                    transform: None,
                    port_status: None,
                    frame: None,
                },
            ],
            system_status: SystemStatus(SystemStatus::TOO_MUCH_IR),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::codec::{Frame, ReplyDecoder};
    use super::tests_support::sample;
    use super::*;

    #[test]
    fn a_bx_reply_has_the_documented_bytes_and_round_trips() {
        let r = sample();
        let frame = r.encode(0x0801);
        // Header: start, length, header CRC over the first 4 bytes.
        let body_len = 1 + (2 + 32 + 8) + (2 + 8) + 2 + 2;
        assert_eq!(frame.len(), body_len + 8);
        assert_eq!(&frame[..4], &[0xC4, 0xA5, body_len as u8, 0]);
        assert_eq!(u16::from_le_bytes([frame[4], frame[5]]), crc16(&frame[..4]));
        // First handle: id, status, q0 = 0.5 (0x3F000000 LE).
        assert_eq!(&frame[6..11], &[3, 0x01, 0x01, 0x00, 0x00]);
        assert_eq!(&frame[11..13], &[0x00, 0x3F]);
        // ndicapi's check: the CRC over header + header CRC + body equals the body CRC's
        // residue property (CRC of everything including the final CRC is 0).
        assert_eq!(crc16(&frame[6..]), 0);
        let mut d = ReplyDecoder::new();
        d.feed(&frame);
        let Some(Frame::Binary(body)) = d.next_frame().unwrap() else {
            panic!("no binary frame")
        };
        assert_eq!(BxReply::decode(&body, 0x0801).unwrap(), r);
    }

    #[test]
    fn malformed_bodies_are_typed_errors() {
        let r = sample();
        let body = r.encode_body(0x0801);
        for cut in 0..body.len() {
            let e = BxReply::decode(&body[..cut], 0x0801).unwrap_err();
            assert!(matches!(e, BxError::Truncated { .. }), "cut {cut}: {e}");
        }
        let mut long = body.clone();
        long.push(0);
        assert_eq!(
            BxReply::decode(&long, 0x0801).unwrap_err(),
            BxError::Trailing { extra: 1 }
        );
        let mut bad = body.clone();
        bad[2] = 0x03;
        assert_eq!(
            BxReply::decode(&bad, 0x0801).unwrap_err(),
            BxError::BadHandleStatus { handle: 1, status: 3 }
        );
        let mut nan = body.clone();
        nan[3..7].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(
            BxReply::decode(&nan, 0x0801),
            Err(BxError::NotFinite { field: "q0", .. })
        ));
        let mut dup = body.clone();
        dup[1 + 42] = 0x01;
        assert_eq!(
            BxReply::decode(&dup, 0x0801).unwrap_err(),
            BxError::DuplicateHandle { handle: 1 }
        );
        assert!(matches!(
            BxReply::decode(&[25], 0x0801),
            Err(BxError::TooManyHandles { n: 25, .. })
        ));
        assert!(matches!(
            BxReply::decode(&body, 0x1001),
            Err(BxError::UnsupportedOption { option: 0x1001 })
        ));
    }

    #[test]
    fn system_status_bits_are_named() {
        assert_eq!(
            SystemStatus(0x12).names(),
            vec!["too much infrared", "hardware failure"]
        );
        assert!(SystemStatus(0x02).has(SystemStatus::TOO_MUCH_IR));
    }
}
