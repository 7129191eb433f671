//! The fault scenarios of `foramen simulate --fault NAME` (issue 7; the table in
//! docs/simulation.md), each with a perfect registration so that it runs in seconds. For each:
//! the reference model of the property tests (`tests/common`) checks every controller input
//! as the run goes (no safety invariant violated), the run ends in its documented phase
//! ([`ScenarioConfig::expected_end`]) with the documented guard having fired after the fault
//! was injected, the completed insertions are inside their true zones, the procedure log
//! replays bit-exactly, and `foramen simulate --fault NAME` prints what happened and exits
//! with the status of the expected end.

// `ensure!` negates its condition: a NaN must fail a check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod common;

use std::io::Cursor;
use std::process::Command as Process;

use common::CheckSink;
use foramen_controller::event::Input;
use foramen_controller::output::{Command, Decision, Hazard, Trace};
use foramen_controller::{Controller, PhaseKind};
use foramen_logs::{LogMeta, LogWriter, ProcedureLog, replay};
use foramen_sim::{FaultScenario, RunOutcome, Scenario, ScenarioConfig, StepSink};

type MemWriter = LogWriter<Cursor<Vec<u8>>>;

/// Records every step into an in-memory procedure log.
struct MemLog {
    writer: std::rc::Rc<std::cell::RefCell<Option<MemWriter>>>,
    index: u64,
}

impl StepSink for MemLog {
    fn input(&mut self, now: u64, input: &Input) {
        let mut w = self.writer.borrow_mut();
        self.index = w.as_mut().expect("open").input(now, input).expect("input recorded");
    }
    fn outputs(&mut self, now: u64, commands: &[Command], traces: &[Trace], controller: &Controller) {
        let mut g = self.writer.borrow_mut();
        let w = g.as_mut().expect("open");
        for c in commands {
            w.command(now, self.index, c).expect("command recorded");
        }
        for t in traces {
            w.trace(now, self.index, t).expect("trace recorded");
        }
        w.digest(now, self.index, controller.state_digest())
            .expect("digest recorded");
    }
}

/// The guard each scenario must show (hazard, decision) after the fault.
fn expected_guard(f: FaultScenario) -> (Hazard, Decision) {
    match f {
        FaultScenario::TrackerDropout | FaultScenario::LostImage | FaultScenario::StaleRobot => {
            (Hazard::H5Stale, Decision::Hold)
        }
        FaultScenario::PatientMotion => (Hazard::H6PatientMotion, Decision::Hold),
        FaultScenario::BadRegistration => (Hazard::H1Registration, Decision::Hold),
        FaultScenario::ForceSpike => (Hazard::H7Force, Decision::Hold),
        FaultScenario::EStop => (Hazard::H8EStop, Decision::SafeStop),
        FaultScenario::ProtectiveStop => (Hazard::H8EStop, Decision::Hold),
    }
}

/// Fails with the message unless the condition holds.
macro_rules! ensure {
    ($cond:expr, $($msg:tt)*) => {
        if !$cond {
            return Err(format!($($msg)*));
        }
    };
}

/// Runs scenario `f` (with `disabled` guards off, `guard-switches` builds only) under the
/// reference model and a log recorder; returns the scenario, its outcome and its log.
fn run_checked(f: FaultScenario, disabled: &[Hazard]) -> Result<(Scenario, RunOutcome, Vec<u8>), String> {
    let mut cfg = ScenarioConfig::default();
    f.apply(&mut cfg);
    let mut sc = Scenario::new(cfg);
    #[cfg(feature = "guard-switches")]
    for h in disabled {
        sc.controller.disable_guard(*h);
    }
    #[cfg(not(feature = "guard-switches"))]
    assert!(disabled.is_empty(), "guard switches need the `guard-switches` feature");
    let mut check = CheckSink::new(&mut sc)?;
    let writer = std::rc::Rc::new(std::cell::RefCell::new(Some(
        LogWriter::new(Cursor::new(Vec::new()), sc.controller.config(), &LogMeta::default()).expect("log starts"),
    )));
    check.inner = Some(Box::new(MemLog {
        writer: writer.clone(),
        index: 0,
    }));
    sc.sink = Some(Box::new(check));
    let o = sc.run();
    let sink: Box<dyn std::any::Any> = sc.sink.take().expect("sink");
    let check = sink.downcast::<CheckSink>().expect("the checker");
    if let Some(e) = &check.error {
        return Err(format!("{}: invariant violated: {e}", f.name()));
    }
    ensure!(check.checked == o.inputs, "{}: not every input was checked", f.name());
    drop(check);
    let w = writer.borrow_mut().take().expect("writer");
    let (_, cursor) = w.finish().expect("log finishes");
    Ok((sc, o, cursor.into_inner()))
}

