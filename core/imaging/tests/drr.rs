//! DRR renderer: geometry (a point-like volume projects where the pinhole says), the line
//! integral (a homogeneous box gives chord × μ), the specification against a plain `f64`
//! reference, summing objects, batching, and bit-identity for any thread count.

use foramen_geometry::{Carm, Ct, Point, Pose, Voxel};
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, render, render_batch, render_batch_into};
use foramen_imaging::{CarmGeometry, Image, Volume};
use nalgebra::{UnitQuaternion, Vector3};

/// A small detector: 96 × 80 pixels of 1.2 mm, SDD 1000 mm, principal point off centre.
fn geometry() -> CarmGeometry {
    CarmGeometry {
        width: 96,
        height: 80,
        pixel_mm: 1.2,
        sdd_mm: 1000.0,
        cu: 50.3,
        cv: 37.6,
    }
}

fn rot(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle)
}

/// A volume placed with a non-trivial rotation and translation in CT.
fn volume(dims: [usize; 3], spacing: [f64; 3], f: impl Fn(usize, usize, usize) -> f32) -> Volume {
    let mut data = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                data.push(f(i, j, k));
            }
        }
    }
    let frame_from_voxel: Pose<Ct, Voxel> =
        Pose::from_parts(Vector3::new(-31.0, 12.5, -140.0), rot([0.3, -1.0, 0.4], 0.7));
    Volume::new(dims, spacing, frame_from_voxel, data).expect("volume")
}

/// A camera-from-CT pose that puts the volume's centre about `depth` mm in front of the
/// source, offset by `(dx, dy)` mm, with the view turned by a non-trivial rotation.
fn pose_for(vol: &Volume, depth: f64, dx: f64, dy: f64, twist: f64) -> Pose<Carm, Ct> {
    let ext = vol.extent_mm();
    let centre_ct = vol
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0));
    let r = rot([0.5, 0.2, -0.8], 1.1 + twist);
    let t = Vector3::new(dx, dy, depth) - r * centre_ct.coords.coords;
    Pose::from_parts(t, r)
}

fn settings(step_mm: f64) -> DrrSettings {
    DrrSettings { step_mm }
}

/// Ray `t ↦ t·d` of pixel `(u, v)`: unit direction and the distance to the detector.
fn ray(g: &CarmGeometry, u: usize, v: usize) -> (Vector3<f64>, f64) {
    let p = g.detector_point(u as f64, v as f64).coords.coords;
    (p / p.norm(), p.norm())
}

/// Chord `[t0, t1]` (mm) of the ray with the voxel-centre box of `vol`, computed in the
/// volume's mm frame; `None` when it misses.
fn chord(vol: &Volume, pose: &Pose<Carm, Ct>, d: &Vector3<f64>, t_det: f64) -> Option<(f64, f64)> {
    let voxel_from_carm = vol.frame_from_voxel.inverse() * pose.inverse();
    let a = voxel_from_carm.transform_point(&Point::origin()).coords.coords;
    let b = voxel_from_carm.rotation() * d;
    let ext = vol.extent_mm();
    let (mut t0, mut t1) = (0.0f64, t_det);
    for ax in 0..3 {
        if b[ax].abs() < 1e-15 {
            if a[ax] < 0.0 || a[ax] > ext[ax] {
                return None;
            }
            continue;
        }
        let (p, q) = ((0.0 - a[ax]) / b[ax], (ext[ax] - a[ax]) / b[ax]);
        t0 = t0.max(p.min(q));
        t1 = t1.min(p.max(q));
    }
    (t1 >= t0).then_some((t0, t1))
}

/// Trilinear value at continuous index `x` (f64, cell clamped into the grid).
fn trilinear(vol: &Volume, x: [f64; 3]) -> f64 {
    let mut c = [0usize; 3];
    let mut f = [0f64; 3];
    for ax in 0..3 {
        let i = (x[ax].floor().max(0.0) as usize).min(vol.dims[ax] - 2);
        c[ax] = i;
        f[ax] = x[ax] - i as f64;
    }
    let at = |di: usize, dj: usize, dk: usize| f64::from(vol.get(c[0] + di, c[1] + dj, c[2] + dk).unwrap());
    let lerp = |a: f64, b: f64, t: f64| a + t * (b - a);
    let c00 = lerp(at(0, 0, 0), at(1, 0, 0), f[0]);
    let c10 = lerp(at(0, 1, 0), at(1, 1, 0), f[0]);
    let c01 = lerp(at(0, 0, 1), at(1, 0, 1), f[0]);
    let c11 = lerp(at(0, 1, 1), at(1, 1, 1), f[0]);
    lerp(lerp(c00, c10, f[1]), lerp(c01, c11, f[1]), f[2])
}

