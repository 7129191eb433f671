//! libFuzzer target for the OpenIGTLink decoders: whole-message `decode`, the streaming
//! `FrameDecoder` (chunked), every content decoder (TRANSFORM, POINT, IMAGE, STRING, STATUS)
//! past the CRC, and the header-version-2 extended header and metadata parsers under a correct
//! CRC; what decodes is encoded again. The same body (`foramen_drivers::igtl::fuzz_decode`)
//! runs in CI as the proptests `fuzz_igtl_decode_never_panics*` in `foramen-drivers`
//! (drivers/src/igtl/mod.rs).
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    foramen_drivers::igtl::fuzz_decode(data);
});
