//! The anatomy from the example CT read as NIfTI and as a DICOM series (written from it) is
//! the same: equal values, the same grid to the precision of the DICOM text.

use std::path::PathBuf;

use foramen_imaging::dicom_ct::write_dicom_series;
use foramen_imaging::nifti::read_nifti;
use foramen_study::anatomy::{Anatomy, default_ct_dir};

#[test]
fn the_anatomy_reads_the_same_from_a_dicom_series() {
    let dir = default_ct_dir();
    let dir = if dir.is_absolute() {
        dir
    } else {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..").join(dir)
    };
    if !dir.join("cxr.nii.gz").exists() {
        println!("NOTICE: example CT not found (run scripts/fetch-ct.sh or set FORAMEN_CT_DIR); skipping");
        return;
    }
    let series = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join(format!("anatomy-dicom-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&series);
    write_dicom_series(&series, &read_nifti(dir.join("cxr.nii.gz")).unwrap()).unwrap();
    let names = ["vertebrae_L1", "vertebrae_L2"];
    let a = Anatomy::load(&dir, &names).unwrap();
    let b = Anatomy::load_with_ct(&dir, &series, &names).unwrap();
    assert_eq!(a.background.dims, b.background.dims);
    assert!(a.background.data == b.background.data);
    assert_eq!(a.vertebrae.len(), 2);
    for (x, y) in a.vertebrae.iter().zip(&b.vertebrae) {
        assert_eq!(
            (&x.name, x.crop_origin, x.voxel_count),
            (&y.name, y.crop_origin, y.voxel_count)
        );
        assert!(x.volume.data == y.volume.data, "{}", x.name);
        let (mm, rad) = x.volume.frame_from_voxel.difference(&y.volume.frame_from_voxel);
        assert!(mm < 1e-6 && rad < 1e-9, "{}: {mm} mm {rad} rad", x.name);
    }
    // A series folder that is not on the mask's grid is refused, naming the mask.
    let _ = std::fs::remove_dir_all(&series);
    let mut small = read_nifti(dir.join("cxr.nii.gz")).unwrap();
    small.dims[2] = 2;
    small.data.truncate(small.dims[0] * small.dims[1] * 2);
    write_dicom_series(&series, &small).unwrap();
    let e = Anatomy::load_with_ct(&dir, &series, &names).unwrap_err().to_string();
    assert!(e.contains("mask.nii.gz"), "{e}");
    let _ = std::fs::remove_dir_all(&series);
}
