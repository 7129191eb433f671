//! NIfTI reading/writing, labelmaps, HU → μ and per-vertebra objects, on synthetic files written
//! here and, when it has been fetched (`scripts/fetch-ct.sh`), on the DiffDRR example CT.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::time::Instant;

use foramen_geometry::{Ct, Point, Pose, Voxel};
use foramen_imaging::Volume;
use foramen_imaging::labels::{
    EXAMPLE_CT_VERTEBRAE, ExtractOptions, HuToMu, LabelError, LabelTable, LabelVolume, ObjectMask, extract_objects,
    extract_objects_with,
};
use foramen_imaging::nifti::{
    GeometrySource, NiftiDatatype, NiftiError, read_nifti, read_nifti_with_info, write_nifti,
};
use nalgebra::{UnitQuaternion, Vector3};

// ---------------------------------------------------------------------------------------------
// A NIfTI-1 header builder, independent of the crate's writer.

#[derive(Clone)]
struct Spec {
    dim: [i16; 8],
    datatype: i16,
    bitpix: i16,
    pixdim: [f32; 8],
    vox_offset: f32,
    slope: f32,
    inter: f32,
    xyzt_units: u8,
    qform_code: i16,
    sform_code: i16,
    quat_bcd: [f32; 3],
    qoffset: [f32; 3],
    srow: [[f32; 4]; 3],
    big_endian: bool,
    magic: [u8; 4],
}

impl Spec {
    fn new(dims: [usize; 3], datatype: i16, bitpix: i16) -> Self {
        Self {
            dim: [3, dims[0] as i16, dims[1] as i16, dims[2] as i16, 1, 1, 1, 1],
            datatype,
            bitpix,
            pixdim: [1.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0],
            vox_offset: 352.0,
            slope: 0.0,
            inter: 0.0,
            xyzt_units: 2,
            qform_code: 0,
            sform_code: 0,
            quat_bcd: [0.0; 3],
            qoffset: [0.0; 3],
            srow: [[0.0; 4]; 3],
            big_endian: false,
            magic: *b"n+1\0",
        }
    }

    fn header(&self) -> Vec<u8> {
        let be = self.big_endian;
        let mut h = vec![0u8; 352];
        let i32b = |v: i32| if be { v.to_be_bytes() } else { v.to_le_bytes() };
        let i16b = |v: i16| if be { v.to_be_bytes() } else { v.to_le_bytes() };
        let f32b = |v: f32| if be { v.to_be_bytes() } else { v.to_le_bytes() };
        let put = |h: &mut Vec<u8>, at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
        put(&mut h, 0, &i32b(348));
        for (a, d) in self.dim.iter().enumerate() {
            put(&mut h, 40 + 2 * a, &i16b(*d));
        }
        put(&mut h, 70, &i16b(self.datatype));
        put(&mut h, 72, &i16b(self.bitpix));
        for (a, p) in self.pixdim.iter().enumerate() {
            put(&mut h, 76 + 4 * a, &f32b(*p));
        }
        put(&mut h, 108, &f32b(self.vox_offset));
        put(&mut h, 112, &f32b(self.slope));
        put(&mut h, 116, &f32b(self.inter));
        h[123] = self.xyzt_units;
        put(&mut h, 148, b"test header");
        put(&mut h, 252, &i16b(self.qform_code));
        put(&mut h, 254, &i16b(self.sform_code));
        for (a, v) in self.quat_bcd.iter().chain(self.qoffset.iter()).enumerate() {
            put(&mut h, 256 + 4 * a, &f32b(*v));
        }
        for r in 0..3 {
            for c in 0..4 {
                put(&mut h, 280 + 16 * r + 4 * c, &f32b(self.srow[r][c]));
            }
        }
        put(&mut h, 344, &self.magic);
        h
    }

    /// Header + voxels; `raw[n]` is the stored value of voxel `n` (file order).
    fn file(&self, raw: &[f64]) -> Vec<u8> {
        let be = self.big_endian;
        let mut b = self.header();
        b.resize(self.vox_offset as usize, 0);
        for &v in raw {
            let mut bytes: Vec<u8> = match self.datatype {
                2 => vec![v as u8],
                256 => vec![(v as i8) as u8],
                4 => (v as i16).to_le_bytes().to_vec(),
                512 => (v as u16).to_le_bytes().to_vec(),
                8 => (v as i32).to_le_bytes().to_vec(),
                16 => (v as f32).to_le_bytes().to_vec(),
                64 => v.to_le_bytes().to_vec(),
                _ => vec![0; (self.bitpix / 8) as usize],
            };
            if be {
                bytes.reverse();
            }
            b.extend_from_slice(&bytes);
        }
        b
    }

