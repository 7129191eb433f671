//! The fast DRR paths (prepared volumes: padded rows, paired rays, empty-space skipping) give
//! exactly the bits of the plain march of the specification, written here straightforwardly:
//! every pixel, no culling, the volume as it is, the arithmetic of the module documentation.
//! On synthetic volumes (dense, sparse with signed zeros and negative values, odd and large
//! row lengths) and, when it is there, on the example CT and a label-masked vertebra.

use std::path::{Path, PathBuf};

use foramen_geometry::{Carm, Ct, Point, Pose, Voxel};
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, PreparedVolume, render, render_batch};
use foramen_imaging::labels::{HuToMu, LabelTable, LabelVolume, extract_objects};
use foramen_imaging::nifti::read_nifti;
use foramen_imaging::{CarmGeometry, Image, Volume};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// The plain march of one object along one pixel's ray (the specification, as first written).
fn reference_line(vol: &Volume, carm_from_voxel: Pose<Carm, Voxel>, d: &Vector3<f64>, t_det: f64, step: f64) -> f64 {
    let voxel_from_carm: Pose<Voxel, Carm> = carm_from_voxel.inverse();
    let inv_s = Matrix3::from_diagonal(&Vector3::from(vol.spacing.map(|s| 1.0 / s)));
    let iso = voxel_from_carm.isometry();
    let m = inv_s * iso.rotation.to_rotation_matrix().into_inner();
    let a = inv_s * iso.translation.vector;
    let dims = vol.dims;
    let b = m * d;
    let mut t0 = 0.0f64;
    let mut t1 = t_det;
    for ax in 0..3 {
        let hi = (dims[ax] - 1) as f64;
        if b[ax] == 0.0 {
            if !(a[ax] >= 0.0 && a[ax] <= hi) {
                return 0.0;
            }
        } else {
            let inv = 1.0 / b[ax];
            let ta = (0.0 - a[ax]) * inv;
            let tb = (hi - a[ax]) * inv;
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    if t0.is_nan() || t1.is_nan() || t1 < t0 {
        return 0.0;
    }
    let n = ((t1 - t0) / step).floor() as usize + 1;
    let start = a + b * t0;
    let inc = b * step;
    let fixed = |x: f64| (x * 4_294_967_296.0).round_ties_even() as i64;
    let last = (n - 1) as i64;
    let mut pos = [0i64; 3];
    let mut delta = [0i64; 3];
    for ax in 0..3 {
        let max = (((dims[ax] - 1) as i64) << 32) - 1;
        let p0 = fixed(start[ax]).clamp(0, max);
        let d = fixed(inc[ax]);
        let p1 = p0.saturating_add(d.saturating_mul(last));
        let p1c = p1.clamp(0, max);
        pos[ax] = p0;
        delta[ax] = if p1 == p1c || last == 0 { d } else { (p1c - p0) / last };
    }
    const FRAC: f32 = 1.0 / 4_294_967_296.0;
    let (nx, nxy) = (dims[0], dims[0] * dims[1]);
    let data = &vol.data;
    let mut sum = 0.0f64;
    for s in 0..n as i64 {
        let p: [i64; 3] = core::array::from_fn(|ax| pos[ax] + s * delta[ax]);
        let (i, j, k) = ((p[0] >> 32) as usize, (p[1] >> 32) as usize, (p[2] >> 32) as usize);
        let (fx, fy, fz) = (
            (p[0] as u32) as f32 * FRAC,
            (p[1] as u32) as f32 * FRAC,
            (p[2] as u32) as f32 * FRAC,
        );
        let at = |di: usize, dj: usize, dk: usize| data[(k + dk) * nxy + (j + dj) * nx + i + di];
        let c00 = at(0, 0, 0) + fx * (at(1, 0, 0) - at(0, 0, 0));
        let c10 = at(0, 1, 0) + fx * (at(1, 1, 0) - at(0, 1, 0));
        let c01 = at(0, 0, 1) + fx * (at(1, 0, 1) - at(0, 0, 1));
        let c11 = at(0, 1, 1) + fx * (at(1, 1, 1) - at(0, 1, 1));
        let c0 = c00 + fy * (c10 - c00);
        let c1 = c01 + fy * (c11 - c01);
        sum += f64::from(c0 + fz * (c1 - c0));
    }
    sum
}

/// The reference image: every pixel, objects in order.
fn reference(g: &CarmGeometry, objects: &[(&Volume, Pose<Carm, Ct>)], step: f64) -> Image {
    let mut img = Image::zeros(g.width, g.height);
    for v in 0..g.height {
        for u in 0..g.width {
            let p = g.detector_point(u as f64, v as f64).coords.coords;
            let t_det = p.norm();
            if !(t_det > 0.0 && t_det.is_finite()) {
                continue;
            }
            let d = p / t_det;
            let mut total = 0.0f32;
            for (vol, pose) in objects {
                let ls = reference_line(vol, *pose * vol.frame_from_voxel, &d, t_det, step);
                total += (step * ls) as f32;
            }
            *img.at_mut(u, v) = total;
        }
    }
    img
}

/// Bits of an image, NaNs folded to one pattern.
fn bits(img: &Image) -> Vec<u32> {
    img.pixels
        .iter()
        .map(|p| if p.is_nan() { u32::MAX } else { p.to_bits() })
        .collect()
}

/// Plain and prepared renders both equal the reference, bit for bit; returns how many pixels
/// are not zero.
fn check(g: &CarmGeometry, objects: &[(&Volume, Pose<Carm, Ct>)], step: f64, what: &str) -> usize {
    let want = bits(&reference(g, objects, step));
    let settings = DrrSettings { step_mm: step };
    let plain: Vec<DrrObject<'_>> = objects.iter().map(|(v, p)| DrrObject::new(*v, *p)).collect();
    assert!(bits(&render(g, &plain, &settings)) == want, "{what}: plain volume");
    let prepared: Vec<PreparedVolume> = objects.iter().map(|(v, _)| PreparedVolume::new(v)).collect();
    let fast: Vec<DrrObject<'_>> = prepared
        .iter()
        .zip(objects)
        .map(|(pv, (_, p))| DrrObject::prepared(pv, *p))
        .collect();
    assert!(bits(&render(g, &fast, &settings)) == want, "{what}: prepared volume");
    want.iter().filter(|&&b| b != 0).count()
}

fn rot(axis: [f64; 3], angle: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_normalize(Vector3::from(axis)), angle)
}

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

/// The volume's centre `depth` mm in front of the source, offset `(dx, dy)`, turned.
fn pose_for(vol: &Volume, depth: f64, dx: f64, dy: f64, twist: f64) -> Pose<Carm, Ct> {
    let ext = vol.extent_mm();
    let centre = vol
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0));
    let r = rot([0.5, 0.2, -0.8], 1.1 + twist);
    let t = Vector3::new(dx, dy, depth) - r * centre.coords.coords;
    Pose::from_parts(t, r)
}

