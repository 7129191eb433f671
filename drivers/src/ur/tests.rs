//! Codec, transcript and fuzz tests of the UR protocols.

use foramen_controller::event::RobotMode;
use proptest::prelude::*;

use super::rtde::{
    ClientMessage, ControllerMessage, Decoder, Direction, FieldType, PackageType, RawPackage, RecipeField, RtdeError,
    Value, decode_values, encode_values, field_type,
};
use super::{Dashboard, DashboardError, OUTPUT_NAMES, SCRIPT, SCRIPT_MARKER, UrConfig, UrError, UrRobot, input_names};
use crate::transport::{Step, Transcript};
use crate::{DeviceError, ErrorKind, Robot};

/// A package written by hand: size (header included), type, payload.
fn pkg(kind: u8, payload: &[u8]) -> Vec<u8> {
    let n = payload.len() + 3;
    let mut v = vec![(n >> 8) as u8, n as u8, kind];
    v.extend_from_slice(payload);
    v
}

#[test]
fn encodes_the_notes_verified_byte_examples() {
    let mut out = Vec::new();
    ClientMessage::RequestProtocolVersion(2).encode(&mut out).unwrap();
    assert_eq!(out, [0x00, 0x05, 0x56, 0x00, 0x02]);
    out.clear();
    ClientMessage::Start.encode(&mut out).unwrap();
    assert_eq!(out, [0x00, 0x03, 0x53]);
    let mut d = Decoder::new();
    d.feed(&[0x00, 0x04, 0x56, 0x01, 0x00, 0x04]);
    let raw = d.next_frame().unwrap().unwrap();
    assert_eq!(
        ControllerMessage::parse(&raw).unwrap(),
        ControllerMessage::ProtocolVersion { accepted: true }
    );
    assert_eq!(d.next_frame().unwrap(), None, "half a header waits for more bytes");
    d.feed(&[0x53, 0x01]);
    let raw = d.next_frame().unwrap().unwrap();
    assert_eq!(
        ControllerMessage::parse(&raw).unwrap(),
        ControllerMessage::Start { accepted: true }
    );
    assert_eq!(d.buffered(), 0);
}

#[test]
fn the_ur_rtde_trailing_comma_is_no_empty_name_and_unknown_names_are_not_found() {
    let raw = RawPackage {
        kind: PackageType::SetupOutputs,
        payload: [&500.0f64.to_be_bytes()[..], b"timestamp,actual_q,"].concat(),
    };
    let ClientMessage::SetupOutputs { frequency, names } = ClientMessage::parse(&raw, 2).unwrap() else {
        panic!("not a setup")
    };
    assert_eq!(frequency, Some(500.0));
    assert_eq!(names, ["timestamp", "actual_q"]);
    assert_eq!(field_type("actual_q", Direction::Output), Some(FieldType::Vector6d));
    assert_eq!(
        field_type("input_int_register_25", Direction::Input),
        Some(FieldType::Int32)
    );
    assert_eq!(field_type("output_int_register_25", Direction::Input), None);
    assert_eq!(field_type("input_double_register_48", Direction::Input), None);
    assert_eq!(field_type("bogus", Direction::Output), None);
    // A reply with NOT_FOUND and IN_USE round-trips.
    let m = ControllerMessage::InputSetup {
        recipe: 3,
        fields: vec![
            RecipeField::Type(FieldType::Int32),
            RecipeField::NotFound,
            RecipeField::InUse,
        ],
    };
    let mut out = Vec::new();
    m.encode(&mut out).unwrap();
    assert_eq!(out, pkg(b'I', b"\x03INT32,NOT_FOUND,IN_USE"));
    let mut d = Decoder::new();
    d.feed(&out);
    assert_eq!(ControllerMessage::parse(&d.next_frame().unwrap().unwrap()).unwrap(), m);
}

