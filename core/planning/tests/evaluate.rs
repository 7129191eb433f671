//! `foramen evaluate` on analytic cases.

mod common;

use foramen_geometry::nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use foramen_planning::evaluate::{Achieved, AchievedFrame, AchievedTarget, Landmarks, VertebraLandmarks, evaluate};

fn at(label: &str, tip: [f64; 3], base: [f64; 3]) -> AchievedTarget {
    AchievedTarget {
        label: label.into(),
        tip,
        base,
    }
}

fn achieved(frame: AchievedFrame, targets: Vec<AchievedTarget>) -> Achieved {
    Achieved {
        version: 1,
        frame,
        targets,
    }
}

/// A point further back on the planned line (`k` mm before the target).
fn on_line(t: &foramen_planning::Target, k: f64) -> [f64; 3] {
    let (e, g) = (Vector3::from(t.entry), Vector3::from(t.target));
    let p = g + (e - g).normalize() * k;
    [p.x, p.y, p.z]
}

#[test]
fn tip_at_target_has_no_error_and_is_inside() {
    let plan = common::plan();
    let a = achieved(
        AchievedFrame::CtLps,
        plan.targets
            .iter()
            .map(|t| at(&t.label, t.target, on_line(t, 30.0)))
            .collect(),
    );
    let ev = evaluate(&plan, &a, None, "test").unwrap();
    for t in &ev.targets {
        assert!(t.tip_error_mm < 1e-12 && t.orientation_error_deg < 1e-6, "{t:?}");
        assert!(t.inside && (t.zone_depth_mm + 3.0).abs() < 1e-9, "{t:?}");
    }
    assert_eq!(ev.inside, 2);
    assert!(ev.tip_error_mm.max < 1e-12);
}

#[test]
fn known_offsets_give_known_errors() {
    let plan = common::plan();
    let t0 = &plan.targets[0];
    let t1 = &plan.targets[1];
    // Target 0: tip 2 mm off along x (inside the ±3 mm box zone), needle parallel to the plan.
    let tip0 = [t0.target[0] + 2.0, t0.target[1], t0.target[2]];
    let b = on_line(t0, 40.0);
    let base0 = [b[0] + 2.0, b[1], b[2]];
    // Target 1: tip 4 mm off along z (outside, by 1 mm), needle rotated by 10° about an axis
    // perpendicular to it.
    let d = (Vector3::from(t1.target) - Vector3::from(t1.entry)).normalize();
    let axis = d.cross(&Vector3::z()).normalize();
    let rot = UnitQuaternion::from_axis_angle(
        &foramen_geometry::nalgebra::Unit::new_normalize(axis),
        10f64.to_radians(),
    );
    let tip1 = [t1.target[0], t1.target[1], t1.target[2] + 4.0];
    let back = Vector3::from(tip1) - rot * d * 50.0;
    let a = achieved(
        AchievedFrame::CtLps,
        vec![
            at(&t0.label, tip0, base0),
            at(&t1.label, tip1, [back.x, back.y, back.z]),
        ],
    );
    let ev = evaluate(&plan, &a, None, "test").unwrap();
    let (e0, e1) = (&ev.targets[0], &ev.targets[1]);
    assert!((e0.tip_error_mm - 2.0).abs() < 1e-9 && e0.orientation_error_deg < 1e-6);
    assert!(e0.inside && (e0.zone_depth_mm + 1.0).abs() < 1e-9);
    assert!((e1.tip_error_mm - 4.0).abs() < 1e-9);
    assert!(
        (e1.orientation_error_deg - 10.0).abs() < 1e-9,
        "{}",
        e1.orientation_error_deg
    );
    assert!(!e1.inside && (e1.zone_depth_mm - 1.0).abs() < 1e-9);
    // Table II: mean 3 ± √2 mm (sample std of 2 and 4), max 4; 5 ± √50 deg.
    assert!((ev.tip_error_mm.mean - 3.0).abs() < 1e-9);
    assert!((ev.tip_error_mm.std - 2f64.sqrt()).abs() < 1e-9);
    assert!((ev.tip_error_mm.max - 4.0).abs() < 1e-9);
    assert!((ev.orientation_error_deg.mean - 5.0).abs() < 1e-9);
    assert!((ev.orientation_error_deg.std - 50f64.sqrt()).abs() < 1e-6);
    assert_eq!(ev.inside, 1);
    let csv = ev.to_csv();
    assert_eq!(csv.lines().count(), 3);
    assert!(
        csv.lines()
            .nth(2)
            .unwrap()
            .starts_with("L1/L2 right,4.0000,10.0000,1.0000,false,")
    );
    assert!(ev.summary().contains("1 of 2 tips inside"));
}

