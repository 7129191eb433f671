//! The X-ray simulator: Poisson statistics of a flat field, determinism for any thread count
//! and seed, the zero-noise limit, the detector blur, the random spine deformation and the
//! soft-tissue background.

use foramen_geometry::{Carm, Ct, Device, Pose, Vertebra, Voxel};
use foramen_imaging::device::{DeviceDesign, NeedleDesign, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrSettings, render};
use foramen_imaging::labels::{LabelEntry, LabelError, LabelTable, LabelVolume, extract_objects};
use foramen_imaging::xray::{
    DrrLayer, SpineDeformation, XrayError, XrayOutput, XraySettings, deformed_spine_objects, expose,
    random_spine_deformation, simulate, soft_tissue_background,
};
use foramen_imaging::{CarmGeometry, Image, Volume};
use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand::rngs::StdRng;

fn flat(w: usize, h: usize, l: f32) -> Image {
    Image {
        width: w,
        height: h,
        pixels: vec![l; w * h],
    }
}

fn mean_var(v: &[f32]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().map(|&x| f64::from(x)).sum::<f64>() / n;
    let var = v.iter().map(|&x| (f64::from(x) - m).powi(2)).sum::<f64>() / (n - 1.0);
    (m, var)
}

#[test]
fn a_flat_field_has_poisson_statistics() {
    for (l, n0) in [(0.4f32, 2000.0), (6.5, 2000.0), (0.0, 5.0)] {
        let lambda = n0 * (-f64::from(l)).exp();
        let settings = XraySettings {
            photons_per_pixel: n0,
            seed: 11,
            output: XrayOutput::Counts,
            ..XraySettings::default()
        };
        let img = expose(&flat(256, 256, l), &settings).unwrap();
        let (m, var) = mean_var(&img.pixels);
        let n = img.pixels.len() as f64;
        eprintln!("λ {lambda:.3}: mean {m:.4}, variance {var:.4}");
        assert!((m - lambda).abs() < 5.0 * (lambda / n).sqrt(), "λ {lambda}: mean {m}");
        // The variance's standard error is about λ·sqrt(2/n) (0.55%): allow 3%.
        assert!((var / lambda - 1.0).abs() < 0.03, "λ {lambda}: variance {var}");
        assert!(img.pixels.iter().all(|c| c.fract() == 0.0 && *c >= 0.0));
    }
    // The −log image of the same field: mean L (+ the 1/(2λ) bias of the log), variance 1/λ.
    let settings = XraySettings::default();
    let img = expose(&flat(256, 256, 0.4), &settings).unwrap();
    let (m, var) = mean_var(&img.pixels);
    let lambda = 2000.0 * (-0.4f64).exp();
    assert!((m - 0.4 - 0.5 / lambda).abs() < 2e-4, "{m}");
    assert!((var * lambda - 1.0).abs() < 0.05, "{var}");
}

/// A small scene: a CT-like block and the device model, in one view.
struct Scene {
    g: CarmGeometry,
    ct: Volume,
    device: Volume<Device>,
    carm_from_ct: Pose<Carm, Ct>,
    carm_from_device: Pose<Carm, Device>,
}

fn scene() -> Scene {
    let dims = [40, 36, 30];
    let mut data = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let r2 = (i as f64 - 20.0).powi(2) + (j as f64 - 18.0).powi(2);
                data.push(if r2 < 150.0 { 0.05 + 0.001 * k as f32 } else { 0.02 });
            }
        }
    }
    let ct = Volume::new(
        dims,
        [2.0, 2.0, 2.5],
        Pose::<Ct, Voxel>::from_parts(Vector3::new(-40.0, -36.0, -37.5), UnitQuaternion::identity()),
        data,
    )
    .unwrap();
    let device = DeviceDesign::default()
        .build(&RasterSettings {
            voxel_mm: 0.7,
            supersample: 2,
        })
        .unwrap()
        .volume;
    Scene {
        g: CarmGeometry::centred(96, 80, 1.6, 1020.0),
        ct,
        device,
        carm_from_ct: Pose::from_parts(
            Vector3::new(3.0, -2.0, 820.0),
            UnitQuaternion::from_euler_angles(1.4, 0.2, -0.3),
        ),
        carm_from_device: Pose::from_parts(
            Vector3::new(-10.0, 8.0, 700.0),
            UnitQuaternion::from_euler_angles(0.3, 1.2, 0.1),
        ),
    }
}

