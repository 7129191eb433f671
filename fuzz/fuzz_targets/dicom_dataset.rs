//! libFuzzer target for the readers of DICOM objects a C-arm sends: a C-STORE dataset in
//! Explicit and Implicit VR Little Endian (our length pre-check, then dicom-object, then the
//! X-ray geometry and pixel rules), and a Part 10 file as the folder watcher reads it. The same
//! bodies run in CI as the proptests `fuzz_dicom_dataset_never_panics*` (drivers/src/dicom/mod.rs)
//! and `fuzz_part10_never_panics*` (drivers/src/dicom/watcher.rs).
#![no_main]

use std::path::Path;

use foramen_drivers::dicom::watcher::read_part10;
use foramen_drivers::dicom::{EXPLICIT_VR_LE, IMPLICIT_VR_LE, decode_dataset};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = decode_dataset(data, EXPLICIT_VR_LE, "fuzz", None);
    let _ = decode_dataset(data, IMPLICIT_VR_LE, "fuzz", None);
    let _ = read_part10(data, Path::new("fuzz.dcm"));
});
