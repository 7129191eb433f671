//! libFuzzer target for the NDI Combined API parsers: the reply framer (ASCII and BX binary
//! replies on one stream, both CRCs), the BX body decoder, the ASCII reply check with the
//! `PHSR`/`PHRQ` parsers, and the emulator's command parser. The same body runs in CI as the
//! proptests `fuzz_ndi_reply_never_panics*` in `foramen-drivers` (drivers/src/ndi/mod.rs).
#![no_main]

use foramen_drivers::ndi::bx::BxReply;
use foramen_drivers::ndi::codec::{Command, Frame, ReplyDecoder, check_ascii_reply, parse_phrq, parse_phsr};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut d = ReplyDecoder::new();
    for chunk in data.chunks(7) {
        d.feed(chunk);
        for _ in 0..64 {
            match d.next_frame() {
                Ok(Some(Frame::Binary(body))) => {
                    let _ = BxReply::decode(&body, 0x0801);
                    let _ = BxReply::decode(&body, 0x0001);
                }
                Ok(Some(Frame::Ascii(line))) => {
                    if let Ok(text) = check_ascii_reply(&line) {
                        let _ = parse_phsr(&text);
                        let _ = parse_phrq(&text);
                    }
                }
                Ok(None) => break,
                Err(_) => {}
            }
        }
    }
    for line in data.split(|&b| b == b'\r') {
        let _ = Command::parse(line);
    }
});
