//! `foramen drr` end to end: a synthetic CT written as NIfTI (and as a DICOM series) is
//! rendered by the binary; the image equals the library's DRR for the same geometry bit for
//! bit (explicit pose, default pose, labelled structures, photon noise), the source + corners
//! form gives the image of the equivalent intrinsics + pose, every output format reads back
//! with `read_xray`, and bad arguments fail with a clear message and no panic.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::sync::atomic::{AtomicUsize, Ordering};

use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
use foramen_geometry::{Carm, Ct, Point, Pose, RawPose, Voxel};
use foramen_imaging::dicom_ct::write_dicom_series;
use foramen_imaging::drr::{DrrObject, DrrSettings, render};
use foramen_imaging::labels::{HuToMu, LabelTable, LabelVolume, extract_objects};
use foramen_imaging::nifti::{read_nifti, write_nifti};
use foramen_imaging::volume::Volume;
use foramen_imaging::xray::{XrayOutput, XraySettings, expose};
use foramen_imaging::xray_io::{PixelMeaning, read_xray};
use foramen_imaging::{CarmGeometry, Image};

const BIN: &str = env!("CARGO_BIN_EXE_foramen");

fn tmp_dir(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("drr_cli").join(format!(
        "{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// A 24 × 20 × 16 CT (integer HU: a water cylinder with a bone block and an air hole), placed
/// obliquely, written as NIfTI; with its labelmap (1 = bone block, 2 = the rest of the
/// cylinder) and names table.
fn synthetic_ct(dir: &Path) -> PathBuf {
    let (nx, ny, nz) = (24, 20, 16);
    let mut hu = Vec::with_capacity(nx * ny * nz);
    let mut lab = Vec::with_capacity(nx * ny * nz);
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let (x, y) = (i as f64 - 11.5, j as f64 - 9.5);
                let inside = x * x + y * y < 81.0;
                let bone = (8..14).contains(&i) && (6..12).contains(&j) && (3..12).contains(&k);
                let hole = (15..18).contains(&i) && (9..12).contains(&j);
                let v = if !inside || hole {
                    -1000.0
                } else if bone {
                    1200.0 + (i * 7 + k * 3) as f32
                } else {
                    (j as f32) * 5.0 - 20.0
                };
                hu.push(v);
                lab.push(if !inside || hole {
                    0.0
                } else if bone {
                    1.0
                } else {
                    2.0
                });
            }
        }
    }
    let q = UnitQuaternion::from_euler_angles(0.05, -0.1, 0.2);
    let pose: Pose<Ct, Voxel> = Pose::from_parts(Vector3::new(-8.25, -6.5, -12.0), q);
    let spacing = [0.75, 0.8, 1.5];
    let ct = Volume::new([nx, ny, nz], spacing, pose, hu).unwrap();
    let labels = Volume::new([nx, ny, nz], spacing, pose, lab).unwrap();
    let path = dir.join("ct.nii.gz");
    write_nifti(&path, &ct).unwrap();
    write_nifti(dir.join("mask.nii.gz"), &labels).unwrap();
    std::fs::write(dir.join("structures.csv"), "id,structure\n1,bone_block\n2,cylinder\n").unwrap();
    path
}

fn run(args: &[&str]) -> Output {
    Command::new(BIN).arg("drr").args(args).output().expect("run foramen")
}

