//! Peer test: pyigtl 0.3.4 (`OpenIGTLinkClient`, standing in for 3D Slicer's connector)
//! against our OpenIGTLink endpoint (`foramen_drivers::igtl::SlicerServer` on 127.0.0.1:0).
//!
//! The endpoint sends the golden TRANSFORM (notes/drivers.md §4.1), the needle pose, the plan
//! and an X-ray; `tests/peers/igtl.py` checks them with pyigtl's decoder, prints pyigtl's own
//! bytes of the golden TRANSFORM (compared here with our encoder's) and sends a TRANSFORM and a
//! STRING back, which this test checks. One message each way has header version 2 (message id
//! and metadata). pyigtl takes its port from argv, so the test uses an
//! ephemeral port and needs no lock.

use std::io::Read;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use foramen_controller::event::{ImageArrived, ImageKind};
use foramen_drivers::XrayImage;
use foramen_drivers::igtl::codec::ENCODING_ASCII;
use foramen_drivers::igtl::{
    Content, Extended, FromSlicer, Message, MetaEntry, SlicerServer, StringBody, Timestamp, Transform, encode,
};
use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Carm, Ct, Line, NeedleTip, Point, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::image::Image;

mod common;

/// Kills the peer if the test fails before it exits.
struct Peer(Child);

