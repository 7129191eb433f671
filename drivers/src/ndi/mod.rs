//! NDI Combined API (Polaris Vega over TCP port 8765, Spectra/Vicra over serial): a sans-I/O
//! codec ([`codec`]: CRC-16/ARC, commands, the reply framer, `ERRORxx`; [`bx`]: the BX binary
//! reply) and the driver ([`driver::NdiTracker`], generic over its byte transport,
//! implementing [`crate::Tracker`]).
//!
//! Implemented: `INIT`, `COMM` (serial), `PHSR`/`PHF`/`PHRQ`, `PVWR` of a ROM file (1024 B in
//! 16 × 64 B chunks as ndicapi writes it), `PINIT`, `PENA`, `TSTART`/`TSTOP`, `BX` with
//! option 0x0001 (+0x0800); the emulator side parses the CRC-less space form too. Not
//! implemented: the TX ASCII reply, BX options 0x0002/0x0004/0x0008/0x1000 (a typed error),
//! BX2, a serial break/reset. Byte layouts: docs/drivers.md.

pub mod bx;
pub mod codec;
pub mod driver;

pub use bx::{BxError, BxHandle, BxReply, HandleStatus, SystemStatus, Transform};
pub use codec::{CodecError, Command, Frame, Priority, ReplyDecoder, crc16};
#[cfg(unix)]
pub use driver::open_serial;
pub use driver::{NdiConfig, NdiError, NdiTracker, ToolRole, connect_tcp};

#[cfg(test)]
mod fuzz_tests {
    use proptest::prelude::*;

    use super::bx::BxReply;
    use super::codec::{Command, ReplyDecoder};

    /// The body of the `ndi_reply` fuzz target: frame replies, check and parse each.
    pub(crate) fn ndi_reply_body(data: &[u8]) {
        let mut d = ReplyDecoder::new();
        for chunk in data.chunks(7) {
            d.feed(chunk);
            for _ in 0..64 {
                match d.next_frame() {
                    Ok(Some(super::Frame::Binary(body))) => {
                        let _ = BxReply::decode(&body, 0x0801);
                        let _ = BxReply::decode(&body, 0x0001);
                    }
                    Ok(Some(super::Frame::Ascii(line))) => {
                        if let Ok(text) = super::codec::check_ascii_reply(&line) {
                            let _ = super::codec::parse_phsr(&text);
                            let _ = super::codec::parse_phrq(&text);
                        }
                    }
                    Ok(None) => break,
                    Err(_) => {}
                }
            }
        }
        // And the emulator's command parser on the same bytes.
        for line in data.split(|&b| b == b'\r') {
            let _ = Command::parse(line);
        }
    }

    fn valid_frames() -> Vec<u8> {
        let mut v = super::bx::tests_support::sample().encode(0x0801);
        super::codec::encode_reply("OKAY", &mut v);
        super::codec::encode_reply("0201031020031", &mut v);
        Command::Bx(0x0801).encode(&mut v);
        v
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]

        #[test]
        fn fuzz_ndi_reply_never_panics(data in proptest::collection::vec(any::<u8>(), 0..600)) {
            ndi_reply_body(&data);
        }

        #[test]
        fn fuzz_ndi_reply_never_panics_on_mutated_frames(
            flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..8),
            cut in any::<usize>(),
        ) {
            let mut v = valid_frames();
            for (at, x) in flips {
                let n = v.len();
                v[at % n] ^= x;
            }
            let n = v.len();
            v.truncate(cut % (n + 1));
            ndi_reply_body(&v);
        }
    }
}