fn run(s: &Scene, settings: &XraySettings) -> Image {
    let anatomy = [DrrObject::new(&s.ct, s.carm_from_ct)];
    let device = [DrrObject::new(&s.device, s.carm_from_device)];
    let layers = [
        DrrLayer {
            objects: &anatomy,
            drr: DrrSettings { step_mm: 1.0 },
        },
        DrrLayer {
            objects: &device,
            drr: DrrSettings { step_mm: 0.35 },
        },
    ];
    simulate(&s.g, &layers, settings).unwrap()
}

#[test]
fn simulation_is_bit_identical_for_any_thread_count_and_depends_on_the_seed() {
    let s = scene();
    let settings = XraySettings {
        seed: 42,
        blur_sigma_px: Some(0.8),
        ..XraySettings::default()
    };
    let in_pool = |n: usize, settings: &XraySettings| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .unwrap()
            .install(|| run(&s, settings))
    };
    let one = in_pool(1, &settings);
    for n in [2, 3, 5] {
        let other = in_pool(n, &settings);
        assert!(
            one.pixels
                .iter()
                .zip(&other.pixels)
                .all(|(a, b)| a.to_bits() == b.to_bits()),
            "{n} threads differ"
        );
    }
    assert_eq!(run(&s, &settings), one);
    let other_seed = run(&s, &XraySettings { seed: 43, ..settings });
    let differing = one
        .pixels
        .iter()
        .zip(&other_seed.pixels)
        .filter(|(a, b)| a != b)
        .count();
    assert!(differing > one.pixels.len() / 2, "{differing}");
    // Counts output of the same seed are the same photons.
    let counts = run(
        &s,
        &XraySettings {
            output: XrayOutput::Counts,
            blur_sigma_px: None,
            ..settings
        },
    );
    let neglog = run(
        &s,
        &XraySettings {
            blur_sigma_px: None,
            ..settings
        },
    );
    for (c, l) in counts.pixels.iter().zip(&neglog.pixels) {
        let want = -(f64::from(*c).max(1.0) / 2000.0).ln();
        assert!((f64::from(*l) - want).abs() < 1e-5);
    }
}

#[test]
fn with_many_photons_the_neglog_image_is_the_drr() {
    let s = scene();
    let objects = [
        DrrObject::new(&s.ct, s.carm_from_ct),
        DrrObject::new(&s.device, s.carm_from_device),
    ];
    let drr = render(&s.g, &objects, &DrrSettings { step_mm: 0.5 });
    let layers = [DrrLayer {
        objects: &objects,
        drr: DrrSettings { step_mm: 0.5 },
    }];
    let max_l = drr.pixels.iter().fold(0.0f32, |a, &b| a.max(b));
    eprintln!("largest line integral in the scene {max_l:.2}");
    let noisy = simulate(
        &s.g,
        &layers,
        &XraySettings {
            photons_per_pixel: 1e12,
            ..XraySettings::default()
        },
    )
    .unwrap();
    let worst = drr
        .pixels
        .iter()
        .zip(&noisy.pixels)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("N0 = 1e12: largest |−log − DRR| {worst:.2e}");
    // Standard deviation 1/sqrt(N0·e^−L) ≤ 1e-6·e^{L/2}.
    assert!(
        f64::from(worst) < 6.0 * 1e-6 * (f64::from(max_l) / 2.0).exp() + 1e-5,
        "{worst}"
    );
    let noiseless = simulate(
        &s.g,
        &layers,
        &XraySettings {
            noise: false,
            ..XraySettings::default()
        },
    )
    .unwrap();
    for (a, b) in drr.pixels.iter().zip(&noiseless.pixels) {
        // Below ln N0 the log undoes the exponential; above, the one-photon floor clips.
        let want = a.min(2000f32.ln());
        assert!((want - b).abs() < 1e-5, "{a} vs {b}");
    }
}

#[test]
fn zero_counts_read_as_one_photon() {
    let img = expose(&flat(8, 8, 40.0), &XraySettings::default()).unwrap();
    assert!(img.pixels.iter().all(|&p| (p - 2000f32.ln()).abs() < 1e-6));
    let nan = expose(&flat(3, 2, f32::NAN), &XraySettings::default()).unwrap();
    assert!(nan.pixels.iter().all(|p| p.is_nan()));
}

