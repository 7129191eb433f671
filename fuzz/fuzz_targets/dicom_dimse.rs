//! libFuzzer target for the DIMSE command-set decoder (C-STORE / C-ECHO requests and
//! responses, Implicit VR Little Endian, group 0000). The same body runs in CI as the proptests
//! `fuzz_dimse_command_never_panics*` in `foramen-drivers` (drivers/src/dicom/dimse.rs).
#![no_main]

use foramen_drivers::dicom::dimse::decode_command;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = decode_command(data);
});
