//! Plan checks: clearance on a synthetic volume with a known answer, zone containment on
//! analytic polytopes, needle length, reachability pass and fail, and plan-file validation.

mod common;

use foramen_controller::config::ControllerConfig;
use foramen_controller::kinematics::RobotModel;
use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Ct, Line, Point, Pose, Voxel};
use foramen_imaging::labels::{LabelEntry, LabelTable, LabelVolume};
use foramen_planning::check::{BoneField, CheckConfig, bone_label_ids};
use foramen_planning::plan::RobotSetup;
use foramen_planning::{Anatomy, PlanFile, Side, Zone, check_plan};

const SPACING: [f64; 3] = [0.8, 0.9, 1.5];
const DIMS: [usize; 3] = [90, 80, 50];
const RADIUS: f64 = 8.0;

/// A tilted, shifted grid (so that the CT↔voxel transforms are exercised).
fn ct_from_voxel() -> Pose<Ct, Voxel> {
    Pose::from_parts(
        Vector3::new(-40.0, 25.0, -300.0),
        UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3),
    )
}

/// The ball centre in voxel-frame mm and in CT.
fn centre() -> (Vector3<f64>, Point<Ct>) {
    let c = Vector3::new(36.0, 36.0, 37.5);
    (c, ct_from_voxel() * Point::<Voxel>::new(c.x, c.y, c.z))
}

/// A labelmap holding one ball of "vertebrae_L1" (and a non-bone organ beside it).
fn ball_labels() -> LabelVolume {
    let (c, _) = centre();
    let [nx, ny, nz] = DIMS;
    let mut data = vec![0u16; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let p = Vector3::new(i as f64 * SPACING[0], j as f64 * SPACING[1], k as f64 * SPACING[2]);
                let idx = (k * ny + j) * nx + i;
                if (p - c).norm() <= RADIUS {
                    data[idx] = 31;
                } else if (p - (c + Vector3::new(0.0, -20.0, 0.0))).norm() <= 5.0 {
                    data[idx] = 3; // kidney: not bone
                }
            }
        }
    }
    let table = LabelTable::from_entries(vec![
        LabelEntry {
            id: 3,
            name: "kidney_left".into(),
            group: Some("organs".into()),
        },
        LabelEntry {
            id: 31,
            name: "vertebrae_L1".into(),
            group: Some("vertebrae".into()),
        },
    ])
    .unwrap();
    LabelVolume::new(DIMS, SPACING, ct_from_voxel(), data)
        .unwrap()
        .with_table(table)
}

/// A line passing the ball centre at `d` mm, along a skewed direction, 80 mm long, its closest
/// point 50 mm from the entry.
fn passing_line(d: f64) -> Line<Ct> {
    let (_, c) = centre();
    // Anterior-going (+y LPS), as a posterior approach: downward for the prone set-up.
    let dir = Vector3::new(0.3, 0.8, -0.5).normalize();
    let perp = dir.cross(&Vector3::new(1.0, 0.0, 0.0)).normalize();
    let foot = c.coords.coords + perp * d;
    Line {
        entry: Point::from(foramen_geometry::nalgebra::Point3::from(foot - dir * 50.0)),
        target: Point::from(foramen_geometry::nalgebra::Point3::from(foot + dir * 30.0)),
    }
}

#[test]
fn clearance_of_a_line_past_a_ball_is_the_analytic_distance() {
    let labels = ball_labels();
    let ids = bone_label_ids(&labels);
    assert_eq!(ids, vec![31]);
    let half_diag = 0.5 * SPACING.iter().map(|s| s * s).sum::<f64>().sqrt();
    for d in [9.0, 10.5, 12.0, 15.0] {
        let line = passing_line(d);
        let field = BoneField::build(&labels, &ids, None, &[line.entry, line.target], 25.0);
        let c = field.clearance(&line, 0.0, 0.25);
        let truth = d - RADIUS;
        eprintln!(
            "d {d} mm: clearance {:.3} mm, analytic {truth:.3} mm, at {:.2} mm",
            c.min_mm, c.depth_mm
        );
        assert!(
            (c.min_mm - truth).abs() <= half_diag,
            "d {d}: clearance {} vs {truth} (±{half_diag})",
            c.min_mm
        );
        assert!(
            c.min_mm <= truth + 0.05,
            "d {d}: {} above the analytic {truth}",
            c.min_mm
        );
        assert!((c.depth_mm - 50.0).abs() < 1.5, "tightest at {} mm", c.depth_mm);
        assert_eq!(c.structure, 31);
        assert!(!c.at_least);
    }
    // Far from any bone: capped at the crop margin and flagged.
    let line = passing_line(60.0);
    let field = BoneField::build(&labels, &ids, None, &[line.entry, line.target], 10.0);
    let c = field.clearance(&line, 0.0, 0.25);
    assert!(c.at_least && (c.min_mm - (10.0 - half_diag)).abs() < 1e-9, "{c:?}");
    // Conservative: never above the analytic clearance by more than interpolation noise.
}

