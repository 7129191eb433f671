//! Slicer interchange: RAS/LPS handling on hand-written Markups JSON and `.fcsv`, and round trips.

mod common;

use foramen_planning::PlanFile;
use foramen_planning::slicer::{
    CoordinateSystem, MarkupKind, apply_markups, plan_to_markups, read_fcsv, read_markups_json, write_fcsv,
    write_markups_json,
};

fn data(name: &str) -> String {
    let p = format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{p}: {e}"))
}

/// The points the LPS file states, in LPS.
const ENTRY: [f64; 3] = [62.5, 81.25, -310.0];
const TARGET: [f64; 3] = [24.0, 10.5, -318.75];

#[test]
fn ras_and_lps_markups_import_to_the_same_lps_points() {
    let lps = read_markups_json(&data("trajectory_lps.mrk.json"), "lps").unwrap();
    let ras = read_markups_json(&data("trajectory_ras.mrk.json"), "ras").unwrap();
    assert_eq!(lps, ras);
    assert_eq!(lps.len(), 2);
    assert_eq!(lps[0].kind, MarkupKind::Line);
    assert_eq!(lps[0].points[0].lps, ENTRY);
    assert_eq!(lps[0].points[1].lps, TARGET);
    assert_eq!(lps[0].points[0].label, "L1/L2 left entry");
    assert_eq!(lps[1].kind, MarkupKind::ClosedCurve);
    assert_eq!(lps[1].points.len(), 5);
    // The RAS file really stores RAS: its first x is the negated LPS x.
    assert!(data("trajectory_ras.mrk.json").contains("-62.5"));
}

#[test]
fn fcsv_in_lps_and_legacy_ras_import_to_the_same_points() {
    let a = read_fcsv(&data("trajectory_lps.fcsv"), "lps").unwrap();
    let b = read_fcsv(&data("trajectory_legacy_ras.fcsv"), "ras").unwrap();
    assert_eq!(a, b);
    assert_eq!(a[0].lps, ENTRY);
    assert_eq!(a[1].lps, TARGET);
    assert_eq!(a[1].description, "target, foramen");
}

#[test]
fn export_then_import_round_trips_in_both_systems() {
    let markups = read_markups_json(&data("trajectory_lps.mrk.json"), "lps").unwrap();
    for cs in [CoordinateSystem::Lps, CoordinateSystem::Ras] {
        let text = write_markups_json(&markups, cs);
        assert_eq!(read_markups_json(&text, "written").unwrap(), markups);
        let fc = write_fcsv(&markups[1].points, cs);
        assert_eq!(read_fcsv(&fc, "written").unwrap(), markups[1].points);
    }
    // RAS export stores the negated x, y.
    let ras = write_markups_json(&markups, CoordinateSystem::Ras);
    let v: serde_json::Value = serde_json::from_str(&ras).unwrap();
    let p = &v["markups"][0]["controlPoints"][0]["position"];
    assert_eq!(p[0].as_f64(), Some(-ENTRY[0]));
    assert_eq!(p[1].as_f64(), Some(-ENTRY[1]));
    assert_eq!(p[2].as_f64(), Some(ENTRY[2]));
}

#[test]
fn plan_to_slicer_to_plan_round_trips() {
    let plan = common::plan();
    for cs in [CoordinateSystem::Lps, CoordinateSystem::Ras] {
        let text = write_markups_json(&plan_to_markups(&plan), cs);
        let mut back = common::plan();
        // Scramble the geometry, then restore it from Slicer.
        for t in &mut back.targets {
            t.entry = [0.0, 0.0, 0.0];
            t.target = [1.0, 2.0, 3.0];
            t.zone = common::box_zone([1.0, 2.0, 3.0], 1.0);
        }
        let updated = apply_markups(&mut back, &read_markups_json(&text, "exported").unwrap(), "exported").unwrap();
        assert_eq!(updated, vec!["L1/L2 left".to_string(), "L1/L2 right".to_string()]);
        for (a, b) in plan.targets.iter().zip(&back.targets) {
            assert_eq!(a.entry, b.entry);
            assert_eq!(a.target, b.target);
            assert!(foramen_planning::polytope::same_vertex_set(
                &a.zone.vertices,
                &b.zone.vertices,
                1e-9
            ));
            assert_eq!(a.zone.faces.len(), b.zone.faces.len());
        }
        let reparsed = PlanFile::parse(&back.to_json(), "round trip").unwrap();
        assert_eq!(reparsed, back);
    }
}

