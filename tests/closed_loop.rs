//! Closed-loop scenarios (issue 2 §6): the controller drives a simulated UR-10 whose true
//! kinematics differ from the controller's model, closed on a simulated optical tracker with
//! 0.25 mm RMS noise at 60 Hz and 12 ms latency, through approach, insert, detach and retract,
//! with a perfect registration.

use foramen_controller::PhaseKind;
use foramen_controller::kinematics::RobotModel;
use foramen_controller::output::{Decision, Hazard};
use foramen_sim::{Fault, RegistrationSource, Scenario, ScenarioConfig};

fn stops(o: &foramen_sim::RunOutcome) -> Vec<(u64, Hazard, Decision)> {
    o.guard_events
        .iter()
        .filter(|g| matches!(g.2, Decision::Hold | Decision::SafeStop | Decision::Reject))
        .map(|g| (g.0, g.1, g.2))
        .collect()
}

fn assert_nominal(cfg: ScenarioConfig) {
    let seed = cfg.seed;
    let mut s = Scenario::new(cfg);
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done, "seed {seed}: {:?}", o.transitions);
    assert_eq!(
        o.targets.len(),
        s.plan().targets.len(),
        "seed {seed}: every target completed"
    );
    for t in &o.targets {
        assert!(
            t.tip_error_mm <= 0.5,
            "seed {seed} target {}: tip error {} mm",
            t.target,
            t.tip_error_mm
        );
        assert!(
            t.max_lateral_mm < 0.5,
            "seed {seed} target {}: lateral {} mm",
            t.target,
            t.max_lateral_mm
        );
        assert!(t.in_zone, "seed {seed} target {} outside its zone", t.target);
    }
    assert!(stops(&o).is_empty(), "seed {seed}: no guard may fire: {:?}", stops(&o));
    assert!(
        o.max_tissue_speed_mm_s <= 2.0,
        "seed {seed}: tissue speed {}",
        o.max_tissue_speed_mm_s
    );
}

#[test]
fn nominal_procedure_reaches_every_target_ur10() {
    for seed in 1..=3 {
        assert_nominal(ScenarioConfig {
            seed,
            ..ScenarioConfig::default()
        });
    }
}

#[test]
fn nominal_procedure_reaches_every_target_ur10e() {
    assert_nominal(ScenarioConfig {
        seed: 7,
        robot: RobotModel::Ur10e,
        ..ScenarioConfig::default()
    });
}

#[test]
fn larger_kinematic_error_is_corrected_by_the_closed_loop() {
    // 3 mm / 0.3° DH errors: open-loop the tip would miss by several millimetres.
    assert_nominal(ScenarioConfig {
        seed: 11,
        dh_error_mm: 3.0,
        dh_error_rad: 0.005,
        ..ScenarioConfig::default()
    });
}

#[test]
fn tracker_dropout_mid_insert_stops_the_robot() {
    let cfg = ScenarioConfig {
        faults: vec![Fault::TrackerDropout {
            at_depth_mm: 10.0,
            duration_ns: 1_000_000_000,
        }],
        ..ScenarioConfig::default()
    };
    let mut s = Scenario::new(cfg);
    let max_age = s.controller.config().guards.tracker_max_age_ns;
    let period = s.period();
    let o = s.run();
    let start = o.dropout_started_ns.expect("the dropout happened");
    let h5 = stops(&o)
        .into_iter()
        .find(|g| g.1 == Hazard::H5Stale)
        .expect("H5 fired");
    assert_eq!(h5.2, Decision::Hold);
    // The last visible frame was measured at most one tracker period before the dropout and
    // arrives 12 ms late; H5 must stop within its age limit plus one control period of that.
    let bound = max_age + 17_000_000 + 12_000_000 + period;
    assert!(
        h5.0 >= start && h5.0 - start <= bound,
        "H5 after {} ns (bound {bound})",
        h5.0 - start
    );
    assert!(!o.moved_while_stale, "the robot moved on stale tracker data");
    assert!(
        o.transitions
            .iter()
            .any(|t| t.1 == PhaseKind::Insert && t.2 == PhaseKind::Hold)
    );
    // After the operator resumed, the procedure still completed accurately.
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert!(o.targets.iter().all(|t| t.tip_error_mm <= 0.5 && t.in_zone));
}

#[test]
fn failed_registration_verification_holds_without_line_motion() {
    let cfg = ScenarioConfig {
        registration: RegistrationSource::Mislabelled,
        ..ScenarioConfig::default()
    };
    let mut s = Scenario::new(cfg);
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Hold);
    assert!(stops(&o).iter().any(|g| g.1 == Hazard::H1Registration));
    assert!(o.targets.is_empty());
    let line_motion = s
        .commands
        .iter()
        .any(|c| matches!(c, foramen_controller::Command::JointVelocity { setpoint: Some(_), .. }));
    assert!(
        !line_motion,
        "no approach or insertion motion without a verified registration"
    );
}

#[test]
fn the_same_seed_gives_identical_commands_and_traces() {
    let run = || {
        let mut s = Scenario::new(ScenarioConfig {
            seed: 5,
            ..ScenarioConfig::default()
        });
        s.run();
        (s.commands, s.traces)
    };
    let (c1, t1) = run();
    let (c2, t2) = run();
    assert_eq!(c1, c2);
    assert_eq!(t1, t2);
}
