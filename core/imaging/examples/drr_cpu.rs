//! CPU time per DRR of the example CT on one thread, and a checksum of the images' bits: the
//! calling thread's user + system time from `/proc/thread-self/stat` (Linux; 10 ms ticks, so
//! many renders are timed together). A companion to `benches/drr.rs` for a shared, loaded
//! machine, where criterion's wall-clock times include time spent waiting for a core; the
//! checksums (FNV-1a over every pixel's bits, over several poses) show that a change of the
//! renderer left its output bit-identical.
//!
//! `FORAMEN_CT_DIR=… cargo run --release -p foramen-imaging --example drr_cpu [CASE]` (cases
//! `ct_full_384`, `ct_vertebra_384`, `ct_batch_20x2x3_359`, `device_oblique_384`; an argument
//! runs those whose name contains it)

use std::hint::black_box;
use std::path::{Path, PathBuf};

use foramen_geometry::{Carm, Ct, Device, Point, Pose};
use foramen_imaging::device::{DeviceDesign, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, PreparedVolume, render, render_batch};
use foramen_imaging::labels::{HuToMu, LabelTable, LabelVolume, extract_objects};
use foramen_imaging::nifti::read_nifti;
use foramen_imaging::{CarmGeometry, Image, Volume};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

/// This thread's CPU seconds (user + system), if `/proc` provides them.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let f: Vec<&str> = s.rsplit(')').next()?.split_whitespace().collect();
    Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
}

/// The example CT's directory, when it is there.
fn example_ct_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FORAMEN_CT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/diffdrr/example-ct"));
    dir.join("cxr.nii.gz").is_file().then_some(dir)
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

/// AP view of `centre` 600 mm from the source, turned by `yaw` about CT z and `tilt` about x.
fn ap(centre: Vector3<f64>, yaw: f64, tilt: f64) -> Pose<Carm, Ct> {
    let m = Rotation3::from_matrix_unchecked(Matrix3::new(1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0));
    let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt)
        * UnitQuaternion::from_rotation_matrix(&m)
        * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
    Pose::from_parts(Vector3::new(0.0, 0.0, 600.0) - r * centre, r)
}

/// A small deterministic perturbation of `pose` about `pivot` (CT, mm): rotation up to 2°,
/// translation up to 2 mm per axis, from the integers `(i, o)` (as in `benches/drr.rs`).
fn perturbed(pose: Pose<Carm, Ct>, pivot: Vector3<f64>, i: usize, o: usize) -> Pose<Carm, Ct> {
    let h = |a: usize| ((((i * 7 + o * 13 + a * 29) * 2_654_435_761) % 1000) as f64 / 500.0) - 1.0;
    let axis = nalgebra::Unit::new_normalize(Vector3::new(h(0) + 0.01, h(1), h(2)));
    let r = UnitQuaternion::from_axis_angle(&axis, 2f64.to_radians() * h(3));
    let shift = Vector3::new(h(4), h(5), h(6)) * 2.0;
    let ct_move: Pose<Ct, Ct> = Pose::from_parts(pivot + shift - r * pivot, r);
    pose * ct_move
}

/// Times `n` calls of `f` on this thread: "X ms cpu/call".
fn cpu_per_call(n: u32, f: &dyn Fn()) -> String {
    let t0 = thread_cpu_s();
    for _ in 0..n {
        f();
    }
    match (t0, thread_cpu_s()) {
        (Some(a), Some(b)) => format!("{:.3} ms cpu/call ({n} calls)", (b - a) / f64::from(n) * 1e3),
        _ => "unavailable (no /proc/thread-self/stat)".to_owned(),
    }
}

/// FNV-1a over the pixels' bits.
fn checksum(images: &[Image]) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for p in images.iter().flat_map(|i| &i.pixels) {
        for b in p.to_bits().to_le_bytes() {
            h = (h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
        }
    }
    h
}