/// A small deterministic hash in `[0, 1)`.
fn hash(i: usize, j: usize, k: usize) -> f32 {
    let h = (i as u64 * 73_856_093) ^ (j as u64 * 19_349_663) ^ (k as u64 * 83_492_791);
    let h = h.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 40;
    h as f32 / (1u64 << 24) as f32
}

/// Blobs of attenuation in a mostly empty grid, with `−0.0` and `+0.0` in the background and
/// a few negative values.
fn sparse(i: usize, j: usize, k: usize) -> f32 {
    let blob = |c: [f32; 3], r: f32| {
        let d = [i as f32 - c[0], j as f32 - c[1], (k as f32 - c[2]) * 2.0];
        d[0] * d[0] + d[1] * d[1] + d[2] * d[2] < r * r
    };
    if blob([12.0, 30.0, 8.0], 7.0) || blob([40.0, 14.0, 12.0], 5.0) || blob([30.0, 33.0, 3.0], 3.0) {
        0.01 + 0.02 * hash(i, j, k)
    } else if (i + j + k).is_multiple_of(7) {
        -0.0
    } else if i == 47 && j == 5 {
        -0.004
    } else {
        0.0
    }
}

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

#[test]
fn dense_volumes_match_the_plain_march() {
    let g = geometry();
    let smooth = |i: usize, j: usize, k: usize| {
        let (x, y, z) = (i as f32, j as f32, k as f32);
        0.01 + 0.02 * ((0.37 * x).sin() * (0.23 * y).cos() + 0.5 * (0.61 * z + 0.1 * x).sin()).abs()
    };
    // Row lengths: a power of two, just above one, odd, and the two-voxel minimum.
    for (n, dims) in [[32, 20, 9], [33, 17, 11], [45, 12, 14], [2, 30, 20]]
        .into_iter()
        .enumerate()
    {
        let vol = volume(dims, [1.1, 1.3, 2.2], smooth);
        assert!(!PreparedVolume::new(&vol).skips_empty_space());
        for (k, step) in [0.7, 1.0, 0.33].into_iter().enumerate() {
            let pose = pose_for(
                &vol,
                400.0 + 90.0 * k as f64,
                -4.0 * k as f64,
                6.0,
                -0.5 + 0.6 * (k + n) as f64,
            );
            let lit = check(&g, &[(&vol, pose)], step, &format!("dims {dims:?}, step {step}"));
            assert!(lit > 100, "dims {dims:?}: only {lit} pixels lit");
        }
    }
}