#[test]
fn blur_reduces_the_noise_and_keeps_the_level() {
    let settings = XraySettings {
        output: XrayOutput::Counts,
        seed: 5,
        ..XraySettings::default()
    };
    let sharp = expose(&flat(128, 128, 0.2), &settings).unwrap();
    let blurred = expose(
        &flat(128, 128, 0.2),
        &XraySettings {
            blur_sigma_px: Some(2.0),
            ..settings
        },
    )
    .unwrap();
    let (m0, v0) = mean_var(&sharp.pixels);
    // Away from the border (replicated, so its pixels are averaged over fewer photons).
    let interior: Vec<f32> = (6..122)
        .flat_map(|v| (6..122).map(move |u| (u, v)))
        .map(|(u, v)| blurred.get(u, v).unwrap())
        .collect();
    let (m1, v1) = mean_var(&interior);
    // A normalised kernel keeps the mean; white noise variance falls by Σw² over the 2-D
    // kernel, (Σ_i w_i²)² for the separable one (radius ⌈3σ⌉ = 6): about 1/(4πσ²) = 0.0199.
    assert!((m0 - m1).abs() < 0.2, "{m0} {m1}");
    let w: Vec<f64> = (-6..=6).map(|i: i32| (-f64::from(i * i) / 8.0).exp()).collect();
    let total: f64 = w.iter().sum();
    let want = w.iter().map(|x| (x / total).powi(2)).sum::<f64>().powi(2);
    let ratio = v1 / v0;
    eprintln!("blur σ = 2 px: variance ratio {ratio:.4} (Σw² = {want:.4})");
    assert!((ratio / want - 1.0).abs() < 0.1, "{ratio} vs {want}");
}

#[test]
fn bad_settings_are_refused() {
    let img = flat(4, 4, 0.0);
    for (settings, what) in [
        (
            XraySettings {
                photons_per_pixel: 0.0,
                ..XraySettings::default()
            },
            "N0",
        ),
        (
            XraySettings {
                photons_per_pixel: f64::INFINITY,
                ..XraySettings::default()
            },
            "N0",
        ),
        (
            XraySettings {
                blur_sigma_px: Some(-1.0),
                ..XraySettings::default()
            },
            "blur",
        ),
    ] {
        let e = expose(&img, &settings).unwrap_err();
        assert!(
            matches!(e, XrayError::BadPhotons(_) | XrayError::BadBlur(_)),
            "{what}: {e}"
        );
    }
    let layers = [DrrLayer {
        objects: &[],
        drr: DrrSettings { step_mm: 0.0 },
    }];
    let e = simulate(
        &CarmGeometry::centred(4, 4, 1.0, 1000.0),
        &layers,
        &XraySettings::default(),
    )
    .unwrap_err();
    assert!(matches!(e, XrayError::BadStep(_)));
}

fn random_frames(n: usize, seed: u64) -> Vec<Pose<Ct, Vertebra>> {
    use rand::Rng;
    let mut rng = StdRng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            let t = Vector3::new(
                rng.random_range(-100.0..100.0),
                rng.random_range(-100.0..100.0),
                rng.random_range(-300.0..0.0),
            );
            let q = UnitQuaternion::from_euler_angles(
                rng.random_range(-3.0..3.0),
                rng.random_range(-1.5..1.5),
                rng.random_range(-3.0..3.0),
            );
            Pose::from_parts(t, q)
        })
        .collect()
}

