//! A real, independent client against our UR emulator: the Python `ur-rtde` 1.6.5 package
//! (`RTDEReceiveInterface` and `DashboardClient`, run by tests/peers/ur.py with the venv that
//! scripts/setup-peers.sh installs) reads the emulator's state over RTDE and the Dashboard;
//! the test checks what it read against the emulator's own state.
//!
//! `RTDEReceiveInterface` hard-codes port 30004 (and `RTDEControlInterface` 29999 and 30003),
//! so these tests bind the standard ports on 127.0.0.1, and they are serialised by [`PORTS`]
//! (tests in one binary run on parallel threads; the ports can be held by one emulator at a
//! time). They are the only tests that bind fixed ports.

use std::collections::BTreeMap;
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use foramen_controller::kinematics::RobotModel;
use foramen_emulators::ur::{UrEmulator, UrEmulatorConfig, UrEmulatorState};
use foramen_sim::{Scenario, ScenarioConfig};

mod common;

/// The fixed ports 30004, 29999, 30002 and 30003 are one resource: one test holds them at a time.
static PORTS: Mutex<()> = Mutex::new(());

fn emulator() -> UrEmulator {
    // The previous test's sockets may linger a moment after it dropped its emulator.
    let t0 = Instant::now();
    loop {
        let dev = Scenario::new(ScenarioConfig {
            robot: RobotModel::Ur10e,
            ..ScenarioConfig::default()
        })
        .into_devices();
        match UrEmulator::start(dev, &UrEmulatorConfig::standard_ports()) {
            Ok(e) => return e,
            Err(e) if t0.elapsed() < Duration::from_secs(5) => {
                eprintln!("{e}; retrying");
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => panic!("{e} (is another UR emulator or URSim running on 127.0.0.1?)"),
        }
    }
}

/// Runs tests/peers/ur.py with `args` (at most 30 s; `during` is called in a loop while it
/// runs) and returns its `key value...` lines (a repeated key keeps its last line; `sample`
/// lines are returned apart).
fn run_peer_with(args: &[&str], during: impl FnMut()) -> (BTreeMap<String, Vec<String>>, Vec<Vec<f64>>) {
    run_script("ur.py", args, during)
}

/// Runs tests/peers/`name` (see [`run_peer_with`]).
fn run_script(name: &str, args: &[&str], mut during: impl FnMut()) -> (BTreeMap<String, Vec<String>>, Vec<Vec<f64>>) {
    let script = common::repo_root().join("tests/peers").join(name);
    let mut child = Command::new(common::python())
        .arg(&script)
        .args(args)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("start the Python peer");
    let t0 = Instant::now();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if t0.elapsed() > Duration::from_secs(30) {
            let _ = child.kill();
            panic!("the Python peer ran for 30 s");
        }
        during();
    }
    let out = child.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "the peer failed ({}):\n{stdout}\n{stderr}",
        out.status
    );
    let samples = stdout
        .lines()
        .filter_map(|l| l.strip_prefix("sample "))
        .map(|l| l.split(' ').map(|v| v.parse().unwrap()).collect())
        .collect();
    let map = stdout
        .lines()
        .filter_map(|l| {
            let mut w = l.splitn(2, ' ');
            let k = w.next()?.to_string();
            let rest = w.next().unwrap_or("");
            Some((k, rest.split(' ').map(str::to_string).collect()))
        })
        .collect();
    (map, samples)
}

fn run_peer() -> BTreeMap<String, Vec<String>> {
    run_peer_with(&[], || std::thread::sleep(Duration::from_millis(20))).0
}

fn floats(m: &BTreeMap<String, Vec<String>>, k: &str) -> Vec<f64> {
    m.get(k)
        .unwrap_or_else(|| panic!("the peer printed no {k}: {m:?}"))
        .iter()
        .map(|v| v.parse().unwrap_or_else(|_| panic!("{k}: {v:?}")))
        .collect()
}

fn int(m: &BTreeMap<String, Vec<String>>, k: &str) -> i64 {
    floats(m, k)[0] as i64
}

fn text(m: &BTreeMap<String, Vec<String>>, k: &str) -> String {
    m.get(k)
        .unwrap_or_else(|| panic!("the peer printed no {k}: {m:?}"))
        .join(" ")
}

fn check_state(m: &BTreeMap<String, Vec<String>>, st: &UrEmulatorState) {
    assert_eq!(int(m, "connected"), 1);
    assert_eq!(floats(m, "q"), st.q, "getActualQ");
    assert_eq!(floats(m, "qd"), st.qd, "getActualQd");
    assert_eq!(floats(m, "tcp"), st.tcp_pose, "getActualTCPPose");
    let t = floats(m, "timestamp")[0];
    let later = floats(m, "timestamp_later")[0];
    assert!(t > 0.0 && t <= st.timestamp, "{t} vs the emulator's {}", st.timestamp);
    assert!(later > t, "the stream runs: {t} then {later}");
    // A 500 Hz stream: the timestamp is a whole number of 2 ms ticks.
    assert!((t / 0.002 - (t / 0.002).round()).abs() < 1e-6, "{t}");
    assert_eq!(int(m, "robot_mode"), i64::from(st.robot_mode));
    assert_eq!(int(m, "safety_mode"), i64::from(st.safety_mode));
    assert_eq!(int(m, "runtime_state"), i64::from(st.runtime_state));
    assert_eq!(floats(m, "speed_scaling"), [1.0]);
}

