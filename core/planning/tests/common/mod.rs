//! Shared fixtures.
#![allow(dead_code)]

use foramen_controller::kinematics::RobotModel;
use foramen_geometry::RawPose;
use foramen_planning::plan::{CtIdentity, Needle, RobotSetup};
use foramen_planning::{PLAN_VERSION, PlanFile, Side, Target, Zone};

/// A box zone `centre ± half` as a plan zone.
pub fn box_zone(c: [f64; 3], half: f64) -> Zone {
    let mut pts = Vec::new();
    for dx in [-half, half] {
        for dy in [-half, half] {
            for dz in [-half, half] {
                pts.push([c[0] + dx, c[1] + dy, c[2] + dz]);
            }
        }
    }
    Zone::from_points(&pts).expect("a box spans a volume")
}

/// A target with a box zone around its target point.
pub fn target(label: &str, side: Side, entry: [f64; 3], tgt: [f64; 3]) -> Target {
    Target {
        label: label.to_string(),
        level: label.split(' ').next().unwrap_or_default().to_string(),
        side,
        vertebra: "vertebrae_L1".into(),
        entry,
        target: tgt,
        zone: box_zone(tgt, 3.0),
        needle: Needle {
            kind: "spinal, Quincke tip".into(),
            gauge: 22,
            length_mm: 90.0,
        },
    }
}

/// A valid two-target plan.
pub fn plan() -> PlanFile {
    PlanFile {
        version: PLAN_VERSION,
        ct: CtIdentity {
            file: "cxr.nii.gz".into(),
            sha256: "0".repeat(64),
            dims: [10, 10, 10],
            spacing: [1.0, 1.0, 1.0],
        },
        vertebrae: vec!["vertebrae_T12".into(), "vertebrae_L1".into()],
        robot: RobotSetup {
            model: RobotModel::Ur10,
            rb_from_ct: RawPose::new([0.0; 3], [1.0, 0.0, 0.0, 0.0]),
        },
        targets: vec![
            target("L1/L2 left", Side::Left, [62.5, 81.25, -310.0], [24.0, 10.5, -318.75]),
            target("L1/L2 right", Side::Right, [-60.0, 80.0, -312.0], [-22.0, 11.0, -319.0]),
        ],
        provenance: "test fixture".into(),
    }
}
