//! The achieved needles and the error budget of `RunOutcome` (issue 7, items 5 and 7): the five
//! parts sum to the tip error, a calibration error shows up as the calibration part, breathing
//! as the breathing part, a bending needle as the deflection part (all of its bend, or what is
//! left of it when the controller aims around the predicted bend), and the achieved points in
//! the CT frame reproduce the true tip error.

use foramen_controller::PhaseKind;
use foramen_controller::output::{PlanCheck, Trace};
use foramen_geometry::{DeviceMarker, NeedleTip, Pose};
use foramen_sim::{MOUNT_RAD, NeedleDeflection, Scenario, ScenarioConfig, true_chain};
use nalgebra::Vector3;

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn dist(a: [f64; 3], b: [f64; 3]) -> f64 {
    norm([a[0] - b[0], a[1] - b[1], a[2] - b[2]])
}

#[test]
fn budget_parts_sum_to_the_tip_error_and_the_achieved_points_reproduce_it() {
    let mut s = Scenario::new(ScenarioConfig {
        seed: 4,
        ..ScenarioConfig::default()
    });
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert_eq!(o.targets.len(), s.plan().targets.len());
    for t in &o.targets {
        let b = &t.budget;
        assert!(
            (norm(b.total()) - t.tip_error_mm).abs() < 1e-9,
            "target {}: parts sum to {} mm, tip error {} mm",
            t.target,
            norm(b.total()),
            t.tip_error_mm
        );
        // A perfect registration and the exact calibration: the control part is all of it.
        assert!(norm(b.registration) < 1e-9, "{b:?}");
        assert!(norm(b.calibration) < 1e-9, "{b:?}");
        assert!(norm(b.motion) < 1e-9, "a still patient: {b:?}");
        assert!(norm(b.deflection) < 1e-9, "a straight needle: {b:?}");
        let plan = &s.plan().targets[usize::from(t.target)];
        let target = plan.line.target.to_array();
        assert!((dist(t.tip_ct, target) - t.tip_error_mm).abs() < 1e-9);
        assert!((dist(t.tip_ct, t.base_ct) - plan.needle_length_mm).abs() < 1e-9);
        // The base lies behind the tip, on the entry's side.
        let entry = plan.line.entry.to_array();
        assert!(dist(t.base_ct, entry) < dist(t.tip_ct, entry) + plan.needle_length_mm);
        assert!(dist(t.base_ct, target) > dist(t.tip_ct, target));
    }
}

#[test]
fn a_calibration_error_is_booked_as_calibration() {
    let truth = true_chain();
    let mut cal = truth.calibration();
    // The controller believes the tip 1.5 mm further along the marker's x than it is.
    let m = cal.marker_from_tip.validate().expect("valid");
    let off: Pose<DeviceMarker, NeedleTip> =
        Pose::from_parts(m.translation() + Vector3::new(1.5, 0.0, 0.0), m.rotation());
    cal.marker_from_tip = off.to_raw();
    let mut s = Scenario::new(ScenarioConfig {
        seed: 2,
        calibration: Some(cal),
        ..ScenarioConfig::default()
    });
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert!(!o.targets.is_empty());
    for t in &o.targets {
        let b = &t.budget;
        assert!((norm(b.calibration) - 1.5).abs() < 1e-6, "{b:?}");
        assert!(norm(b.registration) < 1e-9, "{b:?}");
        // The closed loop put the believed tip on the line: the true tip is ~1.5 mm off.
        assert!(norm(b.control) < 0.3, "{b:?}");
        assert!(t.tip_error_mm > 1.2 && t.tip_error_mm < 1.8, "{t:?}");
        assert!((norm(b.total()) - t.tip_error_mm).abs() < 1e-9);
    }
}

#[test]
fn breathing_is_booked_as_breathing() {
    // A perfect registration (the still anatomy's pose) and the exact calibration: what the
    // breathing moved the target by when the insertion completed is the breathing part, within
    // the model's peak displacement (1 mm anterior–posterior, 0.5 mm cranio-caudal).
    let mut s = Scenario::new(ScenarioConfig {
        seed: 4,
        breathing_mm: 1.0,
        ..ScenarioConfig::default()
    });
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert_eq!(o.targets.len(), s.plan().targets.len());
    assert!(o.breathing.moves());
    let peak = (1.0f64 + 0.25).sqrt();
    let mut moved = 0.0f64;
    for t in &o.targets {
        let b = &t.budget;
        assert!((norm(b.total()) - t.tip_error_mm).abs() < 1e-9, "{b:?} {t:?}");
        assert!(norm(b.registration) < 1e-9, "{b:?}");
        assert!(norm(b.calibration) < 1e-9, "{b:?}");
        assert!(norm(b.motion) <= peak + 1e-9, "{b:?}");
        moved = moved.max(norm(b.motion));
        // The breathing part is the whole difference to the still patient's tip error less
        // the loop's own residual.
        assert!(t.tip_error_mm <= norm(b.motion) + norm(b.control) + 1e-9, "{t:?}");
    }
    assert!(moved > 0.1, "the targets moved {moved} mm at most");
}

/// The bend of `deflection`'s needle for `target` at `depth` mm, and the host's prediction, in
/// the needle-tip frame (the module's formula, written out again here).
fn bends(deflection: &NeedleDeflection, target: u8, depth: f64) -> (Vector3<f64>, Vector3<f64>) {
    let (bevel, scale) = deflection.needle(target);
    let k = (depth / 60.0) * (depth / 60.0);
    let truth = Vector3::new(bevel.cos(), bevel.sin(), 0.0) * (deflection.at_60mm * scale * k);
    let predicted = Vector3::new(MOUNT_RAD.cos(), MOUNT_RAD.sin(), 0.0) * (deflection.at_60mm * k);
    (truth, predicted)
}

