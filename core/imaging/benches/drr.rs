//! DRR rendering time.
//!
//! * `drr/full_volume_384`: a synthetic CT the size of the example (512 × 512 × 133 voxels at
//!   0.703 × 0.703 × 2.5 mm, a smooth fixed pattern of attenuation-like values), centred 600 mm
//!   from the source in an AP view (rays along the volume's j axis, about 360 mm of it),
//!   rendered at 384 × 384 (`CarmGeometry::cios_fusion().downsampled(0.25)`), step 1 mm.
//! * `drr/vertebra_384`: a 114 × 85 × 16 crop (about 80 × 60 × 40 mm) at the same place and
//!   resolution.
//! * `drr/batch_8x2_vertebra_384`: 8 poses × 2 views of the crop in one `render_batch` call.
//!
//! Targets (2-core development machine): full volume ≤ 60 ms, one vertebra ≤ 1 ms.
//!
//! Run: `cargo bench -p foramen-imaging --bench drr -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use foramen_geometry::{Carm, Ct, Pose};
use foramen_imaging::CarmGeometry;
use foramen_imaging::Volume;
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, render, render_batch};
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

/// AP view: CT x → image columns, CT z (superior) → up the image, rays along CT +y; the
/// volume's centre 600 mm from the source, turned by `yaw` (rad) about the CT z axis.
fn ap_pose(volume: &Volume, yaw: f64) -> Pose<Carm, Ct> {
    let ext = volume.extent_mm();
    let centre = Vector3::new(ext[0] / 2.0, ext[1] / 2.0, ext[2] / 2.0);
    let ap = Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0));
    let r = UnitQuaternion::from_rotation_matrix(&ap) * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    let t = Vector3::new(0.0, 0.0, 600.0) - r * centre;
    Pose::from_parts(t, r)
}

fn bench(c: &mut Criterion) {
    let g = CarmGeometry::cios_fusion().downsampled(0.25);
    let settings = DrrSettings::default();
    let spacing = [0.703, 0.703, 2.5];
    let full = synthetic([512, 512, 133], spacing);
    let vert = synthetic([114, 85, 16], spacing);

    let mut group = c.benchmark_group("drr");
    group.sample_size(20);
    let objects = [DrrObject::new(&full, ap_pose(&full, 0.0))];
    group.bench_function("full_volume_384", |b| {
        b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
    });
    let objects = [DrrObject::new(&vert, ap_pose(&vert, 0.0))];
    group.bench_function("vertebra_384", |b| {
        b.iter(|| black_box(render(&g, black_box(&objects), &settings)))
    });

    let per: Vec<[DrrObject<'_>; 1]> = (0..16)
        .map(|i| [DrrObject::new(&vert, ap_pose(&vert, 0.01 * i as f64))])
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
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
