//! Our `UrRobot` driver against the UR emulator over loopback TCP (ports from `127.0.0.1:0`):
//! state, joint motion as integrated, the program's watchdog, a protective stop, a dropped
//! connection, a corrupt package, recipe refusals, and the CB3 rate.

use std::net::TcpStream;
use std::time::{Duration, Instant};

use foramen_controller::event::RobotMode;
use foramen_controller::kinematics::RobotModel;
use foramen_drivers::ur::rtde::{ClientMessage, ControllerMessage, Decoder, RecipeField, RtdeError};
use foramen_drivers::ur::{Dashboard, UrConfig, UrError, UrRobot, UrStatus, connect, upload_script};
use foramen_drivers::{DeviceError, ErrorKind, Robot};
use foramen_emulators::ur::{UrEmulator, UrEmulatorConfig};
use foramen_sim::{Scenario, ScenarioConfig};

const TIMEOUT: Duration = Duration::from_secs(2);

fn emulator(robot: RobotModel) -> UrEmulator {
    let dev = Scenario::new(ScenarioConfig {
        robot,
        ..ScenarioConfig::default()
    })
    .into_devices();
    UrEmulator::start(dev, &UrEmulatorConfig::loopback()).unwrap()
}

fn driver(emu: &UrEmulator) -> UrRobot<TcpStream> {
    UrRobot::new(connect(emu.rtde_addr(), TIMEOUT).unwrap(), UrConfig::default()).unwrap()
}

/// Polls (the driver writes a keep-alive per package) until `f` holds, at most 5 s.
fn poll_until(r: &mut UrRobot<TcpStream>, what: &str, mut f: impl FnMut(&UrStatus) -> bool) -> UrStatus {
    let t0 = Instant::now();
    while t0.elapsed() < Duration::from_secs(5) {
        if r.poll_state(0).unwrap().is_some() {
            let s = *r.last_status().unwrap();
            if f(&s) {
                return s;
            }
        }
    }
    panic!("timed out waiting for {what}; last {:?}", r.last_status());
}

/// Uploads our program and waits until it plays.
fn start_program(emu: &UrEmulator, r: &mut UrRobot<TcpStream>) {
    let mut s = connect(emu.secondary_addr(), TIMEOUT).unwrap();
    upload_script(&mut s).unwrap();
    poll_until(r, "the program to play", |s| s.mode() == RobotMode::Normal);
}

#[test]
fn reads_state_and_the_joints_move_as_integrated() {
    let emu = emulator(RobotModel::Ur10e);
    let q0 = emu.state().q;
    let mut r = driver(&emu);
    assert_eq!(r.controller_version().0, 5, "a UR10e is e-Series");
    assert_eq!(r.period_ns(), 2_000_000, "500 Hz");
    let first = poll_until(&mut r, "a state package", |_| true);
    assert_eq!(first.q, q0, "nothing moves before a command");
    assert_eq!(first.robot_mode, 7);
    assert_eq!(first.safety_mode, 1);
    assert_eq!(first.mode(), RobotMode::NotReady, "no program plays yet");
    let pose = emu.state().tcp_pose;
    assert!(
        (pose[0].powi(2) + pose[1].powi(2) + pose[2].powi(2)).sqrt() > 0.3,
        "{pose:?} (m)"
    );
    start_program(&emu, &mut r);

    let qd = [0.1, -0.05, 0.02, 0.0, 0.0, 0.03];
    // Command every cycle (as the controller does) for 200 packages: each consecutive pair of
    // packages moving at qd advanced by qd × the timestamp step exactly.
    let mut prev: Option<UrStatus> = None;
    let mut moving_pairs = 0;
    for _ in 0..200 {
        r.command_joint_velocity(0, &qd, 16_000_000).unwrap();
        let s = poll_until(&mut r, "a package", |_| true);
        if let Some(p) = prev
            && p.qd == qd
            && s.qd == qd
        {
            let dt = s.timestamp - p.timestamp;
            for (j, v) in qd.iter().enumerate() {
                assert!((s.q[j] - p.q[j] - v * dt).abs() < 1e-12, "joint {j}: {p:?} → {s:?}");
            }
            moving_pairs += 1;
        }
        prev = Some(s);
    }
    assert!(moving_pairs > 150, "{moving_pairs} moving pairs");
    let moved = prev.unwrap();
    assert!(moved.q[0] - q0[0] > 0.1 * 0.3, "moved {} rad", moved.q[0] - q0[0]);
    // No more commands (keep-alives only): the 16 ms hold runs out and the joints stop.
    let stopped = poll_until(&mut r, "the hold to run out", |s| s.qd == [0.0; 6]);
    let later = poll_until(&mut r, "a later package", |s| s.timestamp > stopped.timestamp + 0.1);
    assert_eq!(later.q, stopped.q);
    assert_eq!(later.mode(), RobotMode::Normal, "keep-alives feed the watchdog");
    let st = emu.state();
    // The program echoes the counters the driver writes (the latest, or a few still in flight).
    assert!(st.ack > 200 && st.ack <= r.counter(), "{} vs {}", st.ack, r.counter());
    assert_eq!(emu.stats().watchdog_trips, 0);
}

