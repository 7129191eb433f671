//! CPU time per DRR of the example CT on one thread, and a checksum of the images' bits: the
//! calling thread's user + system time from `/proc/thread-self/stat` (Linux; 10 ms ticks, so
//! many renders are timed together). A companion to `benches/drr.rs` for a shared, loaded
//! machine, where criterion's wall-clock times include time spent waiting for a core; the
//! checksums (FNV-1a over every pixel's bits, over several poses) show that a change of the
//! renderer left its output bit-identical.
//!
//! `FORAMEN_CT_DIR=… cargo run --release -p foramen-imaging --example drr_cpu [full|vertebra]`

use std::hint::black_box;
use std::path::{Path, PathBuf};

use foramen_geometry::{Carm, Ct, Point, Pose};
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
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
            let t0 = thread_cpu_s();
            for _ in 0..n {
                black_box(render(&g, black_box(&objects), &s));
            }
            let cpu = match (t0, thread_cpu_s()) {
                (Some(a), Some(b)) => format!("{:.3} ms cpu/render (AP, {n} renders)", (b - a) / f64::from(n) * 1e3),
                _ => "unavailable (no /proc/thread-self/stat)".to_owned(),
            };
            println!(
                "{name}: {cpu}; checksum prepared {:016x} plain {:016x}",
                checksum(&images),
                checksum(&plain)
            );
        }
    });
}
