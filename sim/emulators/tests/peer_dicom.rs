//! Our DICOM Storage SCP against a real Storage SCU: pynetdicom 3.0.4 with pydicom 3.0.2 and
//! numpy, run as `tests/peers/dicom.py` with the peers' venv. The script builds an XA image
//! with its geometry tags, associates with the SCP (bound here on `127.0.0.1:0`, the actual
//! port passed as argv, so tests may run in parallel), sends C-ECHO then C-STORE and checks
//! that both answer 0x0000, then stores the same image as DX (0x0000) and as CT (refused,
//! 0x0122); this test checks what the SCP received: the pixels, the detector geometry, the
//! source–patient distance and the positioner angles, and the CT refusal.

use std::process::Command;
use std::sync::mpsc::channel;
use std::time::Duration;

use foramen_drivers::dicom::scp::{ScpConfig, ScpEvent, StorageScp};
use foramen_drivers::dicom::{DicomError, XA_IMAGE_STORAGE};

mod common;

#[test]
fn pynetdicom_echoes_and_stores_an_xa_image_that_our_scp_reads_whole() {
    let (tx, rx) = channel();
    let scp = StorageScp::bind(
        "127.0.0.1:0".parse().expect("addr"),
        ScpConfig {
            read_timeout: Duration::from_secs(10),
            ..ScpConfig::default()
        },
        tx,
    )
    .expect("bind");
    let out = Command::new(common::python())
        .arg(common::repo_root().join("tests/peers/dicom.py"))
        .arg(scp.local_addr().port().to_string())
        .output()
        .expect("run the peer");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success() && stdout.contains("PEER OK"),
        "peer failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    for line in ["echo 0x0000", "store 0x0000", "dx 0x0000", "ct 0x0122"] {
        assert!(stdout.contains(line), "no {line:?} in:\n{stdout}");
    }
    let mut echoed = false;
    let image = loop {
        match rx.recv_timeout(Duration::from_secs(10)).expect("an SCP event") {
            ScpEvent::Echo { calling_ae } => {
                assert_eq!(calling_ae, "PYNETDICOM");
                echoed = true;
            }
            ScpEvent::Stored { image, calling_ae } => {
                assert_eq!(calling_ae, "PYNETDICOM");
                break *image;
            }
            other => panic!("unexpected SCP event {other:?}"),
        }
    };
    assert!(echoed, "the C-ECHO came first");
    assert_eq!(image.sop_class_uid, XA_IMAGE_STORAGE);
    assert_eq!(image.sop_instance_uid, "2.25.31415926535");
    let g = image.xray.geometry;
    assert_eq!((g.width, g.height, g.pixel_mm, g.sdd_mm), (64, 48, 0.154, 1150.0));
    assert_eq!((g.cu, g.cv), (31.5, 23.5));
    assert_eq!(image.sod_mm, Some(800.0));
    let a = image.xray.metadata.positioner.expect("angles");
    assert_eq!((a.primary_deg, a.secondary_deg), (-30.5, 2.0));
    let px = &image.xray.image.pixels;
    assert_eq!(px.len(), 64 * 48);
    for v in 0..48 {
        for u in 0..64 {
            assert_eq!(px[v * 64 + u], (7 * u + 100 * v + 3) as f32, "pixel ({u}, {v})");
        }
    }
    // The DX copy is stored, the CT one refused naming its SOP class.
    match rx.recv_timeout(Duration::from_secs(10)).expect("the DX event") {
        ScpEvent::Stored { image, .. } => {
            assert_eq!(image.sop_class_uid, "1.2.840.10008.5.1.4.1.1.1.1");
            assert_eq!(&image.xray.image.pixels, px);
        }
        other => panic!("DX: {other:?}"),
    }
    match rx.recv_timeout(Duration::from_secs(10)).expect("the CT event") {
        ScpEvent::Refused {
            sop_instance_uid,
            error,
        } => {
            assert_eq!(sop_instance_uid, "2.25.31415926535.6");
            assert!(
                matches!(error, DicomError::UnsupportedSopClass { ref uid, .. } if uid == "1.2.840.10008.5.1.4.1.1.2"),
                "{error}"
            );
        }
        other => panic!("CT: {other:?}"),
    }
    // The association was released cleanly: no failure event follows.
    assert!(rx.recv_timeout(Duration::from_millis(300)).is_err());
    scp.shutdown();
}
