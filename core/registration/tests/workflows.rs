//! The registration workflows on synthetic scenes with known truth: a small asymmetric
//! "vertebra" phantom and a small "device" phantom, noise-free DRRs as the fixed images.

use foramen_geometry::{Carm, CarmView, Ct, Device, Point, Pose, Voxel};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
use foramen_imaging::volume::Volume;
use foramen_registration::pipeline::{PreparedImage, Schedule, level_geometry};
use foramen_registration::se3;
use foramen_registration::workflows::{self, VertebraObject};
use nalgebra::{UnitQuaternion, Vector3};

const DEG: f64 = core::f64::consts::PI / 180.0;

/// An asymmetric phantom: a block with an off-centre dense rod and a dense ball, 1 mm voxels.
fn phantom<S: foramen_geometry::Frame>(n: [usize; 3]) -> Volume<S> {
    let [nx, ny, nz] = n;
    let mut data = vec![0.0f32; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let (x, y, z) = (i as f64, j as f64, k as f64);
                let mut v = 0.0;
                if (4.0..nx as f64 - 4.0).contains(&x)
                    && (4.0..ny as f64 - 4.0).contains(&y)
                    && (4.0..nz as f64 - 4.0).contains(&z)
                {
                    v += 0.01;
                }
                if (x - 8.0).powi(2) + (y - 10.0).powi(2) < 6.0 {
                    v += 0.05;
                }
                if (x - 20.0).powi(2) + (y - 14.0).powi(2) + (z - 9.0).powi(2) < 9.0 {
                    v += 0.08;
                }
                if (z - 5.0).abs() < 1.5 && x > 14.0 {
                    v += 0.03;
                }
                data[(k * ny + j) * nx + i] = v as f32;
            }
        }
    }
    let centre = Vector3::new(nx as f64 - 1.0, ny as f64 - 1.0, nz as f64 - 1.0) * -0.5;
    Volume::new(
        n,
        [1.0; 3],
        Pose::<S, Voxel>::from_parts(centre, UnitQuaternion::identity()),
        data,
    )
    .expect("phantom")
}

/// A detector of 1536 × 0.194 mm pixels binned to `w` px.
fn detector(w: usize) -> CarmGeometry {
    CarmGeometry::centred(w, w, 0.194 * 1536.0 / w as f64, 1020.0)
}

fn schedule() -> Schedule {
    let mut s = Schedule::standard();
    for l in &mut s.levels {
        l.max_iterations = 80;
    }
    s
}

fn perturb<S: foramen_geometry::Frame>(p: Pose<Carm, S>, rot_deg: [f64; 3], t: [f64; 3]) -> Pose<Carm, S> {
    let r = UnitQuaternion::from_euler_angles(rot_deg[0] * DEG, rot_deg[1] * DEG, rot_deg[2] * DEG);
    let c = p.origin();
    let d = se3::delta_about(&c, &se3::log(&r, &Vector3::zeros()));
    Pose::<Carm, Carm>::from_parts(Vector3::from(t), UnitQuaternion::identity()) * d * p
}

fn error<S: foramen_geometry::Frame>(truth: &Pose<Carm, S>, est: &Pose<Carm, S>) -> (f64, f64) {
    let (r, t) = se3::magnitude(&(truth.inverse() * *est));
    (t, r / DEG)
}

#[test]
fn level_geometry_matches_the_downsampled_pixels() {
    let g = detector(768);
    let l = level_geometry(&g, 0.5);
    assert_eq!(l.width, 384);
    // Level pixel i samples input index i/ds.
    let p = Point::<Carm>::new(12.0, -30.0, 700.0);
    let a = g.project(&p).unwrap();
    let b = l.project(&p).unwrap();
    assert!((b[0] - a[0] * 0.5).abs() < 1e-9 && (b[1] - a[1] * 0.5).abs() < 1e-9);
}

