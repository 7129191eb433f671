//! The C-arm emulator pushing to our Storage SCP on loopback: what arrives (pixels, geometry,
//! angles) equals what was sent, through the SCP's channel and through the push C-arm driver
//! (the `Carm` trait); the fault switches give typed errors and a stale C-arm, never a panic.

use std::net::SocketAddr;
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use foramen_controller::event::ImageKind;
use foramen_drivers::dicom::push::{CarmPrompt, PushCarm, PushCarmError};
use foramen_drivers::dicom::scp::{ScpConfig, ScpEvent, StorageScp};
use foramen_drivers::dicom::{DicomError, ReceivedImage, StoreStatus};
use foramen_drivers::{Carm, DeviceError, ErrorKind, ImageRequest};
use foramen_emulators::carm::{CarmEmulator, CarmEmulatorConfig, CarmEmulatorError, SimCarm};
use foramen_sim::carm::CarmSettings;

fn settings() -> CarmSettings {
    // 96 × 96 pixels of 3.1 mm: small and quick.
    CarmSettings {
        detector_scale: 0.0625,
        ..CarmSettings::default()
    }
}

fn scp() -> (StorageScp, Receiver<ScpEvent>) {
    let (tx, rx) = channel();
    let scp = StorageScp::bind(
        "127.0.0.1:0".parse().expect("addr"),
        ScpConfig {
            read_timeout: Duration::from_secs(5),
            ..ScpConfig::default()
        },
        tx,
    )
    .expect("bind");
    (scp, rx)
}

fn emulator() -> CarmEmulator<SimCarm> {
    let s = settings();
    CarmEmulator::new(SimCarm::new(s.clone()), CarmEmulatorConfig::for_settings(&s))
}

fn next_event(rx: &Receiver<ScpEvent>) -> ScpEvent {
    rx.recv_timeout(Duration::from_secs(10))
        .expect("an SCP event within 10 s")
}

fn stored(rx: &Receiver<ScpEvent>) -> (ReceivedImage, String) {
    loop {
        match next_event(rx) {
            ScpEvent::Stored { image, calling_ae } => return (*image, calling_ae),
            ScpEvent::Echo { .. } => {}
            other => panic!("expected an image, got {other:?}"),
        }
    }
}

fn request(id: u32, view: u8, kind: ImageKind) -> ImageRequest {
    ImageRequest {
        request_id: id,
        view,
        kind,
    }
}

#[test]
fn echo_then_images_in_three_views_arrive_as_they_were_sent() {
    let (scp, rx) = scp();
    let addr: SocketAddr = scp.local_addr();
    let mut emu = emulator();
    assert_eq!(emu.echo(addr).expect("echo"), 0x0000);
    assert!(matches!(next_event(&rx), ScpEvent::Echo { calling_ae } if calling_ae == "CIOS_FUSION"));
    let side = settings().side_view_deg;
    for (view, angle) in [(0u8, 0.0), (1, side), (2, -side)] {
        emu.position(0, view).expect("position");
        let kind = if view == 1 {
            ImageKind::Device { config: 0 }
        } else {
            ImageKind::Spine
        };
        let sent = emu
            .acquire_and_push(0, &request(u32::from(view) + 1, view, kind), addr)
            .expect("push");
        assert_eq!(sent.status, 0x0000, "{:?}", sent.error_comment);
        let (got, ae) = stored(&rx);
        assert_eq!(ae, "CIOS_FUSION");
        assert_eq!(got.sop_instance_uid, sent.sop_instance_uid);
        assert_eq!(got.sop_class_uid, foramen_drivers::dicom::XA_IMAGE_STORAGE);
        let (g, s) = (got.xray.geometry, sent.geometry);
        assert_eq!((g.width, g.height), (96, 96));
        assert_eq!((g.width, g.height, g.sdd_mm), (s.width, s.height, s.sdd_mm));
        // A decimal string holds 16 characters: 3.1040000000000005 mm is sent as 3.104.
        assert!(
            (g.pixel_mm - s.pixel_mm).abs() < 1e-12,
            "{} vs {}",
            g.pixel_mm,
            s.pixel_mm
        );
        assert_eq!((g.cu, g.cv), (s.cu, s.cv), "centred principal point");
        assert_eq!(got.sod_mm, Some(settings().source_to_iso_mm));
        let a = got.xray.metadata.positioner.expect("positioner angles");
        assert_eq!((a.primary_deg, a.secondary_deg), (angle, 0.0));
        assert_eq!(got.xray.image.pixels, sent.sent_pixels, "pixels equal what was sent");
        let (lo, hi) = sent
            .sent_pixels
            .iter()
            .fold((f32::MAX, f32::MIN), |(l, h), v| (l.min(*v), h.max(*v)));
        assert!(hi > lo, "a real image, not a flat one");
    }
    scp.shutdown();
}