    /// The header's RAS affine `A` (rows), computed here from the spec (sform, qform per the
    /// NIfTI-1 standard, or pixdim).
    fn ras(&self) -> [[f64; 4]; 3] {
        let unit = match self.xyzt_units & 7 {
            1 => 1000.0,
            3 => 1e-3,
            _ => 1.0,
        };
        let a: [[f64; 4]; 3] = if self.sform_code > 0 {
            self.srow.map(|r| r.map(f64::from))
        } else if self.qform_code > 0 {
            let [b, c, d] = self.quat_bcd.map(f64::from);
            let a = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
            let r = [
                [
                    a * a + b * b - c * c - d * d,
                    2.0 * (b * c - a * d),
                    2.0 * (b * d + a * c),
                ],
                [
                    2.0 * (b * c + a * d),
                    a * a + c * c - b * b - d * d,
                    2.0 * (c * d - a * b),
                ],
                [
                    2.0 * (b * d - a * c),
                    2.0 * (c * d + a * b),
                    a * a + d * d - c * c - b * b,
                ],
            ];
            let qfac = if self.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
            let s = [
                f64::from(self.pixdim[1]),
                f64::from(self.pixdim[2]),
                qfac * f64::from(self.pixdim[3]),
            ];
            core::array::from_fn(|i| {
                [
                    r[i][0] * s[0],
                    r[i][1] * s[1],
                    r[i][2] * s[2],
                    f64::from(self.qoffset[i]),
                ]
            })
        } else {
            let p = self.pixdim.map(f64::from);
            [[p[1], 0.0, 0.0, 0.0], [0.0, p[2], 0.0, 0.0], [0.0, 0.0, p[3], 0.0]]
        };
        a.map(|r| r.map(|v| v * unit))
    }
}

fn tmp(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("nifti_labels");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!(
        "{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

fn write_file(path: &Path, bytes: &[u8]) {
    if path.to_string_lossy().ends_with(".gz") {
        let f = std::fs::File::create(path).unwrap();
        let mut enc = flate2::write::GzEncoder::new(f, flate2::Compression::fast());
        enc.write_all(bytes).unwrap();
        enc.finish().unwrap();
    } else {
        std::fs::write(path, bytes).unwrap();
    }
}

/// Stored values that encode the stored voxel index: `i + 10 j + 100 k`.
fn index_code(dims: [usize; 3]) -> Vec<f64> {
    let mut v = Vec::new();
    for k in 0..dims[2] {
        for j in 0..dims[1] {
            for i in 0..dims[0] {
                v.push((i + 10 * j + 100 * k) as f64);
            }
        }
    }
    v
}

fn lps_of_voxel(vol: &Volume, i: usize, j: usize, k: usize) -> Point<Ct> {
    let s = vol.spacing;
    vol.frame_from_voxel
        .transform_point(&Point::<Voxel>::new(i as f64 * s[0], j as f64 * s[1], k as f64 * s[2]))
}

/// Every voxel of `vol` sits where the header's RAS affine (x and y negated) puts the stored
/// voxel its value came from; the value decodes (through `slope`, `inter`) to that index.
fn assert_geometry(vol: &Volume, ras: &[[f64; 4]; 3], slope: f64, inter: f64) {
    let [nx, ny, nz] = vol.dims;
    let mut seen = vec![false; nx * ny * nz];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let v = f64::from(vol.get(i, j, k).unwrap());
                let code = ((v - inter) / slope).round() as usize;
                let (si, sj, sk) = (code % 10, (code / 10) % 10, code / 100);
                assert!(si < nx && sj < ny && sk < nz, "value {v} at ({i},{j},{k})");
                seen[(sk * ny + sj) * nx + si] = true;
                let idx = [si as f64, sj as f64, sk as f64, 1.0];
                let r: [f64; 3] = core::array::from_fn(|row| (0..4).map(|c| ras[row][c] * idx[c]).sum());
                let want = Point::<Ct>::new(-r[0], -r[1], r[2]);
                let got = lps_of_voxel(vol, i, j, k);
                assert!(
                    got.distance(&want) < 1e-6,
                    "voxel ({i},{j},{k}) from stored ({si},{sj},{sk}): {got:?} vs {want:?}"
                );
            }
        }
    }
    assert!(seen.iter().all(|s| *s), "every stored voxel appears once");
}

fn rotation_det(vol: &Volume) -> f64 {
    vol.frame_from_voxel
        .rotation()
        .to_rotation_matrix()
        .into_inner()
        .determinant()
}

// ---------------------------------------------------------------------------------------------
// Reading: datatypes, scaling, geometry.

#[test]
fn int16_with_scaling_and_a_reflected_sform_reads_with_exact_geometry() {
    // The DiffDRR example CT's layout: sform diag(-sx, sy, sz), int16, slope/inter.
    let dims = [4, 3, 2];
    let mut spec = Spec::new(dims, 4, 16);
    spec.slope = 0.5;
    spec.inter = -1024.0;
    spec.sform_code = 1;
    spec.qform_code = 1;
    spec.pixdim = [-1.0, 0.703125, 0.703125, 2.5, 0.0, 0.0, 0.0, 0.0];
    spec.srow = [
        [-0.703125, 0.0, 0.0, 166.0],
        [0.0, 0.703125, 0.0, -187.596_88],
        [0.0, 0.0, 2.5, -340.0],
    ];
    for name in ["a.nii", "a.nii.gz"] {
        let path = tmp(name);
        write_file(&path, &spec.file(&index_code(dims)));
        let n = read_nifti_with_info(&path).unwrap();
        assert_eq!(n.info.datatype, NiftiDatatype::I16);
        assert_eq!(n.info.geometry, GeometrySource::Sform);
        assert_eq!(n.info.gzipped, name.ends_with(".gz"));
        assert_eq!(n.info.scaling, Some((0.5, -1024.0)));
        assert_eq!(n.info.description, "test header");
        // LPS direction diag(1, -1, 1): the j axis is reversed, leaving no rotation at all.
        assert_eq!(n.info.flipped_axis, Some(1));
        assert!((n.volume.frame_from_voxel.rotation().angle()).abs() < 1e-12);
        assert_eq!(n.volume.dims, dims);
        assert_eq!(n.volume.spacing, [0.703125, 0.703125, 2.5]);
        assert_geometry(&n.volume, &spec.ras(), 0.5, -1024.0);
        assert_eq!(n.info.ras_from_index, spec.ras());
        // Exact values: stored 0 → −1024.
        let stored_origin = n.volume.data.iter().copied().fold(f32::INFINITY, f32::min);
        assert_eq!(stored_origin, -1024.0);
    }
}