#[test]
fn rotated_postop_frame_with_paired_points_recovers_the_same_errors() {
    let plan = common::plan();
    let t0 = &plan.targets[0];
    let tip = [t0.target[0] + 1.0, t0.target[1] - 2.0, t0.target[2] + 0.5];
    let base = on_line(t0, 35.0);
    let base = [base[0] + 1.5, base[1], base[2]];
    let direct = evaluate(
        &plan,
        &achieved(AchievedFrame::CtLps, vec![at(&t0.label, tip, base)]),
        None,
        "t",
    )
    .unwrap();
    // Post-op = a rigid motion of the pre-op frame: post = M · pre.
    let m = Isometry3::from_parts(
        Translation3::new(12.0, -30.0, 7.5),
        UnitQuaternion::from_euler_angles(0.3, -0.2, 0.9),
    );
    let f = |p: [f64; 3]| {
        let q = m * foramen_geometry::nalgebra::Point3::from(p);
        [q.x, q.y, q.z]
    };
    let pre: Vec<[f64; 3]> = vec![
        [20.0, 0.0, -320.0],
        [35.0, 15.0, -310.0],
        [10.0, 25.0, -330.0],
        [25.0, 5.0, -300.0],
    ];
    let lm = Landmarks {
        version: 1,
        vertebrae: vec![VertebraLandmarks {
            name: "vertebrae_L1".into(),
            postop: pre.iter().map(|p| f(*p)).collect(),
            preop: pre.clone(),
        }],
    };
    let a = achieved(AchievedFrame::PostopLps, vec![at(&t0.label, f(tip), f(base))]);
    let ev = evaluate(&plan, &a, Some(&lm), "t").unwrap();
    let (x, y) = (&direct.targets[0], &ev.targets[0]);
    assert!((x.tip_error_mm - y.tip_error_mm).abs() < 1e-9);
    assert!((x.orientation_error_deg - y.orientation_error_deg).abs() < 1e-7);
    assert!((x.zone_depth_mm - y.zone_depth_mm).abs() < 1e-9);
    assert!(y.registration_rms_mm.unwrap() < 1e-9);
    // Without landmarks, or for a vertebra without them, the error says what is missing.
    let e = evaluate(&plan, &a, None, "ach.json").unwrap_err().to_string();
    assert!(e.contains("ach.json") && e.contains("--postop-points"), "{e}");
    let lm2 = Landmarks {
        version: 1,
        vertebrae: vec![VertebraLandmarks {
            name: "vertebrae_T12".into(),
            ..lm.vertebrae[0].clone()
        }],
    };
    let e = evaluate(&plan, &a, Some(&lm2), "ach.json").unwrap_err().to_string();
    assert!(e.contains("vertebrae_L1") && e.contains("no landmarks"), "{e}");
}

#[test]
fn bad_achieved_input_is_refused_by_name() {
    let plan = common::plan();
    let t0 = &plan.targets[0];
    let unknown = achieved(AchievedFrame::CtLps, vec![at("L4/L5 left", t0.target, t0.entry)]);
    let e = evaluate(&plan, &unknown, None, "a.json").unwrap_err().to_string();
    assert!(
        e.contains("a.json") && e.contains("\"L4/L5 left\" is not in the plan"),
        "{e}"
    );
    let same = achieved(AchievedFrame::CtLps, vec![at(&t0.label, t0.target, t0.target)]);
    assert!(
        evaluate(&plan, &same, None, "a")
            .unwrap_err()
            .to_string()
            .contains("apart")
    );
    let twice = achieved(
        AchievedFrame::CtLps,
        vec![at(&t0.label, t0.target, t0.entry), at(&t0.label, t0.target, t0.entry)],
    );
    assert!(
        evaluate(&plan, &twice, None, "a")
            .unwrap_err()
            .to_string()
            .contains("twice")
    );
    // The file format: unknown frame and version.
    let dir = std::env::temp_dir().join(format!("foramen-eval-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join("a.json");
    std::fs::write(&p, r#"{"version":1,"frame":"ras","targets":[]}"#).unwrap();
    let e = Achieved::load(&p).unwrap_err().to_string();
    assert!(e.contains("a.json") && e.contains("ras"), "{e}");
    std::fs::write(
        &p,
        r#"{"version":2,"frame":"ct_lps","targets":[{"label":"x","tip":[0,0,0],"base":[0,0,5]}]}"#,
    )
    .unwrap();
    assert!(Achieved::load(&p).unwrap_err().to_string().contains("version 2"));
    std::fs::write(&p, r#"{"version":1,"frame":"ct_lps","targets":[{"label":"L1/L2 left","tip":[24,10.5,-318.75],"base":[62.5,81.25,-310]}]}"#).unwrap();
    let a = Achieved::load(&p).unwrap();
    assert_eq!(a.frame, AchievedFrame::CtLps);
    assert!(evaluate(&plan, &a, None, "a").unwrap().targets[0].tip_error_mm < 1e-12);
    std::fs::remove_dir_all(&dir).unwrap();
}
