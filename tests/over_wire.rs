//! `foramen simulate --over-wire` (issue 8): the procedure's robot reached through our RTDE
//! driver on loopback TCP, the UR emulator running our uploaded URScript program and
//! integrating the simulated OR's joints. The controller must receive exactly what it receives
//! in-process (RTDE carries IEEE-754 doubles as they are, and the loop keeps the clock), for
//! the default procedure, the 500 Hz UR10e and every fault scenario; a link that fails mid-run
//! leaves the robot's stream stale and the controller holding, with the error recorded.

use foramen_controller::PhaseKind;
use foramen_controller::event::{Event, Input};
use foramen_controller::kinematics::RobotModel;
use foramen_controller::output::Hazard;
use foramen_emulators::wire::WireRobot;
use foramen_sim::{FaultScenario, RunOutcome, Scenario, ScenarioConfig};

/// Runs `cfg` in-process, or with the robot over the wire (optionally dropping the link at a
/// cycle); returns the scenario after the run, the outcome, and the link's cycle count.
fn run(cfg: &ScenarioConfig, wire: bool, drop_at: Option<u64>) -> (Scenario, RunOutcome, u64) {
    let mut sc = Scenario::new(cfg.clone());
    if wire {
        let mut link = WireRobot::start(sc.period()).expect("the link starts");
        if let Some(n) = drop_at {
            link = link.dropping_connections_at_cycle(n);
        }
        sc.robot_link = Some(Box::new(link));
    }
    let outcome = sc.run();
    let cycles = sc.robot_link.as_ref().map_or(0, |l| l.cycles());
    (sc, outcome, cycles)
}

fn bytes<T: serde::Serialize>(v: &T) -> Vec<u8> {
    postcard::to_stdvec(v).expect("serialise")
}

/// The in-process and the over-the-wire run of `cfg` give the controller the same inputs, bit
/// for bit, and so the same commands, traces and outcome.
fn same_over_the_wire(cfg: &ScenarioConfig, what: &str) {
    let (a, oa, _) = run(cfg, false, None);
    let (b, ob, cycles) = run(cfg, true, None);
    assert!(
        b.device_errors.is_empty(),
        "{what}: device errors {:?}",
        b.device_errors
    );
    let robot_inputs = b
        .inputs
        .iter()
        .filter(|(_, i)| matches!(i, Input::Event(Event::Robot(_))))
        .count() as u64;
    assert!(robot_inputs > 10_000, "{what}: {robot_inputs} robot states");
    assert_eq!(cycles, robot_inputs, "{what}: one emulator cycle per robot state");
    assert_eq!(a.inputs.len(), b.inputs.len(), "{what}: input counts");
    for (k, (x, y)) in a.inputs.iter().zip(&b.inputs).enumerate() {
        assert!(bytes(x) == bytes(y), "{what}: input {k} differs: {x:?} vs {y:?}");
    }
    assert!(bytes(&a.commands) == bytes(&b.commands), "{what}: commands");
    assert!(bytes(&a.traces) == bytes(&b.traces), "{what}: traces");
    assert_eq!(oa.final_phase, ob.final_phase, "{what}");
    assert_eq!(ob.final_phase, cfg.expected_end().phase, "{what}: the documented end");
    assert_eq!(oa.end_time_ns, ob.end_time_ns, "{what}");
    assert_eq!(
        oa.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
        ob.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
        "{what}: tip errors"
    );
}

#[test]
fn the_default_procedure_over_the_wire_is_bit_identical_to_the_in_process_one() {
    let cfg = ScenarioConfig::default();
    same_over_the_wire(&cfg, "UR10 (CB3, 125 Hz), seed 1");
    same_over_the_wire(
        &ScenarioConfig {
            seed: 7,
            ..ScenarioConfig::default()
        },
        "UR10 seed 7",
    );
}

#[test]
fn a_ur10e_at_500_hz_over_the_wire_is_bit_identical() {
    let cfg = ScenarioConfig {
        robot: RobotModel::Ur10e,
        ..ScenarioConfig::default()
    };
    same_over_the_wire(&cfg, "UR10e (e-Series, 500 Hz)");
}

#[test]
fn every_fault_scenario_over_the_wire_is_bit_identical() {
    for f in FaultScenario::ALL {
        let mut cfg = ScenarioConfig::default();
        f.apply(&mut cfg);
        same_over_the_wire(&cfg, f.name());
    }
}

#[test]
fn a_link_dropped_mid_run_holds_the_controller_then_reconnects_and_the_procedure_completes() {
    let cfg = ScenarioConfig::default();
    let (sc, o, _) = run(&cfg, true, Some(5_000));
    let first = sc.device_errors.first().expect("the link's failure is recorded");
    assert_eq!(first.1, "robot");
    assert!(
        first.2.contains("robot over the wire") && first.2.contains("Disconnected"),
        "{:?}",
        sc.device_errors
    );
    let t_drop = first.0;
    assert_eq!(
        t_drop,
        4_999 * sc.period(),
        "the command of cycle 5000 (at 4999 periods) is refused"
    );
    let link = sc.robot_link.as_ref().expect("linked");
    let d = link.describe();
    assert!(
        d.contains("1 link failures, 1 reconnections") && d.contains("2 program uploads"),
        "{d}"
    );
    // No robot state for the second the link is down, then the stream is back.
    let robot_times: Vec<u64> = sc
        .inputs
        .iter()
        .filter_map(|(t, i)| matches!(i, Input::Event(Event::Robot(_))).then_some(*t))
        .collect();
    let gap = robot_times.windows(2).map(|w| w[1] - w[0]).max().expect("states");
    assert!(
        (125 * sc.period()..=127 * sc.period()).contains(&gap),
        "the stream's gap is the reconnection's: {gap} ns"
    );
    assert!(
        o.guard_events
            .iter()
            .any(|(t, h, ..)| *h == Hazard::H5Stale && *t > t_drop),
        "the stale robot stream is a hold: {:?}",
        o.guard_events
    );
    assert_eq!(
        o.final_phase,
        PhaseKind::Done,
        "the operator resumes once the robot is back"
    );
    assert_eq!(o.targets.len(), sc.plan().targets.len());
    assert!(o.targets.iter().all(|t| t.in_zone), "{:?}", o.targets);
    assert!(!o.moved_while_stale, "the robot did not move while its state was stale");
}

#[test]
fn foramen_simulate_over_the_wire_reports_the_link_and_its_log_replays_bit_exactly() {
    let dir = std::env::temp_dir().join(format!("foramen-over-wire-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let log = dir.join("wire.mcap");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_foramen"))
        .args([
            "simulate",
            "--registration",
            "perfect",
            "--over-wire",
            "--no-report",
            "--log",
        ])
        .arg(&log)
        .output()
        .expect("foramen runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find(|l| l.starts_with("robot over the wire: UR RTDE over loopback TCP"))
        .unwrap_or_else(|| panic!("no link line in\n{stdout}"));
    assert!(line.contains("0 link failures"), "{line}");
    assert!(stdout.contains("replay: BIT-EXACT"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}