#[test]
fn an_oblique_sform_gives_a_rotated_pose() {
    let dims = [5, 4, 3];
    let mut spec = Spec::new(dims, 4, 16);
    spec.sform_code = 2;
    // RAS columns: a rotation about z by 30° and about x by 10°, spacings 0.8, 0.9, 2.0.
    let rot = UnitQuaternion::from_euler_angles(10f64.to_radians(), 0.0, 30f64.to_radians());
    let r = rot.to_rotation_matrix().into_inner();
    let s = [0.8, 0.9, 2.0];
    let t = [12.5, -40.25, 7.0];
    spec.srow = core::array::from_fn(|row| {
        [
            (r[(row, 0)] * s[0]) as f32,
            (r[(row, 1)] * s[1]) as f32,
            (r[(row, 2)] * s[2]) as f32,
            t[row] as f32,
        ]
    });
    let path = tmp("oblique.nii.gz");
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert_eq!(n.info.flipped_axis, None);
    assert!((rotation_det(&n.volume) - 1.0).abs() < 1e-12);
    for (got, want) in n.volume.spacing.iter().zip(s) {
        assert!((got - want).abs() < 1e-6);
    }
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);
}

#[test]
fn qform_with_negative_qfac_and_big_endian_float32() {
    let dims = [3, 4, 5];
    let mut spec = Spec::new(dims, 16, 32);
    spec.big_endian = true;
    spec.qform_code = 1;
    spec.pixdim = [-1.0, 0.75, 1.25, 3.0, 1.0, 0.0, 0.0, 0.0];
    // A unit quaternion (a, b, c, d) ≈ (0.9, 0.3, −0.2, 0.245).
    let q = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.9, 0.3, -0.2, 0.245));
    spec.quat_bcd = [q.i as f32, q.j as f32, q.k as f32];
    spec.qoffset = [-20.0, 35.5, -110.25];
    let path = tmp("qform_be.nii.gz");
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert!(n.info.big_endian);
    assert_eq!(n.info.geometry, GeometrySource::Qform);
    assert!(n.info.flipped_axis.is_some(), "qfac = −1 is a reflection");
    assert!((rotation_det(&n.volume) - 1.0).abs() < 1e-12);
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);

    // The same qform with qfac = +1 needs no reversal.
    spec.pixdim[0] = 1.0;
    let path = tmp("qform_be_pos.nii");
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert_eq!(n.info.flipped_axis, None);
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);
}

#[test]
fn sform_wins_over_qform_and_pixdim_is_the_fallback() {
    let dims = [4, 3, 2];
    let mut spec = Spec::new(dims, 2, 8);
    spec.pixdim = [1.0, 2.0, 3.0, 4.0, 0.0, 0.0, 0.0, 0.0];
    spec.qform_code = 1;
    spec.qoffset = [1.0, 2.0, 3.0];
    spec.sform_code = 1;
    spec.srow = [[0.5, 0.0, 0.0, -1.0], [0.0, 0.5, 0.0, -2.0], [0.0, 0.0, 0.5, -3.0]];
    let path = tmp("both.nii");
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert_eq!(n.info.geometry, GeometrySource::Sform);
    assert_eq!(n.volume.spacing, [0.5; 3]);
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);

    spec.sform_code = 0;
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert_eq!(n.info.geometry, GeometrySource::Qform);
    assert_eq!(n.volume.spacing, [2.0, 3.0, 4.0]);
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);

    spec.qform_code = 0;
    write_file(&path, &spec.file(&index_code(dims)));
    let n = read_nifti_with_info(&path).unwrap();
    assert_eq!(n.info.geometry, GeometrySource::Pixdim);
    assert_geometry(&n.volume, &spec.ras(), 1.0, 0.0);
}

