//! DICOM CT series: synthetic series built slice by slice (axis-aligned and flipped
//! orientations, reversed instance order, shuffled names, big-endian and implicit VR, rescale)
//! read back exactly; the errors for what cannot be read; the series writer's round trip (and
//! the example CT's, NIfTI → DICOM → volume, when it is there); `read_ct`'s dispatch.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use dicom_core::smallvec::SmallVec;
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, Tag, VR};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use foramen_geometry::{Ct, Pose, Voxel};
use foramen_imaging::dicom_ct::{
    CtError, DicomCtError, SeriesOptions, read_ct, read_dicom_series, read_dicom_series_with, write_dicom_series,
};
use foramen_imaging::nifti::{read_nifti, write_nifti};
use foramen_imaging::volume::Volume;
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

fn tmp_dir(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("dicom_ct")
        .join(format!(
            "{}-{}-{name}",
            std::process::id(),
            N.fetch_add(1, Ordering::Relaxed)
        ));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

/// One synthetic slice: what the writer of a scanner would put in it.
#[derive(Clone)]
struct SliceSpec {
    series: String,
    modality: String,
    instance: usize,
    rows: u16,
    cols: u16,
    pixel_spacing: [f64; 2],
    orientation: [f64; 6],
    position: [f64; 3],
    slope: f64,
    intercept: f64,
    /// Stored values (signed 16-bit), row-major.
    stored: Vec<i16>,
    transfer_syntax: &'static str,
    pixel_data: bool,
}

fn ds_list(v: &[f64]) -> PrimitiveValue {
    PrimitiveValue::Strs(SmallVec::from_vec(v.iter().map(|x| format!("{x}")).collect()))
}

fn write_slice(path: &Path, s: &SliceSpec) {
    let st = |t: Tag, vr: VR, v: &str| DataElement::new(t, vr, PrimitiveValue::from(v));
    let us = |t: Tag, v: u16| DataElement::new(t, VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    let mut e = vec![
        st(Tag(0x0008, 0x0016), VR::UI, "1.2.840.10008.5.1.4.1.1.2"),
        st(Tag(0x0008, 0x0018), VR::UI, &format!("{}.{}", s.series, s.instance)),
        st(Tag(0x0008, 0x0060), VR::CS, &s.modality),
        st(Tag(0x0020, 0x000E), VR::UI, &s.series),
        st(Tag(0x0020, 0x0013), VR::IS, &s.instance.to_string()),
        DataElement::new(Tag(0x0020, 0x0032), VR::DS, ds_list(&s.position)),
        DataElement::new(Tag(0x0020, 0x0037), VR::DS, ds_list(&s.orientation)),
        us(Tag(0x0028, 0x0002), 1),
        st(Tag(0x0028, 0x0004), VR::CS, "MONOCHROME2"),
        us(Tag(0x0028, 0x0010), s.rows),
        us(Tag(0x0028, 0x0011), s.cols),
        DataElement::new(Tag(0x0028, 0x0030), VR::DS, ds_list(&s.pixel_spacing)),
        us(Tag(0x0028, 0x0100), 16),
        us(Tag(0x0028, 0x0101), 16),
        us(Tag(0x0028, 0x0102), 15),
        us(Tag(0x0028, 0x0103), 1),
        st(Tag(0x0028, 0x1052), VR::DS, &format!("{}", s.intercept)),
        st(Tag(0x0028, 0x1053), VR::DS, &format!("{}", s.slope)),
    ];
    if s.pixel_data {
        e.push(DataElement::new(
            Tag(0x7FE0, 0x0010),
            VR::OW,
            PrimitiveValue::U16(SmallVec::from_vec(
                s.stored.iter().map(|v| u16::from_le_bytes(v.to_le_bytes())).collect(),
            )),
        ));
    }
    InMemDicomObject::from_element_iter(e)
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(s.transfer_syntax))
        .unwrap()
        .write_to_file(path)
        .unwrap();
}

const NX: usize = 5;
const NY: usize = 4;
const NZ: usize = 6;
const SPACING: [f64; 3] = [0.75, 0.5, 2.0];
const ORIGIN: [f64; 3] = [-10.5, 20.25, -30.0];

/// The stored value of voxel (i, j, k) and, with slope 2 and intercept −1024, its HU.
fn stored(i: usize, j: usize, k: usize) -> i16 {
    (i as i16 * 37 - j as i16 * 101 + k as i16 * 13 - 50) * 7
}

fn hu(i: usize, j: usize, k: usize) -> f32 {
    (2.0 * f64::from(stored(i, j, k)) - 1024.0) as f32
}

/// The slices of an NX × NY × NZ series with row direction `r`, column direction `c` (normal
/// `n = r × c`): slice `k` at `ORIGIN + k·Δz·n`.
fn series(r: [f64; 3], c: [f64; 3]) -> Vec<SliceSpec> {
    let n = Vector3::from(r).cross(&Vector3::from(c));
    (0..NZ)
        .map(|k| {
            let p = Vector3::from(ORIGIN) + n * (k as f64 * SPACING[2]);
            SliceSpec {
                series: "1.2.826.0.1.3680043.2.1125.7".into(),
                modality: "CT".into(),
                instance: k + 1,
                rows: NY as u16,
                cols: NX as u16,
                pixel_spacing: [SPACING[1], SPACING[0]],
                orientation: [r[0], r[1], r[2], c[0], c[1], c[2]],
                position: [p.x, p.y, p.z],
                slope: 2.0,
                intercept: -1024.0,
                stored: (0..NX * NY).map(|p| stored(p % NX, p / NX, k)).collect(),
                transfer_syntax: "1.2.840.10008.1.2.1",
                pixel_data: true,
            }
        })
        .collect()
}

fn write_all(dir: &Path, slices: &[SliceSpec], names: impl Fn(usize) -> String) {
    for (k, s) in slices.iter().enumerate() {
        write_slice(&dir.join(names(k)), s);
    }
}

fn expected(rotation: Matrix3<f64>) -> Volume {
    let data = (0..NX * NY * NZ)
        .map(|p| hu(p % NX, (p / NX) % NY, p / (NX * NY)))
        .collect();
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(rotation));
    let pose: Pose<Ct, Voxel> = Pose::from_parts(Vector3::from(ORIGIN), q);
    Volume::new([NX, NY, NZ], SPACING, pose, data).unwrap()
}