#[test]
fn the_watchdog_stops_the_program_when_the_host_goes_quiet() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    start_program(&emu, &mut r);
    // A long hold: only the watchdog can stop this.
    r.command_joint_velocity(0, &[0.2, 0.0, 0.0, 0.0, 0.0, 0.0], 10_000_000_000)
        .unwrap();
    let moving = poll_until(&mut r, "the command to be taken", |s| s.qd[0] == 0.2);
    // The host goes quiet (no reads, no writes) for 400 ms.
    std::thread::sleep(Duration::from_millis(400));
    let st = emu.state();
    assert_eq!(st.runtime_state, 1, "STOPPED by the watchdog");
    assert_eq!(st.qd, [0.0; 6]);
    assert_eq!(emu.stats().watchdog_trips, 1);
    // It moved for the watchdog's 100 ms (10 Hz) at most, plus a cycle, after the last write.
    let travelled = st.q[0] - moving.q[0];
    assert!(travelled > 0.0 && travelled <= 0.2 * 0.11, "{travelled} rad");
    let s = poll_until(&mut r, "the stop to show", |s| s.runtime_state == 1);
    assert_eq!(s.mode(), RobotMode::NotReady);
    assert_eq!(s.qd, [0.0; 6]);
}

#[test]
fn a_protective_stop_is_reported_and_the_dashboard_recovers_it() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    let mut dash = Dashboard::new(connect(emu.dashboard_addr(), TIMEOUT).unwrap()).unwrap();
    assert_eq!(dash.greeting(), "Connected: Universal Robots Dashboard Server");
    assert_eq!(dash.robot_mode().unwrap(), 7);
    start_program(&emu, &mut r);
    let qd = [0.0, 0.1, 0.0, 0.0, 0.0, 0.0];
    r.command_joint_velocity(0, &qd, 2_000_000_000).unwrap();
    poll_until(&mut r, "motion", |s| s.qd == qd);
    emu.protective_stop();
    let s = poll_until(&mut r, "the protective stop", |s| s.mode() == RobotMode::ProtectiveStop);
    assert_eq!(s.safety_mode, 3);
    assert_ne!(s.safety_status_bits & (1 << 2), 0);
    assert_eq!(s.qd, [0.0; 6], "a protective stop stops the joints");
    assert_eq!(s.runtime_state, 4, "the program is paused");
    assert_eq!(dash.safety_mode().unwrap(), 3);
    // Commands are taken but do not move a stopped robot.
    r.command_joint_velocity(0, &qd, 2_000_000_000).unwrap();
    let s2 = poll_until(&mut r, "a later package", |x| x.timestamp > s.timestamp + 0.05);
    assert_eq!(s2.q, s.q);
    // Recovery: unlock, play, command again.
    assert!(dash.play().is_err(), "no play while protectively stopped");
    dash.unlock_protective_stop().unwrap();
    assert_eq!(dash.safety_mode().unwrap(), 1);
    dash.play().unwrap();
    poll_until(&mut r, "normal again", |s| s.mode() == RobotMode::Normal);
    r.command_joint_velocity(0, &qd, 2_000_000_000).unwrap();
    poll_until(&mut r, "motion again", |s| s.qd == qd);
    dash.stop().unwrap();
    poll_until(&mut r, "stopped", |s| s.runtime_state == 1 && s.qd == [0.0; 6]);
}

#[test]
fn a_dropped_connection_is_a_typed_disconnect_and_a_stale_stream() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    poll_until(&mut r, "a package", |_| true);
    emu.drop_connections();
    let t0 = Instant::now();
    let err = loop {
        match r.poll_state(0) {
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(5), "no error after the drop"),
            Err(e) => break e,
        }
    };
    assert_eq!(err.kind(), ErrorKind::Disconnected, "{err}");
    assert!(err.kind().is_stale_stream());
    assert!(matches!(err, UrError::Closed { .. } | UrError::Io { .. }), "{err:?}");
    // A command after the drop is an error too, never a panic.
    let mut errs = 0;
    for _ in 0..3 {
        errs += usize::from(r.command_joint_velocity(0, &[0.0; 6], 1).is_err());
    }
    assert!(errs > 0);
    // The emulator takes a new connection.
    let mut r2 = driver(&emu);
    poll_until(&mut r2, "a package on a new connection", |_| true);
}