#[test]
fn a_single_object_is_recovered_from_one_view() {
    let vol: Volume<Ct> = phantom([32, 28, 20]);
    let g = detector(512);
    let truth: Pose<Carm, Ct> = Pose::from_parts(
        Vector3::new(4.0, -3.0, 700.0),
        UnitQuaternion::from_euler_angles(0.3, -0.2, 0.5),
    );
    let fixed = render(&g, &[DrrObject::new(&vol, truth)], &DrrSettings::default());
    let s = schedule();
    let img = PreparedImage::new(&fixed, &g, 30, &s.factors(), 512.0 / 1536.0, Pose::identity_between()).unwrap();
    let init = perturb(truth, [4.0, -5.0, 3.0], [3.0, -2.0, 5.0]);
    let prepared = PreparedVolume::new(&vol);
    let obj = VertebraObject {
        volume: &prepared,
        centroid: Point::origin(),
    };
    let r = workflows::rigid_spine(&[img], &[obj], None, init, &s, 7).unwrap();
    let (t0, r0) = error(&truth, &init);
    let (t, a) = error(&truth, &r.pose);
    // One view determines the object's position across the beam well and its depth poorly
    // (the classic single-view ambiguity): check the in-plane error of its centre.
    let d = r.pose.origin() - truth.origin();
    let lateral = (d.v.x * d.v.x + d.v.y * d.v.y).sqrt();
    println!(
        "single view: {t0:.2} mm {r0:.2}° → {t:.3} mm {a:.3}° (across the beam {lateral:.3} mm, depth {:.3} mm)",
        d.v.z
    );
    assert!(lateral < 0.5 && a < 2.0, "{lateral} mm across, {a}°");
    // Deterministic: the same seed gives the same bits.
    let img2 = PreparedImage::new(&fixed, &g, 30, &s.factors(), 512.0 / 1536.0, Pose::identity_between()).unwrap();
    let r2 = workflows::rigid_spine(&[img2], &[obj], None, init, &s, 7).unwrap();
    assert_eq!(r.pose.to_raw(), r2.pose.to_raw());
}

#[test]
fn the_multi_view_device_registration_recovers_the_views_and_the_device() {
    let model: Volume<Device> = phantom([30, 26, 22]);
    let pivot = Point::<Device>::origin();
    let g = detector(384);
    let iso = Vector3::new(0.0, 0.0, 700.0);
    let views: Vec<Pose<CarmView, Carm>> = [0.0, 22.0, -21.0]
        .iter()
        .map(|a: &f64| {
            let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a * DEG);
            Pose::<Carm, CarmView>::from_parts(iso - r * iso, r).inverse()
        })
        .collect();
    let truth: Pose<Carm, Device> = Pose::from_parts(
        Vector3::new(-5.0, 6.0, 690.0),
        UnitQuaternion::from_euler_angles(2.5, 0.3, -0.4),
    );
    let configs: Vec<Pose<Device, Device>> = vec![
        Pose::identity(),
        Pose::from_parts(
            Vector3::new(10.0, -5.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.15, -0.1),
        ),
        Pose::from_parts(
            Vector3::new(-8.0, 7.0, -4.0),
            UnitQuaternion::from_euler_angles(-0.12, 0.05, 0.2),
        ),
    ];
    let s = schedule();
    let mut refine = s.clone();
    refine.levels.remove(0);
    let images: Vec<Vec<PreparedImage>> = views
        .iter()
        .map(|v| {
            configs
                .iter()
                .map(|c| {
                    let fixed = render(
                        &g,
                        &[DrrObject::new(&model, truth * *c).in_view(v)],
                        &DrrSettings::default(),
                    );
                    PreparedImage::new(&fixed, &g, 20, &s.factors(), 0.25, Pose::identity_between()).unwrap()
                })
                .collect()
        })
        .collect();
    let init: Vec<Pose<Carm, Device>> = views
        .iter()
        .enumerate()
        .map(|(k, v)| {
            let t: Pose<CarmView, Device> = *v * truth;
            let t: Pose<Carm, Device> = Pose::from_isometry(*t.isometry());
            perturb(t, [3.0, -4.0 + k as f64, 2.0], [2.0, 3.0, -4.0])
        })
        .collect();
    let prepared = PreparedVolume::new(&model);
    let r = workflows::multi_view_device(&images, &prepared, &pivot, &init, &configs, &s, &refine, 3).unwrap();
    let (t, a) = error(&truth, &r.device);
    println!("multi-view device: {t:.3} mm {a:.3}°");
    // The views come from per-view registrations, whose depth errors they inherit (README,
    // "Registration"); the bound is what this small phantom achieves with margin.
    assert!(t < 2.5 && a < 0.6, "{t} mm {a}°");
    for (k, v) in r.views.iter().enumerate() {
        let (dt, dr) = v.difference(&views[k]);
        println!("view {k}: {dt:.3} mm {:.3}°", dr / DEG);
        // The views inherit each per-view registration's depth error (the same limit).
        assert!(dt < 5.0 && dr < 0.5 * DEG, "view {k}: {dt} mm, {dr} rad");
    }
}

