//! The injection-device model: BBs project where the pinhole says, the attenuation integral is
//! as designed, the needle, the NIfTI + JSON round trip and the errors for bad files.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use foramen_geometry::{Carm, Ct, Device, NeedleTip, Point, Pose, Voxel};
use foramen_imaging::device::{
    Coordinates, DeviceDesign, DeviceError, DeviceModel, DeviceSidecar, NeedleDesign, RasterSettings,
    file_volume_from_device,
};
use foramen_imaging::drr::{DrrObject, DrrSettings, render};
use foramen_imaging::nifti::{NiftiError, write_nifti};
use foramen_imaging::{CarmGeometry, Image, Volume};
use nalgebra::{UnitQuaternion, Vector3};

fn tmp(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("device");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!(
        "{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

fn rot(axis: [f64; 3], deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), deg.to_radians())
}

/// A view of the device's ±y faces: device y close to the principal ray, tilted so that no
/// face is seen edge-on, the tube centre 780 mm from the source and off the principal ray.
fn side_view() -> Pose<Carm, Device> {
    let r = rot([1.0, 0.0, 0.0], 90.0) * rot([0.0, 1.0, 0.0], 17.0) * rot([1.0, 0.3, 0.0], 12.0);
    Pose::from_parts(Vector3::new(-12.0, 6.0, 780.0), r)
}

/// The sub-pixel peak of `img` nearest `(u, v)`: the largest pixel within ±3 px, refined by a
/// 3-point parabola on each axis.
fn peak_near(img: &Image, u: f64, v: f64) -> [f64; 2] {
    let (u0, v0) = (u.round() as i64, v.round() as i64);
    let at = |x: i64, y: i64| img.get(x as usize, y as usize).unwrap() as f64;
    let mut best = (u0, v0);
    for y in v0 - 3..=v0 + 3 {
        for x in u0 - 3..=u0 + 3 {
            if at(x, y) > at(best.0, best.1) {
                best = (x, y);
            }
        }
    }
    let (x, y) = best;
    let fit = |m: f64, c: f64, p: f64| 0.5 * (m - p) / (m - 2.0 * c + p);
    [
        x as f64 + fit(at(x - 1, y), at(x, y), at(x + 1, y)),
        y as f64 + fit(at(x, y - 1), at(x, y), at(x, y + 1)),
    ]
}

#[test]
fn bbs_project_where_the_pinhole_says() {
    let model = DeviceDesign::default().build(&RasterSettings::default()).unwrap();
    let g = CarmGeometry::cios_fusion().downsampled(0.25);
    for (name, pose) in [
        ("side", side_view()),
        (
            "oblique",
            side_view() * Pose::from_parts(Vector3::zeros(), rot([0.2, 0.1, 1.0], -25.0)),
        ),
    ] {
        let img = render(
            &g,
            &[DrrObject::new(&model.volume, pose)],
            &DrrSettings { step_mm: 0.1 },
        );
        let proj = |p: &Point<Device>| g.project(&pose.transform_point(p)).unwrap();
        let px_per_mm = |p: &Point<Device>| g.sdd_mm / (pose.transform_point(p).coords.z * g.pixel_mm);
        // The tube's projected axis, to skip BBs seen over the (denser) tube.
        let (t0, t1) = (proj(&Point::new(0.0, 0.0, -40.0)), proj(&Point::new(0.0, 0.0, 40.0)));
        let to_segment = |q: [f64; 2]| {
            let d = [t1[0] - t0[0], t1[1] - t0[1]];
            let t = (((q[0] - t0[0]) * d[0] + (q[1] - t0[1]) * d[1]) / (d[0] * d[0] + d[1] * d[1])).clamp(0.0, 1.0);
            ((q[0] - t0[0] - t * d[0]).powi(2) + (q[1] - t0[1] - t * d[1]).powi(2)).sqrt()
        };
        let mut worst: f64 = 0.0;
        let mut checked = 0;
        for (n, c) in model.bb_centres.iter().enumerate() {
            let [u, v] = proj(c);
            let ppm = px_per_mm(c);
            let near_tube = to_segment([u, v]) < 2.0 + (3.0 + model.bb_radius_mm) * ppm;
            let near_bb = model.bb_centres.iter().enumerate().any(|(m, o)| {
                let q = proj(o);
                m != n && ((q[0] - u).powi(2) + (q[1] - v).powi(2)).sqrt() < 2.0 + 2.0 * model.bb_radius_mm * ppm
            });
            if near_tube || near_bb {
                eprintln!("{name} view: BB {n} skipped (tube {near_tube}, other BB {near_bb})");
                continue;
            }
            checked += 1;
            let [pu, pv] = peak_near(&img, u, v);
            let err = ((pu - u).powi(2) + (pv - v).powi(2)).sqrt();
            worst = worst.max(err);
            assert!(
                err < 0.5,
                "{name} view, BB {n}: peak ({pu:.2}, {pv:.2}) vs projection ({u:.2}, {v:.2})"
            );
        }
        assert!(checked >= 7, "{name} view: only {checked} BBs stand clear");
        eprintln!("{name} view: {checked} BBs, largest peak offset {worst:.3} px");
    }
}

