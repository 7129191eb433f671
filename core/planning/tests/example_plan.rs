//! The shipped plan for the example CT: it loads, fits the controller, and (when the example CT
//! is cached, `scripts/fetch-ct.sh`) passes every check and is exactly what `foramen plan
//! propose` makes on that CT.

use std::path::PathBuf;

use foramen_controller::config::ControllerConfig;
use foramen_controller::kinematics::RobotModel;
use foramen_imaging::labels::{LabelTable, LabelVolume};
use foramen_imaging::nifti::read_nifti;
use foramen_planning::plan::{CtIdentity, sha256_file};
use foramen_planning::propose::{PlanRequest, ProposeConfig, propose_plan};
use foramen_planning::{Anatomy, CheckConfig, PlanFile, Side, check_plan};

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..")
}

#[test]
fn shipped_plan_loads_and_fits_the_controller() {
    let plan = PlanFile::load(repo().join("plans/example-ct.plan.json")).unwrap();
    let labels: Vec<&str> = plan.targets.iter().map(|t| t.label.as_str()).collect();
    assert_eq!(
        labels,
        [
            "T12/L1 left",
            "T12/L1 right",
            "L1/L2 left",
            "L1/L2 right",
            "L2/L3 left",
            "L2/L3 right"
        ]
    );
    let c = plan.to_controller(&[2.0; 6]).unwrap();
    assert_eq!(c.targets.len(), 6);
    // T12/L1 targets ride on T12 (index 1 of T11..L3).
    assert_eq!(c.targets[0].vertebra, 1);
}

fn example_ct() -> Option<PathBuf> {
    let dir =
        std::env::var_os("FORAMEN_CT_DIR").map_or_else(|| repo().join(".cache/diffdrr/example-ct"), PathBuf::from);
    let ct_path = dir.join("cxr.nii.gz");
    if ct_path.exists() {
        Some(dir)
    } else {
        eprintln!("skipped: {} not present (run scripts/fetch-ct.sh)", ct_path.display());
        None
    }
}

/// `foramen plan propose plans/example-ct.plan.json --vertebrae T11,T12,L1,L2,L3` (default
/// levels T12/L1, L1/L2, L2/L3, both sides, UR10) reproduces the shipped plan exactly.
#[test]
fn shipped_plan_is_what_plan_propose_makes() {
    let Some(dir) = example_ct() else { return };
    let ct_path = dir.join("cxr.nii.gz");
    let ct = read_nifti(&ct_path).unwrap();
    let labels = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .unwrap()
        .with_table(LabelTable::read_csv(dir.join("structures.csv")).unwrap());
    let identity = CtIdentity {
        file: "cxr.nii.gz".into(),
        sha256: sha256_file(&ct_path).unwrap(),
        dims: ct.dims,
        spacing: ct.spacing,
    };
    let v = |s: &str| format!("vertebrae_{s}");
    let vertebrae = ["T11", "T12", "L1", "L2", "L3"].map(v).to_vec();
    let levels = [("T12", "L1"), ("L1", "L2"), ("L2", "L3")].map(|(u, l)| (v(u), v(l)));
    let request = PlanRequest {
        ct: identity,
        vertebrae,
        levels: levels.to_vec(),
        sides: vec![Side::Left, Side::Right],
        model: RobotModel::Ur10,
    };
    let (proposed, _) = propose_plan(&labels, &ct, request, &ProposeConfig::default()).unwrap();
    // Compared as text: `PlanFile::save` writes `to_json()` and a newline (serde_json's float
    // parsing is not exactly round-trip, so the parsed plan may differ in the last bit).
    let shipped = std::fs::read_to_string(repo().join("plans/example-ct.plan.json")).unwrap();
    let text = format!("{}\n", proposed.to_json());
    if text != shipped {
        let out = std::env::temp_dir().join("foramen-proposed-example-ct.plan.json");
        std::fs::write(&out, proposed.to_json()).unwrap();
        eprintln!("the proposed plan is in {}", out.display());
    }
    assert!(
        text == shipped,
        "plans/example-ct.plan.json differs from what plan propose makes now: regenerate it (docs/planning.md)"
    );
}

#[test]
fn shipped_plan_passes_its_checks_on_the_example_ct() {
    let Some(dir) = example_ct() else { return };
    let ct_path = dir.join("cxr.nii.gz");
    let plan = PlanFile::load(repo().join("plans/example-ct.plan.json")).unwrap();
    let ct = read_nifti(&ct_path).unwrap();
    plan.check_ct(&ct_path, ct.dims, ct.spacing).unwrap();
    let labels = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .unwrap()
        .with_table(LabelTable::read_csv(dir.join("structures.csv")).unwrap());
    let controller = ControllerConfig::ur10();
    let cfg = CheckConfig::from_controller(&controller);
    let anatomy = Anatomy {
        labels: &labels,
        ct: Some(&ct),
    };
    let reports = check_plan(&plan, &anatomy, &cfg, &controller).unwrap();
    for r in &reports {
        assert!(r.passed(), "{:?}", r.failures);
        assert!(!r.clearance.at_least, "{}: bone should be within the crop", r.label);
        assert!(r.skin_depth_mm.is_some());
    }
    // The controller accepts the plan with the measured clearances.
    let clearances: Vec<f64> = reports.iter().map(|r| r.clearance.min_mm).collect();
    assert!(plan.to_controller(&clearances).is_ok());
}
