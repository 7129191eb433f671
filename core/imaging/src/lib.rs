//! Imaging for Foramen: CT volumes (NIfTI files and DICOM series) and their labels, the C-arm
//! camera model, the digitally reconstructed radiograph (DRR) renderer, the injection-device
//! model, the X-ray simulator and X-ray image files.
//!
//! Lengths are millimetres; poses are `f64` and typed by frame; images and volumes are `f32`.
//! Every parallel loop writes disjoint outputs in a fixed order, so results are bit-identical
//! for any thread count. This crate never reads a clock; its only random numbers (the X-ray
//! simulator's photon noise and spine deformation) come from seeds and generators the caller
//! passes in.
#![forbid(unsafe_code)]

pub mod camera;
pub mod device;
pub mod dicom_ct;
pub mod drr;
pub mod image;
pub mod labels;
pub mod nifti;
pub mod volume;
pub mod xray;
pub mod xray_dicom;
pub mod xray_io;

pub use camera::CarmGeometry;
pub use image::Image;
pub use volume::Volume;