/// The specification written plainly in `f64` (no culling, no fixed point): the line integral
/// of one object along one pixel's ray, or `None` when `(t1 − t0) / step` is too close to an
/// integer for the sample count to be unambiguous.
fn reference(vol: &Volume, pose: &Pose<Carm, Ct>, g: &CarmGeometry, u: usize, v: usize, step: f64) -> Option<f64> {
    let (d, t_det) = ray(g, u, v);
    let Some((t0, t1)) = chord(vol, pose, &d, t_det) else {
        return Some(0.0);
    };
    let q = (t1 - t0) / step;
    if (q - q.round()).abs() < 1e-7 && q > 0.5 {
        return None;
    }
    let voxel_from_carm = vol.frame_from_voxel.inverse() * pose.inverse();
    let mut sum = 0.0;
    for n in 0..=(q.floor() as usize) {
        let p = voxel_from_carm
            .transform_point(&Point::from(nalgebra::Point3::from(d * (t0 + n as f64 * step))))
            .coords;
        sum += trilinear(vol, [0, 1, 2].map(|a| p[a] / vol.spacing[a]));
    }
    Some(sum * step)
}

fn smooth(i: usize, j: usize, k: usize) -> f32 {
    let (x, y, z) = (i as f32, j as f32, k as f32);
    0.01 + 0.02 * ((0.37 * x).sin() * (0.23 * y).cos() + 0.5 * (0.61 * z + 0.1 * x).sin()).abs()
}

fn bits(images: &[Image]) -> Vec<u32> {
    images
        .iter()
        .flat_map(|im| im.pixels.iter().map(|p| p.to_bits()))
        .collect()
}

#[test]
fn a_point_like_volume_projects_where_the_pinhole_says() {
    let g = geometry();
    // A 3 × 3 × 3 bright cube centred on voxel (40, 21, 30) of a 64³ grid.
    let centre = [40usize, 21, 30];
    let vol = volume([64, 64, 64], [0.8, 0.9, 1.1], |i, j, k| {
        let near = |a: usize, c: usize| a.abs_diff(c) <= 1;
        if near(i, centre[0]) && near(j, centre[1]) && near(k, centre[2]) {
            1.0
        } else {
            0.0
        }
    });
    for (depth, dx, dy, twist) in [
        (600.0, 0.0, 0.0, 0.0),
        (450.0, -20.0, 13.0, 0.4),
        (700.0, 25.0, -9.0, -0.9),
    ] {
        let pose = pose_for(&vol, depth, dx, dy, twist);
        let img = render(&g, &[DrrObject::new(&vol, pose)], &settings(0.05));
        let p_voxel = Point::<Voxel>::new(
            centre[0] as f64 * vol.spacing[0],
            centre[1] as f64 * vol.spacing[1],
            centre[2] as f64 * vol.spacing[2],
        );
        let expected = g
            .project(&(pose * vol.frame_from_voxel).transform_point(&p_voxel))
            .unwrap();
        let (mut m, mut mu, mut mv) = (0.0f64, 0.0f64, 0.0f64);
        for v in 0..g.height {
            for u in 0..g.width {
                let w = f64::from(img.get(u, v).unwrap());
                m += w;
                mu += w * u as f64;
                mv += w * v as f64;
            }
        }
        assert!(m > 0.0, "the cube is not seen");
        let (cu, cv) = (mu / m, mv / m);
        assert!(
            (cu - expected[0]).abs() < 0.5 && (cv - expected[1]).abs() < 0.5,
            "centroid ({cu:.3}, {cv:.3}) vs pinhole {expected:?}"
        );
    }
}

#[test]
fn a_homogeneous_box_gives_the_chord_length_times_mu() {
    let g = geometry();
    let mu = 0.0193f32;
    let vol = volume([20, 30, 12], [0.7, 0.9, 2.0], |_, _, _| mu);
    let pose = pose_for(&vol, 520.0, 3.0, -2.0, 0.3);
    for step in [1.0, 0.25, 0.01] {
        let img = render(&g, &[DrrObject::new(&vol, pose)], &settings(step));
        let mut hits = 0;
        for v in 0..g.height {
            for u in 0..g.width {
                let (d, t_det) = ray(&g, u, v);
                let got = f64::from(img.get(u, v).unwrap());
                let Some((t0, t1)) = chord(&vol, &pose, &d, t_det) else {
                    assert_eq!(got, 0.0, "pixel ({u}, {v}) misses the box");
                    continue;
                };
                hits += 1;
                let len = t1 - t0;
                let mu = f64::from(mu);
                // The rule: N + 1 samples of μ, times the step.
                let q = len / step;
                let candidates = [q.floor(), (q + 1e-7).floor(), (q - 1e-7).floor()];
                let ok = candidates
                    .iter()
                    .any(|n| (got - mu * step * (n + 1.0)).abs() <= 2e-6 * (1.0 + mu * len));
                assert!(
                    ok,
                    "pixel ({u}, {v}) step {step}: {got} vs μ·step·(⌊L/step⌋+1), L = {len}"
                );
                // Hence within one step of chord × μ.
                assert!(
                    got >= mu * len - 1e-5 && got <= mu * (len + step) + 1e-5,
                    "{got} vs {}",
                    mu * len
                );
            }
        }
        assert!(hits > 200, "only {hits} rays hit the box");
    }
}

