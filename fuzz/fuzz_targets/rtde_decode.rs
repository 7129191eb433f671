//! RTDE framing and parsing (both directions, and a data package unpacked in a recipe's
//! order) on arbitrary bytes, fed in 7-byte chunks: it must never panic. The same body runs in
//! CI as the proptest `fuzz_rtde_decode_never_panics` (drivers/src/ur/tests.rs), which also
//! drives the `UrRobot` driver with the bytes after a good handshake.
#![no_main]

use foramen_drivers::ur::rtde::{ClientMessage, ControllerMessage, Decoder, FieldType, decode_values};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let mut d = Decoder::new();
    for chunk in data.chunks(7) {
        d.feed(chunk);
        while let Ok(Some(raw)) = d.next_frame() {
            let _ = ControllerMessage::parse(&raw);
            let _ = ClientMessage::parse(&raw, 1);
            let _ = ClientMessage::parse(&raw, 2);
            if let Some((&r, rest)) = raw.payload.split_first() {
                let _ = decode_values(r, &[FieldType::Double, FieldType::Vector6d, FieldType::Int32], rest);
            }
        }
    }
});
