//! Guard teeth: for each hazard whose guard can be switched off (`guard-switches` feature,
//! `Controller::disable_guard`), the property checker of `tests/common/mod.rs` must FIND a
//! violation once that guard is gone, on a targeted fault sequence, while the same sequence
//! passes with every guard in place. This shows that the invariants of `tests/properties.rs`
//! actually depend on each guard, i.e. that the property suite would catch its removal.
//!
//! Run: `cargo test --features guard-switches --test guard_teeth`.
//!
//! Not shown here: H9 (plan checks; the scenario's plan is valid, so without the checks the
//! same plan is accepted and nothing differs) and H10 (joint limits and singularities; no
//! nominal or injected motion of the simulated procedure comes near a joint limit or a
//! singular configuration).
#![cfg(feature = "guard-switches")]

mod common;

use common::{Case, Corruption, Op, check_case};
use foramen_controller::event::Operator;
use foramen_controller::{Hazard, PhaseKind};
use proptest::prelude::*;
use proptest::test_runner::{RngSeed, TestRunner};

/// A targeted case: `ops` on a 1-view scenario, with the seed drawn by the runner.
fn cases(ops: Vec<Op>) -> impl Strategy<Value = Case> {
    (0u64..1000).prop_map(move |seed| Case {
        seed,
        views: 1,
        noise_mm: 0.05,
        ops: ops.clone(),
    })
}

fn runner(cases: u32) -> TestRunner {
    TestRunner::new(ProptestConfig {
        cases,
        rng_seed: RngSeed::Fixed(20_261_212),
        failure_persistence: None,
        max_shrink_iters: 0,
        ..ProptestConfig::default()
    })
}

/// The sequence passes with every guard, and fails with `disabled` off, with a message naming
/// `expect` (the violated property).
fn assert_teeth(ops: Vec<Op>, disabled: &[Hazard], expect: &str) {
    let strategy = cases(ops);
    let ok = runner(2).run(&strategy, |case| {
        check_case(&case, &[]).map(|_| ()).map_err(TestCaseError::fail)
    });
    assert!(ok.is_ok(), "control run (all guards on) failed: {ok:?}");
    let err = runner(2).run(&strategy, |case| {
        check_case(&case, disabled).map(|_| ()).map_err(TestCaseError::fail)
    });
    let Err(e) = err else {
        panic!("with {disabled:?} disabled the property checker found no violation")
    };
    let msg = e.to_string();
    eprintln!("{disabled:?} off: {}", msg.lines().next().unwrap_or_default());
    assert!(
        msg.contains(expect),
        "with {disabled:?} disabled the violation found was not {expect}: {msg}"
    );
}

fn to_insert() -> Op {
    Op::RunUntil(PhaseKind::Insert, 9000)
}

#[test]
fn h1_registration() {
    // A result whose device poses disagree with the tracker by 5 mm must not be verified.
    assert_teeth(
        vec![Op::BadRegistration(Corruption::DeviceOffset), Op::Run(400)],
        &[Hazard::H1Registration],
        "H1",
    );
}

#[test]
fn h2_deviation() {
    // A bumped device marker (3 mm across the line): the guard holds as soon as the estimate
    // leaves the line; without it the loop steers the true tip 3 mm off the line in tissue.
    // ((0, 1, 0.15) is perpendicular to the first target's direction (0.35, 0.15, -1) in RB.)
    assert_teeth(
        vec![
            to_insert(),
            Op::Run(2500),
            Op::MarkerBias([0.0, 1.0, 0.15], 3.0),
            Op::Run(1000),
        ],
        &[Hazard::H2Deviation],
        "H2",
    );
}

#[test]
fn h3_depth() {
    // Without H3 the insertion setpoint runs past the target.
    assert_teeth(vec![to_insert(), Op::Run(9000)], &[Hazard::H3Depth], "H3");
}

#[test]
fn h4_speed() {
    // Without H4 the first joint move of the acquisition jumps from rest (acceleration limit).
    assert_teeth(vec![to_insert(), Op::Run(200)], &[Hazard::H4Speed], "H4");
}

#[test]
fn h5_stale_tracker() {
    // Tracker frames lost for 500 ms during insertion: without H5 the loop keeps moving on the
    // last (stale) frame.
    assert_teeth(
        vec![to_insert(), Op::Run(300), Op::TrackerLoss(500), Op::Run(200)],
        &[Hazard::H5Stale],
        "H5",
    );
}

#[test]
fn h5_robot_watchdog() {
    // Ten robot states lost during insertion: the watchdog must stop the robot.
    assert_teeth(
        vec![to_insert(), Op::Run(300), Op::RobotGap(10), Op::Run(100)],
        &[Hazard::H5Stale],
        "H5",
    );
}

#[test]
fn h6_patient_motion() {
    // The patient moves 2.5 mm during insertion: without H6 the insertion continues.
    assert_teeth(
        vec![
            to_insert(),
            Op::Run(300),
            Op::MovePatient([1.0, 0.0, 0.0], 2.5),
            Op::Run(300),
        ],
        &[Hazard::H6PatientMotion],
        "H6",
    );
}

#[test]
fn h7_force() {
    assert_teeth(
        vec![to_insert(), Op::Run(300), Op::ForceSpike(20.0), Op::Run(100)],
        &[Hazard::H7Force],
        "H7",
    );
}

#[test]
fn h8_estop() {
    assert_teeth(
        vec![to_insert(), Op::Run(100), Op::Operator(Operator::EStop), Op::Run(300)],
        &[Hazard::H8EStop],
        "H8",
    );
}

#[test]
fn h11_input() {
    // A NaN robot state and a NaN load-cell reading must be rejected and recorded.
    assert_teeth(
        vec![Op::RunUntil(PhaseKind::Approach, 9000), Op::NanRobot, Op::Run(50)],
        &[Hazard::H11Input],
        "H11",
    );
    assert_teeth(vec![to_insert(), Op::NanForce, Op::Run(50)], &[Hazard::H11Input], "H11");
}
