//! OpenIGTLink, the link to 3D Slicer (the planner's scene: the paper's planner is a Slicer
//! module whose transform nodes `needle`, `robot_ee_target`, … are matched to OpenIGTLink
//! device names).
//!
//! * [`codec`]: the sans-I/O wire format (header versions 1 and 2, TRANSFORM, POINT, IMAGE,
//!   STRING, STATUS, anything else raw) and a streaming [`FrameDecoder`];
//! * [`convert`]: TRANSFORM ↔ the project's typed [`Pose`](foramen_geometry::Pose);
//! * [`link`]: the session with Slicer over any [`Transport`](crate::transport::Transport)
//!   ([`SlicerLink`]) and the TCP server Slicer connects to ([`SlicerServer`], port 18944).
//!
//! Checked against `pyigtl` 0.3.4 (`sim/emulators/tests/peer_igtl.rs`) and the golden
//! TRANSFORM of the driver notes (a unit test in [`codec`]).

pub mod codec;
pub mod convert;
mod crc64;
pub mod link;

pub use codec::{
    Content, Coordinates, DecodeError, EncodeError, Endian, Extended, FrameDecoder, Header, ImageBody, Message,
    MetaEntry, PointItem, ScalarType, StatusBody, StringBody, Timestamp, Transform, decode, decode_body, encode,
};
pub use convert::PoseConversionError;
pub use crc64::crc64;
pub use link::{DEFAULT_PORT, FromSlicer, IgtlError, SlicerLink, SlicerServer};

/// The body of the `igtl_decode` fuzz target (and of the proptest that runs it in CI): feeds
/// arbitrary bytes to every decoder, which must return, never panic.
///
/// `data` goes to [`decode`] whole, to a [`FrameDecoder`] in chunks cut where its first byte
/// says, to every content decoder directly (past the CRC, which random bytes never match),
/// and as the body of a header-version-2 message with a correct CRC (so the extended header
/// and metadata parsers see it).
pub fn fuzz_decode(data: &[u8]) {
    let _ = decode(data);
    let step = usize::from(data.first().copied().unwrap_or(1)).max(1);
    let mut frames = FrameDecoder::new();
    for chunk in data.chunks(step) {
        frames.push(chunk);
        while let Some(result) = frames.next_message() {
            if result == Err(DecodeError::Desynchronised) {
                break;
            }
        }
    }
    for type_name in ["TRANSFORM", "POINT", "IMAGE", "STRING", "STATUS", "OTHER"] {
        let _ = Content::decode(type_name, data);
        let header = Header {
            version: 2,
            type_name: type_name.to_owned(),
            device_name: "fuzz".to_owned(),
            timestamp: Timestamp::default(),
            body_size: data.len() as u64,
            crc: crc64(data),
        };
        if let Ok(msg) = decode_body(&header, data) {
            // What decodes must encode again.
            let _ = encode(&msg);
        }
    }
}

#[cfg(test)]
mod tests {
    use proptest::prelude::*;

    use super::codec::{HEADER_SIZE, encode};
    use super::{Content, Message, Timestamp, Transform, fuzz_decode};

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(2000))]

        #[test]
        fn fuzz_igtl_decode_never_panics(data in proptest::collection::vec(any::<u8>(), 0..600)) {
            fuzz_decode(&data);
        }

        #[test]
        fn fuzz_igtl_decode_never_panics_on_mutated_messages(
            flips in proptest::collection::vec((0usize..200, any::<u8>()), 1..6),
            cut in 0usize..200,
            v2 in any::<bool>(),
        ) {
            let msg = Message {
                device_name: "needle".to_owned(),
                timestamp: Timestamp::from_nanos(1_500_000_000),
                extended: v2.then(Default::default),
                content: Content::Transform(Transform::translation([1.0, 2.0, 3.0])),
            };
            let mut bytes = encode(&msg).unwrap();
            for (at, x) in flips {
                let n = bytes.len();
                bytes[at % n] ^= x;
            }
            bytes.truncate(HEADER_SIZE.max(cut));
            fuzz_decode(&bytes);
            fuzz_decode(&bytes[HEADER_SIZE.min(bytes.len())..]);
        }
    }
}
