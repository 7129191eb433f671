//! H9: the plan checks of Idle. Every unsafe plan is rejected with a reason naming the target
//! and the numbers, the controller stays in Idle and commands nothing.

use foramen_controller::config::Plan;
use foramen_controller::output::{PlanCheck, Trace};
use foramen_controller::{Controller, Event, PhaseKind};
use foramen_geometry::{ConvexZone, Point};
use foramen_sim::{Scenario, ScenarioConfig};

fn scenario() -> Scenario {
    Scenario::new(ScenarioConfig::default())
}

/// Loads `plan` into a fresh controller with the scenario's configuration.
fn load(s: &Scenario, plan: Plan) -> (Controller, Vec<Trace>) {
    let mut c = Controller::new(s.controller.config().clone());
    c.handle_event(0, &Event::LoadPlan(plan));
    let mut traces = Vec::new();
    while let Some(t) = c.poll_trace() {
        traces.push(t);
    }
    (c, traces)
}

fn rejected(s: &Scenario, plan: Plan) -> (u8, PlanCheck, f64, f64) {
    let (mut c, traces) = load(s, plan);
    assert_eq!(
        c.phase().kind(),
        PhaseKind::Idle,
        "a rejected plan leaves the controller in Idle"
    );
    assert!(c.poll_command().is_none(), "a rejected plan commands nothing");
    traces
        .iter()
        .find_map(|t| match t {
            Trace::PlanRejected {
                target,
                check,
                value,
                threshold,
                ..
            } => Some((*target, *check, *value, *threshold)),
            _ => None,
        })
        .expect("a PlanRejected trace")
}

#[test]
fn the_scenario_plan_is_accepted() {
    let s = scenario();
    let (c, traces) = load(&s, s.plan().clone());
    assert_eq!(c.phase().kind(), PhaseKind::Acquire);
    assert!(
        traces
            .iter()
            .any(|t| matches!(t, Trace::PlanAccepted { targets: 2, .. }))
    );
}

#[test]
fn target_outside_its_zone_is_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    let t = plan.targets[1].line.target.coords;
    // Move the zone 4 mm away from the target (the zone is a ±3 mm box).
    plan.targets[1].zone = ConvexZone::axis_box(
        Point::new(t.x + 1.0, t.y - 3.0, t.z - 3.0),
        Point::new(t.x + 7.0, t.y + 3.0, t.z + 3.0),
    );
    let (target, check, value, _) = rejected(&s, plan);
    assert_eq!((target, check), (1, PlanCheck::TargetOutsideZone));
    assert!(
        (value - 1.0).abs() < 1e-9,
        "signed depth of the target outside the zone: {value}"
    );
}

#[test]
fn target_on_the_zone_boundary_is_rejected_by_the_margin() {
    let s = scenario();
    let mut plan = s.plan().clone();
    let t = plan.targets[0].line.target.coords;
    plan.targets[0].zone = ConvexZone::axis_box(
        Point::new(t.x - 0.2, t.y - 3.0, t.z - 3.0),
        Point::new(t.x + 3.0, t.y + 3.0, t.z + 3.0),
    );
    let (target, check, value, threshold) = rejected(&s, plan);
    assert_eq!((target, check), (0, PlanCheck::TargetOutsideZone));
    assert!(value > threshold, "{value} vs margin {threshold}");
}

#[test]
fn insufficient_bone_clearance_is_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    plan.targets[0].bone_clearance_mm = 1.2;
    let (target, check, value, threshold) = rejected(&s, plan);
    assert_eq!(
        (target, check, value, threshold),
        (0, PlanCheck::BoneClearance, 1.2, 2.0)
    );
}

#[test]
fn a_needle_too_short_for_the_depth_is_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    plan.targets[1].needle_length_mm = 65.0; // depth 60 mm + 10 mm margin needed
    let (target, check, value, threshold) = rejected(&s, plan);
    assert_eq!((target, check, value), (1, PlanCheck::NeedleLength, 65.0));
    assert!((threshold - 70.0).abs() < 1e-6);
}