#[test]
fn slicer_zone_from_hand_written_curve_is_the_pyramid() {
    let mut plan = common::plan();
    let markups = read_markups_json(&data("trajectory_ras.mrk.json"), "ras").unwrap();
    apply_markups(&mut plan, &markups, "ras").unwrap();
    let t = &plan.targets[0];
    assert_eq!(t.entry, ENTRY);
    // A square pyramid (6 mm base, apex 7 mm above it): 5 faces, 5 vertices; the target lies
    // 3 mm above the base centre, inside.
    assert_eq!(t.zone.faces.len(), 5);
    assert_eq!(t.zone.vertices.len(), 5);
    assert!(t.zone.signed_depth(&TARGET) < 0.0);
}

#[test]
fn bad_slicer_input_is_refused_with_the_problem() {
    let bad_cs = data("trajectory_lps.mrk.json").replacen("\"LPS\"", "\"IJK\"", 1);
    let e = read_markups_json(&bad_cs, "f.mrk.json").unwrap_err().to_string();
    assert!(e.contains("f.mrk.json") && e.contains("IJK"), "{e}");
    let plane = data("trajectory_lps.mrk.json").replacen("\"Line\"", "\"Plane\"", 1);
    let e = read_markups_json(&plane, "p").unwrap_err().to_string();
    assert!(e.contains("Plane"), "{e}");
    let um = data("trajectory_lps.mrk.json").replacen("\"mm\"", "\"um\"", 1);
    assert!(read_markups_json(&um, "u").unwrap_err().to_string().contains("um"));
    let e = read_fcsv("# CoordinateSystem = LPS\n1,abc,2,3,0,0,0,1,1,1,0,x,,\n", "x.fcsv")
        .unwrap_err()
        .to_string();
    assert!(e.contains("line 2") && e.contains("abc"), "{e}");
    let mut plan = common::plan();
    let mut m = read_markups_json(&data("trajectory_lps.mrk.json"), "lps").unwrap();
    m[0].points[0].label = "L5/S1 left entry".into();
    let e = apply_markups(&mut plan, &m, "lps").unwrap_err().to_string();
    assert!(e.contains("L5/S1 left"), "{e}");
}

#[test]
fn zones_as_planes_round_trip_in_lps_and_ras() {
    let plan = common::plan();
    let markups = foramen_planning::slicer::plan_to_markups_with(&plan, true);
    // Per target: one Line and one Plane per zone face (a box: 6).
    assert_eq!(markups.len(), 2 * (1 + 6));
    assert!(
        markups
            .iter()
            .filter(|m| m.kind == MarkupKind::Plane)
            .all(|m| m.normal.is_some())
    );
    for cs in [CoordinateSystem::Lps, CoordinateSystem::Ras] {
        let text = write_markups_json(&markups, cs);
        assert!(text.contains("\"planeType\": \"pointNormal\""));
        let mut back = common::plan();
        for t in &mut back.targets {
            t.zone = common::box_zone([1.0, 2.0, 3.0], 1.0);
        }
        let updated = apply_markups(&mut back, &read_markups_json(&text, "planes").unwrap(), "planes").unwrap();
        assert_eq!(updated, vec!["L1/L2 left".to_string(), "L1/L2 right".to_string()]);
        for (a, b) in plan.targets.iter().zip(&back.targets) {
            assert!(foramen_planning::polytope::same_vertex_set(
                &a.zone.vertices,
                &b.zone.vertices,
                1e-9
            ));
            assert!((a.zone.signed_depth(&a.target) - b.zone.signed_depth(&a.target)).abs() < 1e-9);
        }
    }
}

#[test]
fn bad_zone_planes_are_refused_by_name() {
    let plane = |normal: &str, extra: &str| {
        format!(
            r#"{{"markups":[{{"type":"Plane","coordinateSystem":"LPS",{extra}"normal":{normal},
              "controlPoints":[{{"label":"L1/L2 left zone face 0","position":[24.0,10.5,-315.0]}}]}}]}}"#
        )
    };
    let e = read_markups_json(&plane("[0,0,0]", ""), "p.mrk.json")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("p.mrk.json") && e.contains("markups[0]") && e.contains("normal"),
        "{e}"
    );
    let e = read_markups_json(&plane("[0,0,1]", r#""planeType":"threePoints","#), "p")
        .unwrap_err()
        .to_string();
    assert!(e.contains("threePoints"), "{e}");
    // One face does not bound a zone.
    let m = read_markups_json(&plane("[0,0,1]", ""), "p").unwrap();
    let mut p = common::plan();
    let e = apply_markups(&mut p, &m, "p").unwrap_err().to_string();
    assert!(e.contains("L1/L2 left") && e.contains("zone planes"), "{e}");
}