fn ok(args: &[&str]) -> String {
    let o = run(args);
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    assert!(
        o.status.success(),
        "foramen drr {args:?} failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    stdout
}

fn geometry() -> CarmGeometry {
    CarmGeometry {
        width: 48,
        height: 40,
        pixel_mm: 1.5,
        sdd_mm: 1000.0,
        cu: 23.0,
        cv: 20.25,
    }
}

/// `T_{Carm←CT}`: a slightly oblique AP-like pose with the CT about 600 mm from the source.
fn pose_numbers() -> [f64; 7] {
    let ap = foramen_study::trial::ap_rotation();
    let q = UnitQuaternion::from_euler_angles(0.1, 0.05, -0.15) * ap;
    [2.5, -1.0, 600.0, q.w, q.i, q.j, q.k]
}

fn pose_of(a: &[f64; 7]) -> Pose<Carm, Ct> {
    RawPose::new([a[0], a[1], a[2]], [a[3], a[4], a[5], a[6]])
        .validate()
        .unwrap()
}

fn list(v: &[f64]) -> String {
    v.iter().map(|x| format!("{x:?}")).collect::<Vec<_>>().join(",")
}

fn library_drr(ct_path: &Path, g: &CarmGeometry, pose: Pose<Carm, Ct>, step: f64) -> Image {
    let mu = HuToMu::default().apply(&read_nifti(ct_path).unwrap());
    render(g, &[DrrObject::new(&mu, pose)], &DrrSettings { step_mm: step })
}

fn intrinsic_args(g: &CarmGeometry) -> Vec<String> {
    vec![
        format!("--size={},{}", g.width, g.height),
        format!("--pixel-mm={}", g.pixel_mm),
        format!("--sdd-mm={}", g.sdd_mm),
        format!("--principal-point={},{}", g.cu, g.cv),
    ]
}

fn args_ref(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

#[test]
fn the_cli_renders_the_library_drr_bit_for_bit() {
    let dir = tmp_dir("exact");
    let ct = synthetic_ct(&dir);
    let g = geometry();
    let p = pose_numbers();
    let out = dir.join("drr.npy");
    let mut a = vec![format!("--ct={}", ct.display())];
    a.extend(intrinsic_args(&g));
    a.extend([
        format!("--pose={}", list(&p)),
        "--step-mm=0.7".into(),
        format!("--out={}", out.display()),
    ]);
    let stdout = ok(&args_ref(&a));
    assert!(stdout.contains("render") && stdout.contains(" s"), "{stdout}");
    let x = read_xray(&out).unwrap();
    assert_eq!(x.geometry, g);
    assert_eq!(x.metadata.values, PixelMeaning::LineIntegral);
    let lib = library_drr(&ct, &g, pose_of(&p), 0.7);
    assert!(lib.pixels.iter().any(|v| *v > 0.1), "the CT must be in view");
    assert!(x.image == lib, "CLI and library DRRs differ");

    // The same CT as a DICOM series folder gives the same image.
    let dcm_dir = dir.join("series");
    write_dicom_series(&dcm_dir, &read_nifti(&ct).unwrap()).unwrap();
    let out2 = dir.join("from_dicom.npy");
    a[0] = format!("--ct={}", dcm_dir.display());
    *a.last_mut().unwrap() = format!("--out={}", out2.display());
    ok(&args_ref(&a));
    let y = read_xray(&out2).unwrap();
    let max_diff = y
        .image
        .pixels
        .iter()
        .zip(&lib.pixels)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    // The DICOM geometry is the NIfTI's to ~1e-10 mm (DS text), so the images agree to
    // rounding (a sample more or less on a ray would be μ·step ≈ 0.02).
    assert!(max_diff < 1e-3, "{max_diff}");

    // The default pose: the CT's box centre at the isocentre (700 mm), AP.
    let out3 = dir.join("default.npy");
    let mut b = vec![format!("--ct={}", ct.display())];
    b.extend(intrinsic_args(&g));
    b.push(format!("--out={}", out3.display()));
    ok(&args_ref(&b));
    let v = read_nifti(&ct).unwrap();
    let e = v.extent_mm();
    let centre = v
        .frame_from_voxel
        .transform_point(&Point::new(e[0] / 2.0, e[1] / 2.0, e[2] / 2.0));
    let r = foramen_study::trial::ap_rotation();
    let default: Pose<Carm, Ct> = Pose::from_parts(Vector3::new(0.0, 0.0, 700.0) - r * centre.coords.coords, r);
    assert!(read_xray(&out3).unwrap().image == library_drr(&ct, &g, default, 1.0));
}

#[test]
fn source_and_corners_match_the_equivalent_pinhole() {
    let dir = tmp_dir("corners");
    let ct = synthetic_ct(&dir);
    let g = geometry();
    let p = pose_numbers();
    let pose = pose_of(&p);
    let inv = pose.inverse();
    let corner = |u: f64, v: f64| inv.transform_point(&g.detector_point(u, v)).coords.coords;
    let (o, u, v) = (
        corner(-0.5, -0.5),
        corner(g.width as f64 - 0.5, -0.5),
        corner(-0.5, g.height as f64 - 0.5),
    );
    let s = inv.translation();
    let by_corners = dir.join("corners.npy");
    ok(&[
        &format!("--ct={}", ct.display()),
        &format!("--size={},{}", g.width, g.height),
        &format!("--source={}", list(&[s.x, s.y, s.z])),
        &format!(
            "--detector-corners={}",
            list(&[o.x, o.y, o.z, u.x, u.y, u.z, v.x, v.y, v.z])
        ),
        &format!("--out={}", by_corners.display()),
    ]);
    let a = read_xray(&by_corners).unwrap();
    for (x, y) in [
        (a.geometry.pixel_mm, g.pixel_mm),
        (a.geometry.sdd_mm, g.sdd_mm),
        (a.geometry.cu, g.cu),
        (a.geometry.cv, g.cv),
    ] {
        assert!((x - y).abs() < 1e-9, "{:?}", a.geometry);
    }
    // The intrinsics (as K) and the pose as a 4x4 matrix, from a JSON geometry file.
    let r = pose.rotation().to_rotation_matrix().into_inner();
    let t = pose.translation();
    let f = g.sdd_mm / g.pixel_mm;
    let json = serde_json::json!({
        "size": [g.width, g.height],
        "sdd_mm": g.sdd_mm,
        "intrinsics": [[f, 0.0, g.cu], [0.0, f, g.cv], [0.0, 0.0, 1.0]],
        "pose": [r[(0, 0)], r[(0, 1)], r[(0, 2)], t.x, r[(1, 0)], r[(1, 1)], r[(1, 2)], t.y,
                 r[(2, 0)], r[(2, 1)], r[(2, 2)], t.z, 0.0, 0.0, 0.0, 1.0],
    });
    let gfile = dir.join("geometry.json");
    std::fs::write(&gfile, json.to_string()).unwrap();
    let by_k = dir.join("k.npy");
    ok(&[
        &format!("--ct={}", ct.display()),
        &format!("--geometry={}", gfile.display()),
        &format!("--out={}", by_k.display()),
    ]);
    let b = read_xray(&by_k).unwrap();
    let lib = library_drr(&ct, &g, pose, 1.0);
    let scale = lib.pixels.iter().copied().fold(0.0f32, f32::max);
    assert!(scale > 0.1);
    for (name, img) in [("corners", &a.image), ("K + 4x4", &b.image)] {
        let d = img
            .pixels
            .iter()
            .zip(&lib.pixels)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        // The geometry agrees to ~1e-12 mm, so the images agree to f32 rounding unless a ray's
        // sample count flips (one sample, μ·step ≤ 0.06 here).
        assert!(d <= 1e-4 * scale, "{name}: max difference {d} of {scale}");
    }
}

#[test]
fn every_format_reads_back_and_noise_is_seeded() {
    let dir = tmp_dir("formats");
    let ct = synthetic_ct(&dir);
    let g = CarmGeometry::centred(40, 32, 1.5, 1000.0);
    let p = pose_numbers();
    let lib = library_drr(&ct, &g, pose_of(&p), 1.0);
    let base = |out: &Path, extra: &[&str]| {
        let mut a = vec![
            format!("--ct={}", ct.display()),
            format!("--size={},{}", g.width, g.height),
            format!("--pixel-mm={}", g.pixel_mm),
            format!("--sdd-mm={}", g.sdd_mm),
            format!("--pose={}", list(&p)),
            format!("--out={}", out.display()),
        ];
        a.extend(extra.iter().map(|s| (*s).to_string()));
        ok(&args_ref(&a))
    };
    let max = lib.pixels.iter().copied().fold(0.0f32, f32::max);
    for name in ["drr.png", "drr.dcm"] {
        let out = dir.join(name);
        base(&out, &[]);
        let x = read_xray(&out).unwrap();
        assert_eq!(x.geometry, g, "{name}");
        assert_eq!(x.metadata.values, PixelMeaning::LineIntegral, "{name}");
        // 16-bit quantisation over [min, max]: at most half a step (plus f32 rounding).
        let step = f64::from(max) / 65535.0;
        for (a, b) in x.image.pixels.iter().zip(&lib.pixels) {
            assert!(f64::from((a - b).abs()) <= 0.5 * step + 1e-5, "{name}: {a} vs {b}");
        }
    }
    // Photon noise: the library's exposure of the same DRR, seeded.
    let n1 = dir.join("n1.npy");
    let stdout = base(&n1, &["--photons=500", "--seed=42"]);
    assert!(stdout.contains("seed 42"), "{stdout}");
    let settings = XraySettings {
        photons_per_pixel: 500.0,
        seed: 42,
        noise: true,
        blur_sigma_px: None,
        output: XrayOutput::NegLog,
    };
    let want = expose(&lib, &settings).unwrap();
    assert!(read_xray(&n1).unwrap().image == want);
    let n2 = dir.join("n2.npy");
    base(&n2, &["--photons=500", "--seed=43"]);
    assert!(read_xray(&n2).unwrap().image != want, "another seed, other noise");

    // Labelled structures: the library's DRR of the label-masked crops.
    let lab = dir.join("bone.npy");
    base(
        &lab,
        &[
            &format!("--labels={}", dir.join("mask.nii.gz").display()),
            "--vertebrae=bone_block",
        ],
    );
    let mu = HuToMu::default().apply(&read_nifti(&ct).unwrap());
    let labels = LabelVolume::read_nifti(dir.join("mask.nii.gz"))
        .unwrap()
        .with_table(LabelTable::read_csv(dir.join("structures.csv")).unwrap());
    let crops = extract_objects(&mu, &labels, &["bone_block"], 3.0).unwrap();
    let objs: Vec<DrrObject<'_>> = crops.iter().map(|c| DrrObject::new(&c.volume, pose_of(&p))).collect();
    let want = render(&g, &objs, &DrrSettings { step_mm: 1.0 });
    let got = read_xray(&lab).unwrap().image;
    assert!(got == want);
    assert!(got != lib, "the structure alone differs from the whole CT");
}

#[test]
fn bad_arguments_fail_with_a_message_and_no_panic() {
    let dir = tmp_dir("bad");
    let ct = synthetic_ct(&dir);
    let ct_arg = format!("--ct={}", ct.display());
    let out = format!("--out={}", dir.join("x.npy").display());
    let good = ["--size=16,16", "--pixel-mm=1", "--sdd-mm=1000"];
    let cases: Vec<(Vec<String>, &str)> = vec![
        (vec!["--size=0,16".into(), good[1].into(), good[2].into()], "--size"),
        (
            vec![good[0].into(), "--pixel-mm=nan".into(), good[2].into()],
            "not finite",
        ),
        (vec![good[0].into(), good[1].into(), "--sdd-mm=-5".into()], "positive"),
        (
            vec![
                good[0].into(),
                good[1].into(),
                good[2].into(),
                "--pose=0,0,inf,1,0,0,0".into(),
            ],
            "not finite",
        ),
        (
            vec![
                good[0].into(),
                good[1].into(),
                good[2].into(),
                "--pose=0,0,500,1,1,0,0".into(),
            ],
            "unit",
        ),
        (
            vec![
                good[0].into(),
                "--source=0,0,0".into(),
                "--detector-corners=0,0,100,16,0,100,32,0,100".into(),
            ],
            "perpendicular",
        ),
        (
            vec![
                good[0].into(),
                "--source=0,0,0".into(),
                "--detector-corners=0,0,100,0,0,100,0,16,100".into(),
            ],
            "zero length",
        ),
        (vec![good[0].into(), good[1].into()], "SDD is missing"),
        (
            vec![good[0].into(), good[1].into(), good[2].into(), "--step-mm=0".into()],
            "--step-mm",
        ),
        (
            vec![good[0].into(), good[1].into(), good[2].into(), "--photons=abc".into()],
            "not a number",
        ),
    ];
    for (extra, want) in &cases {
        let mut a = vec![ct_arg.clone()];
        a.extend(extra.iter().cloned());
        a.push(out.clone());
        let o = run(&args_ref(&a));
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{a:?} succeeded");
        assert!(err.contains(want), "{a:?}: {err}");
        assert!(!err.contains("panicked"), "{a:?}: {err}");
    }
    // Unknown extension, missing CT.
    let mut a: Vec<String> = vec![ct_arg.clone()];
    a.extend(good.iter().map(|s| (*s).to_string()));
    a.push(format!("--out={}", dir.join("x.tiff").display()));
    let o = run(&args_ref(&a));
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("unknown format"));
    assert!(!dir.join("x.tiff").exists());
    a[0] = format!("--ct={}", dir.join("nope.nii").display());
    a.pop();
    a.push(out.clone());
    let o = run(&args_ref(&a));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success());
    assert!(err.contains("nope.nii") && !err.contains("panicked"), "{err}");
}