#[test]
fn every_datatype_both_byte_orders_and_a_4d_file_with_one_time_point() {
    let dims = [4, 3, 2];
    for (code, bitpix, dt) in [
        (2, 8, NiftiDatatype::U8),
        (256, 8, NiftiDatatype::I8),
        (4, 16, NiftiDatatype::I16),
        (512, 16, NiftiDatatype::U16),
        (8, 32, NiftiDatatype::I32),
        (16, 32, NiftiDatatype::F32),
        (64, 64, NiftiDatatype::F64),
    ] {
        for big_endian in [false, true] {
            let mut spec = Spec::new(dims, code, bitpix);
            spec.big_endian = big_endian;
            spec.dim[0] = 4;
            spec.dim[4] = 1;
            spec.pixdim = [1.0, 0.5, 0.6, 0.7, 1.0, 0.0, 0.0, 0.0];
            spec.qform_code = 1;
            spec.slope = 2.0;
            spec.inter = 1.5;
            let path = tmp(&format!("dt{code}-{big_endian}.nii"));
            write_file(&path, &spec.file(&index_code(dims)));
            let n = read_nifti_with_info(&path).unwrap_or_else(|e| panic!("{dt:?}: {e}"));
            assert_eq!(n.info.datatype, dt);
            assert_eq!(n.info.big_endian, big_endian);
            assert_geometry(&n.volume, &spec.ras(), 2.0, 1.5);
        }
    }
}

#[test]
fn metres_are_converted_to_millimetres() {
    let dims = [2, 2, 2];
    let mut spec = Spec::new(dims, 4, 16);
    spec.xyzt_units = 1;
    spec.sform_code = 1;
    spec.srow = [[0.001, 0.0, 0.0, 0.1], [0.0, 0.001, 0.0, 0.2], [0.0, 0.0, 0.002, 0.3]];
    let path = tmp("metres.nii");
    write_file(&path, &spec.file(&index_code(dims)));
    let v = read_nifti(&path).unwrap();
    for a in 0..3 {
        assert!((v.spacing[a] - [1.0, 1.0, 2.0][a]).abs() < 1e-4);
    }
    assert_geometry(&v, &spec.ras(), 1.0, 0.0);
}

// ---------------------------------------------------------------------------------------------
// Errors.

fn read_err(name: &str, bytes: &[u8]) -> (PathBuf, NiftiError) {
    let path = tmp(name);
    write_file(&path, bytes);
    let e = read_nifti(&path).expect_err("must fail");
    (path, e)
}

fn assert_names(path: &Path, e: &NiftiError, words: &[&str]) {
    let msg = e.to_string();
    assert!(msg.contains(&path.display().to_string()), "{msg:?} names the file");
    for w in words {
        assert!(msg.contains(w), "{msg:?} mentions {w:?}");
    }
}

