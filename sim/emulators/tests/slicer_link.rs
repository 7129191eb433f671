//! The OpenIGTLink endpoint against the Slicer stand-in on loopback: the needle pose and the
//! plan arrive as sent; the stand-in's faults (a corrupted CRC, a delay, a dropped connection)
//! reach the runtime as typed errors whose kind makes the stream stale, never as a panic or a
//! wrong reading.

use std::time::{Duration, Instant};

use foramen_drivers::error::{DeviceError, ErrorKind};
use foramen_drivers::igtl::{Content, DecodeError, FromSlicer, IgtlError, SlicerLink, SlicerServer, Transform};
use foramen_emulators::slicer::SlicerEmulator;
use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Ct, Line, NeedleTip, Point, Pose};

fn poll_until(link: &mut SlicerLink<std::net::TcpStream>) -> Result<FromSlicer, IgtlError> {
    let deadline = Instant::now() + Duration::from_secs(5);
    loop {
        if let Some(m) = link.poll()? {
            return Ok(m);
        }
        assert!(Instant::now() < deadline, "nothing from the stand-in within 5 s");
        std::thread::sleep(Duration::from_millis(1));
    }
}

#[test]
fn poses_and_plan_arrive_and_faults_are_typed_stale_errors() {
    let server = SlicerServer::bind("127.0.0.1:0").unwrap();
    let mut slicer = SlicerEmulator::connect(server.local_addr().unwrap()).unwrap();
    let mut link = server.accept().unwrap();

    let pose: Pose<Ct, NeedleTip> = Pose::from_parts(Vector3::new(1.0, 2.0, 3.0), UnitQuaternion::identity());
    link.send_needle_pose(7_000_000_000, &pose).unwrap();
    let lines = [Line::new(Point::new(0.0, 0.0, 0.0), Point::new(0.0, 0.0, 50.0), 1.0).unwrap()];
    link.send_plan(7_000_000_000, &lines).unwrap();
    let needle = slicer.receive(Duration::from_secs(5)).unwrap().unwrap();
    assert_eq!(needle.device_name, "needle");
    assert_eq!(needle.timestamp.to_nanos(), 7_000_000_000);
    assert_eq!(
        needle.content,
        Content::Transform(Transform::translation([-1.0, -2.0, 3.0]))
    );
    let plan = slicer.receive(Duration::from_secs(5)).unwrap().unwrap();
    let Content::Point(points) = plan.content else {
        panic!("{plan:?}")
    };
    assert_eq!(points.len(), 2);
    assert_eq!(points[1].position, [0.0, 0.0, 50.0]);

    // A corrupted CRC: a Protocol error (stale), and the next message still decodes.
    slicer.faults.corrupt_crc = true;
    slicer
        .send_transform(1, "slicer_target", Transform::translation([1.0, 1.0, 1.0]))
        .unwrap();
    slicer.faults.corrupt_crc = false;
    slicer.send_text(2, "cmd", "RESUME").unwrap();
    let err = poll_until(&mut link).unwrap_err();
    assert!(matches!(err, IgtlError::Decode(DecodeError::BadCrc { .. })), "{err}");
    assert_eq!(err.kind(), ErrorKind::Protocol);
    assert!(err.kind().is_stale_stream());
    assert!(err.to_string().contains("TRANSFORM from \"slicer_target\""), "{err}");
    assert!(matches!(poll_until(&mut link).unwrap(), FromSlicer::String { text, .. } if text == "RESUME"));

    // A delay: nothing yet, then the message.
    slicer.faults.delay = Some(Duration::from_millis(200));
    let sender = std::thread::spawn(move || {
        slicer.send_text(3, "cmd", "late").unwrap();
        slicer
    });
    assert!(link.poll().unwrap().is_none());
    let slicer = sender.join().unwrap();
    assert!(matches!(poll_until(&mut link).unwrap(), FromSlicer::String { text, .. } if text == "late"));

    // Slicer goes away: Disconnected, and the link keeps saying so.
    slicer.drop_connection();
    let err = poll_until(&mut link).unwrap_err();
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    assert_eq!(link.poll().unwrap_err().kind(), ErrorKind::Disconnected);
}