#[test]
fn a_corrupt_package_is_a_typed_protocol_error() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    poll_until(&mut r, "a package", |_| true);
    emu.corrupt_next_package();
    let t0 = Instant::now();
    let err = loop {
        match r.poll_state(0) {
            Ok(_) => assert!(t0.elapsed() < Duration::from_secs(5), "no error after the corruption"),
            Err(e) => break e,
        }
    };
    assert!(matches!(err, UrError::Codec(RtdeError::UnknownType(0))), "{err:?}");
    assert_eq!(err.kind(), ErrorKind::Protocol);
    assert!(err.kind().is_stale_stream());
}

#[test]
fn unknown_outputs_are_not_found_and_taken_inputs_are_in_use() {
    let emu = emulator(RobotModel::Ur10e);
    let _first = driver(&emu);
    // A second driver wants the same input registers.
    let err = UrRobot::new(connect(emu.rtde_addr(), TIMEOUT).unwrap(), UrConfig::default()).unwrap_err();
    assert!(
        matches!(err, UrError::InUse(ref n) if n == "input_int_register_24"),
        "{err:?}"
    );
    assert_eq!(err.kind(), ErrorKind::Refused);
    // A raw client: an unknown output name is NOT_FOUND.
    let mut s = connect(emu.rtde_addr(), TIMEOUT).unwrap();
    let mut out = Vec::new();
    ClientMessage::RequestProtocolVersion(2).encode(&mut out).unwrap();
    ClientMessage::SetupOutputs {
        frequency: Some(125.0),
        names: vec!["timestamp".into(), "bogus".into()],
    }
    .encode(&mut out)
    .unwrap();
    std::io::Write::write_all(&mut s, &out).unwrap();
    let mut dec = Decoder::new();
    let mut replies = Vec::new();
    while replies.len() < 2 {
        let mut buf = [0u8; 256];
        let n = std::io::Read::read(&mut s, &mut buf).unwrap();
        assert!(n > 0);
        dec.feed(&buf[..n]);
        while let Some(raw) = dec.next_frame().unwrap() {
            replies.push(ControllerMessage::parse(&raw).unwrap());
        }
    }
    assert_eq!(replies[0], ControllerMessage::ProtocolVersion { accepted: true });
    let ControllerMessage::OutputSetup { recipe, fields } = &replies[1] else {
        panic!("{replies:?}")
    };
    assert_eq!(*recipe, 0, "a recipe with an unknown name is not set up");
    assert_eq!(fields[1], RecipeField::NotFound);
}

#[test]
fn a_cb3_streams_at_125_hz() {
    let emu = emulator(RobotModel::Ur10);
    let mut r = driver(&emu);
    assert_eq!(r.controller_version().0, 3);
    assert_eq!(r.period_ns(), 8_000_000);
    let a = poll_until(&mut r, "a package", |_| true);
    let b = poll_until(&mut r, "the next package", |_| true);
    assert!(
        (b.timestamp - a.timestamp - 0.008).abs() < 1e-9,
        "{} → {}",
        a.timestamp,
        b.timestamp
    );
}

#[test]
fn a_delayed_stream_arrives_late_but_in_order() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    poll_until(&mut r, "a package", |_| true);
    let switched = emu.state().timestamp;
    let at = Instant::now();
    emu.set_delay(Duration::from_millis(50));
    // A package made after the switch arrives 50 ms or more after it was made, so after the
    // switch by as much (wall time: the controller's clock may run slow on a loaded machine).
    poll_until(&mut r, "a delayed package", |s| s.timestamp > switched + 0.004);
    let waited = at.elapsed();
    assert!(
        waited >= Duration::from_millis(50),
        "arrived {waited:?} after the switch"
    );
    assert_eq!(r.dropped_stale(), 0, "late is not out of order");
    emu.set_delay(Duration::ZERO);
}

