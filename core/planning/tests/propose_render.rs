//! `plan propose` on a synthetic spine with a known answer, and `plan render` on it.

use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Ct, Pose, Voxel};
use foramen_imaging::labels::{LabelEntry, LabelTable, LabelVolume};
use foramen_imaging::volume::Volume;
use foramen_planning::check::{BoneField, bone_label_ids};
use foramen_planning::plan::Needle;
use foramen_planning::propose::{ProposeConfig, ProposeError, propose_target};
use foramen_planning::render::{ViewKind, colour, render_view};
use foramen_planning::{Side, Target};

const N: [usize; 3] = [121, 121, 81];
const ORIGIN: [f64; 3] = [-60.0, -60.0, 0.0];

/// Two box vertebrae (1 mm grid, LPS: x left, y posterior, z superior): body x ±15,
/// y −20..0; pedicles |x| 8..14, y 0..12, top 10 mm of the body's height; arch y 12..18,
/// spinous process |x| ≤ 2 to y 35; canal |x| < 8, y 0..12. The upper (id 31) spans z 42..58,
/// the lower (id 30) 20..36: a 6 mm disc space. Tissue (0 HU) for |x| ≤ 50, y −45..50.
fn spine() -> (LabelVolume, Volume) {
    let [nx, ny, nz] = N;
    let mut lab = vec![0u16; nx * ny * nz];
    let mut hu = vec![-1000.0f32; nx * ny * nz];
    let within = |v: f64, lo: f64, hi: f64| v >= lo && v <= hi;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let (x, y, z) = (ORIGIN[0] + i as f64, ORIGIN[1] + j as f64, ORIGIN[2] + k as f64);
                let idx = (k * ny + j) * nx + i;
                if x.abs() <= 50.0 && within(y, -45.0, 50.0) {
                    hu[idx] = 0.0;
                }
                for (id, z0) in [(31u16, 42.0), (30u16, 20.0)] {
                    let zr = z - z0; // 0..16 within the vertebra
                    let body = x.abs() <= 15.0 && within(y, -20.0, 0.0) && within(zr, 0.0, 16.0);
                    let pedicle = within(x.abs(), 8.0, 14.0) && within(y, 0.0, 12.0) && within(zr, 6.0, 16.0);
                    let arch = x.abs() <= 14.0 && within(y, 12.0, 18.0) && within(zr, 2.0, 16.0);
                    let spinous = x.abs() <= 2.0 && within(y, 18.0, 35.0) && within(zr, 4.0, 12.0);
                    if body || pedicle || arch || spinous {
                        lab[idx] = id;
                        hu[idx] = 700.0;
                    }
                }
            }
        }
    }
    let pose: Pose<Ct, Voxel> = Pose::from_parts(Vector3::from(ORIGIN), UnitQuaternion::identity());
    let table = LabelTable::from_entries(vec![
        LabelEntry {
            id: 30,
            name: "vertebrae_L2".into(),
            group: Some("vertebrae".into()),
        },
        LabelEntry {
            id: 31,
            name: "vertebrae_L1".into(),
            group: Some("vertebrae".into()),
        },
    ])
    .unwrap();
    let labels = LabelVolume::new(N, [1.0; 3], pose, lab).unwrap().with_table(table);
    let ct = Volume::new(
        N,
        [1.0; 3],
        Pose::from_parts(Vector3::from(ORIGIN), UnitQuaternion::identity()),
        hu,
    )
    .unwrap();
    (labels, ct)
}

#[test]
fn proposal_lands_below_the_pedicle_with_a_clear_oblique_path() {
    let (labels, ct) = spine();
    let cfg = ProposeConfig::default();
    for side in [Side::Left, Side::Right] {
        let p = propose_target(&labels, &ct, "vertebrae_L1", "vertebrae_L2", side, &cfg).unwrap();
        let sx = if side == Side::Left { 1.0 } else { -1.0 };
        let [x, y, z] = p.target;
        // Below the upper pedicle (its underside at z = 48), above the disc's mid-height (39).
        assert!(z < 48.0 - 1.0 && z > 39.0, "{side:?}: target z {z}");
        // Lateral of the canal, under the pedicle/body margin; behind the body's back wall.
        assert!(sx * x >= 8.0 && sx * x <= 15.5, "{side:?}: target x {x}");
        assert!((0.0..=12.0).contains(&y), "{side:?}: target y {y}");
        // The landmarks: pedicle underside and canal found from the mask.
        let lm = &p.landmarks;
        let ped_z = lm.centroid[2] + lm.pedicle_inferior_s_mm;
        assert!((ped_z - 48.0).abs() <= 1.0, "pedicle underside at z {ped_z}");
        let wall_y = lm.centroid[1] + lm.body_posterior_p_mm;
        assert!((wall_y - 0.5).abs() <= 1.0, "body wall at y {wall_y}");
        // Inside its zone with margin; oblique from posterolateral; entry on the skin (y = 50
        // or |x| = 50).
        assert!(p.zone.signed_depth(&p.target) <= -cfg.zone_margin_mm);
        assert!(cfg.thetas_deg.contains(&p.theta_deg));
        let d = Vector3::from(p.entry) - Vector3::from(p.target);
        assert!(d.y > 0.0 && sx * d.x > 0.0, "{side:?}: entry not posterolateral: {d:?}");
        let axial_angle = (d.x.abs()).atan2(d.y).to_degrees();
        assert!((axial_angle - p.theta_deg).abs() < 1e-6 || p.tilt_deg != 0.0);
        let [ex, ey, _] = p.entry;
        assert!(
            (ey - 50.0).abs() <= 1.0 || (ex.abs() - 50.0).abs() <= 1.0,
            "entry {:?}",
            p.entry
        );
        // The path clears bone as plan check measures it.
        let line = foramen_geometry::Line {
            entry: foramen_geometry::Point::from_array(p.entry),
            target: foramen_geometry::Point::from_array(p.target),
        };
        let f = BoneField::build(
            &labels,
            &bone_label_ids(&labels),
            None,
            &[line.entry, line.target],
            25.0,
        );
        let c = f.clearance(&line, cfg.tip_allowance_mm, 0.25);
        assert!(c.min_mm >= cfg.min_clearance_mm, "clearance {}", c.min_mm);
        assert!((c.min_mm - p.clearance_mm).abs() < 1e-9);
    }
    // Symmetric phantom: the two sides mirror each other in x.
    let l = propose_target(&labels, &ct, "vertebrae_L1", "vertebrae_L2", Side::Left, &cfg).unwrap();
    let r = propose_target(&labels, &ct, "vertebrae_L1", "vertebrae_L2", Side::Right, &cfg).unwrap();
    assert!((l.target[0] + r.target[0]).abs() < 1e-6 && (l.target[2] - r.target[2]).abs() < 1e-6);
}