#[test]
fn malformed_packages_give_typed_errors() {
    let mut d = Decoder::new();
    d.feed(&[0x00, 0x02, 0x56]);
    assert_eq!(d.next_frame(), Err(RtdeError::BadSize(2)));
    let mut d = Decoder::new();
    d.feed(&[0x00, 0x03, b'x']);
    assert_eq!(d.next_frame(), Err(RtdeError::UnknownType(b'x')));
    let raw = RawPackage {
        kind: PackageType::GetUrcontrolVersion,
        payload: vec![0; 15],
    };
    let e = ControllerMessage::parse(&raw).unwrap_err();
    assert!(
        e.to_string().contains("controller version reply: payload is 15 bytes"),
        "{e}"
    );
    let raw = RawPackage {
        kind: PackageType::SetupOutputs,
        payload: b"\x01DOUBLE,FLOAT".to_vec(),
    };
    assert_eq!(
        ControllerMessage::parse(&raw),
        Err(RtdeError::UnknownFieldType("FLOAT".into()))
    );
    assert!(matches!(
        decode_values(1, &[FieldType::Double], &[0; 7]),
        Err(RtdeError::DataLength {
            recipe: 1,
            got: 7,
            expected: 8
        })
    ));
    let mut out = Vec::new();
    assert!(matches!(
        encode_values(1, &[FieldType::Double], &[Value::Int32(1)], &mut out),
        Err(RtdeError::ValueType { index: 0, .. })
    ));
}

#[test]
fn values_round_trip_in_recipe_order() {
    let types = [
        FieldType::Double,
        FieldType::Vector6d,
        FieldType::Vector3d,
        FieldType::Uint32,
        FieldType::Int32,
        FieldType::Uint64,
        FieldType::Vector6Int32,
        FieldType::Vector6Uint32,
        FieldType::Uint8,
        FieldType::Bool,
    ];
    let values = [
        Value::Double(1.5),
        Value::Vector6d([1.0, -2.0, 3.0, 4.0, 5.0, 6.5]),
        Value::Vector3d([0.1, 0.2, 0.3]),
        Value::Uint32(7),
        Value::Int32(-7),
        Value::Uint64(1 << 40),
        Value::Vector6Int32([-1, 2, -3, 4, -5, 6]),
        Value::Vector6Uint32([1, 2, 3, 4, 5, 6]),
        Value::Uint8(9),
        Value::Bool(true),
    ];
    let mut out = Vec::new();
    encode_values(1, &types, &values, &mut out).unwrap();
    assert_eq!(out.len(), types.iter().map(|t| t.size()).sum::<usize>());
    assert_eq!(&out[..8], &1.5f64.to_be_bytes(), "big-endian, no padding");
    assert_eq!(decode_values(1, &types, &out).unwrap(), values);
}

fn output_reply() -> Vec<u8> {
    pkg(
        b'O',
        b"\x01DOUBLE,VECTOR6D,VECTOR6D,VECTOR6D,INT32,INT32,UINT32,UINT32,UINT32,INT32",
    )
}

fn handshake(major: u32, hz: f64) -> Vec<Step> {
    let mut version = Vec::new();
    for v in [major, 12, 0, 1101534u32] {
        version.extend_from_slice(&v.to_be_bytes());
    }
    let outputs = [&hz.to_be_bytes()[..], OUTPUT_NAMES.join(",").as_bytes()].concat();
    vec![
        Step::Expect(vec![0x00, 0x05, 0x56, 0x00, 0x02]),
        Step::Reply(vec![0x00, 0x04, 0x56, 0x01]),
        Step::Expect(vec![0x00, 0x03, 0x76]),
        Step::Reply(pkg(b'v', &version)),
        Step::Expect(pkg(b'O', &outputs)),
        Step::Reply(output_reply()),
        Step::Expect(pkg(b'I', input_names().join(",").as_bytes())),
        Step::Reply(pkg(
            b'I',
            b"\x02INT32,INT32,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE",
        )),
        Step::Expect(vec![0x00, 0x03, 0x53]),
        Step::Reply(vec![0x00, 0x04, 0x53, 0x01]),
    ]
}

struct State {
    t: f64,
    q: [f64; 6],
    robot_mode: i32,
    safety_mode: i32,
    bits: u32,
    runtime: u32,
    /// `output_int_register_24`: the counter the program took.
    ack: i32,
}

fn state(s: &State) -> Vec<u8> {
    let mut p = vec![1u8];
    p.extend_from_slice(&s.t.to_be_bytes());
    for v in s.q.iter().chain(&[0.1; 6]).chain(&[0.5, 0.0, 0.8, 0.0, 3.0, 0.0]) {
        p.extend_from_slice(&v.to_be_bytes());
    }
    p.extend_from_slice(&s.robot_mode.to_be_bytes());
    p.extend_from_slice(&s.safety_mode.to_be_bytes());
    p.extend_from_slice(&s.bits.to_be_bytes());
    p.extend_from_slice(&s.runtime.to_be_bytes());
    p.extend_from_slice(&3u32.to_be_bytes());
    p.extend_from_slice(&s.ack.to_be_bytes());
    pkg(b'U', &p)
}

