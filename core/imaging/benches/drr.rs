//! DRR rendering time.
//!
//! Every case renders [`PreparedVolume`]s (prepared once, outside the timing) unless its name
//! ends in `_plain` (the `Volume` as it is). Synthetic cases (always run):
//!
//! * `drr/full_volume_384`: a synthetic CT the size of the example (512 × 512 × 133 voxels at
//!   0.703 × 0.703 × 2.5 mm, a smooth fixed pattern of attenuation-like values), centred 600 mm
//!   from the source in an AP view (rays along the volume's j axis, about 360 mm of it),
//!   rendered at 384 × 384 (`CarmGeometry::cios_fusion().downsampled(0.25)`), step 1 mm.
//! * `drr/vertebra_384`: a 114 × 85 × 16 crop (about 80 × 60 × 40 mm) at the same place and
//!   resolution.
//! * `drr/batch_8x2_vertebra_384`: 8 poses × 2 views of the crop in one `render_batch` call.
//! * `drr/device_oblique_384`: the default injector model (`DeviceDesign::default()`, default
//!   raster), 600 mm from the source, turned 50° about x and 35° about y, 384².
//!
//! The real example CT (DiffDRR's, `FORAMEN_CT_DIR` or `.cache/diffdrr/example-ct` at the
//! workspace root; skipped with a notice when absent), HU → μ by `HuToMu::default()`:
//!
//! * `drr/ct_full_384`: the whole CT in an AP view, its centre 600 mm from the source, 384².
//! * `drr/ct_vertebra_384`: the label-masked L1 crop (`extract_objects`, 5 mm margin, about
//!   89% zeros) in an AP view centred on it, 384².
//! * `drr/ct_full_384_plain`, `drr/ct_vertebra_384_plain`: the same from the plain volumes.
//! * `drr/ct_prepare_full`, `drr/ct_prepare_vertebra`: `PreparedVolume::new` of the CT and of
//!   the L1 crop.
//! * `drr/ct_batch_20x2x3_359` and `drr/ct_batch_20x2x3_180`: one `render_batch` of
//!   λ = 20 poses × 2 views (AP and a 20° orbit, centred on L1) of T12, L1 and L2 (each
//!   request sums the three crops, each with its own perturbed pose: up to 2°, 2 mm), at
//!   xreg's level sizes: the CIOS detector cropped to 1436² and downsampled by 0.25 (359²)
//!   and 0.125 (180²).
//!
//! Targets (2-core development machine): full volume ≤ 60 ms, one vertebra ≤ 1 ms.
//!
//! Run: `FORAMEN_CT_DIR=… cargo bench -p foramen-imaging --bench drr -- --warm-up-time 1
//! --measurement-time 3`.

use std::hint::black_box;
use std::path::{Path, PathBuf};

use criterion::{Criterion, criterion_group, criterion_main};
use foramen_geometry::{Carm, Ct, Device, Point, Pose};
use foramen_imaging::CarmGeometry;
use foramen_imaging::Volume;
use foramen_imaging::device::{DeviceDesign, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, PreparedVolume, render, render_batch};
use foramen_imaging::labels::{HuToMu, LabelTable, LabelVolume, ObjectVolume, extract_objects};
use foramen_imaging::nifti::read_nifti;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// A volume of the given size and spacing at the CT origin, filled with a smooth pattern.
fn synthetic(dims: [usize; 3], spacing: [f64; 3]) -> Volume {
    let [nx, ny, nz] = dims;
    let mut data = Vec::with_capacity(nx * ny * nz);
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let (x, y, z) = (i as f32 * 0.05, j as f32 * 0.07, k as f32 * 0.3);
                data.push(0.02 * (1.0 + (x.sin() * y.cos() + (z + x).sin()) * 0.25));
            }
        }
    }
    Volume::new(dims, spacing, Pose::identity_between(), data).expect("consistent volume")
}

/// The centre of a volume's voxel-centre box, in CT (mm).
fn centre_ct(volume: &Volume) -> Vector3<f64> {
    let ext = volume.extent_mm();
    volume
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0))
        .coords
        .coords
}

/// AP view: CT x → image columns, CT z (superior) → up the image, rays along CT +y; `centre`
/// (CT, mm) 600 mm from the source, the view turned by `yaw` (rad) about the CT z axis.
fn ap_pose_at(centre: Vector3<f64>, yaw: f64) -> Pose<Carm, Ct> {
    let ap = Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0));
    let r = UnitQuaternion::from_rotation_matrix(&ap) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let t = Vector3::new(0.0, 0.0, 600.0) - r * centre;
    Pose::from_parts(t, r)
}

/// [`ap_pose_at`] the volume's own centre.
fn ap_pose(volume: &Volume, yaw: f64) -> Pose<Carm, Ct> {
    ap_pose_at(centre_ct(volume), yaw)
}

/// The example CT's directory, when it is there.
fn example_ct_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FORAMEN_CT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/diffdrr/example-ct"));
    dir.join("cxr.nii.gz").is_file().then_some(dir)
}

/// The example CT in μ and its T12, L1, L2 crops.
fn example_ct() -> Option<(Volume, Vec<ObjectVolume>)> {
    let Some(dir) = example_ct_dir() else {
        println!("NOTICE: example CT not found (set FORAMEN_CT_DIR); skipping the ct_* cases");
        return None;
    };
    let ct = read_nifti(dir.join("cxr.nii.gz")).expect("example CT");
    let table = LabelTable::read_csv(dir.join("structures.csv")).expect("structures.csv");
    let mask = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .expect("mask")
        .with_table(table);
    let mu = HuToMu::default().apply(&ct);
    let objects =
        extract_objects(&mu, &mask, &["vertebrae_T12", "vertebrae_L1", "vertebrae_L2"], 5.0).expect("vertebrae");
    Some((mu, objects))
}