#[test]
fn proposal_errors_name_the_problem() {
    let (labels, ct) = spine();
    let cfg = ProposeConfig::default();
    let e = propose_target(&labels, &ct, "vertebrae_T9", "vertebrae_L2", Side::Left, &cfg).unwrap_err();
    assert_eq!(e, ProposeError::UnknownLabel("vertebrae_T9".into()));
    // A clearance no path can keep (one angle and candidate, to keep the search short).
    let strict = ProposeConfig {
        min_clearance_mm: 40.0,
        thetas_deg: vec![30.0],
        tilts_deg: vec![0.0],
        max_candidates: 1,
        ..ProposeConfig::default()
    };
    let e = propose_target(&labels, &ct, "vertebrae_L1", "vertebrae_L2", Side::Left, &strict).unwrap_err();
    assert!(matches!(e, ProposeError::NoTrajectory { .. }), "{e}");
    assert!(e.to_string().contains("L1/L2 left"), "{e}");
}

#[test]
fn render_draws_the_needle_target_and_zone_where_they_are() {
    let (labels, ct) = spine();
    let cfg = ProposeConfig::default();
    let p = propose_target(&labels, &ct, "vertebrae_L1", "vertebrae_L2", Side::Left, &cfg).unwrap();
    let t = Target {
        label: "L1/L2 left".into(),
        level: "L1/L2".into(),
        side: Side::Left,
        vertebra: "vertebrae_L1".into(),
        entry: p.entry,
        target: p.target,
        zone: p.zone.clone(),
        needle: Needle {
            kind: "spinal".into(),
            gauge: 22,
            length_mm: 127.0,
        },
    };
    let ids = bone_label_ids(&labels);
    for view in ViewKind::ALL {
        let (sl, img) = render_view(&ct, Some((&labels, &ids)), &t, view, 0.5);
        assert_eq!(img.data.len(), img.width * img.height * 3);
        assert_eq!([img.width, img.height], sl.size);
        // The target projects to a red pixel, in the plane (every view passes through it).
        let (px, off) = sl.pixel(&Vector3::from(p.target));
        assert!(off.abs() < 1e-9, "{view:?}: target {off} mm off the plane");
        let (c, r) = (px[0].round() as usize, px[1].round() as usize);
        assert_eq!(img.get(c, r), colour::TARGET, "{view:?}");
        // A zone outline is drawn (the target is inside the zone).
        assert!(
            img.data.chunks(3).any(|q| q == colour::ZONE),
            "{view:?}: no zone outline"
        );
        // The needle: halfway along it, in the views that contain it.
        if matches!(view, ViewKind::AxialOblique | ViewKind::SagittalOblique) {
            let mid = 0.5 * (Vector3::from(p.entry) + Vector3::from(p.target));
            let (q, off) = sl.pixel(&mid);
            assert!(off.abs() < 1e-9);
            if q[0] >= 0.0 && q[1] >= 0.0 && (q[0] as usize) < img.width && (q[1] as usize) < img.height {
                assert_eq!(
                    img.get(q[0].round() as usize, q[1].round() as usize),
                    colour::NEEDLE,
                    "{view:?}"
                );
            }
        }
    }
    // The axial view: image right is patient left; a bone voxel (the body at x=0, y=−10) is
    // bright, air dark.
    let (sl, img) = render_view(&ct, None, &t, ViewKind::Axial, 0.5);
    assert_eq!(sl.u, Vector3::x());
    let ax = |x: f64, y: f64| {
        let (q, _) = sl.pixel(&Vector3::new(x, y, p.target[2]));
        img.get(q[0].round() as usize, q[1].round() as usize)[0]
    };
    assert!(ax(0.0, -10.0) > 200, "bone {}", ax(0.0, -10.0));
    assert!(ax(0.0, -52.0) < 10, "air {}", ax(0.0, -52.0));
}