fn command(cmd: i32, counter: i32, qd: [f64; 6], hold: f64, acc: f64) -> Vec<u8> {
    let mut p = vec![2u8];
    p.extend_from_slice(&cmd.to_be_bytes());
    p.extend_from_slice(&counter.to_be_bytes());
    for v in qd.iter().chain(&[hold, acc]) {
        p.extend_from_slice(&v.to_be_bytes());
    }
    pkg(b'U', &p)
}

#[test]
fn transcript_handshake_state_speedj_keep_alive_and_modes() {
    let run = State {
        t: 10.0,
        q: [0.1, -1.5, 1.5, -1.5, -1.5, 0.0],
        robot_mode: 7,
        safety_mode: 1,
        bits: 1,
        runtime: 2,
        ack: 0,
    };
    let mut steps = handshake(5, 500.0);
    steps.push(Step::Reply(state(&run)));
    steps.push(Step::Expect(command(0, 1, [0.0; 6], 0.0, 2.5)));
    let qd = [0.1, 0.0, 0.0, 0.0, 0.0, -0.2];
    steps.push(Step::Expect(command(1, 2, qd, 0.004, 2.5)));
    // A frozen timestamp is dropped; the next newer one is reported (no keep-alive: a
    // command was written since the last report).
    steps.push(Step::Reply(state(&run)));
    steps.push(Step::Reply(state(&State {
        t: 10.002,
        safety_mode: 3,
        bits: 1 | (1 << 2),
        ..run
    })));
    steps.push(Step::Expect(command(2, 3, [0.0; 6], 0.0, 2.5)));
    steps.push(Step::Reply(state(&State {
        t: 10.004,
        safety_mode: 7,
        bits: 1 << 6,
        ..run
    })));
    steps.push(Step::Reply(state(&State {
        t: 10.006,
        runtime: 1,
        ack: 3,
        ..run
    })));
    steps.push(Step::Expect(command(0, 4, [0.0; 6], 0.0, 2.5)));
    let mut r = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap();
    assert_eq!(r.period_ns(), 2_000_000, "e-Series (major 5): 500 Hz");
    assert_eq!(r.controller_version(), (5, 12, 0, 1101534));
    let s = r.poll_state(1_000).unwrap().unwrap();
    assert_eq!(s.time_ns, 1_000);
    assert_eq!(s.q, run.q);
    assert_eq!(s.mode, RobotMode::Normal);
    r.command_joint_velocity(1_000, &qd, 4_000_000).unwrap();
    let s = r.poll_state(3_000_000).unwrap().unwrap();
    assert_eq!(s.time_ns, 2_001_000, "controller time mapped onto the host clock");
    assert_eq!(s.mode, RobotMode::ProtectiveStop);
    assert_eq!(r.dropped_stale(), 1);
    r.stop(3_000_000).unwrap();
    assert_eq!(r.poll_state(0).unwrap().unwrap().mode, RobotMode::EmergencyStop);
    assert_eq!(
        r.poll_state(0).unwrap().unwrap().mode,
        RobotMode::NotReady,
        "no program playing"
    );
    assert!(r.transport_mut().is_done(), "{:?}", r.transport_mut().remaining());
    let e = r.poll_state(0).unwrap_err();
    assert_eq!(
        e.kind(),
        ErrorKind::Disconnected,
        "the end of the stream is a lost connection: {e}"
    );
}

#[test]
fn transcript_cb3_runs_at_125_hz() {
    let r = UrRobot::new(Transcript::new(handshake(3, 125.0)), UrConfig::default()).unwrap();
    assert_eq!(r.period_ns(), 8_000_000);
}