#[test]
fn ur_rtde_reads_the_emulators_state_over_rtde_and_the_dashboard() {
    let _ports = PORTS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let emu = emulator();
    let m = run_peer();
    eprintln!("the peer read: {m:?}");
    let st = emu.state();
    check_state(&m, &st);
    assert_eq!(st.robot_mode, 7);
    assert_eq!(int(&m, "robot_status"), 1, "powered, no program running");
    assert_eq!(int(&m, "safety_status_bits"), 1, "normal mode");
    assert_eq!(int(&m, "protective_stopped"), 0);
    assert_eq!(int(&m, "dash_connected"), 1);
    assert!(text(&m, "dash_robotmode").contains("RUNNING"), "{m:?}");
    assert!(text(&m, "dash_safetymode").contains("NORMAL"), "{m:?}");
    assert!(text(&m, "dash_polyscope").contains("5.12.0"), "{m:?}");
    assert_eq!(int(&m, "dash_running"), 0);
    assert!(emu.stats().rtde_connections >= 1);
}

#[test]
fn ur_rtde_sees_a_protective_stop() {
    let _ports = PORTS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let emu = emulator();
    emu.protective_stop();
    let m = run_peer();
    eprintln!("the peer read: {m:?}");
    let st = emu.state();
    check_state(&m, &st);
    assert_eq!(st.safety_mode, 3);
    assert_eq!(int(&m, "protective_stopped"), 1, "isProtectiveStopped");
    assert_ne!(int(&m, "safety_status_bits") & (1 << 2), 0);
    assert!(text(&m, "dash_safetymode").contains("PROTECTIVE_STOP"), "{m:?}");
}

#[test]
fn ur_rtde_sees_the_joints_our_driver_moves_as_integrated() {
    use foramen_controller::event::RobotMode;
    use foramen_drivers::Robot;
    use foramen_drivers::ur::{UrConfig, UrRobot, connect, upload_script};
    let _ports = PORTS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let emu = emulator();
    let timeout = Duration::from_secs(2);
    let mut r = UrRobot::new(connect(emu.rtde_addr(), timeout).unwrap(), UrConfig::default()).unwrap();
    upload_script(&mut connect(emu.realtime_addr(), timeout).unwrap()).unwrap();
    let t0 = Instant::now();
    while r.last_status().is_none_or(|s| s.mode() != RobotMode::Normal) {
        let _ = r.poll_state(0).unwrap();
        assert!(t0.elapsed() < Duration::from_secs(5), "the program did not start");
    }
    let qd = [0.05, -0.04, 0.03, 0.0, 0.02, -0.01];
    let (m, samples) = run_peer_with(&["samples", "30"], || {
        if r.poll_state(0).unwrap().is_some() {
            // A 200 ms hold: a host stalled by a loaded machine between two 10 ms samples does not
            // let it run out (the check below assumes qd held throughout).
            r.command_joint_velocity(0, &qd, 200_000_000).unwrap();
        }
    });
    assert_eq!(int(&m, "connected"), 1);
    assert_eq!(samples.len(), 30);
    let mut pairs = 0;
    for w in samples.windows(2) {
        let (a, b) = (&w[0], &w[1]);
        if a[1..7] == qd && b[1..7] == qd && b[0] > a[0] {
            let dt = b[0] - a[0];
            for j in 0..6 {
                assert!(
                    (b[7 + j] - a[7 + j] - qd[j] * dt).abs() < 1e-9,
                    "joint {j}: {a:?} -> {b:?}"
                );
            }
            pairs += 1;
        }
    }
    assert!(pairs >= 20, "{pairs} pairs of moving samples: {samples:?}");
    assert_eq!(emu.stats().programs_started, 1);
}

#[test]
fn ur_rtde_control_interface_uploads_its_script_and_streams_speedj() {
    let _ports = PORTS.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let emu = emulator();
    let (m, _) = run_script("ur_control.py", &[], || std::thread::sleep(Duration::from_millis(20)));
    eprintln!("the peer read: {m:?}");
    assert_eq!(int(&m, "control_connected"), 1);
    assert_eq!(
        int(&m, "program_running"),
        1,
        "the emulator runs ur_rtde's rtde_control script"
    );
    assert_eq!(floats(&m, "moving_qd"), [0.1, 0.0, 0.0, 0.0, 0.0, -0.05]);
    assert_eq!(floats(&m, "stopped_qd"), [0.0; 6], "speedStop");
    let (q0, q1) = (floats(&m, "q0"), floats(&m, "q1"));
    // 100 cycles of 2 ms at 0.1 rad/s, give or take the cycles before the first and the stop.
    let moved = q1[0] - q0[0];
    assert!((0.018..0.03).contains(&moved), "{moved} rad");
    assert!(
        (q1[5] - q0[5] + moved / 2.0).abs() < 1e-9,
        "joint 6 at half the speed, the other way"
    );
    assert_eq!(q1, emu.state().q, "the emulator stopped where the peer saw it");
    assert_eq!(int(&m, "runtime_state"), 1, "stopScript stops the program");
    assert_eq!(emu.stats().programs_started, 1);
}