#[test]
fn the_attenuation_integral_is_as_designed() {
    let design = DeviceDesign::default();
    let want = design.attenuation_integral();
    for voxel_mm in [0.4, 0.6] {
        let model = design
            .build(&RasterSettings {
                voxel_mm,
                supersample: 4,
            })
            .unwrap();
        let got = model.attenuation_integral();
        let rel = (got - want).abs() / want;
        eprintln!("voxel {voxel_mm} mm: ∫μ dV {got:.3} vs designed {want:.3} mm² (rel. {rel:.2e})");
        assert!(rel < 2e-3, "voxel {voxel_mm}: {got} vs {want}");
        // The grid has empty margins: nothing touches its faces.
        let v = &model.volume;
        let [nx, ny, nz] = v.dims;
        for k in [0, nz - 1] {
            for j in 0..ny {
                for i in 0..nx {
                    assert_eq!(v.get(i, j, k), Some(0.0));
                }
            }
        }
    }
}

#[test]
fn the_model_is_deterministic_and_the_frame_is_the_tube_centre() {
    let design = DeviceDesign::default();
    let raster = RasterSettings {
        voxel_mm: 0.6,
        supersample: 3,
    };
    let a = design.build(&raster).unwrap();
    let b = design.build(&raster).unwrap();
    assert_eq!(a, b);
    assert_eq!(a.rotation_centre, Point::origin());
    assert_eq!(a.needle_axis.entry, Point::new(0.0, 0.0, 40.0));
    // The voxel at the tube wall (x = 2.25 mm, y = z = 0) is steel, the bore is air.
    let value_at = |p: [f64; 3]| {
        let q = a
            .volume
            .frame_from_voxel
            .inverse()
            .transform_point(&Point::from_array(p))
            .coords;
        let idx = [0, 1, 2].map(|ax| (q[ax] / a.volume.spacing[ax]).round() as usize);
        a.volume.get(idx[0], idx[1], idx[2]).unwrap()
    };
    assert!((value_at([2.25, 0.0, 0.0]) - 0.94).abs() < 1e-6);
    assert_eq!(value_at([0.0, 0.0, 0.0]), 0.0);
    assert!((value_at([20.0, 0.0, 0.0]) - 0.0242).abs() < 1e-6);
    // The bb centroid is not the origin (the BBs sit on the housing, +x).
    assert!(a.bb_centroid().coords.x > 10.0);
}

