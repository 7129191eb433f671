//! libFuzzer target for the Storage SCP's association loop: arbitrary bytes after the
//! negotiation, read as PDUs (our framing, dicom-ul's PDU parser), P-DATA values reassembled into
//! DIMSE commands and datasets. The same body runs in CI as the proptests
//! `fuzz_scp_*_never_panics` in `foramen-drivers` (drivers/src/dicom/scp.rs).
#![no_main]

use std::sync::mpsc::channel;

use foramen_drivers::dicom::EXPLICIT_VR_LE;
use foramen_drivers::dicom::scp::{PduStream, serve_link};
use foramen_drivers::transport::{Step, Transcript};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let (tx, rx) = channel();
    let mut link = PduStream::new(Transcript::new([Step::Reply(data.to_vec())]), 16_384);
    serve_link(&mut link, "fuzz", "FUZZ", &[(1, EXPLICIT_VR_LE.to_owned())], &tx);
    drop(tx);
    for _ in rx.iter() {}
});
