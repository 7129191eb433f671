//! Imaging for Foramen: CT volumes and their labels, the C-arm camera model, and the
//! digitally reconstructed radiograph (DRR) renderer.
//!
//! Lengths are millimetres; poses are `f64` and typed by frame; images and volumes are `f32`.
//! Every parallel loop writes disjoint outputs in a fixed order, so results are bit-identical
//! for any thread count. This crate never reads a clock and never draws a random number.
#![forbid(unsafe_code)]

pub mod camera;
pub mod drr;
pub mod image;
pub mod labels;
pub mod nifti;
pub mod volume;

pub use camera::CarmGeometry;
pub use image::Image;
pub use volume::Volume;