#[test]
fn transcript_refusals_and_malformed_replies_are_typed() {
    let mut steps = handshake(5, 500.0);
    steps.truncate(7);
    steps.push(Step::Reply(pkg(
        b'I',
        b"\x02INT32,IN_USE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE,DOUBLE",
    )));
    let e = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap_err();
    assert!(matches!(&e, UrError::InUse(n) if n == "input_int_register_25"), "{e}");
    assert_eq!(e.kind(), ErrorKind::Refused);

    let mut steps = handshake(5, 500.0);
    steps.truncate(5);
    steps.push(Step::Reply(pkg(b'O', b"\x01DOUBLE,NOT_FOUND")));
    let e = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap_err();
    assert!(matches!(e, UrError::RecipeLength { .. }), "{e}");
    assert_eq!(e.kind(), ErrorKind::Protocol);

    let mut steps = handshake(5, 500.0);
    steps.truncate(1);
    steps.push(Step::Reply(vec![0x00, 0x04, 0x56, 0x00]));
    let e = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap_err();
    assert!(matches!(e, UrError::VersionRefused(2)));

    // A truncated state package followed by the end of the stream: the driver waits for the
    // rest, then sees the connection closed; a corrupt header is a protocol error.
    let mut steps = handshake(5, 500.0);
    let mut s = state(&State {
        t: 1.0,
        q: [0.0; 6],
        robot_mode: 7,
        safety_mode: 1,
        bits: 0,
        runtime: 2,
        ack: 0,
    });
    s.truncate(40);
    steps.push(Step::Reply(s));
    let mut r = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap();
    let e = r.poll_state(0).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Disconnected, "{e}");

    let mut steps = handshake(5, 500.0);
    steps.push(Step::Reply(pkg(b'U', &[1, 0, 0])));
    let mut r = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap();
    let e = r.poll_state(0).unwrap_err();
    assert!(matches!(e, UrError::Codec(RtdeError::DataLength { .. })), "{e}");
    assert_eq!(e.kind(), ErrorKind::Protocol);
    assert!(e.kind().is_stale_stream());

    let mut r = UrRobot::new(Transcript::new(handshake(5, 500.0)), UrConfig::default()).unwrap();
    let e = r
        .command_joint_velocity(0, &[0.0, f64::NAN, 0.0, 0.0, 0.0, 0.0], 1)
        .unwrap_err();
    assert!(matches!(e, UrError::BadCommand { index: 1, .. }));
}

#[test]
fn dashboard_transcript() {
    let t = Transcript::new([
        Step::Reply(b"Connected: Universal Robots Dashboard Server\n".to_vec()),
        Step::Expect(b"power on\n".to_vec()),
        Step::Reply(b"Powering on\n".to_vec()),
        Step::Expect(b"brake release\n".to_vec()),
        Step::Reply(b"Brake releasing\n".to_vec()),
        Step::Expect(b"robotmode\n".to_vec()),
        Step::Reply(b"Robotmode: RUNNING\n".to_vec()),
        Step::Expect(b"safetymode\n".to_vec()),
        Step::Reply(b"Safetymode: PROTECTIVE_STOP\n".to_vec()),
        Step::Expect(b"play\n".to_vec()),
        Step::Reply(b"Failed to execute: play\n".to_vec()),
        Step::Expect(b"stop\n".to_vec()),
        Step::Reply(b"Stopped\n".to_vec()),
        Step::Expect(b"power off\n".to_vec()),
        Step::Reply(b"Powering off\n".to_vec()),
    ]);
    let mut d = Dashboard::new(t).unwrap();
    assert_eq!(d.greeting(), "Connected: Universal Robots Dashboard Server");
    d.power_on().unwrap();
    d.brake_release().unwrap();
    assert_eq!(d.robot_mode().unwrap(), 7);
    assert_eq!(d.safety_mode().unwrap(), 3);
    let e = d.play().unwrap_err();
    assert!(matches!(&e, DashboardError::Refused { reply, .. } if reply == "Failed to execute: play"));
    assert_eq!(e.kind(), ErrorKind::Refused);
    d.stop().unwrap();
    d.power_off().unwrap();
    assert!(d.transport_mut().is_done());
    let e = Dashboard::new(Transcript::new([Step::Reply(vec![b'x'; 5000])])).unwrap_err();
    assert!(matches!(e, DashboardError::LineTooLong));
}

#[test]
fn the_script_uses_the_registers_the_driver_writes() {
    assert!(SCRIPT.starts_with(SCRIPT_MARKER));
    assert!(SCRIPT.contains("rtde_set_watchdog(\"input_int_register_25\", 10.0, \"stop\")"));
    assert!(SCRIPT.contains("speedj(qd, acc, dt)"));
    for name in input_names() {
        let (kind, index) = name.strip_prefix("input_").unwrap().split_once("_register_").unwrap();
        let f = if kind == "int" { "integer" } else { "float" };
        assert!(SCRIPT.contains(&format!("read_input_{f}_register({index})")), "{name}");
    }
}

