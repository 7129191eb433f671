//! The calibration file: round trip and every refusal.

use foramen_calibration::file::{CALIBRATION_VERSION, Calibration, CalibrationBounds, CalibrationFileError};
use foramen_calibration::simulate::{SimulationSettings, run};
use serde_json::{Value, json};

fn calibration() -> Calibration {
    run(&SimulationSettings {
        date: "2026-12-12".to_string(),
        ..SimulationSettings::default()
    })
    .unwrap()
    .calibration
}

fn with(cal: &Calibration, edit: impl FnOnce(&mut Value)) -> String {
    let mut v: Value = serde_json::from_str(&cal.to_json()).unwrap();
    edit(&mut v);
    v.to_string()
}

/// Same structure, equal strings, numbers equal to a relative 1e-15 (a few ulps).
fn assert_close(a: &Value, b: &Value, path: &str) {
    match (a, b) {
        (Value::Object(x), Value::Object(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (k, v) in x {
                assert_close(v, &y[k], &format!("{path}.{k}"));
            }
        }
        (Value::Array(x), Value::Array(y)) => {
            assert_eq!(x.len(), y.len(), "{path}");
            for (i, (p, q)) in x.iter().zip(y).enumerate() {
                assert_close(p, q, &format!("{path}[{i}]"));
            }
        }
        (Value::Number(x), Value::Number(y)) => {
            let (p, q) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((p - q).abs() <= 1e-15 * p.abs().max(q.abs()), "{path}: {p} vs {q}");
        }
        _ => assert_eq!(a, b, "{path}"),
    }
}

fn assert_same(a: &Calibration, b: &Calibration) {
    let (x, y) = (serde_json::to_value(a).unwrap(), serde_json::to_value(b).unwrap());
    assert_close(&x, &y, "calibration");
}

#[test]
fn a_calibration_round_trips_to_a_few_ulps() {
    let cal = calibration();
    assert_eq!(cal.version, CALIBRATION_VERSION);
    assert_eq!(cal.provenance.date, "2026-12-12");
    let back = Calibration::from_json(&cal.to_json(), &CalibrationBounds::default()).unwrap();
    assert_same(&back, &cal);
    // A second round trip of what was read changes nothing any more than the first.
    let again = Calibration::from_json(&back.to_json(), &CalibrationBounds::default()).unwrap();
    assert_same(&again, &cal);
    let dir = std::env::temp_dir().join(format!("foramen-calibration-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("calibration.json");
    cal.save(&path).unwrap();
    let loaded = Calibration::load(&path, &CalibrationBounds::default()).unwrap();
    assert_same(&loaded, &cal);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn an_unknown_or_missing_version_is_refused() {
    let cal = calibration();
    let b = CalibrationBounds::default();
    // Version 1 lacked robot_base_from_tracker and the declared frames: refused as such.
    for (version, shown) in [
        (json!(1), "1"),
        (json!(3), "3"),
        (json!("2"), "\"2\""),
        (json!(null), "null"),
    ] {
        let text = with(&cal, |v| v["version"] = version);
        match Calibration::from_json(&text, &b).unwrap_err() {
            CalibrationFileError::UnknownVersion { found, supported, .. } => {
                assert_eq!((found.as_str(), supported), (shown, 2));
            }
            e => panic!("expected UnknownVersion, got {e:?}"),
        }
    }
    let text = with(&cal, |v| {
        v.as_object_mut().unwrap().remove("version");
    });
    assert!(matches!(
        Calibration::from_json(&text, &b).unwrap_err(),
        CalibrationFileError::UnknownVersion { found, .. } if found == "missing"
    ));
}

#[test]
fn a_pose_that_is_not_rigid_is_refused_by_field() {
    let cal = calibration();
    let b = CalibrationBounds::default();
    let text = with(&cal, |v| {
        v["device_from_marker"]["rotation_wxyz"] = json!([1.0, 0.1, 0.0, 0.0])
    });
    let err = Calibration::from_json(&text, &b).unwrap_err();
    let msg = err.to_string();
    match err {
        CalibrationFileError::BadPose {
            field, rotation_wxyz, ..
        } => {
            assert_eq!(field, "device_from_marker");
            assert_eq!(rotation_wxyz, [1.0, 0.1, 0.0, 0.0]);
        }
        e => panic!("expected BadPose, got {e:?}"),
    }
    assert!(msg.contains("device_from_marker") && msg.contains("norm"), "{msg}");
    let text = with(&cal, |v| {
        v["flange_from_marker"]["rotation_wxyz"] = json!([0.0, 0.0, 0.0, 0.0])
    });
    assert!(matches!(
        Calibration::from_json(&text, &b).unwrap_err(),
        CalibrationFileError::BadPose {
            field: "flange_from_marker",
            ..
        }
    ));
    // JSON has no NaN: a null component is a parse error, which names the line.
    let text = with(&cal, |v| v["flange_from_marker"]["translation"][1] = Value::Null);
    assert!(matches!(
        Calibration::from_json(&text, &b).unwrap_err(),
        CalibrationFileError::Json { .. }
    ));
    // Out-of-range numbers (1e999) are refused by the parser too.
    let text = cal.to_json().replacen("\"tip\": [", "\"tip\": [1e999, ", 1);
    assert!(Calibration::from_json(&text, &b).is_err());
}

#[test]
fn residuals_outside_the_bounds_are_refused_by_field() {
    let cal = calibration();
    let tight = CalibrationBounds {
        tip_error_mean_mm: 0.1,
        ..CalibrationBounds::default()
    };
    match Calibration::from_json(&cal.to_json(), &tight).unwrap_err() {
        CalibrationFileError::ResidualOutOfBounds {
            field,
            value,
            bound,
            bound_name,
            ..
        } => {
            assert_eq!(field, "residuals.tip_error.mean_mm");
            assert_eq!(bound_name, "tip_error_mean_mm");
            assert!(value > bound);
        }
        e => panic!("expected ResidualOutOfBounds, got {e:?}"),
    }
    let tight = CalibrationBounds {
        needle_mean_mm: 0.01,
        ..CalibrationBounds::default()
    };
    assert!(matches!(
        Calibration::from_json(&cal.to_json(), &tight).unwrap_err(),
        CalibrationFileError::ResidualOutOfBounds { field, .. } if field == "residuals.needle_tip.mean_mm"
    ));
    let tight = CalibrationBounds {
        hand_eye_translation_rms_mm: 0.01,
        ..CalibrationBounds::default()
    };
    assert!(matches!(
        Calibration::from_json(&cal.to_json(), &tight).unwrap_err(),
        CalibrationFileError::ResidualOutOfBounds { field, .. }
            if field == "residuals.device_hand_eye.poses.translation_rms_mm"
    ));
    let text = with(&cal, |v| {
        v["residuals"]["robot_hand_eye"]["motions"]["rotation_max_deg"] = json!(-1.0)
    });
    assert!(matches!(
        Calibration::from_json(&text, &CalibrationBounds::default()).unwrap_err(),
        CalibrationFileError::BadValue { field, value, .. }
            if field == "residuals.robot_hand_eye.motions.rotation_max_deg" && value == -1.0
    ));
    let bad = CalibrationBounds {
        needle_max_mm: f64::NAN,
        ..CalibrationBounds::default()
    };
    assert!(matches!(
        Calibration::from_json(&cal.to_json(), &bad).unwrap_err(),
        CalibrationFileError::InvalidBounds(_)
    ));
}

#[test]
fn unknown_fields_and_unreadable_files_are_refused() {
    let cal = calibration();
    let text = with(&cal, |v| v["extra"] = json!(1));
    assert!(matches!(
        Calibration::from_json(&text, &CalibrationBounds::default()).unwrap_err(),
        CalibrationFileError::Json { .. }
    ));
    let missing = std::env::temp_dir().join("foramen-calibration-no-such-file.json");
    assert!(matches!(
        Calibration::load(&missing, &CalibrationBounds::default()).unwrap_err(),
        CalibrationFileError::Io { .. }
    ));
}

#[test]
fn poses_whose_frames_do_not_chain_are_refused_by_field() {
    let cal = calibration();
    let b = CalibrationBounds::default();
    // An inverted transform written into a field: its declared frames give it away.
    let text = with(&cal, |v| {
        v["flange_from_marker"]["to"] = json!("DF");
        v["flange_from_marker"]["from"] = json!("Flange");
    });
    let err = Calibration::from_json(&text, &b).unwrap_err();
    let msg = err.to_string();
    match err {
        CalibrationFileError::FramesDoNotChain {
            field,
            declared,
            expected,
            ..
        } => {
            assert_eq!(field, "flange_from_marker");
            assert_eq!(declared, "Flange → DF");
            assert_eq!(expected, "DF → Flange");
        }
        e => panic!("expected FramesDoNotChain, got {e:?}"),
    }
    assert!(msg.contains("flange_from_marker") && msg.contains("inverted"), "{msg}");
    let text = with(&cal, |v| v["robot_base_from_tracker"]["from"] = json!("Carm"));
    assert!(matches!(
        Calibration::from_json(&text, &b).unwrap_err(),
        CalibrationFileError::FramesDoNotChain {
            field: "robot_base_from_tracker",
            ..
        }
    ));
    let text = with(&cal, |v| v["needle"]["frame"] = json!("Tip"));
    assert!(matches!(
        Calibration::from_json(&text, &b).unwrap_err(),
        CalibrationFileError::FramesDoNotChain {
            field: "needle.frame",
            ..
        }
    ));
    // A missing pose (a version-1 body under version 2) is a parse error naming the field.
    let text = with(&cal, |v| {
        v.as_object_mut().unwrap().remove("robot_base_from_tracker");
    });
    let msg = Calibration::from_json(&text, &b).unwrap_err().to_string();
    assert!(msg.contains("robot_base_from_tracker"), "{msg}");
}

#[test]
fn the_file_gives_the_controller_its_chain() {
    let cal = calibration();
    let c = cal.to_controller().unwrap();
    let rb_from_tracker = c.rb_from_tracker.validate().unwrap();
    let flange_from_marker = c.flange_from_marker.validate().unwrap();
    let marker_from_device = c.marker_from_device.validate().unwrap();
    let marker_from_tip = c.marker_from_tip.validate().unwrap();
    // Equal up to the renormalisation of the quaternion on validation (a few ulps).
    for (dt, dr) in [
        rb_from_tracker.difference(&cal.robot_base_from_tracker),
        flange_from_marker.difference(&cal.flange_from_marker),
        marker_from_device.difference(&cal.device_from_marker.inverse()),
    ] {
        assert!(dt < 1e-9 && dr < 1e-12, "{dt} {dr}");
    }
    // The tip frame's origin is the calibrated tip, its +z the needle's direction.
    let tip = (cal.device_from_marker * marker_from_tip).origin();
    assert!(tip.distance(&cal.needle.tip) < 1e-9);
    let z = (cal.device_from_marker * marker_from_tip).rotation() * nalgebra::Vector3::z();
    let axis = (cal.needle.tip.coords - cal.needle.base.coords).normalize();
    assert!((z - axis).norm() < 1e-9);
    // A needle without an axis is refused.
    let mut flat = cal.clone();
    flat.needle.base = flat.needle.tip;
    assert!(matches!(
        flat.to_controller().unwrap_err(),
        CalibrationFileError::NeedleWithoutAxis { .. }
    ));
}
