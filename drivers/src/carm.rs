//! The C-arm: it answers image requests with images and their geometry.

use foramen_controller::event::{ImageArrived, ImageKind};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::image::Image;

use crate::{DeviceError, Nanos};

/// A request for one X-ray image (the controller's `AcquireImage` command).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct ImageRequest {
    /// The controller's request id, which the answer carries back.
    pub request_id: u32,
    /// The C-arm view it is taken in.
    pub view: u8,
    /// What it shows.
    pub kind: ImageKind,
}

/// One image as the C-arm delivered it: the controller's event (ids and metadata only) and,
/// for the log and the registration worker, the pixels and the detector geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct XrayImage {
    /// The event the controller gets.
    pub arrived: ImageArrived,
    /// The pixels (photon counts or the C-arm's processed image), when the C-arm sends them (a
    /// simulated C-arm for a perfect registration sends none).
    pub pixels: Option<Image>,
    /// The detector's intrinsics for this image (from the DICOM geometry tags, or the
    /// simulated detector), with the pixels.
    pub geometry: Option<CarmGeometry>,
}

/// A C-arm (a CIOS Fusion pushing images by DICOM C-STORE, or exporting them to a folder).
///
/// Contract: [`Carm::position`] says which view the C-arm is being moved to (a person or a
/// motorised C-arm moves it; the operator confirms it in position); every
/// [`Carm::request_image`] is answered by at most one image carrying the request's id, or by
/// none (a lost image, which the controller's image timeout catches).
pub trait Carm {
    /// The driver's error.
    type Error: DeviceError;

    /// The C-arm is being moved to view `view`.
    ///
    /// # Errors
    /// The driver's error (e.g. the view is not one the C-arm knows).
    fn position(&mut self, now: Nanos, view: u8) -> Result<(), Self::Error>;

    /// Takes an image.
    ///
    /// # Errors
    /// The driver's error: the request did not reach the C-arm.
    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), Self::Error>;

    /// When the next image arrives, if the driver knows (a simulated C-arm does).
    fn next_due(&self) -> Option<Nanos>;

    /// The image that has arrived by `now`, if any.
    ///
    /// # Errors
    /// The driver's error (a transfer that failed; the image counts as lost).
    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, Self::Error>;
}