#[test]
fn a_bending_needle_is_booked_as_deflection() {
    // 0.8 mm at 60 mm inserted for the type, not compensated: the tip leaves the shaft's line
    // by the needle's own bend, at right angles to it, and the tip error holds it.
    let mut s = Scenario::new(ScenarioConfig {
        seed: 4,
        deflection_mm: 0.8,
        compensate_deflection: false,
        ..ScenarioConfig::default()
    });
    assert!(
        s.plan().targets.iter().all(|t| t.tip_offset_mm == [0.0; 3]),
        "nothing to aim around"
    );
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert_eq!(o.targets.len(), s.plan().targets.len());
    assert!(o.deflection.bends() && !o.deflection_compensated);
    for t in &o.targets {
        let b = &t.budget;
        assert!((norm(b.total()) - t.tip_error_mm).abs() < 1e-9, "{b:?} {t:?}");
        assert!(norm(b.registration) < 1e-9 && norm(b.motion) < 1e-9 && norm(b.calibration) < 1e-9);
        let plan = &s.plan().targets[usize::from(t.target)];
        let depth = dist(plan.line.entry.to_array(), plan.line.target.to_array());
        let expected = bends(&o.deflection, t.target, depth).0.norm();
        // The rigid tip ends within the loop's residual of the target, so the inserted length
        // is the line's length to within it.
        assert!(
            (norm(b.deflection) - expected).abs() < 0.05 * expected,
            "{b:?}, expected {expected}"
        );
        assert!(t.tip_error_mm >= norm(b.deflection) - norm(b.control) - 1e-9, "{t:?}");
        // The achieved tip in the CT frame is the bent tip.
        assert!((dist(t.tip_ct, plan.line.target.to_array()) - t.tip_error_mm).abs() < 1e-9);
    }
}

#[test]
fn aiming_around_the_predicted_bend_leaves_only_the_needles_own_spread() {
    // The same needles, compensated: the plan carries the predicted bend of each target's
    // needle, the controller aims around it, the deflection part is the bend less the
    // prediction, and every tip lands nearer than without compensation.
    let cfg = ScenarioConfig {
        seed: 4,
        deflection_mm: 0.8,
        ..ScenarioConfig::default()
    };
    assert!(cfg.compensate_deflection, "on by default");
    let mut straight = Scenario::new(ScenarioConfig {
        compensate_deflection: false,
        ..cfg.clone()
    });
    let uncompensated = straight.run();
    let mut s = Scenario::new(cfg);
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert_eq!(o.targets.len(), s.plan().targets.len());
    assert!(o.deflection_compensated);
    for (t, u) in o.targets.iter().zip(&uncompensated.targets) {
        let b = &t.budget;
        assert!((norm(b.total()) - t.tip_error_mm).abs() < 1e-9, "{b:?} {t:?}");
        let plan = &s.plan().targets[usize::from(t.target)];
        let depth = dist(plan.line.entry.to_array(), plan.line.target.to_array());
        let (truth, predicted) = bends(&o.deflection, t.target, depth);
        let offset = Vector3::from(plan.tip_offset_mm);
        assert!((offset - predicted).norm() < 1e-12, "{offset:?} vs {predicted:?}");
        assert!(offset.norm() > 0.7, "a real bend to aim around: {offset:?}");
        // The calibration part is still the (exact) calibration's: nothing.
        assert!(norm(b.calibration) < 1e-9, "{b:?}");
        let expected = (truth - predicted).norm();
        assert!(
            (norm(b.deflection) - expected).abs() < 0.05 * truth.norm(),
            "{b:?}, expected {expected}"
        );
        assert!(
            t.tip_error_mm < u.tip_error_mm,
            "target {}: {} mm compensated, {} mm not",
            t.target,
            t.tip_error_mm,
            u.tip_error_mm
        );
        assert!((dist(t.tip_ct, plan.line.target.to_array()) - t.tip_error_mm).abs() < 1e-9);
    }
}

#[test]
fn a_predicted_bend_beyond_the_guard_is_refused_with_the_plan() {
    // 3.5 mm at 60 mm for the type predicts more than the controller's 3 mm limit at the
    // plan's depths: H9 refuses the plan, naming the target and the offset, and nothing moves.
    let mut s = Scenario::new(ScenarioConfig {
        seed: 4,
        deflection_mm: 3.5,
        ..ScenarioConfig::default()
    });
    let o = s.run();
    assert_eq!(o.final_phase, PhaseKind::Idle, "{:?}", o.transitions);
    assert!(o.targets.is_empty());
    let rejected = s
        .traces
        .iter()
        .find_map(|t| match t {
            Trace::PlanRejected {
                check,
                value,
                threshold,
                ..
            } => Some((*check, *value, *threshold)),
            _ => None,
        })
        .expect("the plan is rejected");
    assert_eq!(rejected.0, PlanCheck::TipOffset);
    assert!(rejected.1 > 3.0 && rejected.2 == 3.0, "{rejected:?}");
    assert_eq!(
        o.plan_rejected,
        Some((0, PlanCheck::TipOffset, rejected.1, rejected.2)),
        "the outcome says so"
    );
}