#[test]
fn malformed_client_bytes_are_refused_and_the_emulator_keeps_serving() {
    use std::io::{Read, Write};
    let emu = emulator(RobotModel::Ur10e);
    let garbage: [&[u8]; 6] = [
        &[0x00, 0x01, 0xff],             // size below the header: the connection is dropped
        &[0x00, 0x03, b'X'],             // unknown type
        &[0x00, 0x05, b'U', 9, 9],       // data for a recipe never set up
        &[0x00, 0x04, b'V', 2],          // truncated version request
        b"\x00\x06I\xff\xfe\xfd",        // names that are not UTF-8
        &[0x00, 0x05, b'V', 0x00, 0x07], // a protocol version we do not speak
    ];
    for g in garbage {
        let mut s = connect(emu.rtde_addr(), TIMEOUT).unwrap();
        s.write_all(g).unwrap();
        let mut buf = [0u8; 512];
        let _ = s.read(&mut buf);
    }
    let mut d = connect(emu.dashboard_addr(), TIMEOUT).unwrap();
    d.write_all(b"\xff\xfe garbage\nfly to the moon\n").unwrap();
    let mut s = connect(emu.secondary_addr(), TIMEOUT).unwrap();
    s.write_all(b"\xff\xfe\ndef other():\n  movej([0,0,0,0,0,0])\nend\n")
        .unwrap();
    std::thread::sleep(Duration::from_millis(100));
    let stats = emu.stats();
    assert!(stats.client_errors >= 4, "{stats:?}");
    assert_eq!(stats.programs_unsupported, 1, "{stats:?}");
    assert_eq!(emu.state().runtime_state, 1, "another program is not run");
    // A well-behaved client is still served.
    let mut r = driver(&emu);
    start_program(&emu, &mut r);
    r.command_joint_velocity(0, &[0.1; 6], 20_000_000).unwrap();
    poll_until(&mut r, "motion", |s| s.qd == [0.1; 6]);
}

#[test]
fn the_dashboard_powers_off_and_on_and_a_program_needs_a_running_robot() {
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    let mut dash = Dashboard::new(connect(emu.dashboard_addr(), TIMEOUT).unwrap()).unwrap();
    dash.power_off().unwrap();
    assert_eq!(dash.robot_mode().unwrap(), 3, "POWER_OFF");
    let s = poll_until(&mut r, "power off", |s| s.robot_mode == 3);
    assert_eq!(s.mode(), RobotMode::NotReady);
    assert_eq!(s.robot_status_bits & 1, 0, "not powered");
    // A program uploaded to a powered-off robot does not run.
    upload_script(&mut connect(emu.secondary_addr(), TIMEOUT).unwrap()).unwrap();
    let t0 = Instant::now();
    while emu.stats().programs_refused == 0 {
        assert!(t0.elapsed() < Duration::from_secs(5), "the upload was not refused");
        let _ = r.poll_state(0).unwrap();
    }
    assert_eq!(emu.state().runtime_state, 1);
    dash.power_on().unwrap();
    assert_eq!(dash.robot_mode().unwrap(), 5, "IDLE");
    dash.brake_release().unwrap();
    assert_eq!(dash.robot_mode().unwrap(), 7, "RUNNING");
    // The loaded program plays from the Dashboard now.
    assert_eq!(
        dash.request("get loaded program").unwrap(),
        "Loaded program: foramen_speedj"
    );
    dash.play().unwrap();
    assert_eq!(dash.request("programState").unwrap(), "PLAYING foramen_speedj");
    poll_until(&mut r, "the program to play", |s| {
        s.mode() == RobotMode::Normal && s.robot_status_bits == 3
    });
    assert!(dash.request("fly").unwrap().starts_with("could not understand"));
}

#[test]
fn a_single_line_speedj_on_the_realtime_port_moves_for_its_time_then_stops() {
    use std::io::Write;
    let emu = emulator(RobotModel::Ur10e);
    let mut r = driver(&emu);
    let before = poll_until(&mut r, "a package", |_| true);
    // sawUniversalRobot's way: one `speedj(qd, a, t)` line per cycle to 30003; here one line.
    let mut rt = connect(emu.realtime_addr(), TIMEOUT).unwrap();
    rt.write_all(b"speedj([0.1, 0, 0, 0, 0, -0.1], 1.4, 0.1)\n").unwrap();
    poll_until(&mut r, "motion", |s| s.qd == [0.1, 0.0, 0.0, 0.0, 0.0, -0.1]);
    let stopped = poll_until(&mut r, "the line to return", |s| s.qd == [0.0; 6]);
    // 0.1 s at 2 ms: 50 cycles of 0.1 rad/s.
    assert!(
        (stopped.q[0] - before.q[0] - 0.1 * 0.1).abs() < 1e-12,
        "{}",
        stopped.q[0] - before.q[0]
    );
    assert!((stopped.q[5] - before.q[5] + 0.1 * 0.1).abs() < 1e-12);
    assert_eq!(stopped.runtime_state, 1, "the one-line program ended");
}