/// The device phantom, its true pose, the views, the configurations and the images.
type DeviceScene = (
    Volume<Device>,
    Pose<Carm, Device>,
    Vec<Pose<CarmView, Carm>>,
    Vec<Pose<Device, Device>>,
    Vec<Vec<PreparedImage>>,
);

/// The device phantom seen from three known views in two configurations.
fn three_view_device_scene() -> DeviceScene {
    let model: Volume<Device> = phantom([30, 26, 22]);
    let g = detector(384);
    let iso = Vector3::new(0.0, 0.0, 700.0);
    let views: Vec<Pose<CarmView, Carm>> = [0.0, 22.0, -21.0]
        .iter()
        .map(|a: &f64| {
            let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a * DEG);
            Pose::<Carm, CarmView>::from_parts(iso - r * iso, r).inverse()
        })
        .collect();
    let truth: Pose<Carm, Device> = Pose::from_parts(
        Vector3::new(-5.0, 6.0, 690.0),
        UnitQuaternion::from_euler_angles(2.5, 0.3, -0.4),
    );
    let configs: Vec<Pose<Device, Device>> = vec![
        Pose::identity(),
        Pose::from_parts(
            Vector3::new(10.0, -5.0, 3.0),
            UnitQuaternion::from_euler_angles(0.1, 0.15, -0.1),
        ),
    ];
    let factors = schedule().factors();
    let images = views
        .iter()
        .map(|v| {
            configs
                .iter()
                .map(|c| {
                    let fixed = render(
                        &g,
                        &[DrrObject::new(&model, truth * *c).in_view(v)],
                        &DrrSettings::default(),
                    );
                    PreparedImage::new(&fixed, &g, 20, &factors, 0.25, Pose::identity_between()).unwrap()
                })
                .collect()
        })
        .collect();
    (model, truth, views, configs, images)
}

#[test]
fn with_the_views_known_the_multi_view_device_registration_removes_the_depth_error() {
    let (model, truth, views, configs, images) = three_view_device_scene();
    let prepared = PreparedVolume::new(&model);
    let mut refine = schedule();
    refine.levels.remove(0);
    // A start 3 mm deep and 2 mm across, 2° off: what a single-view joint registration leaves.
    let init = perturb(truth, [1.0, -1.5, 1.0], [1.0, -1.5, 3.0]);
    let r =
        workflows::device_in_views(&images, &views, &prepared, &Point::origin(), init, &configs, &refine, 5).unwrap();
    let (t0, a0) = error(&truth, &init);
    let (t, a) = error(&truth, &r.pose);
    println!("device in known views: {t0:.2} mm {a0:.2}° → {t:.3} mm {a:.3}°");
    // Measured 0.02 mm 0.03°; three views fix the depth a single view leaves open.
    assert!(t < 0.2 && a < 0.2, "{t} mm {a}°");
    // Views and images must agree in number.
    assert!(
        workflows::device_in_views(
            &images,
            &views[..2],
            &prepared,
            &Point::origin(),
            init,
            &configs,
            &refine,
            5
        )
        .is_err()
    );
}