#[test]
fn the_push_carm_answers_the_controllers_requests_through_the_carm_trait() {
    let (scp, rx) = scp();
    let addr = scp.local_addr();
    let (ptx, prx) = channel();
    let mut carm = PushCarm::new(rx, ptx);
    let mut emu = emulator();
    carm.position(0, 1).expect("position");
    carm.request_image(1_000, &request(41, 1, ImageKind::Spine))
        .expect("request");
    // The "operator": moves the C-arm and takes the shot when prompted.
    for p in prx.try_iter() {
        match p {
            CarmPrompt::Position { view } => emu.position(0, view).expect("position"),
            CarmPrompt::Acquire(r) => {
                let sent = emu.acquire_and_push(0, &r, addr).expect("push");
                assert_eq!(sent.status, 0);
            }
        }
    }
    let t0 = Instant::now();
    let img = loop {
        if let Some(i) = carm.poll_image(2_000).expect("poll") {
            break i;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no image");
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(
        (img.arrived.request_id, img.arrived.view, img.arrived.image_id),
        (41, 1, 1)
    );
    assert_eq!(img.geometry.expect("geometry").width, 96);
    assert_eq!(img.pixels.expect("pixels").pixels.len(), 96 * 96);
    scp.shutdown();
}

#[test]
fn a_corrupted_geometry_tag_is_refused_naming_the_tag_and_the_request_is_lost() {
    let (scp, rx) = scp();
    let addr = scp.local_addr();
    let (ptx, _prx) = channel();
    let mut carm = PushCarm::new(rx, ptx);
    let mut emu = emulator();
    emu.faults.corrupt_geometry = true;
    carm.request_image(0, &request(9, 0, ImageKind::Spine))
        .expect("request");
    let sent = emu
        .acquire_and_push(0, &request(9, 0, ImageKind::Spine), addr)
        .expect("push");
    assert_eq!(sent.status, StoreStatus::NotAnXray.code(), "0xC001");
    let comment = sent.error_comment.expect("an ErrorComment");
    assert!(comment.contains("DistanceSourceToDetector"), "{comment}");
    let t0 = Instant::now();
    let e = loop {
        match carm.poll_image(1) {
            Err(e) => break e,
            Ok(None) => {
                assert!(t0.elapsed() < Duration::from_secs(10), "no refusal");
                std::thread::sleep(Duration::from_millis(5));
            }
            Ok(Some(i)) => panic!("a corrupt image was delivered: {:?}", i.arrived),
        }
    };
    assert_eq!(e.kind(), ErrorKind::Protocol);
    assert!(e.kind().is_stale_stream());
    let PushCarmError::Refused {
        request_id: Some(9),
        source: DicomError::Image(inner),
    } = &e
    else {
        panic!("{e}")
    };
    assert!(
        inner.to_string().contains("DistanceSourceToDetector (0018,1110)"),
        "{inner}"
    );
    assert!(carm.open_requests().is_empty());
    scp.shutdown();
}

#[test]
fn a_dropped_association_is_a_lost_transfer_and_a_disconnected_carm() {
    let (scp, rx) = scp();
    let addr = scp.local_addr();
    let (ptx, _prx) = channel();
    let mut carm = PushCarm::new(rx, ptx);
    let mut emu = emulator();
    emu.faults.drop_association = true;
    carm.request_image(0, &request(12, 0, ImageKind::Spine))
        .expect("request");
    let e = emu
        .acquire_and_push(0, &request(12, 0, ImageKind::Spine), addr)
        .expect_err("dropped");
    assert!(matches!(e, CarmEmulatorError::Dropped), "{e}");
    let t0 = Instant::now();
    let e = loop {
        match carm.poll_image(1) {
            Err(e) => break e,
            Ok(None) => {
                assert!(t0.elapsed() < Duration::from_secs(10), "no failure reported");
                std::thread::sleep(Duration::from_millis(5));
            }
            Ok(Some(i)) => panic!("a cut-off image was delivered: {:?}", i.arrived),
        }
    };
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");
    assert!(e.kind().is_stale_stream(), "the runtime marks the C-arm stale");
    assert!(
        matches!(
            e,
            PushCarmError::TransferLost {
                request_id: Some(12),
                ..
            }
        ),
        "{e}"
    );
    // The SCP goes on serving: the next push arrives.
    emu.faults.drop_association = false;
    carm.request_image(5, &request(13, 0, ImageKind::Spine))
        .expect("request");
    assert_eq!(
        emu.acquire_and_push(0, &request(13, 0, ImageKind::Spine), addr)
            .expect("push")
            .status,
        0
    );
    let t0 = Instant::now();
    let img = loop {
        if let Some(i) = carm.poll_image(6).expect("poll") {
            break i;
        }
        assert!(t0.elapsed() < Duration::from_secs(10), "no image");
        std::thread::sleep(Duration::from_millis(5));
    };
    assert_eq!(img.arrived.request_id, 13);
    scp.shutdown();
}

#[test]
fn a_delayed_push_arrives_late_but_whole() {
    let (scp, rx) = scp();
    let addr = scp.local_addr();
    let mut emu = emulator();
    emu.faults.delay = Some(Duration::from_millis(300));
    let t0 = Instant::now();
    let sent = emu
        .acquire_and_push(0, &request(1, 0, ImageKind::Spine), addr)
        .expect("push");
    let took = t0.elapsed();
    assert!(took >= Duration::from_millis(300), "{took:?}");
    let (got, _) = stored(&rx);
    assert_eq!(got.xray.image.pixels, sent.sent_pixels);
    // No SCP listening: a typed association error, not a panic.
    let gone = scp.local_addr();
    scp.shutdown();
    emu.faults.delay = None;
    emu.config.timeout = Duration::from_secs(2);
    let e = emu
        .acquire_and_push(0, &request(2, 0, ImageKind::Spine), gone)
        .expect_err("nobody listening");
    assert!(matches!(e, CarmEmulatorError::Associate { .. }), "{e}");
}

#[test]
fn non_integer_pixels_are_rescaled_and_read_back_through_the_rescale() {
    let (scp, rx) = scp();
    let addr = scp.local_addr();
    let mut emu = emulator();
    let g = settings().detector();
    let img = foramen_imaging::image::Image {
        width: g.width,
        height: g.height,
        pixels: (0..g.width * g.height).map(|i| (i as f32) * 0.37 - 12.5).collect(),
    };
    let sent = emu.push(&img, &g, (-30.5, 2.0), addr).expect("push");
    assert_eq!(sent.status, 0);
    let (got, _) = stored(&rx);
    assert_eq!(got.xray.image.pixels, sent.sent_pixels);
    let span = 0.37 * (g.width * g.height) as f32;
    for (a, b) in img.pixels.iter().zip(&got.xray.image.pixels) {
        assert!((a - b).abs() <= span / 65535.0, "{a} vs {b}");
    }
    let a = got.xray.metadata.positioner.expect("angles");
    assert_eq!((a.primary_deg, a.secondary_deg), (-30.5, 2.0));
    assert!(matches!(
        rx.recv_timeout(Duration::from_millis(200)),
        Err(std::sync::mpsc::RecvTimeoutError::Timeout)
    ));
    scp.shutdown();
}