fn main() {
    let Some(dir) = example_ct_dir() else {
        println!("example CT not found (run scripts/fetch-ct.sh or set FORAMEN_CT_DIR)");
        return;
    };
    let ct = read_nifti(dir.join("cxr.nii.gz")).expect("example CT");
    let table = LabelTable::read_csv(dir.join("structures.csv")).expect("structures.csv");
    let mask = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .expect("mask")
        .with_table(table);
    let mu = HuToMu::default().apply(&ct);
    let l1 = extract_objects(&mu, &mask, &["vertebrae_L1"], 5.0)
        .expect("L1")
        .remove(0)
        .volume;
    let (mu_p, l1_p) = (PreparedVolume::new(&mu), PreparedVolume::new(&l1));
    let g = CarmGeometry::cios_fusion().downsampled(0.25);
    let s = DrrSettings::default();
    let poses = [(0.0, 0.0), (0.35, 0.0), (-0.2, 0.15), (1.2, -0.3)];
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .use_current_thread()
        .build()
        .expect("pool");
    // An argument picks the cases whose name contains it (e.g. `vertebra`).
    let only = std::env::args().nth(1).unwrap_or_default();
    pool.install(|| {
        for (name, vol, prepared, n) in [("ct_full_384", &mu, &mu_p, 6), ("ct_vertebra_384", &l1, &l1_p, 200)] {
            if !name.contains(&only) {
                continue;
            }
            let centre = centre_ct(vol);
            let images: Vec<Image> = poses
                .iter()
                .map(|&(yaw, tilt)| render(&g, &[DrrObject::prepared(prepared, ap(centre, yaw, tilt))], &s))
                .collect();
            let plain: Vec<Image> = poses
                .iter()
                .map(|&(yaw, tilt)| render(&g, &[DrrObject::new(vol, ap(centre, yaw, tilt))], &s))
                .collect();
            let objects = [DrrObject::prepared(prepared, ap(centre, 0.0, 0.0))];
            let cpu = cpu_per_call(n, &|| {
                black_box(render(&g, black_box(&objects), &s));
            });
            println!(
                "{name}: {cpu}; checksum prepared {:016x} plain {:016x}",
                checksum(&images),
                checksum(&plain)
            );
        }
        if "ct_batch_20x2x3_359".contains(&only) {
            // λ = 20 poses × 2 views × T12, L1, L2 at 359² (the bench's case).
            let crops = extract_objects(&mu, &mask, &["vertebrae_T12", "vertebrae_L1", "vertebrae_L2"], 5.0)
                .expect("vertebrae");
            let prepared: Vec<PreparedVolume> = crops.iter().map(|c| PreparedVolume::new(&c.volume)).collect();
            let pivot = centre_ct(&crops[1].volume);
            let views = [ap(pivot, 0.0, 0.0), ap(pivot, 20f64.to_radians(), 0.0)];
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
            let level = CarmGeometry::centred(1436, 1436, 0.194, 1020.0).downsampled(0.25);
            let requests: Vec<DrrRequest<'_>> = per
                .iter()
                .map(|o| DrrRequest {
                    geometry: &level,
                    objects: o,
                })
                .collect();
            let sum = checksum(&render_batch(&requests, &s));
            let cpu = cpu_per_call(5, &|| {
                black_box(render_batch(black_box(&requests), &s));
            });
            println!("ct_batch_20x2x3_359: {cpu}; checksum {sum:016x}");
        }
        if "device_oblique_384".contains(&only) {
            // The injector model turned 50° and 35° off the view axis (the bench's case).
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
            let images: Vec<Image> = [(50.0f64, 35.0f64), (0.0, 0.0), (80.0, 10.0)]
                .iter()
                .map(|&(ax, ay)| {
                    let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), ax.to_radians())
                        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), ay.to_radians());
                    let pose: Pose<Carm, Device> = Pose::from_parts(Vector3::new(0.0, 0.0, 600.0) - r * centre, r);
                    render(&g, &[DrrObject::prepared(&device_p, pose)], &s)
                })
                .collect();
            let r = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 50f64.to_radians())
                * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 35f64.to_radians());
            let pose: Pose<Carm, Device> = Pose::from_parts(Vector3::new(0.0, 0.0, 600.0) - r * centre, r);
            let objects = [DrrObject::prepared(&device_p, pose)];
            let cpu = cpu_per_call(100, &|| {
                black_box(render(&g, black_box(&objects), &s));
            });
            println!("device_oblique_384: {cpu}; checksum {:016x}", checksum(&images));
        }
    });
}
