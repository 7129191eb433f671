//! The controller's calibration in the simulated operating room (issue 5): by default the true
//! chain ([`crate::world::true_chain`]), or a versioned calibration file
//! ([`foramen_calibration::file`]) — loaded from disk ([`load_calibration_file`]) or produced
//! by core/calibration's simulated calibration run against this world's true chain
//! ([`simulated_calibration`]). Either way the controller gets the file's chain
//! ([`foramen_calibration::Calibration::to_controller`]) while the world's physics keeps the
//! truth, and the file's exact text and SHA-256 are kept for the procedure log.

use std::path::Path;

use foramen_calibration::file::{Calibration as CalibrationFile, CalibrationBounds, CalibrationFileError};
use foramen_calibration::simulate::{BbSource, GroundTruth, SimulationError, SimulationReport, SimulationSettings};
use foramen_controller::config::Calibration;
use foramen_imaging::device::DeviceDesign;
use sha2::{Digest, Sha256};

use crate::world::{ScenarioConfig, true_chain};

/// Why the controller's calibration could not be produced.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationError {
    /// The calibration file could not be read, does not chain, or exceeds its bounds.
    #[error(transparent)]
    File(#[from] CalibrationFileError),
    /// The simulated calibration failed.
    #[error("simulated calibration: {0}")]
    Simulation(#[from] SimulationError),
    /// The world's true chain does not fit the device design (needle off the design's axis).
    #[error("the simulated OR's needle tip {tip_mm:?} (device frame) is not on the device design's needle axis")]
    NeedleOffAxis {
        /// The true tip in `D` (mm).
        tip_mm: [f64; 3],
    },
}

/// A calibration file the controller runs with, and what the log records of it.
#[derive(Clone, Debug)]
pub struct ControllerCalibration {
    /// The file's text, exactly as the controller's chain was parsed from it.
    pub json: String,
    /// SHA-256 of [`ControllerCalibration::json`] (lower-case hex).
    pub sha256: String,
    /// Where it came from: the path, or `"simulated (seed N)"`.
    pub source: String,
    /// The parsed and checked file.
    pub file: CalibrationFile,
    /// The controller's chain from it.
    pub controller: Calibration,
    /// The simulated calibration's report, when it was simulated.
    pub report: Option<SimulationReport>,
}

impl ControllerCalibration {
    fn from_json(json: String, source: String, bounds: &CalibrationBounds) -> Result<Self, CalibrationError> {
        let file = CalibrationFile::from_json_named(&json, &source, bounds)?;
        let controller = file.to_controller()?;
        let sha256 = Sha256::digest(json.as_bytes())
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        Ok(Self {
            json,
            sha256,
            source,
            file,
            controller,
            report: None,
        })
    }
}

/// Reads a calibration file for the controller ([`CalibrationFile::load`]'s checks: version,
/// frames that chain, rigid poses, residuals within `bounds`), errors naming the file and field.
///
/// # Errors
///
/// [`CalibrationError::File`].
pub fn load_calibration_file(
    path: &Path,
    bounds: &CalibrationBounds,
) -> Result<ControllerCalibration, CalibrationError> {
    let json = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    ControllerCalibration::from_json(json, path.display().to_string(), bounds)
}

/// The settings of the simulated calibration of this world for `cfg`: core/calibration's
/// defaults (30 stations, 6 needle images, robot 0.05 mm / 0.01°, BB centres 0.5 px, the CIOS
/// Fusion) with the world's ground truth ([`true_chain`]: marker, device and tracker poses, the
/// needle tip's protrusion beyond the guide tube), the world's tracker noise, and the scenario
/// seed.
///
/// # Errors
///
/// [`CalibrationError::NeedleOffAxis`] if the world's tip is not on the design's needle axis.
pub fn simulation_settings(cfg: &ScenarioConfig, bb_source: BbSource) -> Result<SimulationSettings, CalibrationError> {
    let chain = true_chain();
    let marker_from_device = chain.flange_from_marker.inverse() * chain.flange_from_device;
    let tip_in_device = (chain.flange_from_device.inverse() * chain.flange_from_tip).origin();
    let axis = DeviceDesign::default().needle_axis();
    let along = tip_in_device - axis.entry;
    let protrusion = along.dot(&axis.direction.as_vector());
    let lateral2 = along.dot(&along) - protrusion * protrusion;
    if !(lateral2 < 1e-12 && protrusion > 0.0) {
        return Err(CalibrationError::NeedleOffAxis {
            tip_mm: tip_in_device.to_array(),
        });
    }
    Ok(SimulationSettings {
        seed: cfg.seed,
        tracker_translation_rms_mm: cfg.tracker_noise_mm,
        // The world's per-axis rotation noise as an RMS angle.
        tracker_rotation_rms_deg: (cfg.tracker_rot_noise_rad * libm::sqrt(3.0)).to_degrees(),
        bb_source,
        needle_protrusion_mm: protrusion,
        truth: Some(GroundTruth {
            marker_from_device,
            flange_from_marker: chain.flange_from_marker,
            robot_base_from_tracker: chain.rb_from_tracker,
        }),
        ..SimulationSettings::default()
    })
}

/// Runs core/calibration's simulated calibration against this world's true chain
/// ([`simulation_settings`]), seeded from the scenario seed, and returns the resulting file
/// (checked against `bounds` exactly as a file from disk) for the controller.
///
/// # Errors
///
/// [`CalibrationError`]: the simulation failed, or its result exceeds `bounds`.
pub fn simulated_calibration(
    cfg: &ScenarioConfig,
    bb_source: BbSource,
    bounds: &CalibrationBounds,
) -> Result<ControllerCalibration, CalibrationError> {
    let settings = simulation_settings(cfg, bb_source)?;
    let report = foramen_calibration::simulate::run(&settings)?;
    let json = report.calibration.to_json() + "\n";
    let mut c = ControllerCalibration::from_json(json, format!("simulated (seed {})", cfg.seed), bounds)?;
    c.report = Some(report);
    Ok(c)
}