impl Drop for Peer {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

fn output(child: &mut Child) -> (String, String) {
    let mut out = String::new();
    let mut err = String::new();
    if let Some(s) = child.stdout.as_mut() {
        let _ = s.read_to_string(&mut out);
    }
    if let Some(s) = child.stderr.as_mut() {
        let _ = s.read_to_string(&mut err);
    }
    (out, err)
}

fn meta(key: &str, value: &str) -> MetaEntry {
    MetaEntry {
        key: key.to_owned(),
        encoding: ENCODING_ASCII,
        value: value.to_owned(),
    }
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

#[test]
fn pyigtl_receives_pose_plan_and_xray_and_sends_a_transform_and_a_string_back() {
    let python = common::python();
    let server = SlicerServer::bind("127.0.0.1:0").unwrap();
    let port = server.local_addr().unwrap().port();
    let mut peer = Peer(
        Command::new(&python)
            .arg(common::repo_root().join("tests/peers/igtl.py"))
            .arg(port.to_string())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap(),
    );

    let deadline = Instant::now() + Duration::from_secs(20);
    let mut link = loop {
        if let Some(link) = server.try_accept().unwrap() {
            break link;
        }
        if let Ok(Some(status)) = peer.0.try_wait() {
            let (out, err) = output(&mut peer.0);
            panic!("pyigtl exited ({status}) before connecting:\n{out}\n{err}");
        }
        assert!(Instant::now() < deadline, "pyigtl did not connect within 20 s");
        std::thread::sleep(Duration::from_millis(5));
    };

    // The golden pose: RAS (10, -20.5, 300.25) is LPS (-10, 20.5, 300.25).
    let golden: Pose<Ct, NeedleTip> = Pose::from_parts(Vector3::new(-10.0, 20.5, 300.25), UnitQuaternion::identity());
    link.send_pose(1_500_000_000, "robot_ee_target", &golden).unwrap();
    let needle: Pose<Ct, NeedleTip> = Pose::from_parts(
        Vector3::new(12.5, -30.0, 250.0),
        UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::FRAC_PI_2),
    );
    link.send_needle_pose(5_000_000_000, &needle).unwrap();
    let lines = [
        Line::new(Point::new(10.0, 20.0, 30.0), Point::new(15.0, 25.0, 90.0), 1.0).unwrap(),
        Line::new(Point::new(-10.0, 20.0, 30.0), Point::new(-15.0, 25.0, 90.0), 1.0).unwrap(),
    ];
    link.send_plan(5_000_000_000, &lines).unwrap();
    let pixels: Vec<f32> = (0..48)
        .flat_map(|v| (0..64).map(move |u| (u + 100 * v) as f32))
        .collect();
    let xray = XrayImage {
        arrived: ImageArrived {
            request_id: 1,
            image_id: 1,
            view: 0,
            kind: ImageKind::Spine,
        },
        pixels: Some(Image::from_pixels(64, 48, pixels).unwrap()),
        geometry: Some(CarmGeometry::centred(64, 48, 0.194, 1020.0)),
    };
    let ct_from_carm: Pose<Ct, Carm> = Pose::identity_between();
    link.send_xray(6_000_000_000, &xray, &ct_from_carm).unwrap();
    link.send(&Message {
        device_name: "procedure".to_owned(),
        timestamp: Timestamp::from_nanos(6_500_000_000),
        extended: Some(Extended {
            message_id: 7,
            metadata: vec![meta("phase", "registration"), meta("view", "AP")],
        }),
        content: Content::String(StringBody {
            encoding: ENCODING_ASCII,
            text: "registration done".to_owned(),
        }),
    })
    .unwrap();

    let mut moved = None;
    let mut command = None;
    while moved.is_none() || command.is_none() {
        match link.poll_message() {
            Ok(Some(msg)) => {
                let extended = msg.extended.clone();
                match FromSlicer::from(msg) {
                    m @ FromSlicer::Transform { .. } => moved = Some((m, extended)),
                    FromSlicer::String { device_name, text, .. } => command = Some((device_name, text)),
                    other => panic!("unexpected {other:?}"),
                }
            }
            Ok(None) => {
                assert!(
                    Instant::now() < deadline,
                    "no TRANSFORM and STRING from pyigtl within 20 s"
                );
                std::thread::sleep(Duration::from_millis(2));
            }
            Err(e) => {
                // The peer has gone (a failed check closes its socket): show why.
                while peer.0.try_wait().ok().flatten().is_none() && Instant::now() < deadline {
                    std::thread::sleep(Duration::from_millis(10));
                }
                let (out, err) = output(&mut peer.0);
                panic!("link to pyigtl: {e}\n{out}\n{err}");
            }
        }
    }

    let status = loop {
        if let Some(status) = peer.0.try_wait().unwrap() {
            break status;
        }
        assert!(Instant::now() < deadline, "pyigtl did not exit within 20 s");
        std::thread::sleep(Duration::from_millis(10));
    };
    let (out, err) = output(&mut peer.0);
    assert!(status.success(), "pyigtl's checks failed ({status}):\n{out}\n{err}");
    assert!(
        out.contains("RECEIVED needle plan xray robot_ee_target"),
        "{out}\n{err}"
    );

    // pyigtl's bytes of the golden TRANSFORM are ours.
    let ours = encode(&Message {
        device_name: "robot_ee_target".to_owned(),
        timestamp: Timestamp::from_nanos(1_500_000_000),
        extended: None,
        content: Content::Transform(Transform::translation([10.0, -20.5, 300.25])),
    })
    .unwrap();
    assert_eq!(ours.len(), 106);
    let theirs = out
        .lines()
        .find_map(|l| l.strip_prefix("GOLDEN "))
        .unwrap_or_else(|| panic!("no GOLDEN line:\n{out}"));
    assert_eq!(theirs, hex(&ours));
    assert_eq!(&theirs[100..116], "97c84a310984243c");

    // What pyigtl sent back: 90° about z and (5, 6, 7) in RAS; STRING "PAUSE at L4".
    let Some((moved, extended)) = &moved else {
        unreachable!()
    };
    // Header version 2 from pyigtl: message id and metadata in its order.
    assert_eq!(
        extended,
        &Some(Extended {
            message_id: 42,
            metadata: vec![meta("frame", "RAS"), meta("source", "pyigtl")],
        })
    );
    let FromSlicer::Transform {
        device_name,
        timestamp,
        ras,
    } = moved
    else {
        unreachable!()
    };
    assert_eq!(device_name, "slicer_target");
    assert_eq!(timestamp.to_nanos(), 2_250_000_000);
    assert_eq!(
        ras.rows,
        [[0.0, -1.0, 0.0, 5.0], [1.0, 0.0, 0.0, 6.0], [0.0, 0.0, 1.0, 7.0]]
    );
    let in_ct: Pose<Ct, NeedleTip> = moved.pose_in_ct().unwrap().unwrap();
    assert!((in_ct.translation() - Vector3::new(-5.0, -6.0, 7.0)).norm() < 1e-9);
    // S·Rz(90°)·S = Rz(90°): a rotation about the axis the flip keeps is unchanged.
    let expected_rotation = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), core::f64::consts::FRAC_PI_2);
    assert!(in_ct.rotation().angle_to(&expected_rotation) < 1e-6);
    assert_eq!(command, Some(("cmd".to_owned(), "PAUSE at L4".to_owned())));
}