/// The body of the `rtde_decode` fuzz target: frame, then parse in both directions and as a
/// state package of the driver's recipe; never panics.
pub fn fuzz_body(data: &[u8]) {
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
    let mut steps = handshake(5, 500.0);
    steps.push(Step::Reply(data.to_vec()));
    if let Ok(mut r) = UrRobot::new(Transcript::new(steps), UrConfig::default()) {
        for _ in 0..8 {
            if r.poll_state(0).is_err() {
                break;
            }
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 3000, ..ProptestConfig::default() })]
    #[test]
    fn fuzz_rtde_decode_never_panics(data in proptest::collection::vec(any::<u8>(), 0..300)) {
        fuzz_body(&data);
    }

    #[test]
    fn fuzz_rtde_decode_never_panics_on_mutated_frames(
        at in 0usize..2000, byte in any::<u8>(), cut in 0usize..2000,
    ) {
        let mut frame = output_reply();
        frame.extend(state(&State { t: 1.0, q: [0.5; 6], robot_mode: 7, safety_mode: 1, bits: 0, runtime: 2, ack: 0 }));
        frame.extend(pkg(b'M', b"\x02hi\x03src\x03"));
        let i = at % frame.len();
        frame[i] = byte;
        frame.truncate(cut % (frame.len() + 1));
        fuzz_body(&frame[output_reply().len().min(frame.len())..]);
        fuzz_body(&frame);
    }
}

/// The body of the `dashboard_reply` fuzz target: the Dashboard client on arbitrary reply
/// bytes (greeting, `robotmode` reply, `safetymode` reply); never panics.
pub fn fuzz_dashboard_body(data: &[u8]) {
    let a = data.len() / 3;
    let b = 2 * data.len() / 3;
    let t = Transcript::new([
        Step::Reply(data[..a].to_vec()),
        Step::Expect(b"robotmode\n".to_vec()),
        Step::Reply(data[a..b].to_vec()),
        Step::Expect(b"safetymode\n".to_vec()),
        Step::Reply(data[b..].to_vec()),
    ]);
    if let Ok(mut d) = Dashboard::new(t) {
        let _ = d.robot_mode();
        let _ = d.safety_mode();
    }
}

proptest! {
    #[test]
    fn fuzz_dashboard_reply_never_panics(data in proptest::collection::vec(any::<u8>(), 0..300)) {
        fuzz_dashboard_body(&data);
    }

    #[test]
    fn fuzz_dashboard_reply_never_panics_on_near_valid_lines(
        mode in "[A-Z_ ]{0,24}", sep in prop::sample::select(vec!["\n", "\r\n", "", "\0"]),
    ) {
        let data = format!("Connected: Universal Robots Dashboard Server\nRobotmode: {mode}{sep}Safetymode: {mode}{sep}");
        fuzz_dashboard_body(data.as_bytes());
    }
}

#[test]
fn a_keep_alive_never_overwrites_a_command_the_program_has_not_taken() {
    let run = State {
        t: 1.0,
        q: [0.0; 6],
        robot_mode: 7,
        safety_mode: 1,
        bits: 1,
        runtime: 2,
        ack: 0,
    };
    let qd = [0.2, 0.0, 0.0, 0.0, 0.0, 0.0];
    let mut steps = handshake(5, 500.0);
    steps.push(Step::Reply(state(&run)));
    steps.push(Step::Expect(command(0, 1, [0.0; 6], 0.0, 2.5)));
    steps.push(Step::Expect(command(1, 2, qd, 1.0, 2.5)));
    // Two packages from before the program took counter 2: nothing is written (a keep-alive
    // would replace the speedj in the registers before the program read it).
    steps.push(Step::Reply(state(&State {
        t: 1.002,
        ack: 1,
        ..run
    })));
    steps.push(Step::Reply(state(&State {
        t: 1.004,
        ack: 1,
        ..run
    })));
    // Taken: keep-alives again.
    steps.push(Step::Reply(state(&State {
        t: 1.006,
        ack: 2,
        ..run
    })));
    steps.push(Step::Expect(command(0, 3, [0.0; 6], 0.0, 2.5)));
    // Never taken (no program running), but 50 ms on: the keep-alive goes out anyway.
    steps.push(Step::Reply(state(&State { t: 1.008, ..run })));
    steps.push(Step::Reply(state(&State { t: 1.06, ..run })));
    steps.push(Step::Expect(command(0, 4, [0.0; 6], 0.0, 2.5)));
    let mut r = UrRobot::new(Transcript::new(steps), UrConfig::default()).unwrap();
    r.poll_state(0).unwrap().unwrap();
    r.command_joint_velocity(0, &qd, 1_000_000_000).unwrap();
    for _ in 0..5 {
        r.poll_state(0).unwrap().unwrap();
    }
    assert!(r.transport_mut().is_done(), "{:?}", r.transport_mut().remaining());
}