#[test]
fn bad_designs_and_rasters_are_refused() {
    let mut d = DeviceDesign::default();
    d.bb_centres[0] = [20.0, 14.5, 0.0]; // half inside the housing
    assert!(
        matches!(d.validate(), Err(DeviceError::BadDesign { .. })),
        "{:?}",
        d.validate()
    );
    let mut d = DeviceDesign::default();
    d.bb_centres.truncate(3);
    assert!(matches!(d.validate(), Err(DeviceError::BadDesign { .. })));
    let mut d = DeviceDesign::default();
    d.tube.inner_radius_mm = 3.5;
    assert!(matches!(d.validate(), Err(DeviceError::BadDesign { .. })));
    let mut d = DeviceDesign::default();
    d.housing.hole_centre_xz = [30.0, 14.0]; // meets the step cut
    assert!(matches!(d.validate(), Err(DeviceError::BadDesign { .. })));
    let d = DeviceDesign::default();
    for raster in [
        RasterSettings {
            voxel_mm: 0.8,
            supersample: 4,
        },
        RasterSettings {
            voxel_mm: f64::NAN,
            supersample: 4,
        },
        RasterSettings {
            voxel_mm: 0.4,
            supersample: 0,
        },
    ] {
        let e = d.build(&raster).unwrap_err();
        assert!(matches!(e, DeviceError::BadRaster { .. }), "{e}");
    }
}

#[test]
fn the_needle_has_its_design_attenuation_and_follows_the_axis() {
    let design = NeedleDesign::default();
    let needle = design.build(&NeedleDesign::default_raster()).unwrap();
    let want = design.attenuation_integral();
    let got = needle.attenuation_integral();
    eprintln!("needle ∫μ dV {got:.4} vs designed {want:.4} mm²");
    assert!((got - want).abs() / want < 5e-3, "{got} vs {want}");

    // Side-on, a ray through the axis crosses one diameter of steel: μ · 0.7176 mm.
    let g = CarmGeometry::centred(65, 65, 0.5, 1000.0);
    let carm_from_tip: Pose<Carm, NeedleTip> =
        Pose::from_parts(Vector3::new(0.0, 20.0, 600.0), rot([1.0, 0.0, 0.0], -90.0));
    let img = render(
        &g,
        &[DrrObject::new(&needle.volume, carm_from_tip)],
        &DrrSettings { step_mm: 0.02 },
    );
    let centre = f64::from(img.get(32, 32).unwrap());
    let chord = design.mu_per_mm * design.outer_diameter_mm;
    eprintln!("needle centre-ray line integral {centre:.4} vs μ·d {chord:.4}");
    assert!((centre - chord).abs() / chord < 0.03, "{centre} vs {chord}");
    // A ray 2.4 mm beside the axis (at the needle's depth) misses it.
    assert_eq!(img.get(40, 32), Some(0.0));

    // Inserting along the axis: the tip is at entry + depth · direction, +z forward.
    let model = DeviceDesign::default()
        .build(&RasterSettings {
            voxel_mm: 0.6,
            supersample: 2,
        })
        .unwrap();
    let device_from_tip = model.needle_axis.needle_pose(12.5);
    let tip = device_from_tip.transform_point(&Point::origin());
    assert!(tip.distance(&Point::new(0.0, 0.0, 52.5)) < 1e-12);
    let fwd = device_from_tip.rotation() * Vector3::z();
    assert!((fwd - Vector3::z()).norm() < 1e-12);
    // A needle along −z gets a proper rotation too.
    let mut back = model.needle_axis;
    back.direction = foramen_geometry::Direction::from_unit(-Vector3::z_axis());
    let p = back.needle_pose(1.0);
    assert!((p.rotation() * Vector3::z() + Vector3::z()).norm() < 1e-12);
}

fn coarse_model() -> DeviceModel {
    DeviceDesign::default()
        .build(&RasterSettings {
            voxel_mm: 0.7,
            supersample: 2,
        })
        .unwrap()
}

#[test]
fn nifti_and_sidecar_round_trip() {
    let model = coarse_model();
    let nii = tmp("device.nii.gz");
    let json = tmp("device.json");
    model.write(&nii, &json).unwrap();
    let back = DeviceModel::read(&nii, &json).unwrap();
    assert_eq!(back.volume.dims, model.volume.dims);
    assert_eq!(back.volume.data, model.volume.data);
    for a in 0..3 {
        assert!((back.volume.spacing[a] - model.volume.spacing[a]).abs() < 1e-6);
    }
    let (dt, dr) = back.volume.frame_from_voxel.difference(&model.volume.frame_from_voxel);
    assert!(dt < 1e-4 && dr < 1e-6, "{dt} {dr}");
    assert_eq!(back.bb_centres, model.bb_centres);
    assert_eq!(back.bb_radius_mm, model.bb_radius_mm);
    assert_eq!(back.needle_axis, model.needle_axis);
    assert_eq!(back.rotation_centre, model.rotation_centre);
    // The sidecar's JSON is the documented schema.
    let text = std::fs::read_to_string(&json).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["format"], "foramen-device-model");
    assert_eq!(v["version"], 1);
    assert_eq!(v["coordinates"], "LPS");
    assert_eq!(v["bb_centres_mm"].as_array().unwrap().len(), 9);
}