#[test]
fn sparse_volumes_match_the_plain_march() {
    let g = geometry();
    let vol = volume([50, 44, 16], [0.9, 0.8, 2.0], sparse);
    assert!(PreparedVolume::new(&vol).skips_empty_space());
    for (k, step) in [1.0, 0.4, 2.5, 0.05].into_iter().enumerate() {
        for twist in [0.0, 0.8, -1.7] {
            let pose = pose_for(&vol, 380.0 + 60.0 * k as f64, 3.0, -2.0 * k as f64, twist);
            let lit = check(&g, &[(&vol, pose)], step, &format!("step {step}, twist {twist}"));
            assert!(lit > 100, "only {lit} pixels lit");
        }
    }
    // Axis-aligned views (increments exactly zero on two axes) and a grazing one.
    let ext = vol.extent_mm();
    let centre = vol
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0))
        .coords
        .coords;
    let r_vox = vol.frame_from_voxel.rotation();
    for r in [
        r_vox.inverse(),
        (r_vox * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2)).inverse(),
        (r_vox * rot([0.0, 1.0, 0.0], 1.5)).inverse(),
    ] {
        let pose = Pose::from_parts(Vector3::new(0.5, -0.25, 450.0) - r * centre, r);
        check(&g, &[(&vol, pose)], 0.6, "axis-aligned");
    }
    // Oblique views whose rays cross many cell columns (there the live span is not looked
    // up and the whole ray is marched with the distance skips).
    for (ax, ay) in [(0.87, 0.61), (1.2, -0.9), (0.3, 1.3)] {
        let r = (r_vox * rot([1.0, 0.0, 0.0], ax) * rot([0.0, 1.0, 0.0], ay)).inverse();
        let pose = Pose::from_parts(Vector3::new(-1.0, 0.5, 420.0) - r * centre, r);
        for step in [0.6, 2.5] {
            let lit = check(&g, &[(&vol, pose)], step, &format!("oblique {ax} {ay}, step {step}"));
            assert!(lit > 100, "only {lit} pixels lit");
        }
    }
}

#[test]
fn mixed_objects_batches_and_threads_match() {
    let g = geometry();
    let a = volume([50, 44, 16], [0.9, 0.8, 2.0], sparse);
    let b = volume([33, 17, 11], [1.1, 1.3, 2.2], |i, j, k| 0.01 + 0.01 * hash(k, i, j));
    let (pa, pb) = (
        pose_for(&a, 500.0, -4.0, 2.0, 0.1),
        pose_for(&b, 560.0, 3.0, -1.0, -0.7),
    );
    check(&g, &[(&a, pa), (&b, pb)], 0.8, "two objects");
    // A batch mixing plain and prepared objects over two views, on 1 to 3 threads.
    let (qa, qb) = (PreparedVolume::new(&a), PreparedVolume::new(&b));
    let other = CarmGeometry::centred(64, 72, 1.5, 980.0);
    let objects: Vec<[DrrObject<'_>; 2]> = (0..4)
        .map(|c| {
            let t = 0.3 * c as f64;
            if c % 2 == 0 {
                [
                    DrrObject::prepared(&qa, pose_for(&a, 500.0, -4.0, 2.0, t)),
                    DrrObject::new(&b, pb),
                ]
            } else {
                [
                    DrrObject::new(&a, pa),
                    DrrObject::prepared(&qb, pose_for(&b, 560.0, 3.0, -1.0, t)),
                ]
            }
        })
        .collect();
    let requests: Vec<DrrRequest<'_>> = objects
        .iter()
        .enumerate()
        .map(|(i, o)| DrrRequest {
            geometry: if i % 2 == 0 { &g } else { &other },
            objects: o,
        })
        .collect();
    let s = DrrSettings { step_mm: 0.7 };
    let want: Vec<Vec<u32>> = (0..4)
        .map(|c| {
            let t = 0.3 * c as f64;
            let gi = if c % 2 == 0 { &g } else { &other };
            let objs: [(&Volume, Pose<Carm, Ct>); 2] = if c % 2 == 0 {
                [(&a, pose_for(&a, 500.0, -4.0, 2.0, t)), (&b, pb)]
            } else {
                [(&a, pa), (&b, pose_for(&b, 560.0, 3.0, -1.0, t))]
            };
            bits(&reference(gi, &objs, 0.7))
        })
        .collect();
    for threads in [1, 2, 3] {
        let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
        let got = pool.install(|| render_batch(&requests, &s));
        for (c, im) in got.iter().enumerate() {
            assert!(bits(im) == want[c], "{threads} threads, request {c}");
        }
    }
}

#[test]
fn long_rows_use_the_plain_layout_and_match() {
    // A row longer than the largest padded stride (4096).
    let vol = volume([4100, 2, 3], [0.05, 1.0, 1.0], |i, j, k| {
        if i % 3 == 0 { 0.0 } else { hash(i, j, k) }
    });
    let g = CarmGeometry::centred(40, 8, 2.0, 1000.0);
    let ext = vol.extent_mm();
    let centre = vol
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0))
        .coords
        .coords;
    // Rays along the volume's j axis, its i axis across the image.
    let r_vox = vol.frame_from_voxel.rotation();
    let r = (r_vox * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), -std::f64::consts::FRAC_PI_2)).inverse();
    let pose = Pose::from_parts(Vector3::new(0.0, 0.0, 500.0) - r * centre, r);
    let lit = check(&g, &[(&vol, pose)], 0.3, "long rows");
    assert!(lit > 0);
    // Rows too long for a square layout of reasonable size, mostly empty (skipping in the
    // volume's own layout).
    let vol = volume([3000, 3, 4], [0.05, 1.0, 1.0], |i, j, k| {
        if (1000..1040).contains(&i) || (2500..2510).contains(&i) {
            0.01 + hash(i, j, k)
        } else {
            0.0
        }
    });
    assert!(PreparedVolume::new(&vol).skips_empty_space());
    let centre = vol
        .frame_from_voxel
        .transform_point(&Point::new(51.0, 1.0, 1.5))
        .coords
        .coords;
    let pose = Pose::from_parts(Vector3::new(0.0, 0.0, 500.0) - r * centre, r);
    let lit = check(&g, &[(&vol, pose)], 0.3, "long sparse rows");
    assert!(lit > 0);
}