#[test]
fn tip_allowance_excludes_the_end_of_the_path() {
    let labels = ball_labels();
    let ids = bone_label_ids(&labels);
    // A line ending 1 mm from the ball surface, approaching radially.
    let (_, c) = centre();
    let dir = Vector3::new(0.0, 0.6, 0.8);
    let target = c.coords.coords - dir * (RADIUS + 1.0);
    let entry = target - dir * 60.0;
    let p = |v: Vector3<f64>| Point::<Ct>::from(foramen_geometry::nalgebra::Point3::from(v));
    let line = Line {
        entry: p(entry),
        target: p(target),
    };
    let field = BoneField::build(&labels, &ids, None, &[line.entry, line.target], 25.0);
    let full = field.clearance(&line, 0.0, 0.25);
    assert!((full.min_mm - 1.0).abs() < 1.0, "{full:?}");
    let allowed = field.clearance(&line, 10.0, 0.25);
    assert!((allowed.min_mm - 11.0).abs() < 1.0, "{allowed:?}");
    assert!((allowed.depth_mm - 50.0).abs() < 1e-9);
}

/// A plan of one target on the ball phantom, placed so the robot reaches it.
fn phantom_plan(d: f64) -> PlanFile {
    let mut plan = common::plan();
    plan.targets.truncate(1);
    let line = passing_line(d);
    let t = &mut plan.targets[0];
    t.entry = line.entry.to_array();
    t.target = line.target.to_array();
    t.zone = common::box_zone(t.target, 3.0);
    t.needle.length_mm = 100.0;
    plan.robot = RobotSetup::prone(RobotModel::Ur10, t.target);
    plan
}

fn check(plan: &PlanFile, labels: &LabelVolume) -> Vec<foramen_planning::TargetReport> {
    let controller = ControllerConfig::ur10();
    let cfg = CheckConfig::from_controller(&controller);
    let anatomy = Anatomy { labels, ct: None };
    check_plan(plan, &anatomy, &cfg, &controller).unwrap()
}

#[test]
fn a_safe_plan_passes_every_check() {
    let labels = ball_labels();
    let r = check(&phantom_plan(12.0), &labels);
    assert!(r[0].passed(), "{:?}", r[0].failures);
    assert!((r[0].zone_depth_mm + 3.0).abs() < 1e-9);
    assert!(r[0].reach.iter().all(|p| p.q.is_some()));
}

#[test]
fn each_failure_names_the_target_and_the_numbers() {
    let labels = ball_labels();
    // Too close to bone.
    let r = check(&phantom_plan(9.0), &labels);
    assert_eq!(r[0].failures.len(), 1, "{:?}", r[0].failures);
    let f = &r[0].failures[0];
    assert!(
        f.starts_with("L1/L2 left:") && f.contains("from bone (vertebrae_L1)") && f.contains("≥ 2.00 mm"),
        "{f}"
    );
    // Target outside its zone.
    let mut plan = phantom_plan(12.0);
    let tgt = plan.targets[0].target;
    plan.targets[0].zone = common::box_zone([tgt[0] + 4.0, tgt[1], tgt[2]], 3.0);
    let r = check(&plan, &labels);
    assert!(
        r[0].failures[0].contains("1.00 mm outside its safety zone"),
        "{:?}",
        r[0].failures
    );
    // Inside, but by less than the margin.
    plan.targets[0].zone = common::box_zone([tgt[0] + 2.8, tgt[1], tgt[2]], 3.0);
    let r = check(&plan, &labels);
    assert!(r[0].failures[0].contains("only 0.20 mm inside"), "{:?}", r[0].failures);
    // Needle too short: the path is 80 mm, 10 mm margin.
    let mut plan = phantom_plan(12.0);
    plan.targets[0].needle.length_mm = 85.0;
    let r = check(&plan, &labels);
    assert!(
        r[0].failures[0].contains("85.0 mm is too short: 90.0 mm needed"),
        "{:?}",
        r[0].failures
    );
    // Robot 3 m away.
    let mut plan = phantom_plan(12.0);
    plan.robot.rb_from_ct.translation[0] += 3000.0;
    let r = check(&plan, &labels);
    assert_eq!(r[0].failures.len(), 2, "{:?}", r[0].failures);
    assert!(r[0].failures[0].contains("start pose is not reachable"));
    assert!(r[0].failures[1].contains("target pose is not reachable"));
}