#[test]
fn deformation_angles_are_within_bounds_and_about_the_centroids() {
    let frames = random_frames(300, 1);
    let bounds = SpineDeformation::default();
    let motions = random_spine_deformation(&frames, &bounds, &mut StdRng::seed_from_u64(9)).unwrap();
    assert_eq!(motions.len(), frames.len());
    let max = 5f64.to_radians();
    let mut largest = [0.0f64; 3];
    for (m, t) in motions.iter().zip(&frames) {
        // The drawn angles are within ±5°, and the local rotation is exactly them.
        for (l, angle) in largest.iter_mut().zip(m.angles_rad) {
            assert!(angle.abs() <= max, "{:?}", m.angles_rad);
            *l = l.max(angle.abs());
        }
        let (r, p, y) = m.local.rotation().euler_angles();
        for (got, want) in [r, p, y].iter().zip(&m.angles_rad) {
            assert!((got - want).abs() < 1e-12);
        }
        assert_eq!(m.translation_mm, [0.0; 3]);
        // The centroid does not move; the rotation in CT has the same angle.
        let c = t.origin();
        assert!(m.moved_from_original.transform_point(&c).distance(&c) < 1e-9);
        assert!((m.moved_from_original.rotation().angle() - m.local.rotation().angle()).abs() < 1e-9);
        // The ground truth is the moved frame.
        let carm_from_ct: Pose<Carm, Ct> = Pose::from_parts(Vector3::new(0.0, 0.0, 800.0), UnitQuaternion::identity());
        let gt = m.carm_from_vertebra(carm_from_ct, *t);
        let via_crop = m.carm_from_crop(carm_from_ct) * *t;
        let (dt, dr) = gt.difference(&via_crop);
        assert!(dt < 1e-9 && dr < 1e-12);
    }
    // The draws fill the range (300 draws per axis).
    for l in largest {
        assert!(l > 0.95 * max, "{largest:?}");
    }
    // Deterministic for a seed, different for another.
    let again = random_spine_deformation(&frames, &bounds, &mut StdRng::seed_from_u64(9)).unwrap();
    assert_eq!(motions, again);
    let other = random_spine_deformation(&frames, &bounds, &mut StdRng::seed_from_u64(10)).unwrap();
    assert_ne!(motions, other);
    // Translations when asked, within their bounds.
    let with_t = SpineDeformation {
        max_rotation_deg: [2.0, 0.0, 1.0],
        max_translation_mm: [1.0, 2.0, 0.5],
    };
    for m in random_spine_deformation(&frames, &with_t, &mut StdRng::seed_from_u64(3)).unwrap() {
        assert_eq!(m.angles_rad[1], 0.0);
        for a in 0..3 {
            assert!(m.translation_mm[a].abs() <= with_t.max_translation_mm[a]);
        }
        assert!((m.local.translation() - Vector3::from(m.translation_mm)).norm() < 1e-15);
    }
    let bad = SpineDeformation {
        max_rotation_deg: [f64::NAN, 5.0, 5.0],
        ..SpineDeformation::default()
    };
    assert!(matches!(
        random_spine_deformation(&frames, &bad, &mut StdRng::seed_from_u64(3)),
        Err(XrayError::BadBound(_))
    ));
}

/// A CT with two labelled "vertebrae" (blocks) in soft tissue.
fn labelled_ct() -> (Volume, LabelVolume) {
    let dims = [30, 28, 40];
    let pose = Pose::<Ct, Voxel>::from_parts(Vector3::new(-30.0, -28.0, -60.0), UnitQuaternion::identity());
    let mut mu = Vec::new();
    let mut lab = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                let inside = (8..22).contains(&i) && (6..20).contains(&j);
                let l = if inside && (5..17).contains(&k) {
                    7
                } else if inside && (20..33).contains(&k) {
                    9
                } else {
                    0
                };
                lab.push(l);
                mu.push(if l == 0 {
                    0.02
                } else {
                    0.04 + 0.0005 * (i + j + k) as f32
                });
            }
        }
    }
    let ct = Volume::new(dims, [2.0, 2.0, 3.0], pose, mu).unwrap();
    let table = LabelTable::from_entries(vec![
        LabelEntry {
            id: 7,
            name: "vertebrae_L3".into(),
            group: None,
        },
        LabelEntry {
            id: 9,
            name: "vertebrae_L4".into(),
            group: None,
        },
    ])
    .unwrap();
    let labels = LabelVolume::new(dims, [2.0, 2.0, 3.0], pose, lab)
        .unwrap()
        .with_table(table);
    (ct, labels)
}