#[test]
fn nan_voxels_poison_the_same_pixels() {
    let g = geometry();
    let vol = volume([50, 44, 16], [0.9, 0.8, 2.0], |i, j, k| {
        if (i, j, k) == (12, 30, 8) {
            f32::NAN
        } else {
            sparse(i, j, k)
        }
    });
    let nan = bits(&reference(&g, &[(&vol, pose_for(&vol, 450.0, 0.0, 0.0, 0.3))], 0.5))
        .iter()
        .filter(|&&b| b == u32::MAX)
        .count();
    assert!(nan > 0);
    check(&g, &[(&vol, pose_for(&vol, 450.0, 0.0, 0.0, 0.3))], 0.5, "NaN voxel");
}

fn example_ct_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FORAMEN_CT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/diffdrr/example-ct"));
    dir.join("cxr.nii.gz").is_file().then_some(dir)
}

/// AP view: CT x → columns, CT z → up, rays along +y, `centre` (CT) 600 mm from the source.
fn ap(centre: Vector3<f64>, yaw: f64) -> Pose<Carm, Ct> {
    let m = Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0));
    let r = UnitQuaternion::from_rotation_matrix(&m) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    Pose::from_parts(Vector3::new(0.0, 0.0, 600.0) - r * centre, r)
}

fn centre_ct(v: &Volume) -> Vector3<f64> {
    let ext = v.extent_mm();
    v.frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0))
        .coords
        .coords
}

#[test]
fn the_example_ct_and_a_vertebra_match_the_plain_march() {
    let Some(dir) = example_ct_dir() else {
        println!("NOTICE: example CT not found (run scripts/fetch-ct.sh or set FORAMEN_CT_DIR); skipping");
        return;
    };
    let ct = read_nifti(dir.join("cxr.nii.gz")).unwrap();
    let table = LabelTable::read_csv(dir.join("structures.csv")).unwrap();
    let mask = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .unwrap()
        .with_table(table);
    let mu = HuToMu::default().apply(&ct);
    let l1 = extract_objects(&mu, &mask, &["vertebrae_L1"], 5.0)
        .unwrap()
        .remove(0)
        .volume;
    assert!(PreparedVolume::new(&l1).skips_empty_space());
    assert!(!PreparedVolume::new(&mu).skips_empty_space());
    // The vertebra at ds 0.125 (192²) from two views; the whole CT at 96².
    let g = CarmGeometry::cios_fusion().downsampled(0.125);
    for yaw in [0.0, 0.35] {
        let lit = check(&g, &[(&l1, ap(centre_ct(&l1), yaw))], 1.0, "L1");
        assert!(lit > 1000, "{lit}");
    }
    let small = CarmGeometry::cios_fusion().downsampled(0.0625);
    let lit = check(&small, &[(&mu, ap(centre_ct(&mu), 0.0))], 1.0, "example CT");
    assert!(lit > 5000, "{lit}");
}