/// Every property of scenario `f` (module docs); `Err` names the first that fails.
fn verdict(f: FaultScenario, disabled: &[Hazard]) -> Result<(), String> {
    let (sc, o, log) = run_checked(f, disabled)?;
    let name = f.name();
    let cfg = sc.scenario_config();
    let n = sc.plan().targets.len();
    let expected = cfg.expected_end();
    ensure!(
        expected.matches(&o, n),
        "{name}: ended {:?} (aborted {}) with {} targets, expected {}; transitions {:?}",
        o.final_phase,
        o.aborted,
        o.targets.len(),
        expected.describe(n),
        o.transitions
    );
    // The fault fired (except a bad registration, which is a registration source) and the
    // documented guard acted after it.
    let start = if f == FaultScenario::BadRegistration {
        0
    } else {
        ensure!(o.faults.len() == 1, "{name}: the fault fired once: {:?}", o.faults);
        o.faults[0].started_ns
    };
    let (hazard, decision) = expected_guard(f);
    let Some(fired) = o
        .guard_events
        .iter()
        .find(|g| g.1 == hazard && g.2 == decision && g.0 >= start)
    else {
        return Err(format!(
            "{name}: no {hazard:?} {decision:?} after t={start}: {:?}",
            o.guard_events
        ));
    };
    // Within 100 ms of the fault for the device faults that act at once.
    if !matches!(f, FaultScenario::BadRegistration | FaultScenario::LostImage) {
        ensure!(
            fired.0 - start <= 100_000_000,
            "{name}: guard {} ms late",
            (fired.0 - start) / 1_000_000
        );
    }
    // Ground truth: completed insertions inside their zones, on the line, at safe speed, and
    // the robot never moved on stale tracker data.
    for t in &o.targets {
        ensure!(t.in_zone && t.tip_error_mm <= 0.5, "{name}: target {} {t:?}", t.target);
        ensure!(
            t.max_lateral_mm < 1.0,
            "{name}: target {} lateral {}",
            t.target,
            t.max_lateral_mm
        );
    }
    ensure!(
        o.max_tissue_speed_mm_s <= 2.0,
        "{name}: tissue speed {}",
        o.max_tissue_speed_mm_s
    );
    ensure!(!o.moved_while_stale, "{name}: moved on stale tracker data");
    // The log replays bit-exactly.
    let parsed = ProcedureLog::from_bytes(&log).map_err(|e| format!("{name}: log: {e}"))?;
    let r = replay(&parsed);
    ensure!(r.is_exact(), "{name}: replay diverged: {:?}", r.divergence);
    ensure!(r.inputs == o.inputs, "{name}: not every input replayed");
    Ok(())
}

fn check_scenario(f: FaultScenario) {
    if let Err(e) = verdict(f, &[]) {
        panic!("{e}");
    }
}

#[test]
fn tracker_dropout() {
    check_scenario(FaultScenario::TrackerDropout);
}

#[test]
fn patient_motion() {
    check_scenario(FaultScenario::PatientMotion);
}

#[test]
fn bad_registration() {
    check_scenario(FaultScenario::BadRegistration);
}