#[test]
fn background_plus_crops_is_the_ct() {
    let (ct, labels) = labelled_ct();
    let names = ["vertebrae_L3", "vertebrae_L4"];
    let bg = soft_tissue_background(&ct, &labels, &names).unwrap();
    let crops = extract_objects(&ct, &labels, &names, 4.0).unwrap();
    // Voxel for voxel: the background is zero on the labels, and the crops put back restore
    // the CT exactly.
    let [nx, ny, _] = ct.dims;
    let mut rebuilt = bg.data.clone();
    for (i, (&l, &b)) in labels.data.iter().zip(&bg.data).enumerate() {
        if l != 0 {
            assert_eq!(b, 0.0);
        } else {
            assert_eq!(b, ct.data[i]);
        }
    }
    for crop in &crops {
        let [cx, cy, cz] = crop.volume.dims;
        let o = crop.crop_origin;
        for k in 0..cz {
            for j in 0..cy {
                for i in 0..cx {
                    let v = crop.volume.get(i, j, k).unwrap();
                    rebuilt[((o[2] + k) * ny + o[1] + j) * nx + o[0] + i] += v;
                }
            }
        }
    }
    assert_eq!(rebuilt, ct.data);

    // With no motion the simulated spine renders like the CT (the crops' samples fall at other
    // points along the rays, so not bit for bit).
    let g = CarmGeometry::centred(64, 64, 1.5, 1020.0);
    let carm_from_ct: Pose<Carm, Ct> = Pose::from_parts(
        Vector3::new(2.0, -3.0, 800.0),
        UnitQuaternion::from_euler_angles(1.5, 0.1, 0.2),
    );
    let frames: Vec<_> = crops.iter().map(|c| c.centroid_frame).collect();
    let still = SpineDeformation {
        max_rotation_deg: [0.0; 3],
        max_translation_mm: [0.0; 3],
    };
    let motions = random_spine_deformation(&frames, &still, &mut StdRng::seed_from_u64(1)).unwrap();
    let objects = deformed_spine_objects(&bg, &crops, &motions, carm_from_ct).unwrap();
    let settings = DrrSettings { step_mm: 0.5 };
    let parts = render(&g, &objects, &settings);
    let whole = render(&g, &[DrrObject::new(&ct, carm_from_ct)], &settings);
    let scale = whole.pixels.iter().fold(0.0f32, |a, &b| a.max(b));
    let worst = parts
        .pixels
        .iter()
        .zip(&whole.pixels)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    eprintln!("background + crops vs CT: largest difference {worst:.4} of {scale:.3}");
    assert!(worst < 0.05 * scale, "{worst} of {scale}");

    // A deformed spine differs, and the vertebra moves about its centroid.
    let moved = random_spine_deformation(&frames, &SpineDeformation::default(), &mut StdRng::seed_from_u64(2)).unwrap();
    let objects = deformed_spine_objects(&bg, &crops, &moved, carm_from_ct).unwrap();
    let deformed = render(&g, &objects, &settings);
    assert_ne!(deformed, parts);
    assert!(matches!(
        deformed_spine_objects(&bg, &crops, &moved[..1], carm_from_ct),
        Err(XrayError::CountMismatch { crops: 2, motions: 1 })
    ));
    let e = soft_tissue_background(&ct, &labels, &["vertebrae_S1"]).unwrap_err();
    assert!(matches!(e, LabelError::UnknownName { .. }));
}

#[test]
fn the_needle_renders_along_the_device_axis() {
    // The device and an inserted needle: the needle's pixels lie on the projected axis line.
    let device = DeviceDesign::default()
        .build(&RasterSettings {
            voxel_mm: 0.7,
            supersample: 2,
        })
        .unwrap();
    let needle = NeedleDesign::default().build(&NeedleDesign::default_raster()).unwrap();
    let g = CarmGeometry::centred(200, 200, 0.8, 1020.0);
    // Device z (the needle axis) runs roughly along the image's +u.
    let carm_from_device: Pose<Carm, Device> = Pose::from_parts(
        Vector3::new(-30.0, 5.0, 750.0),
        UnitQuaternion::from_euler_angles(0.2, 1.3, 0.1),
    );
    let depth = 30.0;
    let carm_from_tip = carm_from_device * device.needle_axis.needle_pose(depth);
    let img = render(
        &g,
        &[DrrObject::new(&needle.volume, carm_from_tip)],
        &DrrSettings { step_mm: 0.05 },
    );
    let tip = g
        .project(&(carm_from_device * device.needle_axis.point_at(depth)))
        .unwrap();
    let back = g
        .project(&(carm_from_device * device.needle_axis.point_at(depth - 40.0)))
        .unwrap();
    // Brightest pixel of the column range between them lies within a pixel of the line.
    let mut checked = 0;
    for t in [0.2, 0.5, 0.8] {
        let p = [tip[0] + t * (back[0] - tip[0]), tip[1] + t * (back[1] - tip[1])];
        let (u, v) = (p[0].round() as usize, p[1].round() as usize);
        let around: f32 = (v - 1..=v + 1)
            .flat_map(|y| (u - 1..=u + 1).map(move |x| (x, y)))
            .map(|(x, y)| img.get(x, y).unwrap())
            .fold(0.0, f32::max);
        assert!(around > 0.3, "no needle near {p:?}: {around}");
        checked += 1;
    }
    assert_eq!(checked, 3);
}