#[test]
fn a_predicted_tip_offset_too_long_or_not_finite_is_rejected() {
    // The host's predicted bend (the controller aims around it) is bounded, and a NaN is no
    // bend at all: both refused.
    let s = scenario();
    let mut plan = s.plan().clone();
    plan.targets[1].tip_offset_mm = [2.4, -1.8, 0.0]; // 3 mm, at the limit: accepted
    let (c, _) = load(&s, plan.clone());
    assert_eq!(c.phase().kind(), PhaseKind::Acquire);
    plan.targets[1].tip_offset_mm = [2.4, -1.9, 0.0];
    let (target, check, value, threshold) = rejected(&s, plan.clone());
    assert_eq!((target, check, threshold), (1, PlanCheck::TipOffset, 3.0));
    assert!((value - 2.4f64.hypot(1.9)).abs() < 1e-12, "{value}");
    plan.targets[1].tip_offset_mm = [f64::NAN, 0.0, 0.0];
    let (target, check, value, _) = rejected(&s, plan);
    assert_eq!((target, check), (1, PlanCheck::TipOffset));
    assert!(value.is_nan());
}

#[test]
fn an_unreachable_target_is_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    // Shift the whole line 2 m away (CT frame): far outside the UR-10's reach.
    let line = &mut plan.targets[0].line;
    line.entry.coords.x += 2000.0;
    line.target.coords.x += 2000.0;
    let c = plan.targets[0].line.target.coords;
    plan.targets[0].zone = ConvexZone::axis_box(
        Point::new(c.x - 3.0, c.y - 3.0, c.z - 3.0),
        Point::new(c.x + 3.0, c.y + 3.0, c.z + 3.0),
    );
    let (target, check, _, _) = rejected(&s, plan);
    assert_eq!((target, check), (0, PlanCheck::Unreachable));
}

#[test]
fn degenerate_and_non_finite_lines_are_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    plan.targets[0].line.entry = plan.targets[0].line.target;
    assert_eq!(rejected(&s, plan).1, PlanCheck::BadLine);
    let mut plan = s.plan().clone();
    plan.targets[1].line.entry.coords.y = f64::NAN;
    assert_eq!(rejected(&s, plan).1, PlanCheck::BadLine);
}

#[test]
fn an_empty_plan_is_rejected() {
    let s = scenario();
    let mut plan = s.plan().clone();
    plan.targets.clear();
    assert_eq!(rejected(&s, plan).1, PlanCheck::NoTargets);
}

#[test]
fn a_bad_configuration_is_rejected_with_the_plan() {
    let s = scenario();
    let mut config = s.controller.config().clone();
    config.guards.lateral_warn_mm = 3.0; // warn above stop
    let mut c = Controller::new(config);
    c.handle_event(0, &Event::LoadPlan(s.plan().clone()));
    let mut found = None;
    while let Some(t) = c.poll_trace() {
        if let Trace::PlanRejected { check, .. } = t {
            found = Some(check);
        }
    }
    assert_eq!(found, Some(PlanCheck::BadConfig));
    assert_eq!(c.phase().kind(), PhaseKind::Idle);
}

/// Teeth for H9: with the plan checks switched off, a target outside its zone is accepted and
/// the closed loop faithfully drives the needle outside the zone, which the scenario's
/// ground-truth check (every completed tip inside its zone) reports.
#[cfg(feature = "guard-switches")]
#[test]
fn without_h9_a_target_outside_its_zone_ends_outside() {
    let mut s = scenario();
    let t = s.plan().targets[0].line.target.coords;
    s.plan_mut().targets[0].zone = ConvexZone::axis_box(
        Point::new(t.x + 1.0, t.y - 3.0, t.z - 3.0),
        Point::new(t.x + 7.0, t.y + 3.0, t.z + 3.0),
    );
    s.controller.disable_guard(foramen_controller::Hazard::H9Plan);
    // H1's verification re-checks targets against their zones after registration: disabled
    // too, so that only the plan checks stand between the bad plan and the patient.
    s.controller.disable_guard(foramen_controller::Hazard::H1Registration);
    let o = s.run();
    assert!(o.targets.iter().any(|t| t.target == 0 && !t.in_zone), "{:?}", o.targets);
}