/// Writes `model`'s volume and a sidecar whose JSON is `edit`ed first.
fn files_with(model: &DeviceModel, edit: impl FnOnce(&mut serde_json::Value)) -> (PathBuf, PathBuf) {
    let nii = tmp("dev.nii");
    let json = tmp("dev.json");
    write_nifti(&nii, &file_volume_from_device(&model.volume)).unwrap();
    let mut v = serde_json::to_value(model.sidecar()).unwrap();
    edit(&mut v);
    std::fs::write(&json, serde_json::to_string(&v).unwrap()).unwrap();
    (nii, json)
}

fn names(e: &DeviceError, p: &Path) -> bool {
    e.to_string().contains(&p.display().to_string())
}

#[test]
fn bad_sidecars_are_clear_errors() {
    let model = coarse_model();
    type Edit = Box<dyn Fn(&mut serde_json::Value)>;
    let cases: Vec<(&str, Edit)> = vec![
        ("format", Box::new(|v| v["format"] = "something-else".into())),
        ("version", Box::new(|v| v["version"] = 2.into())),
        (
            "too few BBs",
            Box::new(|v| v["bb_centres_mm"].as_array_mut().unwrap().truncate(3)),
        ),
        ("radius", Box::new(|v| v["bb_radius_mm"] = (-1.0).into())),
        (
            "direction",
            Box::new(|v| v["needle_axis"]["direction"] = serde_json::json!([0.0, 0.0, 0.0])),
        ),
    ];
    for (what, edit) in cases {
        let (nii, json) = files_with(&model, edit);
        let e = DeviceModel::read(&nii, &json).unwrap_err();
        assert!(matches!(e, DeviceError::BadSidecar { .. }), "{what}: {e}");
        assert!(names(&e, &json), "{what}: {e}");
        eprintln!("{what}: {e}");
    }
    // Schema errors: an unknown field, a missing field, not JSON at all.
    let (nii, json) = files_with(&model, |v| v["bb_centers_mm"] = serde_json::json!([]));
    let e = DeviceModel::read(&nii, &json).unwrap_err();
    assert!(matches!(e, DeviceError::Json { .. }) && names(&e, &json), "{e}");
    let (nii, json) = files_with(&model, |v| {
        v.as_object_mut().unwrap().remove("needle_axis");
    });
    let e = DeviceModel::read(&nii, &json).unwrap_err();
    assert!(
        matches!(e, DeviceError::Json { .. }) && e.to_string().contains("needle_axis"),
        "{e}"
    );
    std::fs::write(&json, "{ not json").unwrap();
    let e = DeviceModel::read(&nii, &json).unwrap_err();
    assert!(matches!(e, DeviceError::Json { .. }) && names(&e, &json), "{e}");
    // Missing files.
    let missing = tmp("missing.json");
    let e = DeviceModel::read(&nii, &missing).unwrap_err();
    assert!(matches!(e, DeviceError::Io { .. }) && names(&e, &missing), "{e}");
    let (_, json) = files_with(&model, |_| {});
    let missing = tmp("missing.nii");
    let e = DeviceModel::read(&missing, &json).unwrap_err();
    assert!(
        matches!(e, DeviceError::Nifti(NiftiError::Io { .. })) && names(&e, &missing),
        "{e}"
    );
    // A BB outside the volume.
    let (nii, json) = files_with(&model, |v| v["bb_centres_mm"][2] = serde_json::json!([0.0, 0.0, 500.0]));
    let e = DeviceModel::read(&nii, &json).unwrap_err();
    assert!(matches!(e, DeviceError::BadVolume { .. }) && names(&e, &nii), "{e}");
}

