//! Simulated calibration images: the device model's DRR over an optional soft-tissue-like
//! background, exposed with Poisson noise ([`foramen_imaging::xray::expose`]), for testing the
//! BB detector ([`crate::detect`]) and for the image-based simulated calibration
//! ([`crate::simulate`] with [`crate::simulate::BbSource::Images`]).
//!
//! The background ([`Background::SoftTissue`]) is analytic, not a CT: the chord of a water
//! cylinder (μ = 0.0206 mm⁻¹, water at 60 keV, the device model's energy) 200 mm across, its
//! axis along the image's `v` and centred in the image, plus a smooth ripple of amplitude 0.15
//! (periods ≈ 0.7 and 0.45 of the image). At its centre the line integral is 4.1, so the
//! photon counts under the BBs fall to ≈ 0.016 · N0 · e^{−2.35}. No bone edges are modelled.

use foramen_geometry::{Carm, Device, Pose};
use foramen_imaging::device::{DeviceDesign, DeviceError, DeviceModel, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
use foramen_imaging::xray::{XrayError, XrayOutput, XraySettings, expose};
use foramen_imaging::{CarmGeometry, Image};

/// What lies behind the device.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
pub enum Background {
    /// Nothing (the device in air).
    Air,
    /// The analytic water cylinder with ripple (module docs).
    #[default]
    SoftTissue,
}

/// Renders simulated calibration images of one device model.
pub struct ImageSimulator {
    /// The device model (BB centres and radius among it).
    pub model: DeviceModel,
    prepared: PreparedVolume<Device>,
    /// DRR step (mm).
    pub step_mm: f64,
    /// Photons per pixel `N0`.
    pub photons_per_pixel: f64,
    /// The background.
    pub background: Background,
}

impl ImageSimulator {
    /// The default device design rasterised with the default settings (0.4 mm voxels), DRR
    /// step 0.2 mm, `N0` = 2000.
    ///
    /// # Errors
    /// The rasteriser's [`DeviceError`].
    pub fn new(background: Background) -> Result<Self, DeviceError> {
        let model = DeviceDesign::default().build(&RasterSettings::default())?;
        let prepared = PreparedVolume::new(&model.volume);
        Ok(Self {
            model,
            prepared,
            step_mm: 0.2,
            photons_per_pixel: 2000.0,
            background,
        })
    }

    /// The noise-free line integrals of the device at `pose` plus the background.
    #[must_use]
    pub fn line_integrals(&self, camera: &CarmGeometry, pose: &Pose<Carm, Device>) -> Image {
        let object = DrrObject::prepared(&self.prepared, *pose);
        let mut img = render(camera, &[object], &DrrSettings { step_mm: self.step_mm });
        if self.background == Background::SoftTissue {
            let (w, h) = (camera.width as f64, camera.height as f64);
            let half_width_px = 100.0 * camera.sdd_mm / (700.0 * camera.pixel_mm);
            for v in 0..camera.height {
                for u in 0..camera.width {
                    let x = (u as f64 - 0.5 * w) / half_width_px;
                    let chord = 2.0 * 100.0 * libm::sqrt((1.0 - x * x).max(0.0));
                    let ripple = 0.15
                        * libm::sin(u as f64 / (0.7 * w) * core::f64::consts::TAU)
                        * libm::cos(v as f64 / (0.45 * h) * core::f64::consts::TAU);
                    *img.at_mut(u, v) += (0.0206 * chord + ripple.max(-0.0206 * chord)) as f32;
                }
            }
        }
        img
    }

    /// A noisy `−log` image (Poisson counts with `N0`, photon seed `seed`).
    ///
    /// # Errors
    /// [`XrayError`] for an invalid `N0`.
    pub fn image(&self, camera: &CarmGeometry, pose: &Pose<Carm, Device>, seed: u64) -> Result<Image, XrayError> {
        expose(
            &self.line_integrals(camera, pose),
            &XraySettings {
                photons_per_pixel: self.photons_per_pixel,
                seed,
                noise: true,
                blur_sigma_px: None,
                output: XrayOutput::NegLog,
            },
        )
    }
}
