//! Writes `plans/example-ct.plan.json`: T12/L1, L1/L2 and L2/L3 on both sides of the example CT,
//! made by the deterministic construction of `foramen_planning::construct`.
//!
//! ```text
//! ./scripts/fetch-ct.sh && cargo run --release -p foramen-planning --example example_plan
//! ```
//! (the CT folder is `$FORAMEN_CT_DIR` or `.cache/diffdrr/example-ct`).

use std::path::PathBuf;

use foramen_controller::kinematics::RobotModel;
use foramen_imaging::labels::{EXAMPLE_CT_VERTEBRAE, LabelTable, LabelVolume};
use foramen_imaging::nifti::read_nifti;
use foramen_planning::construct::construct_target;
use foramen_planning::plan::{CtIdentity, Needle, RobotSetup, sha256_file};
use foramen_planning::{PLAN_VERSION, PlanFile, Side, Target};

fn main() -> Result<(), String> {
    let dir =
        std::env::var_os("FORAMEN_CT_DIR").map_or_else(|| PathBuf::from(".cache/diffdrr/example-ct"), PathBuf::from);
    let ct_path = dir.join("cxr.nii.gz");
    let ct = read_nifti(&ct_path).map_err(|e| format!("{}: {e}", ct_path.display()))?;
    let table = LabelTable::read_csv(dir.join("structures.csv")).map_err(|e| e.to_string())?;
    let labels = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .map_err(|e| e.to_string())?
        .with_table(table);
    let mut targets = Vec::new();
    for (upper, lower) in [("T12", "L1"), ("L1", "L2"), ("L2", "L3")] {
        for side in [Side::Left, Side::Right] {
            let (u, l) = (format!("vertebrae_{upper}"), format!("vertebrae_{lower}"));
            let c = construct_target(&labels, &ct, &u, &l, side)?;
            let level = format!("{upper}/{lower}");
            eprintln!(
                "{level} {}: target {:?}, entry {:?}, θ {}°, tilt {}°, room {:.2} mm, depth {:.1} mm",
                side.name(),
                c.target,
                c.entry,
                c.theta_deg,
                c.tilt_deg,
                c.room_mm,
                (0..3).map(|a| (c.entry[a] - c.target[a]).powi(2)).sum::<f64>().sqrt()
            );
            let depth = (0..3).map(|a| (c.entry[a] - c.target[a]).powi(2)).sum::<f64>().sqrt();
            // The shortest standard spinal needle (89, 127, 178 mm) with the 10 mm margin.
            let length_mm = [89.0, 127.0, 178.0]
                .into_iter()
                .find(|l| *l >= depth + 15.0)
                .unwrap_or(178.0);
            targets.push(Target {
                label: format!("{level} {}", side.name()),
                level,
                side,
                vertebra: u,
                entry: c.entry,
                target: c.target,
                zone: c.zone,
                needle: Needle {
                    kind: "spinal, Quincke tip".into(),
                    gauge: 22,
                    length_mm,
                },
            });
        }
    }
    let n = targets.len() as f64;
    let centroid = [0, 1, 2].map(|a| targets.iter().map(|t| t.target[a]).sum::<f64>() / n);
    let plan = PlanFile {
        version: PLAN_VERSION,
        ct: CtIdentity {
            file: "cxr.nii.gz".into(),
            sha256: sha256_file(&ct_path).map_err(|e| e.to_string())?,
            dims: ct.dims,
            spacing: ct.spacing,
        },
        vertebrae: EXAMPLE_CT_VERTEBRAE.iter().map(|s| (*s).to_string()).collect(),
        robot: RobotSetup::prone(RobotModel::Ur10, centroid),
        targets,
        provenance: "foramen_planning::construct (deterministic construction from the segmentation; \
                     `cargo run --release -p foramen-planning --example example_plan`); robot: RobotSetup::prone"
            .into(),
    };
    std::fs::create_dir_all("plans").map_err(|e| e.to_string())?;
    plan.save("plans/example-ct.plan.json").map_err(|e| e.to_string())?;
    eprintln!("wrote plans/example-ct.plan.json");
    Ok(())
}