#[test]
fn zone_containment_on_analytic_polytopes() {
    // Tetrahedron with vertices at the origin and 6 mm along each axis: inradius 6/(3+√3).
    let tet = Zone::from_points(&[[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 6.0, 0.0], [0.0, 0.0, 6.0]]).unwrap();
    let r = 6.0 / (3.0 + 3f64.sqrt());
    assert!((tet.signed_depth(&[r, r, r]) + r).abs() < 1e-9);
    assert!((tet.signed_depth(&[-1.0, 1.0, 1.0]) - 1.0).abs() < 1e-9);
    // Converted to the controller's zone, the depth is the same.
    let cz = tet.to_controller().unwrap();
    for p in [[r, r, r], [-1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [3.0, 3.0, 3.0]] {
        assert!((cz.signed_depth(&Point::from_array(p)) - tet.signed_depth(&p)).abs() < 1e-9);
    }
    let cube = common::box_zone([1.0, 2.0, 3.0], 2.0);
    assert!((cube.signed_depth(&[1.0, 2.0, 3.0]) + 2.0).abs() < 1e-12);
    assert!((cube.signed_depth(&[1.5, 2.0, 4.5]) + 0.5).abs() < 1e-12);
    assert!((cube.signed_depth(&[4.0, 2.0, 3.0]) - 1.0).abs() < 1e-12);
}

#[test]
fn plan_files_are_validated_on_load() {
    let good = common::plan();
    let text = good.to_json();
    assert_eq!(PlanFile::parse(&text, "good").unwrap(), good);
    let err = |f: &dyn Fn(&mut PlanFile)| {
        let mut p = common::plan();
        f(&mut p);
        PlanFile::parse(&p.to_json(), "bad.plan.json").unwrap_err().to_string()
    };
    let e = PlanFile::parse(&text.replacen("\"version\": 1", "\"version\": 2", 1), "v2").unwrap_err();
    assert!(e.to_string().contains("version 2 is not supported"), "{e}");
    let e = err(&|p| p.targets[1].target = p.targets[1].entry);
    assert!(
        e.contains("bad.plan.json") && e.contains("\"L1/L2 right\"") && e.contains("0.000 mm apart"),
        "{e}"
    );
    let e = err(&|p| p.targets[0].zone.vertices.pop().map(|_| ()).unwrap_or(()));
    assert!(e.contains("listed vertices are not"), "{e}");
    let e = err(&|p| {
        p.targets[0].zone.faces.remove(0);
    });
    assert!(e.contains("unbounded"), "{e}");
    let e = err(&|p| p.targets[0].vertebra = "vertebrae_L4".into());
    assert!(e.contains("vertebrae_L4"), "{e}");
    let e = err(&|p| p.targets[1].label = p.targets[0].label.clone());
    assert!(e.contains("label used twice"), "{e}");
    // NaN is not JSON; a number out of range is refused by the parser.
    let e = PlanFile::parse(&text.replacen("62.5", "1e999", 1), "big").unwrap_err();
    assert!(e.to_string().contains("big"), "{e}");
}

#[test]
fn controller_plan_conversion_reports_what_does_not_fit() {
    let plan = common::plan();
    let c = plan.to_controller(&[4.0, 5.0]).unwrap();
    assert_eq!(c.targets.len(), 2);
    assert_eq!(c.targets[0].vertebra, 1);
    assert_eq!(c.targets[1].side, foramen_controller::config::Side::Right);
    assert_eq!(c.targets[1].bone_clearance_mm, 5.0);
    let mut long = plan.clone();
    long.targets[0].label = "L1/L2 left, second attempt".into();
    let e = long.to_controller(&[4.0, 5.0]).unwrap_err().to_string();
    assert!(e.contains("26 bytes (at most 24)"), "{e}");
    let mut many = plan.clone();
    for i in 0..8 {
        let mut t = many.targets[0].clone();
        t.label = format!("extra {i}");
        many.targets.push(t);
    }
    let e = many.to_controller(&[1.0; 10]).unwrap_err().to_string();
    assert!(e.contains("10 targets (at most 8)"), "{e}");
    // A zone with 18 faces (a prism over a 16-gon) fits the plan but not the controller.
    let mut pts = Vec::new();
    for i in 0..16 {
        let a = i as f64 * std::f64::consts::TAU / 16.0;
        for z in [-318.0, -320.0] {
            pts.push([24.0 + 3.0 * a.cos(), 10.5 + 3.0 * a.sin(), z]);
        }
    }
    let mut big = plan;
    big.targets[0].zone = Zone::from_points(&pts).unwrap();
    assert_eq!(big.targets[0].zone.faces.len(), 18);
    let e = big.to_controller(&[4.0, 5.0]).unwrap_err().to_string();
    assert!(e.contains("\"L1/L2 left\"") && e.contains("more than 16 faces"), "{e}");
    let _ = Side::Left;
}