#[test]
fn the_local_refiner_never_ends_worse_and_is_deterministic() {
    let vol: Volume<Ct> = phantom([32, 28, 20]);
    let g = detector(384);
    let truth: Pose<Carm, Ct> = Pose::from_parts(
        Vector3::new(2.0, 3.0, 700.0),
        UnitQuaternion::from_euler_angles(-0.2, 0.4, 0.1),
    );
    let fixed = render(&g, &[DrrObject::new(&vol, truth)], &DrrSettings::default());
    let mut s = schedule();
    s.levels.remove(0);
    s.levels[0].max_iterations = 10;
    let img = PreparedImage::new(&fixed, &g, 20, &s.factors(), 0.25, Pose::identity_between()).unwrap();
    let prepared = PreparedVolume::new(&vol);
    let obj = VertebraObject {
        volume: &prepared,
        centroid: Point::origin(),
    };
    let init = perturb(truth, [1.0, -1.0, 0.5], [0.8, -0.5, 1.0]);
    let plain = workflows::rigid_spine(std::slice::from_ref(&img), &[obj], None, init, &s, 3).unwrap();
    let mut sl = s.clone();
    sl.levels[0].local = Some(foramen_registration::neldermead::NelderMeadSettings {
        max_evaluations: 120,
        ..Default::default()
    });
    let local = workflows::rigid_spine(std::slice::from_ref(&img), &[obj], None, init, &sl, 3).unwrap();
    let (lp, ll) = (&plain.run.levels[0], &local.run.levels[0]);
    println!(
        "CMA-ES alone cost {:.6}, then Nelder–Mead {:.6} ({} evaluations); errors {:?} → {:?}",
        lp.cost,
        ll.cost,
        ll.local_evaluations,
        error(&truth, &plain.pose),
        error(&truth, &local.pose)
    );
    assert_eq!(lp.local_evaluations, 0);
    assert!(ll.local_evaluations > 0 && ll.cost <= lp.cost && ll.local_gain >= 0.0);
    assert!((lp.cost - ll.cost - ll.local_gain).abs() < 1e-12);
    let again = workflows::rigid_spine(&[img], &[obj], None, init, &sl, 3).unwrap();
    assert_eq!(again.pose.to_raw(), local.pose.to_raw());
}

#[test]
fn the_automatic_initialisation_finds_an_object_far_from_its_nominal_pose() {
    let vol: Volume<Ct> = phantom([32, 28, 20]);
    let g = detector(384);
    let truth: Pose<Carm, Ct> = Pose::from_parts(
        Vector3::new(2.0, 3.0, 700.0),
        UnitQuaternion::from_euler_angles(-0.2, 0.4, 0.1),
    );
    let fixed = render(&g, &[DrrObject::new(&vol, truth)], &DrrSettings::default());
    let s = schedule();
    let auto = workflows::AutoInitSettings::default();
    let factors = {
        let mut f = s.factors();
        f.extend(
            auto.search
                .factors()
                .iter()
                .filter(|d| !f.contains(d))
                .collect::<Vec<_>>(),
        );
        f
    };
    let img = PreparedImage::new(&fixed, &g, 20, &factors, 0.25, Pose::identity_between()).unwrap();
    let prepared = PreparedVolume::new(&vol);
    let obj = VertebraObject {
        volume: &prepared,
        centroid: Point::origin(),
    };
    // The nominal pose is 27 mm off along the long axis and 4 mm across: outside a single
    // search's reach (its σ is 8 mm there), inside the multi-start grid's.
    let nominal = perturb(truth, [2.0, -2.0, 1.0], [4.0, -27.0, 3.0]);
    let r = workflows::automatic_rigid_spine(&[img], &[obj], None, nominal, &auto, &s, 9).unwrap();
    let d = r.registered.pose.origin() - truth.origin();
    let lateral = (d.v.x * d.v.x + d.v.y * d.v.y).sqrt();
    println!(
        "automatic initialisation: start {} won, costs {:?}; across the beam {lateral:.3} mm",
        r.start, r.start_costs
    );
    assert!(lateral < 1.0, "{lateral} mm");
    // The winner is the start nearest the truth (offset +24 mm, index 2).
    assert_eq!(r.start, 2, "costs {:?}", r.start_costs);
}