#[test]
fn the_renderer_matches_a_plain_f64_reference() {
    let g = geometry();
    let vol = volume([23, 17, 11], [1.1, 1.3, 2.2], smooth);
    for (k, step) in [0.7, 1.0, 0.33].into_iter().enumerate() {
        let pose = pose_for(
            &vol,
            400.0 + 90.0 * k as f64,
            -4.0 * k as f64,
            6.0,
            -0.5 + 0.6 * k as f64,
        );
        let img = render(&g, &[DrrObject::new(&vol, pose)], &settings(step));
        let mut checked = 0;
        for v in 0..g.height {
            for u in 0..g.width {
                let Some(r) = reference(&vol, &pose, &g, u, v, step) else {
                    continue;
                };
                let got = f64::from(img.get(u, v).unwrap());
                assert!(
                    (got - r).abs() <= 1e-5 * (1.0 + r.abs()),
                    "pixel ({u}, {v}): {got} vs {r}"
                );
                checked += usize::from(r > 0.0);
            }
        }
        assert!(checked > 200, "only {checked} rays hit");
    }
}

#[test]
fn rays_that_miss_give_zero() {
    let g = geometry();
    let vol = volume([16, 16, 16], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    // Far off to the side, behind the source, and beyond the detector.
    for (depth, dx) in [(500.0, 400.0), (-300.0, 0.0), (1300.0, 0.0)] {
        let img = render(
            &g,
            &[DrrObject::new(&vol, pose_for(&vol, depth, dx, 0.0, 0.0))],
            &settings(0.5),
        );
        assert!(img.pixels.iter().all(|&p| p == 0.0), "depth {depth}, dx {dx}");
    }
    // Partly in view: some pixels see it, the others are exactly zero.
    let img = render(
        &g,
        &[DrrObject::new(&vol, pose_for(&vol, 500.0, 26.0, 0.0, 0.0))],
        &settings(0.5),
    );
    let lit = img.pixels.iter().filter(|&&p| p > 0.0).count();
    assert!(lit > 0 && lit < img.pixels.len() / 2, "{lit}");
    assert!(img.pixels.iter().all(|&p| p == 0.0 || p >= 0.5));
}

#[test]
fn objects_sum() {
    let g = geometry();
    let a = volume([20, 18, 9], [1.0, 1.2, 2.5], smooth);
    let b = volume([12, 25, 14], [0.8, 0.8, 1.5], |i, j, k| smooth(k, i, j) * 2.0);
    let (pa, pb) = (
        pose_for(&a, 500.0, -4.0, 2.0, 0.1),
        pose_for(&b, 560.0, 3.0, -1.0, -0.7),
    );
    let s = settings(0.8);
    let ia = render(&g, &[DrrObject::new(&a, pa)], &s);
    let ib = render(&g, &[DrrObject::new(&b, pb)], &s);
    let both = render(&g, &[DrrObject::new(&a, pa), DrrObject::new(&b, pb)], &s);
    let mut overlap = 0;
    for ((x, y), z) in ia.pixels.iter().zip(&ib.pixels).zip(&both.pixels) {
        assert_eq!((x + y).to_bits(), z.to_bits());
        overlap += usize::from(*x > 0.0 && *y > 0.0);
    }
    assert!(overlap > 50, "the objects barely overlap ({overlap} px)");
}

/// Per request, the poses of the two objects.
type PosePairs = Vec<[Pose<Carm, Ct>; 2]>;

/// λ = 3 candidate poses × V = 2 views of two objects.
fn batch_case() -> (Vec<CarmGeometry>, Volume, Volume, PosePairs) {
    let views = vec![geometry(), CarmGeometry::centred(64, 72, 1.5, 980.0)];
    let a = volume([30, 22, 10], [0.9, 0.9, 2.0], smooth);
    let b = volume([14, 14, 20], [1.0, 1.0, 1.0], |i, j, k| smooth(j, k, i));
    let poses = (0..3)
        .flat_map(|c| {
            let c = f64::from(c);
            let (a, b) = (&a, &b);
            (0..2).map(move |view| {
                let twist = 0.9 * f64::from(view) + 0.05 * c;
                [
                    pose_for(a, 520.0 + c, -5.0, c, twist),
                    pose_for(b, 540.0, 8.0 - c, 2.0, twist - 0.2),
                ]
            })
        })
        .collect();
    (views, a, b, poses)
}

#[test]
fn a_batch_equals_one_by_one_and_is_bit_identical_for_any_thread_count() {
    let (views, a, b, poses) = batch_case();
    let s = settings(0.6);
    let objects: Vec<[DrrObject<'_>; 2]> = poses
        .iter()
        .map(|p| [DrrObject::new(&a, p[0]), DrrObject::new(&b, p[1])])
        .collect();
    let requests: Vec<DrrRequest<'_>> = objects
        .iter()
        .enumerate()
        .map(|(i, o)| DrrRequest {
            geometry: &views[i % 2],
            objects: o,
        })
        .collect();
    let one_by_one: Vec<Image> = requests.iter().map(|r| render(r.geometry, r.objects, &s)).collect();
    let reference_bits = bits(&one_by_one);
    assert!(one_by_one.iter().all(|im| im.pixels.iter().any(|&p| p > 0.0)));
    for threads in [1, 2, 3, 4] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let batch = pool.install(|| render_batch(&requests, &s));
        assert_eq!(batch.len(), requests.len());
        for (im, r) in batch.iter().zip(&requests) {
            assert_eq!((im.width, im.height), (r.geometry.width, r.geometry.height));
        }
        assert!(bits(&batch) == reference_bits, "{threads} threads");
        let single = pool.install(|| render(requests[1].geometry, requests[1].objects, &s));
        assert!(
            bits(&[single]) == bits(&one_by_one[1..2]),
            "{threads} threads, one image"
        );
    }
}

#[test]
fn rendering_into_reused_buffers_equals_a_fresh_batch() {
    let (views, a, b, poses) = batch_case();
    let s = settings(0.6);
    let objects: Vec<[DrrObject<'_>; 2]> = poses
        .iter()
        .map(|p| [DrrObject::new(&a, p[0]), DrrObject::new(&b, p[1])])
        .collect();
    let requests: Vec<DrrRequest<'_>> = objects
        .iter()
        .enumerate()
        .map(|(i, o)| DrrRequest {
            geometry: &views[i % 2],
            objects: o,
        })
        .collect();
    let fresh = render_batch(&requests, &s);
    // Stale buffers: too many, wrong sizes, NaN contents; then too few.
    let mut images = vec![Image::from_pixels(3, 2, vec![f32::NAN; 6]).unwrap(); requests.len() + 2];
    render_batch_into(&requests, &s, &mut images);
    assert_eq!(images, fresh);
    assert!(bits(&images) == bits(&fresh));
    images.truncate(1);
    images[0].pixels.fill(f32::NAN);
    render_batch_into(&requests, &s, &mut images);
    assert!(bits(&images) == bits(&fresh));
    render_batch_into(&[], &s, &mut images);
    assert!(images.is_empty());
}

#[test]
fn degenerate_inputs() {
    let g = geometry();
    let vol = volume([16, 16, 16], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    let flat = volume([16, 1, 16], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    let good = pose_for(&vol, 500.0, 0.0, 0.0, 0.0);
    // A grid with a single layer has an empty voxel-centre box.
    let img = render(
        &g,
        &[DrrObject::new(&flat, pose_for(&flat, 500.0, 0.0, 0.0, 0.0))],
        &settings(0.5),
    );
    assert!(img.pixels.iter().all(|&p| p == 0.0));
    // A non-finite pose poisons the whole image.
    let bad: Pose<Carm, Ct> = Pose::from_parts(Vector3::new(f64::NAN, 0.0, 500.0), UnitQuaternion::identity());
    let img = render(
        &g,
        &[DrrObject::new(&vol, good), DrrObject::new(&vol, bad)],
        &settings(0.5),
    );
    assert!(img.pixels.iter().all(|p| p.is_nan()));
    // No objects, no requests.
    assert!(render(&g, &[], &settings(1.0)).pixels.iter().all(|&p| p == 0.0));
    assert!(render_batch(&[], &settings(1.0)).is_empty());
    assert_eq!(DrrSettings::default().step_mm, 1.0);
}

#[test]
#[should_panic(expected = "step")]
fn a_zero_step_is_refused() {
    let g = geometry();
    let vol = volume([4, 4, 4], [1.0, 1.0, 1.0], |_, _, _| 1.0);
    let _ = render(
        &g,
        &[DrrObject::new(&vol, pose_for(&vol, 500.0, 0.0, 0.0, 0.0))],
        &settings(0.0),
    );
}