#[test]
fn an_axial_series_reads_back_exactly() {
    let dir = tmp_dir("axial");
    write_all(&dir, &series([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), |k| format!("IM{k:03}"));
    // A stray file without the preamble is skipped.
    std::fs::write(dir.join("README.txt"), "not DICOM").unwrap();
    let v = read_dicom_series(&dir).unwrap();
    assert_eq!(v, expected(Matrix3::identity()));
    assert_eq!(
        v.frame_from_voxel.to_array(),
        [ORIGIN[0], ORIGIN[1], ORIGIN[2], 1.0, 0.0, 0.0, 0.0]
    );
    // read_ct dispatches a folder to the DICOM reader.
    assert_eq!(read_ct(&dir).unwrap(), v);
}

#[test]
fn slice_order_comes_from_the_positions_not_the_numbers_or_names() {
    let reference = {
        let dir = tmp_dir("ref");
        write_all(&dir, &series([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]), |k| format!("{k}.dcm"));
        read_dicom_series(&dir).unwrap()
    };
    // Instance numbers counting down (feet first), file names shuffled.
    let mut s = series([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    for (k, sl) in s.iter_mut().enumerate() {
        sl.instance = NZ - k;
    }
    let perm = [3, 0, 5, 1, 4, 2];
    let dir = tmp_dir("shuffled");
    write_all(&dir, &s, |k| format!("x{}.dcm", perm[k]));
    assert_eq!(read_dicom_series(&dir).unwrap(), reference);
    // Big-endian and implicit VR files of the same slices.
    for ts in ["1.2.840.10008.1.2.2", "1.2.840.10008.1.2"] {
        let mut s = s.clone();
        for sl in &mut s {
            sl.transfer_syntax = ts;
        }
        let dir = tmp_dir("syntax");
        write_all(&dir, &s, |k| format!("s{k}"));
        assert_eq!(read_dicom_series(&dir).unwrap(), reference, "{ts}");
    }
}

#[test]
fn a_flipped_orientation_gives_a_proper_rotation() {
    // Rows run along +x, columns along −y: the normal is −z, slices go down.
    let dir = tmp_dir("flipped");
    write_all(&dir, &series([1.0, 0.0, 0.0], [0.0, -1.0, 0.0]), |k| format!("{k:02}"));
    let v = read_dicom_series(&dir).unwrap();
    let rot = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    assert_eq!(v, expected(rot));
    // Voxel (0, 1, 1) is one row along −y and one slice along −z from the origin.
    let p = v
        .frame_from_voxel
        .transform_point(&foramen_geometry::Point::new(0.0, SPACING[1], SPACING[2]));
    assert_eq!(
        p.coords.coords,
        Vector3::new(ORIGIN[0], ORIGIN[1] - 0.5, ORIGIN[2] - 2.0)
    );
}

fn err_of(slices: &[SliceSpec]) -> DicomCtError {
    let dir = tmp_dir("bad");
    write_all(&dir, slices, |k| format!("f{k}.dcm"));
    read_dicom_series(&dir).unwrap_err()
}

#[test]
fn a_missing_slice_is_uneven_spacing() {
    let mut s = series([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);
    s.remove(3);
    let e = err_of(&s);
    match &e {
        DicomCtError::UnevenSpacing {
            path,
            gap_mm,
            median_mm,
            ..
        } => {
            assert_eq!((*gap_mm, *median_mm), (4.0, 2.0));
            assert!(path.ends_with("f3.dcm"), "{e}");
        }
        other => panic!("{other}"),
    }
    assert!(e.to_string().contains("missing"), "{e}");
}

#[test]
fn bad_series_give_their_errors() {
    let good = series([1.0, 0.0, 0.0], [0.0, 1.0, 0.0]);

    // Two series in one folder: refused with both listed, or one picked.
    let mut mixed = good.clone();
    let mut other = good[0].clone();
    other.series = "1.2.3.999".into();
    mixed.push(other);
    let dir = tmp_dir("mixed");
    write_all(&dir, &mixed, |k| format!("m{k}"));
    match read_dicom_series(&dir).unwrap_err() {
        DicomCtError::SeveralSeries { series, .. } => {
            assert_eq!(series, vec![("1.2.3.999".into(), 1), (good[0].series.clone(), NZ)]);
        }
        other => panic!("{other}"),
    }
    let pick = |uid: &str| SeriesOptions {
        series_uid: Some(uid.into()),
    };
    assert_eq!(
        read_dicom_series_with(&dir, &pick(&good[0].series)).unwrap(),
        expected(Matrix3::identity())
    );
    assert!(matches!(
        read_dicom_series_with(&dir, &pick("1.2.3.999")).unwrap_err(),
        DicomCtError::TooFewSlices { count: 1, .. }
    ));
    assert!(matches!(
        read_dicom_series_with(&dir, &pick("9.9")).unwrap_err(),
        DicomCtError::NoSuchSeries { .. }
    ));
    // A file of another series that is not a CT slice (a report without pixels) does not
    // matter once the CT series is chosen.
    let mut report = good[0].clone();
    report.series = "1.2.3.888".into();
    report.modality = "SR".into();
    report.pixel_data = false;
    let dir = tmp_dir("with-report");
    write_all(&dir, &good, |k| format!("c{k}"));
    write_slice(&dir.join("report.dcm"), &report);
    assert!(matches!(
        read_dicom_series(&dir).unwrap_err(),
        DicomCtError::SeveralSeries { .. }
    ));
    assert_eq!(
        read_dicom_series_with(&dir, &pick(&good[0].series)).unwrap(),
        expected(Matrix3::identity())
    );
    assert!(matches!(
        read_dicom_series_with(&dir, &pick("1.2.3.888")).unwrap_err(),
        DicomCtError::NotCt { .. }
    ));

    // Wrong modality.
    let mut s = good.clone();
    s[2].modality = "MR".into();
    assert!(matches!(err_of(&s), DicomCtError::NotCt { modality, .. } if modality == "MR"));

    // No pixel data.
    let mut s = good.clone();
    s[4].pixel_data = false;
    assert!(matches!(err_of(&s), DicomCtError::NoPixelData { path } if path.ends_with("f4.dcm")));

    // A slice of another size.
    let mut s = good.clone();
    s[1].cols = NX as u16 + 1;
    s[1].stored = vec![0; (NX + 1) * NY];
    match err_of(&s) {
        DicomCtError::Mismatch { path, what, .. } => {
            assert!(path.ends_with("f1.dcm"));
            assert!(what.contains("size"));
        }
        other => panic!("{other}"),
    }

    // Pixel data of the wrong length.
    let mut s = good.clone();
    s[1].stored.pop();
    assert!(matches!(err_of(&s), DicomCtError::BadAttribute { attribute, .. } if attribute.starts_with("PixelData")));

    // Another pixel spacing, another orientation.
    let mut s = good.clone();
    s[5].pixel_spacing[0] = 0.6;
    assert!(matches!(
        err_of(&s),
        DicomCtError::Mismatch {
            what: "PixelSpacing",
            ..
        }
    ));
    let mut s = good.clone();
    s[5].orientation = [1.0, 0.0, 0.0, 0.0, 0.0, 1.0];
    assert!(matches!(
        err_of(&s),
        DicomCtError::Mismatch {
            what: "ImageOrientationPatient",
            ..
        }
    ));

    // Not orthonormal.
    let mut s = good.clone();
    for sl in &mut s {
        sl.orientation = [1.0, 0.0, 0.0, 0.1, 1.0, 0.0];
    }
    assert!(matches!(err_of(&s), DicomCtError::BadOrientation { .. }));

    // Two slices at one position.
    let mut s = good.clone();
    s[3].position = s[2].position;
    assert!(matches!(err_of(&s), DicomCtError::DuplicatePosition { .. }));

    // A tilted stack (each slice shifted 0.5 mm in y).
    let mut s = good.clone();
    for (k, sl) in s.iter_mut().enumerate() {
        sl.position[1] += 0.5 * k as f64;
    }
    assert!(matches!(err_of(&s), DicomCtError::NotStacked { .. }));

    // A missing attribute.
    let mut s = good.clone();
    s[0].position = [f64::NAN, 0.0, 0.0];
    assert!(
        matches!(err_of(&s), DicomCtError::BadAttribute { attribute, .. } if attribute.starts_with("ImagePositionPatient"))
    );

    // A compressed transfer syntax (JPEG baseline) is named.
    let mut s = good.clone();
    s[0].transfer_syntax = "1.2.840.10008.1.2.4.50";
    s[0].pixel_data = false;
    match err_of(&s) {
        DicomCtError::CompressedSyntax { path, syntax } => {
            assert!(path.ends_with("f0.dcm"));
            assert_eq!(syntax, "1.2.840.10008.1.2.4.50");
        }
        other => panic!("{other}"),
    }

    // An empty folder, a folder of other files, a corrupt DICOM file.
    let dir = tmp_dir("empty");
    assert!(matches!(
        read_dicom_series(&dir).unwrap_err(),
        DicomCtError::NoFiles { .. }
    ));
    let mut bytes = vec![0u8; 128];
    bytes.extend_from_slice(b"DICM\x02\x00\x00");
    std::fs::write(dir.join("broken.dcm"), bytes).unwrap();
    assert!(matches!(
        read_dicom_series(&dir).unwrap_err(),
        DicomCtError::Unreadable { .. }
    ));
    assert!(matches!(
        read_dicom_series(dir.join("nope")).unwrap_err(),
        DicomCtError::Io { .. }
    ));
}

#[test]
fn the_writer_round_trips_and_read_ct_reads_both_formats() {
    // An oblique volume: rotated 0.6 rad about an axis, integer HU.
    let axis = nalgebra::Unit::new_normalize(Vector3::new(0.3, -0.5, 1.0));
    let q = UnitQuaternion::from_axis_angle(&axis, 0.6);
    let pose: Pose<Ct, Voxel> = Pose::from_parts(Vector3::new(-100.125, 35.5, 1200.0), q);
    let (nx, ny, nz) = (7, 3, 9);
    let data = (0..nx * ny * nz).map(|p| ((p * 7919) % 4000) as f32 - 1024.0).collect();
    let v = Volume::new([nx, ny, nz], [0.703125, 0.703125, 2.5], pose, data).unwrap();
    let dir = tmp_dir("writer");
    write_dicom_series(&dir, &v).unwrap();
    let back = read_dicom_series(&dir).unwrap();
    assert_eq!((back.dims, &back.data), (v.dims, &v.data));
    for a in 0..3 {
        assert!((back.spacing[a] - v.spacing[a]).abs() < 1e-9, "{:?}", back.spacing);
    }
    let (mm, rad) = back.frame_from_voxel.difference(&v.frame_from_voxel);
    assert!(mm < 1e-9 && rad < 1e-9, "{mm} mm {rad} rad");
    // Written twice, the same bytes (deterministic UIDs).
    let dir2 = tmp_dir("writer2");
    write_dicom_series(&dir2, &v).unwrap();
    for k in 0..nz {
        let name = format!("slice_{k:04}.dcm");
        assert_eq!(
            std::fs::read(dir.join(&name)).unwrap(),
            std::fs::read(dir2.join(&name)).unwrap()
        );
    }
    // read_ct: a NIfTI file is read as NIfTI.
    let nii = tmp_dir("nifti").join("ct.nii");
    write_nifti(&nii, &back).unwrap();
    assert_eq!(read_ct(&nii).unwrap().data, v.data);
    assert!(matches!(
        read_ct(dir.join("missing.nii")).unwrap_err(),
        CtError::Io { .. }
    ));
    assert!(matches!(
        read_ct(dir.join("slice_0000.dcm")).unwrap_err(),
        CtError::Nifti(_)
    ));

    // Values the 16-bit writer cannot keep are refused.
    let mut frac = v.clone();
    frac.data[5] = 0.5;
    assert!(matches!(
        write_dicom_series(tmp_dir("frac"), &frac).unwrap_err(),
        DicomCtError::Unwritable { .. }
    ));
}

#[test]
fn the_example_ct_round_trips_through_dicom() {
    let dir = std::env::var_os("FORAMEN_CT_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.cache/diffdrr/example-ct"));
    let path = dir.join("cxr.nii.gz");
    if !path.exists() {
        println!("NOTICE: example CT not found (run scripts/fetch-ct.sh or set FORAMEN_CT_DIR); skipping");
        return;
    }
    let ct = read_nifti(&path).unwrap();
    let out = tmp_dir("example");
    write_dicom_series(&out, &ct).unwrap();
    let back = read_ct(&out).unwrap();
    assert_eq!(back.dims, ct.dims);
    assert!(back.data == ct.data, "voxel values differ");
    for a in 0..3 {
        assert!(
            (back.spacing[a] - ct.spacing[a]).abs() < 1e-9,
            "{:?} vs {:?}",
            back.spacing,
            ct.spacing
        );
    }
    let (mm, rad) = back.frame_from_voxel.difference(&ct.frame_from_voxel);
    assert!(mm < 1e-9 && rad < 1e-9, "{mm} mm {rad} rad");
    let _ = std::fs::remove_dir_all(&out);
}