#[test]
fn volumes_that_are_not_attenuations_are_refused() {
    let model = coarse_model();
    let json = tmp("neg.json");
    std::fs::write(&json, serde_json::to_string(&model.sidecar()).unwrap()).unwrap();
    let mut v = file_volume_from_device(&model.volume);
    v.data[17] = -0.5;
    let nii = tmp("neg.nii");
    write_nifti(&nii, &v).unwrap();
    let e = DeviceModel::read(&nii, &json).unwrap_err();
    assert!(matches!(e, DeviceError::BadVolume { .. }) && names(&e, &nii), "{e}");
    assert!(e.to_string().contains("-0.5"), "{e}");
}

#[test]
fn ras_sidecars_are_converted_to_the_device_frame() {
    // A tiny hand-made model: 4 BBs in a 20 mm cube, sidecar in RAS.
    let dims = [21, 21, 21];
    let vol: Volume<Ct> = Volume::new(
        dims,
        [1.0; 3],
        Pose::<Ct, Voxel>::from_parts(Vector3::new(-10.0, -10.0, -10.0), UnitQuaternion::identity()),
        vec![0.0; 21 * 21 * 21],
    )
    .unwrap();
    let nii = tmp("ras.nii");
    write_nifti(&nii, &vol).unwrap();
    let sidecar = DeviceSidecar {
        format: DeviceSidecar::FORMAT.into(),
        version: 1,
        coordinates: Coordinates::Ras,
        description: Some("hand-made".into()),
        bb_radius_mm: 1.0,
        bb_centres_mm: vec![[1.0, 2.0, 3.0], [-4.0, 5.0, 6.0], [7.0, -8.0, 9.0], [0.0, 0.0, -9.0]],
        needle_axis: foramen_imaging::device::SidecarAxis {
            entry_mm: [1.0, 1.0, 1.0],
            direction: [0.0, 2.0, 0.0],
        },
        rotation_centre_mm: [3.0, -3.0, 0.5],
    };
    let json = tmp("ras.json");
    std::fs::write(&json, serde_json::to_string_pretty(&sidecar).unwrap()).unwrap();
    let m = DeviceModel::read(&nii, &json).unwrap();
    assert_eq!(m.bb_centres[0], Point::new(-1.0, -2.0, 3.0));
    assert_eq!(m.bb_centres[2], Point::new(-7.0, 8.0, 9.0));
    assert_eq!(m.needle_axis.entry, Point::new(-1.0, -1.0, 1.0));
    assert!((m.needle_axis.direction.u.into_inner() - Vector3::new(0.0, -1.0, 0.0)).norm() < 1e-15);
    assert_eq!(m.rotation_centre, Point::new(-3.0, 3.0, 0.5));
}

#[test]
fn the_bb_layout_has_no_symmetry() {
    // All pairwise distances distinct (by ≥ 0.5 mm) and the BBs not coplanar: then the only
    // isometry mapping the set onto itself is the identity, so a PnP on them is unambiguous.
    let c = &DeviceDesign::default().bb_centres;
    assert!((6..=10).contains(&c.len()));
    let mut d: Vec<f64> = Vec::new();
    for i in 0..c.len() {
        for j in 0..i {
            d.push((0..3).map(|a| (c[i][a] - c[j][a]).powi(2)).sum::<f64>().sqrt());
        }
    }
    d.sort_by(f64::total_cmp);
    let closest = d.windows(2).map(|w| w[1] - w[0]).fold(f64::INFINITY, f64::min);
    eprintln!("smallest gap between pairwise BB distances {closest:.3} mm");
    assert!(closest >= 0.5, "{closest}");
    let v = |i: usize| Vector3::from(c[i]) - Vector3::from(c[0]);
    let max_volume = (1..c.len())
        .flat_map(|i| (1..c.len()).flat_map(move |j| (1..c.len()).map(move |k| (i, j, k))))
        .map(|(i, j, k)| v(i).cross(&v(j)).dot(&v(k)).abs())
        .fold(0.0, f64::max);
    assert!(max_volume > 1000.0, "{max_volume}");
}