/// A small deterministic perturbation of `pose` about `pivot` (CT, mm): rotation up to 2°,
/// translation up to 2 mm per axis, from the integers `(i, o)`.
fn perturbed(pose: Pose<Carm, Ct>, pivot: Vector3<f64>, i: usize, o: usize) -> Pose<Carm, Ct> {
    let h = |a: usize| ((((i * 7 + o * 13 + a * 29) * 2_654_435_761) % 1000) as f64 / 500.0) - 1.0;
    let axis = nalgebra::Unit::new_normalize(Vector3::new(h(0) + 0.01, h(1), h(2)));
    let r = UnitQuaternion::from_axis_angle(&axis, 2f64.to_radians() * h(3));
    let shift = Vector3::new(h(4), h(5), h(6)) * 2.0;
    // p ↦ R (p − pivot) + pivot + shift in CT, then the view.
    let ct_move: Pose<Ct, Ct> = Pose::from_parts(pivot + shift - r * pivot, r);
    pose * ct_move
}

fn bench(c: &mut Criterion) {
    let g = CarmGeometry::cios_fusion().downsampled(0.25);
    let settings = DrrSettings::default();
    let spacing = [0.703, 0.703, 2.5];
    let full = synthetic([512, 512, 133], spacing);
    let vert = synthetic([114, 85, 16], spacing);

    let mut group = c.benchmark_group("drr");
    group.sample_size(20);
    let full_p = PreparedVolume::new(&full);
    let vert_p = PreparedVolume::new(&vert);
    let objects = [DrrObject::prepared(&full_p, ap_pose(&full, 0.0))];
    group.bench_function("full_volume_384", |b| {
        b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
    });
    let objects = [DrrObject::prepared(&vert_p, ap_pose(&vert, 0.0))];
    group.bench_function("vertebra_384", |b| {
        b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
    });

    let per: Vec<[DrrObject<'_>; 1]> = (0..16)
        .map(|i| [DrrObject::prepared(&vert_p, ap_pose(&vert, 0.01 * i as f64))])
        .collect();
    let requests: Vec<DrrRequest<'_>> = per
        .iter()
        .map(|o| DrrRequest {
            geometry: &g,
            objects: o,
        })
        .collect();
    group.bench_function("batch_8x2_vertebra_384", |b| {
        b.iter(|| black_box(render_batch(black_box(&requests), &settings)))
    });
    drop((full, full_p));

    // The injector model (the study's device, default raster), turned 50° and 35° off the
    // view axis so that its rays cross it obliquely.
    let device = DeviceDesign::default()
        .build(&RasterSettings::default())
        .expect("default device");
    let device_p = PreparedVolume::new(&device.volume);
    let ext = device.volume.extent_mm();
    let centre = device
        .volume
        .frame_from_voxel
        .transform_point(&Point::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0))
        .coords
        .coords;
    let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 50f64.to_radians())
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 35f64.to_radians());
    let device_pose: Pose<Carm, Device> = Pose::from_parts(Vector3::new(0.0, 0.0, 600.0) - r * centre, r);
    let objects = [DrrObject::prepared(&device_p, device_pose)];
    group.bench_function("device_oblique_384", |b| {
        b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
    });

    if let Some((mu, crops)) = example_ct() {
        let mu_p = PreparedVolume::new(&mu);
        let objects = [DrrObject::prepared(&mu_p, ap_pose(&mu, 0.0))];
        group.bench_function("ct_full_384", |b| {
            b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
        });
        let objects = [DrrObject::new(&mu, ap_pose(&mu, 0.0))];
        group.bench_function("ct_full_384_plain", |b| {
            b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
        });
        group.bench_function("ct_prepare_full", |b| {
            b.iter(|| black_box(PreparedVolume::new(black_box(&mu))))
        });
        drop(mu_p);
        let l1 = &crops[1].volume;
        let prepared: Vec<PreparedVolume> = crops.iter().map(|c| PreparedVolume::new(&c.volume)).collect();
        let objects = [DrrObject::prepared(&prepared[1], ap_pose(l1, 0.0))];
        group.bench_function("ct_vertebra_384", |b| {
            b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
        });
        let objects = [DrrObject::new(l1, ap_pose(l1, 0.0))];
        group.bench_function("ct_vertebra_384_plain", |b| {
            b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
        });
        group.bench_function("ct_prepare_vertebra", |b| {
            b.iter(|| black_box(PreparedVolume::new(black_box(l1))))
        });

        // λ = 20 poses × 2 views × 3 vertebrae, centred on L1.
        let pivot = centre_ct(l1);
        let views = [ap_pose_at(pivot, 0.0), ap_pose_at(pivot, 20f64.to_radians())];
        let per: Vec<Vec<DrrObject<'_>>> = (0..20)
            .flat_map(|i| {
                let prepared = &prepared;
                views.iter().map(move |&view| {
                    prepared
                        .iter()
                        .enumerate()
                        .map(|(o, crop)| DrrObject::prepared(crop, perturbed(view, pivot, i, o)))
                        .collect()
                })
            })
            .collect();
        let detector = CarmGeometry::centred(1436, 1436, 0.194, 1020.0);
        for (name, ds) in [("ct_batch_20x2x3_359", 0.25), ("ct_batch_20x2x3_180", 0.125)] {
            let level = detector.downsampled(ds);
            let requests: Vec<DrrRequest<'_>> = per
                .iter()
                .map(|o| DrrRequest {
                    geometry: &level,
                    objects: o,
                })
                .collect();
            group.bench_function(name, |b| {
                b.iter(|| black_box(render_batch(black_box(&requests), &settings)))
            });
        }
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