#[test]
fn bad_files_give_errors_that_name_the_file_and_the_problem() {
    let dims = [4, 3, 2];
    let spec = Spec::new(dims, 4, 16);
    let good = spec.file(&index_code(dims));

    let (p, e) = read_err("short.nii", &good[..100]);
    assert!(matches!(e, NiftiError::Truncated { what: "header", .. }), "{e:?}");
    assert_names(&p, &e, &["truncated", "header"]);

    let (p, e) = read_err("cut.nii", &good[..good.len() - 3]);
    assert!(matches!(e, NiftiError::Truncated { what: "voxel data", .. }), "{e:?}");
    assert_names(&p, &e, &["truncated", "voxel data"]);

    let (p, e) = read_err("garbage.nii", &[b'x'; 600]);
    assert!(matches!(e, NiftiError::NotNifti1 { .. }), "{e:?}");
    assert_names(&p, &e, &["not a NIfTI-1"]);

    let mut s = spec.clone();
    s.magic = *b"ni1\0";
    let (p, e) = read_err("magic.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::BadMagic { .. }), "{e:?}");
    assert_names(&p, &e, &["bad magic"]);

    let mut s = spec.clone();
    s.datatype = 128; // RGB24
    s.bitpix = 24;
    let (p, e) = read_err("rgb.nii", &s.header());
    assert!(matches!(e, NiftiError::UnsupportedDatatype { code: 128, .. }), "{e:?}");
    assert_names(&p, &e, &["unsupported datatype", "128"]);

    let mut s = spec.clone();
    s.bitpix = 8;
    let (p, e) = read_err("bitpix.nii", &s.header());
    assert!(matches!(e, NiftiError::BadBitpix { .. }), "{e:?}");
    assert_names(&p, &e, &["bitpix"]);

    let mut s = spec.clone();
    s.dim[0] = 4;
    s.dim[4] = 3;
    let (p, e) = read_err("4d.nii", &s.header());
    assert!(matches!(e, NiftiError::BadDims { .. }), "{e:?}");
    assert_names(&p, &e, &["bad dims", "time point"]);

    let mut s = spec.clone();
    s.dim[2] = 0;
    let (p, e) = read_err("zero.nii", &s.header());
    assert!(matches!(e, NiftiError::BadDims { .. }), "{e:?}");
    assert_names(&p, &e, &["bad dims", "at least 1"]);

    let mut s = spec.clone();
    s.vox_offset = 100.0;
    let (p, e) = read_err("voxoff.nii", &s.header());
    assert!(matches!(e, NiftiError::BadVoxOffset { .. }), "{e:?}");
    assert_names(&p, &e, &["vox_offset"]);

    let mut s = spec.clone();
    s.sform_code = 1;
    s.srow = [[1.0, 0.3, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]];
    let (p, e) = read_err("shear.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::NotRigid { .. }), "{e:?}");
    assert_names(&p, &e, &["shear", "sform"]);

    let mut s = spec.clone();
    s.sform_code = 1;
    s.srow = [[1.0, 0.0, 0.0, f32::NAN], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]];
    let (p, e) = read_err("nan.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::NonFiniteAffine { .. }), "{e:?}");
    assert_names(&p, &e, &["non-finite"]);

    let mut s = spec.clone();
    s.sform_code = 1; // all-zero rows
    let (p, e) = read_err("zero_affine.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::BadSpacing { .. }), "{e:?}");
    assert_names(&p, &e, &["spacing"]);

    let mut s = spec.clone();
    s.qform_code = 1;
    s.quat_bcd = [0.9, 0.9, 0.0];
    let (p, e) = read_err("quat.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::BadQuaternion { .. }), "{e:?}");
    assert_names(&p, &e, &["quaternion"]);

    let mut s = spec.clone();
    s.slope = f32::INFINITY;
    let (p, e) = read_err("slope.nii", &s.file(&index_code(dims)));
    assert!(matches!(e, NiftiError::BadScaling { .. }), "{e:?}");
    assert_names(&p, &e, &["scaling"]);

    // A gzip stream cut short.
    let gz = tmp("whole.nii.gz");
    write_file(&gz, &good);
    let bytes = std::fs::read(&gz).unwrap();
    let (p, e) = read_err("cut.nii", &bytes[..bytes.len() / 2]);
    assert!(matches!(e, NiftiError::Gzip { .. }), "{e:?}");
    assert_names(&p, &e, &["gzip"]);

    let missing = tmp("missing.nii");
    let e = read_nifti(&missing).unwrap_err();
    assert!(matches!(e, NiftiError::Io { .. }), "{e:?}");
    assert_names(&missing, &e, &[]);
}

// ---------------------------------------------------------------------------------------------
// Writing.

fn test_volume(dims: [usize; 3], spacing: [f64; 3], pose: Pose<Ct, Voxel>) -> Volume {
    let n = dims[0] * dims[1] * dims[2];
    let data = (0..n).map(|i| (i as f32) * 0.25 - 7.0).collect();
    Volume::new(dims, spacing, pose, data).unwrap()
}

#[test]
fn written_volumes_read_back_with_the_same_values_and_geometry() {
    let rot = UnitQuaternion::from_euler_angles(0.3, -0.2, 2.5);
    let pose = Pose::<Ct, Voxel>::from_parts(Vector3::new(-120.5, 33.25, -400.0), rot);
    let vol = test_volume([6, 5, 4], [0.703125, 0.8, 2.5], pose);
    for name in ["w.nii", "w.nii.gz"] {
        let path = tmp(name);
        write_nifti(&path, &vol).unwrap();
        let n = read_nifti_with_info(&path).unwrap();
        assert_eq!(n.info.gzipped, name.ends_with(".gz"));
        assert_eq!(n.info.flipped_axis, None);
        assert_eq!(n.volume.dims, vol.dims);
        assert_eq!(n.volume.data, vol.data);
        for a in 0..3 {
            assert!((n.volume.spacing[a] - vol.spacing[a]).abs() < 1e-6);
        }
        // Header fields are f32: positions agree to f32 precision.
        for (i, j, k) in [(0, 0, 0), (5, 4, 3), (2, 1, 3)] {
            let d = lps_of_voxel(&n.volume, i, j, k).distance(&lps_of_voxel(&vol, i, j, k));
            assert!(d < 1e-4, "voxel ({i},{j},{k}) moved {d} mm");
        }
    }
    // An identity LPS pose is a 180° rotation in RAS: the quaternion must survive that.
    let vol = test_volume([3, 3, 3], [1.0, 1.0, 1.0], Pose::identity_between());
    let path = tmp("identity.nii");
    write_nifti(&path, &vol).unwrap();
    let back = read_nifti(&path).unwrap();
    assert!(back.frame_from_voxel.difference(&vol.frame_from_voxel).0 < 1e-9);
    assert!(back.frame_from_voxel.rotation().angle() < 1e-9);
    // The sform is ignored if zeroed: the qform carries the same geometry.
    let mut bytes = std::fs::read(&path).unwrap();
    bytes[254] = 0;
    std::fs::write(&path, &bytes).unwrap();
    let q = read_nifti_with_info(&path).unwrap();
    assert_eq!(q.info.geometry, GeometrySource::Qform);
    assert!(q.volume.frame_from_voxel.difference(&vol.frame_from_voxel).0 < 1e-6);

    let e = write_nifti(tmp("w.raw"), &vol).unwrap_err();
    assert!(matches!(e, NiftiError::UnsupportedExtension { .. }), "{e:?}");
}

// ---------------------------------------------------------------------------------------------
// HU → μ.

#[test]
fn hu_to_mu_follows_xreg() {
    let m = HuToMu::default();
    assert_eq!(m.mu_water_per_mm, 0.02683);
    assert_eq!(m.hu_lower, -1000.0);
    let slope = (0.02683 - 0.02485e-4) / 1000.0;
    assert_eq!(m.mu(-1000.0), 0.0);
    assert_eq!(m.mu(-3024.0), 0.0);
    assert!((m.mu(0.0) - (0.02683 - 0.02485e-4)).abs() < 1e-15);
    assert!((m.mu(1000.0) - 2000.0 * slope).abs() < 1e-15);
    assert_eq!(m.mu(f64::NAN), 0.0);
    let soft = HuToMu {
        hu_lower: -130.0,
        ..HuToMu::default()
    };
    assert_eq!(soft.mu(-200.0), 0.0);
    assert!((soft.mu(0.0) - 130.0 * slope).abs() < 1e-15);

    let ct = Volume::new(
        [4, 1, 1],
        [1.0; 3],
        Pose::identity_between(),
        vec![-1024.0, -1000.0, 0.0, 1000.0],
    )
    .unwrap();
    let mu = m.apply(&ct);
    assert_eq!(mu.dims, ct.dims);
    assert_eq!(mu.frame_from_voxel, ct.frame_from_voxel);
    let want = [0.0, 0.0, m.mu(0.0) as f32, m.mu(1000.0) as f32];
    assert_eq!(mu.data, want);
}

// ---------------------------------------------------------------------------------------------
// Labels and objects.

const TABLE: &str = "group,original_idx,structure,id\r\nvertebrae,1,vertebrae_L1,5\r\nvertebrae,2,vertebrae_L2,7\r\norgans,1,spleen,9\r\n\r\n";

/// A 40×30×20 grid with two boxes: label 5 long along i, label 7 long along k.
fn two_boxes() -> (Volume, LabelVolume) {
    let dims = [40, 30, 20];
    let spacing = [0.5, 0.8, 1.5];
    let rot = UnitQuaternion::from_euler_angles(0.2, 0.1, -0.4);
    let pose = Pose::<Ct, Voxel>::from_parts(Vector3::new(10.0, -20.0, 30.0), rot);
    let mut labels = vec![0u16; 40 * 30 * 20];
    let mut ct = vec![0f32; 40 * 30 * 20];
    for k in 0..20 {
        for j in 0..30 {
            for i in 0..40 {
                let n = (k * 30 + j) * 40 + i;
                ct[n] = 1.0 + n as f32;
                if (5..=30).contains(&i) && (4..=10).contains(&j) && (3..=8).contains(&k) {
                    labels[n] = 5;
                }
                if (33..=37).contains(&i) && (15..=20).contains(&j) && (2..=18).contains(&k) {
                    labels[n] = 7;
                }
            }
        }
    }
    let table = LabelTable::parse_csv(TABLE, "<test>").unwrap();
    let ct = Volume::new(dims, spacing, pose, ct).unwrap();
    let lv = LabelVolume::new(dims, spacing, pose, labels).unwrap().with_table(table);
    (ct, lv)
}

#[test]
fn names_table_parses_the_totalsegmentator_csv() {
    let t = LabelTable::parse_csv(TABLE, "<test>").unwrap();
    assert_eq!(t.len(), 3);
    assert_eq!(t.id("vertebrae_L2"), Some(7));
    assert_eq!(t.name(9), Some("spleen"));
    assert_eq!(t.entries()[0].group.as_deref(), Some("vertebrae"));
    assert_eq!(t.id("nope"), None);
    let e = LabelTable::parse_csv("structure,id\na,1\nb,1\n", "t.csv").unwrap_err();
    assert!(e.to_string().contains("t.csv:3"), "{e}");
    let e = LabelTable::parse_csv("structure,id\na,x\n", "t.csv").unwrap_err();
    assert!(e.to_string().contains("not an integer"), "{e}");
    let e = LabelTable::parse_csv("group,name\n", "t.csv").unwrap_err();
    assert!(e.to_string().contains("'id'"), "{e}");
}

#[test]
fn two_boxes_give_the_right_crops_and_centroid_frames() {
    let (ct, lv) = two_boxes();
    let margin = 2.0;
    let objs = extract_objects(&ct, &lv, &["vertebrae_L2", "vertebrae_L1"], margin).unwrap();
    assert_eq!(objs.len(), 2);
    let rot = ct.frame_from_voxel.rotation();
    let axis = |a: usize| rot * Vector3::ith(a, 1.0);

    for (o, name, label, lo, hi, long) in [
        (&objs[0], "vertebrae_L2", 7u16, [33, 15, 2], [37, 20, 18], [2, 1, 0]),
        (&objs[1], "vertebrae_L1", 5u16, [5, 4, 3], [30, 10, 8], [0, 2, 1]),
    ] {
        assert_eq!(o.name, name);
        assert_eq!(o.label, label);
        // Crop: the box grown by ceil(2 mm / spacing) = 4, 3, 2 voxels, clamped to the grid.
        let grow = [4, 3, 2];
        let clo: [usize; 3] = core::array::from_fn(|a| lo[a] - grow[a].min(lo[a]));
        let chi: [usize; 3] = core::array::from_fn(|a| (hi[a] + grow[a]).min(ct.dims[a] - 1));
        assert_eq!(o.crop_origin, clo);
        assert_eq!(o.volume.dims, core::array::from_fn(|a| chi[a] - clo[a] + 1));
        assert_eq!(o.volume.spacing, ct.spacing);
        // The crop's voxel (0,0,0) is the full grid's voxel crop_origin.
        let p0 = lps_of_voxel(&o.volume, 0, 0, 0);
        assert!(p0.distance(&lps_of_voxel(&ct, clo[0], clo[1], clo[2])) < 1e-9);
        // Values: the CT inside the label, 0 elsewhere.
        let [cx, cy, cz] = o.volume.dims;
        for k in 0..cz {
            for j in 0..cy {
                for i in 0..cx {
                    let (gi, gj, gk) = (clo[0] + i, clo[1] + j, clo[2] + k);
                    let want = if lv.get(gi, gj, gk) == Some(label) {
                        ct.get(gi, gj, gk).unwrap()
                    } else {
                        0.0
                    };
                    assert_eq!(o.volume.get(i, j, k), Some(want));
                }
            }
        }
        let n: usize = (0..3).map(|a| hi[a] - lo[a] + 1).product();
        assert_eq!(o.voxel_count, n);
        // Centroid: the box centre.
        let c = [0, 1, 2].map(|a| (lo[a] + hi[a]) as f64 / 2.0 * ct.spacing[a]);
        let want = ct
            .frame_from_voxel
            .transform_point(&Point::<Voxel>::new(c[0], c[1], c[2]));
        assert!(o.centroid_frame.origin().distance(&want) < 1e-9);
        // Axes: the box's edges by decreasing length, each with its largest |LPS component|
        // positive, z = x × y.
        let r = o.centroid_frame.rotation().to_rotation_matrix().into_inner();
        for (fa, &ga) in long.iter().enumerate() {
            let col = r.column(fa).into_owned();
            assert!((col.dot(&axis(ga)).abs() - 1.0).abs() < 1e-9, "{name} axis {fa}");
            if fa < 2 {
                let big = (0..3).max_by(|&a, &b| col[a].abs().total_cmp(&col[b].abs())).unwrap();
                assert!(col[big] > 0.0);
            }
        }
        assert!((r.column(0).cross(&r.column(1)) - r.column(2)).norm() < 1e-12);
        let sd = o.principal_sd_mm;
        assert!(sd[0] > sd[1] && sd[1] > sd[2]);
        let len = |a: usize| (hi[a] - lo[a] + 1) as f64;
        let var = |a: usize| ct.spacing[a].powi(2) * (len(a).powi(2) - 1.0) / 12.0;
        assert!((sd[0] - var(long[0]).sqrt()).abs() < 1e-9);
    }
}

#[test]
fn object_masks_and_extraction_errors() {
    let (ct, lv) = two_boxes();
    let boxed = extract_objects_with(
        &ct,
        &lv,
        &["vertebrae_L1"],
        &ExtractOptions {
            margin_mm: 3.0,
            mask: ObjectMask::Box,
        },
    )
    .unwrap();
    let o = &boxed[0];
    let [ox, oy, oz] = o.crop_origin;
    assert_eq!(o.volume.get(0, 0, 0), ct.get(ox, oy, oz));
    assert!(o.volume.data.iter().all(|v| *v > 0.0));

    let dil = extract_objects_with(
        &ct,
        &lv,
        &["vertebrae_L1"],
        &ExtractOptions {
            margin_mm: 3.0,
            mask: ObjectMask::Dilated { radius_mm: 1.0 },
        },
    )
    .unwrap();
    let d = &dil[0];
    assert_eq!(d.crop_origin, o.crop_origin);
    // Box L1 spans i 5..=30 (spacing 0.5): i = 3 is 1 mm from it (kept), i = 2 is 1.5 mm (not).
    let (j, k) = (4 + 2 - oy, 3 + 2 - oz);
    assert_eq!(d.volume.get(3 - ox, j, k), ct.get(3, 4 + 2, 3 + 2));
    assert_eq!(d.volume.get(2 - ox, j, k), Some(0.0));
    // Same centroid frame whatever the mask.
    assert_eq!(d.centroid_frame, o.centroid_frame);

    let e = extract_objects(&ct, &lv, &["vertebrae_L9"], 1.0).unwrap_err();
    assert!(matches!(e, LabelError::UnknownName { .. }), "{e:?}");
    let e = extract_objects(&ct, &lv, &["spleen"], 1.0).unwrap_err();
    assert!(matches!(e, LabelError::Absent { label: 9, .. }), "{e:?}");
    let e = extract_objects(&ct, &lv, &["vertebrae_L1"], -1.0).unwrap_err();
    assert!(matches!(e, LabelError::BadMargin(_)), "{e:?}");
    let mut other = ct.clone();
    other.spacing[2] = 1.6;
    let e = extract_objects(&other, &lv, &["vertebrae_L1"], 1.0).unwrap_err();
    assert!(matches!(e, LabelError::GridMismatch { .. }), "{e:?}");
}

#[test]
fn labelmaps_read_from_nifti_share_the_ct_grid() {
    // CT and mask with the example CT's reflected sform: both get the same axis reversal.
    let dims = [4, 3, 2];
    let mut spec = Spec::new(dims, 4, 16);
    spec.sform_code = 1;
    spec.srow = [[-0.7, 0.0, 0.0, 10.0], [0.0, 0.7, 0.0, -5.0], [0.0, 0.0, 2.5, 3.0]];
    let ct_path = tmp("ct.nii.gz");
    write_file(&ct_path, &spec.file(&index_code(dims)));
    let mut mspec = spec.clone();
    mspec.datatype = 2;
    mspec.bitpix = 8;
    let labels: Vec<f64> = (0..24).map(|n| f64::from(u8::from(n % 4 == 1) * 5)).collect();
    let mask_path = tmp("mask.nii.gz");
    write_file(&mask_path, &mspec.file(&labels));
    let ct = read_nifti(&ct_path).unwrap();
    let (lv, info) = LabelVolume::read_nifti_with_info(&mask_path).unwrap();
    assert_eq!(info.flipped_axis, Some(1));
    lv.check_same_grid(&ct).unwrap();
    assert_eq!(lv.counts().get(&5), Some(&6));
    // Label and CT value stay together through the reversal: stored i = 1 ↔ label 5.
    for (l, v) in lv.data.iter().zip(&ct.data) {
        assert_eq!(*l == 5, (*v as usize) % 10 == 1);
    }

    // A non-integer label is refused with its stored voxel index.
    let mut fspec = spec.clone();
    fspec.datatype = 16;
    fspec.bitpix = 32;
    let mut vals = vec![0.0; 24];
    vals[13] = 2.5;
    let bad = tmp("badmask.nii");
    write_file(&bad, &fspec.file(&vals));
    let e = LabelVolume::read_nifti(&bad).unwrap_err();
    assert!(matches!(e, LabelError::NotALabel { index: [1, 0, 1], .. }), "{e:?}");
    assert!(e.to_string().contains("2.5"), "{e}");
}

// ---------------------------------------------------------------------------------------------
// The real example CT.

fn example_ct_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("FORAMEN_CT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/diffdrr/example-ct"));
    dir.join("cxr.nii.gz").is_file().then_some(dir)
}

#[test]
fn the_example_ct_loads_with_its_labels_and_vertebrae() {
    let Some(dir) = example_ct_dir() else {
        println!("NOTICE: example CT not found (run scripts/fetch-ct.sh or set FORAMEN_CT_DIR); skipping");
        return;
    };
    let t0 = Instant::now();
    let ct = read_nifti_with_info(dir.join("cxr.nii.gz")).unwrap();
    let t_ct = t0.elapsed();
    let t1 = Instant::now();
    let (mask, minfo) = LabelVolume::read_nifti_with_info(dir.join("mask.nii.gz")).unwrap();
    let t_mask = t1.elapsed();
    let table = LabelTable::read_csv(dir.join("structures.csv")).unwrap();
    let mask = mask.with_table(table);
    let v = &ct.volume;
    println!("CT: {:?} in {t_ct:?}; mask {:?} in {t_mask:?}", ct.info, minfo);
    assert_eq!(v.dims, [512, 512, 133]);
    for (a, s) in [0.703, 0.703, 2.5].iter().enumerate() {
        assert!((v.spacing[a] - s).abs() < 1e-3, "spacing {:?}", v.spacing);
    }
    mask.check_same_grid(v).unwrap();
    println!(
        "ct_from_voxel: t = {:?}, q = {:?}",
        v.frame_from_voxel.translation(),
        v.frame_from_voxel.rotation()
    );

    // LPS bounding box of the voxel centres.
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for k in [0, 132] {
        for j in [0, 511] {
            for i in [0, 511] {
                let p = lps_of_voxel(v, i, j, k).to_array();
                for a in 0..3 {
                    lo[a] = lo[a].min(p[a]);
                    hi[a] = hi[a].max(p[a]);
                }
            }
        }
    }
    println!("CT LPS bounding box (voxel centres, mm): {lo:?} .. {hi:?}");
    let (vmin, vmax) = v
        .data
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), x| (a.min(*x), b.max(*x)));
    println!("HU range {vmin} .. {vmax}");

    let t2 = Instant::now();
    let mu = HuToMu::default().apply(v);
    let objs = extract_objects(&mu, &mask, &EXAMPLE_CT_VERTEBRAE, 5.0).unwrap();
    println!("HU→μ and 5 objects in {:?}", t2.elapsed());
    let mut last_s = f64::INFINITY;
    for o in &objs {
        let c = o.centroid_frame.origin().to_array();
        let r = o.centroid_frame.rotation().to_rotation_matrix().into_inner();
        println!(
            "{} (label {}): {} voxels, crop {:?} at {:?}, centroid LPS {:.2?}, sd {:.2?} mm, axes x {:.3?} y {:.3?} z {:.3?}",
            o.name,
            o.label,
            o.voxel_count,
            o.volume.dims,
            o.crop_origin,
            c,
            o.principal_sd_mm,
            r.column(0).as_slice(),
            r.column(1).as_slice(),
            r.column(2).as_slice(),
        );
        assert!(o.voxel_count > 1000);
        // Superior to inferior: S decreases.
        assert!(c[2] < last_s, "{} is not below the previous vertebra", o.name);
        last_s = c[2];
    }
    let ids: Vec<u16> = objs.iter().map(|o| o.label).collect();
    assert_eq!(ids, [33, 32, 31, 30, 29]);
}