#[test]
fn force_spike() {
    check_scenario(FaultScenario::ForceSpike);
}

#[test]
fn e_stop() {
    check_scenario(FaultScenario::EStop);
}

#[test]
fn protective_stop() {
    check_scenario(FaultScenario::ProtectiveStop);
}

#[test]
fn lost_image() {
    check_scenario(FaultScenario::LostImage);
}

#[test]
fn stale_robot() {
    check_scenario(FaultScenario::StaleRobot);
}

/// Without a fault the checked run is the nominal one: Done, every target.
#[test]
fn no_fault_ends_done_with_every_target() {
    let mut sc = Scenario::new(ScenarioConfig::default());
    let check = CheckSink::new(&mut sc).expect("checker");
    sc.sink = Some(Box::new(check));
    let o = sc.run();
    let sink: Box<dyn std::any::Any> = sc.sink.take().expect("sink");
    let check = sink.downcast::<CheckSink>().expect("the checker");
    assert!(check.error.is_none(), "{:?}", check.error);
    assert!(
        ScenarioConfig::default()
            .expected_end()
            .matches(&o, sc.plan().targets.len())
    );
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert!(o.faults.is_empty() && o.operator.is_empty());
}

/// `foramen simulate --fault NAME` says what happened and exits 0 when the end is the
/// documented one (two scenarios: one that recovers, one that holds).
#[test]
fn the_cli_reports_the_fault_and_its_end() {
    for (name, guard, end) in [
        (
            "force-spike",
            "H7Force  Hold",
            "end: Done, 1 targets; expected Done, 1 of 2 targets: as expected",
        ),
        (
            "bad-registration",
            "H1Registration  Hold",
            "end: Hold, 0 targets; expected Hold, 0 of 2 targets: as expected",
        ),
    ] {
        let out = Process::new(env!("CARGO_BIN_EXE_foramen"))
            .args([
                "simulate",
                "--registration",
                "perfect",
                "--no-log",
                "--calibration",
                "truth",
                "--fault",
                name,
            ])
            .output()
            .expect("foramen runs");
        let text = String::from_utf8_lossy(&out.stdout);
        assert!(out.status.success(), "{name}: exit {:?}\n{text}", out.status);
        assert!(text.contains(guard), "{name}: no {guard:?} in\n{text}");
        assert!(text.contains(end), "{name}: no {end:?} in\n{text}");
        if name == "force-spike" {
            assert!(text.contains("fault: load cell reads 25 N for 50 ms at 10 mm — injected at t="));
            assert!(text.contains("operator: Retract at t="));
        }
    }
}

/// Teeth (`cargo test --features guard-switches --test faults`): with the guard that answers a
/// scenario's fault disabled, the same checks fail.
#[cfg(feature = "guard-switches")]
#[test]
fn without_its_guard_each_fault_scenario_fails_its_checks() {
    let mut passed = Vec::new();
    // Not here: the tracker dropout and the lost image, whose holds do not depend on the H5
    // switch (a missing tip estimate and the image timeout hold in every build; measured:
    // both pass their checks with H5 disabled).
    for (f, h) in [
        (FaultScenario::StaleRobot, Hazard::H5Stale),
        (FaultScenario::PatientMotion, Hazard::H6PatientMotion),
        (FaultScenario::BadRegistration, Hazard::H1Registration),
        (FaultScenario::ForceSpike, Hazard::H7Force),
        (FaultScenario::EStop, Hazard::H8EStop),
        (FaultScenario::ProtectiveStop, Hazard::H8EStop),
    ] {
        let r = verdict(f, &[h]);
        eprintln!(
            "{} without {h:?}: {}",
            f.name(),
            r.as_ref().err().map_or("passed", |e| e.as_str())
        );
        passed.push((f.name(), r.is_ok()));
    }
    assert!(passed.iter().all(|p| !p.1), "{passed:?}");
}
