//! A simulated system calibration with a known ground truth (paper §III-A).
//!
//! From one seed ([`SimulationSettings::seed`], `StdRng`), in this order:
//!
//! 1. **Ground truth.** Uniformly random rotations (normalised 4D Gaussians) for
//!    `T^{DF}_D` (translation 80 mm in a random direction: the marker body beside the
//!    injector), `T^{Tracker}_{Carm}` (1500 mm), `T^{Flange}_{DF}` (150 mm) and
//!    `T^{RB}_{Tracker}` (2000 mm); with [`SimulationSettings::truth`] all but
//!    `T^{Tracker}_{Carm}` are replaced by the given ones (after being drawn).
//! 2. **Hand-eye stations** ([`SimulationSettings::configurations`], the paper's 30, the C-arm
//!    and the tracker static). The device pose in the C-arm is drawn about a nominal pose that
//!    looks through the housing's large faces (device `+y` along the beam, the needle pointing
//!    to the image top), its centre of interest (midway between the BB centroid and the needle
//!    tip) at [`SimulationSettings::source_to_device_mm`] on the principal ray: a rotation vector
//!    with components uniform in ±[`SimulationSettings::rotation_range_deg`] and a shift uniform
//!    in ±[`SimulationSettings::translation_range_mm`] per axis, redrawn until every BB, the tip
//!    and the base project inside the image. The marker and flange poses follow from the
//!    chain (`T^{Tracker}_{DF} = Y_D · T^{Carm}_D · X_D⁻¹`, `T^{RB}_{Flange} = Y_R ·
//!    T^{Tracker}_{DF} · X_R⁻¹`). Measurements: the marker pose times a body-frame error with
//!    RMS [`SimulationSettings::tracker_translation_rms_mm`] /
//!    [`SimulationSettings::tracker_rotation_rms_deg`] (isotropic Gaussians, σ = RMS/√3 per
//!    axis), the flange pose likewise with the robot's repeatability, and the device pose by
//!    [`device_pose_from_bbs`] (the existing PnP) on the BB centres: with
//!    [`BbSource::Gaussian`] (the default) projected with the [`CarmGeometry`] plus Gaussian
//!    pixel noise of σ = [`SimulationSettings::bb_noise_px`] per axis; with
//!    [`BbSource::Images`] detected ([`detect_bbs`], no rough pose) in an image rendered at
//!    the true pose ([`ImageSimulator`]: device DRR, background, Poisson noise, photon seed
//!    drawn from the run's `StdRng`), the detector's errors against the true projections
//!    tallied in [`SimulationReport::detector`].
//! 3. **Needle images** ([`SimulationSettings::needle_images`]): new device poses drawn the same
//!    way, PnP as above, and the true tip and base projected with σ =
//!    [`SimulationSettings::needle_point_noise_px`]; then [`calibrate_needle`].
//! 4. **Hand-eye**: the device calibration (`A` = measured marker poses, `B` = PnP poses) and
//!    the robot calibration (`A` = measured flange poses, `B` = measured marker poses), both by
//!    [`crate::handeye::calibrate`].
//! 5. **The eq. 6 check**: for each station `i ≥ 1`, the calibrated tip through the chain from
//!    station 0 ([`crate::chain::predict_carm_from_device`]) against the same tip through PnP
//!    `i`; mean ± std over the stations, for each solver. Also measured against the truth:
//!    the `X` errors, the needle points' 3D errors, and the tip in the robot base through the
//!    whole robot chain against the true tip.
//!
//! Needle geometry: the needle base is where the needle leaves the guide tube
//! ([`NeedleAxis::entry`](foramen_imaging::device::NeedleAxis)) and the tip
//! [`SimulationSettings::needle_protrusion_mm`] beyond it along the axis.

use core::fmt;

use foramen_geometry::{Carm, Device, DeviceMarker, Flange, Point, Pose, RobotBase, Tracker};
use foramen_imaging::CarmGeometry;
use foramen_imaging::device::DeviceDesign;
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use crate::bb::{BbError, BbObservation, BbPnpSettings, device_pose_from_bbs};
use crate::chain;
use crate::detect::{DetectError, DetectSettings, detect_bbs};
use crate::file::{Calibration, Provenance};
use crate::handeye::{self, HandEyeError, HandEyeEstimate, HandEyeSettings};
use crate::linalg::{quaternion_from_rotation_vector, stats};
use crate::needle::{NeedleError, NeedleObservation, NeedleSettings, calibrate_needle};
use crate::synthetic::{Background, ImageSimulator};
use foramen_imaging::xray::XrayError;

/// How many times a device pose is redrawn before the simulation gives up on visibility.
const MAX_POSE_DRAWS: usize = 1000;

/// Settings of [`run`] (all lengths mm, angles deg, pixels of [`SimulationSettings::camera`]).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimulationSettings {
    /// Seed of the `StdRng` that draws everything.
    pub seed: u64,
    /// Hand-eye stations (robot configurations).
    pub configurations: usize,
    /// Needle-calibration images.
    pub needle_images: usize,
    /// Tracker marker-pose translation error, 3D RMS.
    pub tracker_translation_rms_mm: f64,
    /// Tracker marker-pose rotation error, RMS angle.
    pub tracker_rotation_rms_deg: f64,
    /// Robot flange-pose translation error (repeatability), 3D RMS.
    pub robot_translation_rms_mm: f64,
    /// Robot flange-pose rotation error, RMS angle.
    pub robot_rotation_rms_deg: f64,
    /// BB centre detection noise, σ per image axis (pixels), with [`BbSource::Gaussian`].
    pub bb_noise_px: f64,
    /// Where the BB centres come from.
    pub bb_source: BbSource,
    /// Needle tip/base marking noise, σ per image axis (pixels).
    pub needle_point_noise_px: f64,
    /// Needle tip distance beyond the guide tube's end.
    pub needle_protrusion_mm: f64,
    /// Source to the device's centre of interest.
    pub source_to_device_mm: f64,
    /// Half-range of each rotation-vector component of the device poses.
    pub rotation_range_deg: f64,
    /// Half-range of each translation component of the device poses.
    pub translation_range_mm: f64,
    /// The C-arm.
    pub camera: CarmGeometry,
    /// The hand-eye solvers' settings (both calibrations).
    pub hand_eye: HandEyeSettings,
    /// The needle calibration's settings.
    pub needle: NeedleSettings,
    /// The date written to the calibration's provenance (given, never read from the clock).
    pub date: String,
    /// A given ground truth (e.g. a simulated operating room's true chain) instead of the
    /// random one; the random poses are drawn all the same, so the rest of the run sees the
    /// same random numbers.
    pub truth: Option<GroundTruth>,
}

/// A ground truth for [`run`]: the chain the calibration should recover. `T^{Tracker}_{Carm}`
/// (where the C-arm stands during the calibration) stays random.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GroundTruth {
    /// `T^{DF}_D`: the device model in the marker frame.
    pub marker_from_device: Pose<DeviceMarker, Device>,
    /// `T^{Flange}_{DF}`: the marker body on the flange.
    pub flange_from_marker: Pose<Flange, DeviceMarker>,
    /// `T^{RB}_{Tracker}`: the tracker in the robot base.
    pub robot_base_from_tracker: Pose<RobotBase, Tracker>,
}

impl Default for SimulationSettings {
    /// Seed 1; 30 stations and 6 needle images (the paper's); tracker 0.25 mm / 0.1°, robot
    /// 0.05 mm / 0.01°; BB and needle marks 0.5 px; needle 50 mm beyond the tube; device 700 mm
    /// from the source, ±25° and ±30 mm; the Siemens CIOS Fusion; default solver settings.
    fn default() -> Self {
        Self {
            seed: 1,
            configurations: 30,
            needle_images: 6,
            tracker_translation_rms_mm: 0.25,
            tracker_rotation_rms_deg: 0.1,
            robot_translation_rms_mm: 0.05,
            robot_rotation_rms_deg: 0.01,
            bb_noise_px: 0.5,
            bb_source: BbSource::Gaussian,
            needle_point_noise_px: 0.5,
            needle_protrusion_mm: 50.0,
            source_to_device_mm: 700.0,
            rotation_range_deg: 25.0,
            translation_range_mm: 30.0,
            camera: CarmGeometry::cios_fusion(),
            hand_eye: HandEyeSettings::default(),
            needle: NeedleSettings::default(),
            date: "simulation".to_string(),
            truth: None,
        }
    }
}

/// Where the simulated BB centres come from.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default, Serialize, Deserialize)]
pub enum BbSource {
    /// The true projections plus Gaussian noise of [`SimulationSettings::bb_noise_px`].
    #[default]
    Gaussian,
    /// Each image rendered ([`ImageSimulator`]: the device DRR over the background, Poisson
    /// noise at N0 = 2000) and its BBs detected ([`detect_bbs`], no rough pose, seeded by
    /// the station), so the PnP sees the detector's real error.
    Images {
        /// What lies behind the device.
        background: Background,
    },
}

/// The detector's accuracy in a [`BbSource::Images`] simulation (against the true projected
/// centres).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DetectorReport {
    /// BBs inside the image and not merged with another BB (under the true pose).
    pub visible: usize,
    /// Of those, observed (matched within 3 px of the truth).
    pub found: usize,
    /// Observations more than 3 px from their BB's true projection (mislabels).
    pub wrong: usize,
    /// Centre error of the observed BBs (pixels).
    pub centre_error_px: MeanStd,
    /// RMS of the centre errors (pixels).
    pub centre_error_rms_px: f64,
}

/// Why a simulated calibration failed.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SimulationError {
    /// A settings value is out of range; the text names it.
    #[error("invalid simulation settings: {0}")]
    InvalidSettings(&'static str),
    /// No device pose with every point inside the image was drawn.
    #[error("no device pose with all BBs, tip and base inside the image in {draws} draws")]
    NotVisible {
        /// Draws tried.
        draws: usize,
    },
    /// PnP on a station's or image's BBs failed.
    #[error("PnP failed ({what} {index}): {source}")]
    Pnp {
        /// `"station"` or `"needle image"`.
        what: &'static str,
        /// Its index.
        index: usize,
        /// The BB/PnP error.
        #[source]
        source: BbError,
    },
    /// A hand-eye calibration failed.
    #[error("{which} hand-eye calibration: {source}")]
    HandEye {
        /// `"device"` or `"robot"`.
        which: &'static str,
        /// The hand-eye error.
        #[source]
        source: HandEyeError,
    },
    /// The needle calibration failed.
    #[error("needle calibration: {0}")]
    Needle(#[from] NeedleError),
    /// The device model for the images could not be built.
    #[error("device model: {0}")]
    Device(String),
    /// An image could not be simulated.
    #[error("simulating {what} {index}'s image: {reason}")]
    Xray {
        /// `"station"` or `"needle image"`.
        what: &'static str,
        /// Its index.
        index: usize,
        /// The simulator's error.
        reason: String,
    },
    /// BB detection failed on an image.
    #[error("BB detection ({what} {index}): {source}")]
    Detect {
        /// `"station"` or `"needle image"`.
        what: &'static str,
        /// Its index.
        index: usize,
        /// The detector's error.
        #[source]
        source: DetectError,
    },
}

/// Mean ± std and maximum of a list (mm or deg).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation.
    pub std: f64,
    /// Maximum.
    pub max: f64,
}

impl MeanStd {
    fn of(values: &[f64]) -> Self {
        let s = stats(values);
        Self {
            mean: s.mean,
            std: s.std,
            max: s.max,
        }
    }
}

/// One solver's results in the simulation.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SolverReport {
    /// eq. 6 tip error, chain from station 0 vs PnP, stations 1.. (mm).
    pub tip_error_mm: MeanStd,
    /// The same with the chain through the estimated `Y = T^{Tracker}_{Carm}` instead of
    /// station 0 ([`chain::carm_from_device_via_tracker`]), all stations (mm).
    pub tip_error_via_tracker_mm: MeanStd,
    /// The chain through `Y` against the true tip (not PnP), all stations (mm): the error the
    /// calibration itself contributes.
    pub tip_error_vs_truth_mm: MeanStd,
    /// Device `X = T^{DF}_D` error against the truth: rotation (deg).
    pub device_x_rotation_deg: f64,
    /// Device `X` translation error (mm).
    pub device_x_translation_mm: f64,
    /// Robot `X = T^{Flange}_{DF}` rotation error (deg).
    pub robot_x_rotation_deg: f64,
    /// Robot `X` translation error (mm).
    pub robot_x_translation_mm: f64,
}

/// The result of a simulated calibration.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct SimulationReport {
    /// The settings (the seed among them).
    pub settings: SimulationSettings,
    /// Needle tip 2D residuals (mm at the detector).
    pub needle_tip_residual_mm: MeanStd,
    /// Needle base 2D residuals (mm at the detector).
    pub needle_base_residual_mm: MeanStd,
    /// Needle tip 2D residuals (pixels).
    pub needle_tip_residual_px: MeanStd,
    /// Needle tip 3D error against the truth (mm).
    pub needle_tip_error_mm: f64,
    /// Needle base 3D error against the truth (mm).
    pub needle_base_error_mm: f64,
    /// RMS BB reprojection error of the hand-eye stations' PnP (pixels), mean over stations.
    pub pnp_rms_px: f64,
    /// The detector's accuracy over all images ([`BbSource::Images`] only).
    pub detector: Option<DetectorReport>,
    /// Park–Martin.
    pub park_martin: SolverReport,
    /// Daniilidis.
    pub daniilidis: SolverReport,
    /// The refinement (`None` when switched off).
    pub refined: Option<SolverReport>,
    /// The calibrated tip in the robot base through the whole chain (flange pose, both
    /// hand-eye results, needle calibration) against the true tip, over the stations (mm).
    pub robot_chain_tip_error_mm: MeanStd,
    /// The calibration built from the best estimates.
    pub calibration: Calibration,
}

/// Paper §III-A figures shown beside ours.
const PAPER_TIP_ERROR: &str = "2.5 ± 1.6 mm";
const PAPER_NEEDLE_TIP: &str = "0.6 ± 0.5 mm";
const PAPER_NEEDLE_BASE: &str = "0.6 ± 0.4 mm";

impl fmt::Display for SimulationReport {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let s = &self.settings;
        let bbs = match (&s.bb_source, &self.detector) {
            (BbSource::Images { background }, Some(d)) => format!(
                "BBs detected in simulated images ({background:?} background, N0 2000): {}/{} visible found, {} mislabelled, centre error {:.3} ± {:.3} px (RMS {:.3}, max {:.3})",
                d.found,
                d.visible,
                d.wrong,
                d.centre_error_px.mean,
                d.centre_error_px.std,
                d.centre_error_rms_px,
                d.centre_error_px.max
            ),
            _ => format!("BBs: true projections + Gaussian σ {} px per axis", s.bb_noise_px),
        };
        writeln!(
            f,
            "Simulated calibration (seed {}, {} stations, {} needle images; tracker {} mm / {}°, robot {} mm / {}°, needle marks {} px)",
            s.seed,
            s.configurations,
            s.needle_images,
            s.tracker_translation_rms_mm,
            s.tracker_rotation_rms_deg,
            s.robot_translation_rms_mm,
            s.robot_rotation_rms_deg,
            s.needle_point_noise_px
        )?;
        writeln!(f, "{bbs}")?;
        writeln!(f, "{:<44} {:>22} {:>16}", "quantity", "ours", "paper")?;
        let ms = |m: &MeanStd| format!("{:.3} ± {:.3} mm", m.mean, m.std);
        writeln!(
            f,
            "{:<44} {:>22} {:>16}",
            "needle tip 2D residual (detector)",
            ms(&self.needle_tip_residual_mm),
            PAPER_NEEDLE_TIP
        )?;
        writeln!(
            f,
            "{:<44} {:>22} {:>16}",
            "needle base 2D residual (detector)",
            ms(&self.needle_base_residual_mm),
            PAPER_NEEDLE_BASE
        )?;
        let mut solvers = vec![("Park–Martin", &self.park_martin), ("Daniilidis", &self.daniilidis)];
        if let Some(r) = &self.refined {
            solvers.push(("refined", r));
        }
        for (name, r) in &solvers {
            writeln!(
                f,
                "{:<44} {:>22} {:>16}",
                format!("eq. 6 tip error, {name}"),
                ms(&r.tip_error_mm),
                PAPER_TIP_ERROR
            )?;
        }
        for (name, r) in &solvers {
            writeln!(
                f,
                "{:<44} {:>22} {:>16}",
                format!("tip error via Y (no reference), {name}"),
                ms(&r.tip_error_via_tracker_mm),
                "—"
            )?;
        }
        writeln!(f, "against the ground truth (not available in the paper):")?;
        writeln!(
            f,
            "  needle tip / base 3D error: {:.3} / {:.3} mm; BB PnP RMS {:.3} px",
            self.needle_tip_error_mm, self.needle_base_error_mm, self.pnp_rms_px
        )?;
        for (name, r) in &solvers {
            writeln!(
                f,
                "  {name:<12} device X {:.4}° {:.3} mm, robot X {:.4}° {:.3} mm, tip via Y vs truth {}",
                r.device_x_rotation_deg,
                r.device_x_translation_mm,
                r.robot_x_rotation_deg,
                r.robot_x_translation_mm,
                ms(&r.tip_error_vs_truth_mm)
            )?;
        }
        writeln!(
            f,
            "  tip in the robot base through the whole chain: {}",
            ms(&self.robot_chain_tip_error_mm)
        )
    }
}

fn check(s: &SimulationSettings) -> Result<(), SimulationError> {
    let nonneg = [
        (
            s.tracker_translation_rms_mm,
            "tracker_translation_rms_mm must be finite and ≥ 0",
        ),
        (
            s.tracker_rotation_rms_deg,
            "tracker_rotation_rms_deg must be finite and ≥ 0",
        ),
        (
            s.robot_translation_rms_mm,
            "robot_translation_rms_mm must be finite and ≥ 0",
        ),
        (
            s.robot_rotation_rms_deg,
            "robot_rotation_rms_deg must be finite and ≥ 0",
        ),
        (s.bb_noise_px, "bb_noise_px must be finite and ≥ 0"),
        (s.needle_point_noise_px, "needle_point_noise_px must be finite and ≥ 0"),
        (s.rotation_range_deg, "rotation_range_deg must be finite and ≥ 0"),
        (s.translation_range_mm, "translation_range_mm must be finite and ≥ 0"),
        (s.needle_protrusion_mm, "needle_protrusion_mm must be finite and ≥ 0"),
    ];
    for (v, msg) in nonneg {
        if !(v.is_finite() && v >= 0.0) {
            return Err(SimulationError::InvalidSettings(msg));
        }
    }
    if !(s.source_to_device_mm.is_finite() && s.source_to_device_mm > 0.0) {
        return Err(SimulationError::InvalidSettings(
            "source_to_device_mm must be finite and > 0",
        ));
    }
    if s.configurations < handeye::MIN_POSES {
        return Err(SimulationError::InvalidSettings("configurations must be ≥ 3"));
    }
    if s.needle_images < 2 {
        return Err(SimulationError::InvalidSettings("needle_images must be ≥ 2"));
    }
    let c = &s.camera;
    if !(c.pixel_mm.is_finite() && c.pixel_mm > 0.0 && c.sdd_mm.is_finite() && c.sdd_mm > 0.0) {
        return Err(SimulationError::InvalidSettings(
            "camera pixel_mm and sdd_mm must be finite and > 0",
        ));
    }
    Ok(())
}

fn gauss(rng: &mut StdRng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

fn random_rotation(rng: &mut StdRng) -> UnitQuaternion<f64> {
    loop {
        let q = Quaternion::new(gauss(rng), gauss(rng), gauss(rng), gauss(rng));
        if q.norm() > 1e-6 {
            return UnitQuaternion::new_normalize(q);
        }
    }
}

fn random_pose<To: foramen_geometry::Frame, From: foramen_geometry::Frame>(
    rng: &mut StdRng,
    distance_mm: f64,
) -> Pose<To, From> {
    let r = random_rotation(rng);
    let d = random_rotation(rng) * Vector3::x();
    Pose::from_parts(d * distance_mm, r)
}

/// A body-frame error with the given 3D RMS translation and RMS rotation angle.
fn noise(rng: &mut StdRng, translation_rms_mm: f64, rotation_rms_deg: f64) -> Isometry3<f64> {
    let st = translation_rms_mm / libm::sqrt(3.0);
    let sr = rotation_rms_deg.to_radians() / libm::sqrt(3.0);
    let w = Vector3::new(gauss(rng) * sr, gauss(rng) * sr, gauss(rng) * sr);
    let t = Vector3::new(gauss(rng) * st, gauss(rng) * st, gauss(rng) * st);
    Isometry3::from_parts(Translation3::from(t), quaternion_from_rotation_vector(&w))
}

fn noisy<To: foramen_geometry::Frame, From: foramen_geometry::Frame>(
    p: &Pose<To, From>,
    rng: &mut StdRng,
    translation_rms_mm: f64,
    rotation_rms_deg: f64,
) -> Pose<To, From> {
    Pose::from_isometry(p.isometry() * noise(rng, translation_rms_mm, rotation_rms_deg))
}

struct Scene {
    bbs: Vec<Point<Device>>,
    tip: Point<Device>,
    base: Point<Device>,
    centre: Point<Device>,
}

fn inside(camera: &CarmGeometry, p: &Point<Carm>) -> bool {
    camera.project(p).is_some_and(|q| {
        q[0] >= 0.0 && q[1] >= 0.0 && q[0] <= camera.width as f64 - 1.0 && q[1] <= camera.height as f64 - 1.0
    })
}

fn draw_device_pose(
    rng: &mut StdRng,
    s: &SimulationSettings,
    scene: &Scene,
) -> Result<Pose<Carm, Device>, SimulationError> {
    // Device +y along the beam (+z of Carm), device +z (the needle) towards −y (image top).
    let nominal = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::FRAC_PI_2);
    let rr = s.rotation_range_deg.to_radians();
    let tr = s.translation_range_mm;
    for _ in 0..MAX_POSE_DRAWS {
        let w = Vector3::new(
            rng.random_range(-1.0..=1.0) * rr,
            rng.random_range(-1.0..=1.0) * rr,
            rng.random_range(-1.0..=1.0) * rr,
        );
        let shift = Vector3::new(
            rng.random_range(-1.0..=1.0) * tr,
            rng.random_range(-1.0..=1.0) * tr,
            rng.random_range(-1.0..=1.0) * tr,
        );
        let rot = quaternion_from_rotation_vector(&w) * nominal;
        let target = Vector3::new(0.0, 0.0, s.source_to_device_mm) + shift;
        let t = target - rot * scene.centre.coords.coords;
        let pose: Pose<Carm, Device> = Pose::from_parts(t, rot);
        let all = scene.bbs.iter().chain([&scene.tip, &scene.base]);
        if all.clone().all(|p| inside(&s.camera, &pose.transform_point(p))) {
            return Ok(pose);
        }
    }
    Err(SimulationError::NotVisible { draws: MAX_POSE_DRAWS })
}

fn project_noisy(camera: &CarmGeometry, p: &Point<Carm>, sigma: f64, rng: &mut StdRng) -> [f64; 2] {
    // Visible by construction (draw_device_pose), so project() is Some.
    let q = camera.project(p).unwrap_or([f64::NAN, f64::NAN]);
    [q[0] + gauss(rng) * sigma, q[1] + gauss(rng) * sigma]
}

/// Detector statistics accumulated over the images.
#[derive(Default)]
struct DetectorTally {
    visible: usize,
    found: usize,
    wrong: usize,
    errors: Vec<f64>,
}

fn detected_observations(
    s: &SimulationSettings,
    scene: &Scene,
    truth: &Pose<Carm, Device>,
    imager: &ImageSimulator,
    photon_seed: u64,
    (what, index): (&'static str, usize),
    tally: &mut DetectorTally,
) -> Result<Vec<BbObservation>, SimulationError> {
    let cam = &s.camera;
    let image = imager
        .image(cam, truth, photon_seed)
        .map_err(|e: XrayError| SimulationError::Xray {
            what,
            index,
            reason: e.to_string(),
        })?;
    let settings = DetectSettings {
        seed: photon_seed,
        ..DetectSettings::default()
    };
    let det = detect_bbs(&image, cam, &scene.bbs, imager.model.bb_radius_mm, None, &settings)
        .map_err(|source| SimulationError::Detect { what, index, source })?;
    let proj: Vec<[f64; 2]> = scene
        .bbs
        .iter()
        .map(|b| cam.project(&truth.transform_point(b)).unwrap_or([f64::NAN, f64::NAN]))
        .collect();
    let r_px = det.expected_radius_px;
    for (k, p) in proj.iter().enumerate() {
        let apart = proj
            .iter()
            .enumerate()
            .all(|(j, q)| j == k || (q[0] - p[0]).hypot(q[1] - p[1]) >= 2.2 * r_px);
        let inside =
            p[0] > r_px && p[1] > r_px && p[0] < cam.width as f64 - 1.0 - r_px && p[1] < cam.height as f64 - 1.0 - r_px;
        if apart && inside {
            tally.visible += 1;
        }
    }
    for o in &det.observations {
        let Some(k) = o.bb_index else { continue };
        let e = (o.centre_px[0] - proj[k][0]).hypot(o.centre_px[1] - proj[k][1]);
        if e > 3.0 {
            tally.wrong += 1;
        } else {
            tally.found += 1;
            tally.errors.push(e);
        }
    }
    Ok(det.observations)
}

struct PnpContext<'a> {
    imager: Option<&'a ImageSimulator>,
    tally: DetectorTally,
}

fn pnp_pose(
    s: &SimulationSettings,
    scene: &Scene,
    truth: &Pose<Carm, Device>,
    rng: &mut StdRng,
    ctx: &mut PnpContext<'_>,
    what: &'static str,
    index: usize,
) -> Result<(Pose<Carm, Device>, f64), SimulationError> {
    if let Some(imager) = ctx.imager {
        let photon_seed: u64 = rng.random();
        let observations = detected_observations(s, scene, truth, imager, photon_seed, (what, index), &mut ctx.tally)?;
        let r = device_pose_from_bbs(&s.camera, &scene.bbs, &observations, &BbPnpSettings::default())
            .map_err(|source| SimulationError::Pnp { what, index, source })?;
        return Ok((r.pose, r.rms_px));
    }
    let observations: Vec<BbObservation> = scene
        .bbs
        .iter()
        .enumerate()
        .map(|(k, b)| BbObservation {
            centre_px: project_noisy(&s.camera, &truth.transform_point(b), s.bb_noise_px, rng),
            bb_index: Some(k),
            confidence: 1.0,
        })
        .collect();
    let r = device_pose_from_bbs(&s.camera, &scene.bbs, &observations, &BbPnpSettings::default())
        .map_err(|source| SimulationError::Pnp { what, index, source })?;
    Ok((r.pose, r.rms_px))
}

fn pose_error<A: foramen_geometry::Frame, B: foramen_geometry::Frame>(
    est: &Pose<A, B>,
    truth: &Pose<A, B>,
) -> (f64, f64) {
    let (t, r) = truth.difference(est);
    (r.to_degrees(), t)
}

/// Runs the simulated calibration (see the module docs).
///
/// # Errors
///
/// [`SimulationError`]: invalid settings, or a PnP, hand-eye or needle failure.
pub fn run(settings: &SimulationSettings) -> Result<SimulationReport, SimulationError> {
    run_with_progress(settings, &mut |_, _| {})
}

/// [`run`], calling `progress(done, total)` after each image (stations, then needle images).
///
/// # Errors
///
/// As [`run`].
pub fn run_with_progress(
    settings: &SimulationSettings,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<SimulationReport, SimulationError> {
    check(settings)?;
    let imager = match settings.bb_source {
        BbSource::Gaussian => None,
        BbSource::Images { background } => {
            Some(ImageSimulator::new(background).map_err(|e| SimulationError::Device(e.to_string()))?)
        }
    };
    let mut ctx = PnpContext {
        imager: imager.as_ref(),
        tally: DetectorTally::default(),
    };
    let total_images = settings.configurations + settings.needle_images;
    let s = settings;
    let mut rng = StdRng::seed_from_u64(s.seed);
    let design = DeviceDesign::default();
    let axis = design.needle_axis();
    let bbs: Vec<Point<Device>> = design.bb_centres.iter().map(|c| Point::from_array(*c)).collect();
    let tip = axis.point_at(s.needle_protrusion_mm);
    let base = axis.entry;
    let n_bb = bbs.len() as f64;
    let centroid = bbs.iter().fold(Vector3::zeros(), |a, b| a + b.coords.coords) / n_bb;
    let centre = Point::<Device>::from_array(((centroid + tip.coords.coords) * 0.5).into());
    let scene = Scene { bbs, tip, base, centre };

    // 1. Ground truth.
    let x_dev: Pose<DeviceMarker, Device> = random_pose(&mut rng, 80.0);
    let y_dev: Pose<Tracker, Carm> = random_pose(&mut rng, 1500.0);
    let x_rob: Pose<Flange, DeviceMarker> = random_pose(&mut rng, 150.0);
    let y_rob: Pose<RobotBase, Tracker> = random_pose(&mut rng, 2000.0);
    let (x_dev, x_rob, y_rob) = match &s.truth {
        Some(t) => (t.marker_from_device, t.flange_from_marker, t.robot_base_from_tracker),
        None => (x_dev, x_rob, y_rob),
    };

    // 2. Stations.
    let n = s.configurations;
    let mut truth_carm = Vec::with_capacity(n);
    let mut marker_meas: Vec<Pose<Tracker, DeviceMarker>> = Vec::with_capacity(n);
    let mut flange_meas: Vec<Pose<RobotBase, Flange>> = Vec::with_capacity(n);
    let mut pnp_poses: Vec<Pose<Carm, Device>> = Vec::with_capacity(n);
    let mut pnp_rms = 0.0;
    for i in 0..n {
        let carm_dev = draw_device_pose(&mut rng, s, &scene)?;
        let tracker_marker = y_dev * carm_dev * x_dev.inverse();
        let base_flange = y_rob * tracker_marker * x_rob.inverse();
        marker_meas.push(noisy(
            &tracker_marker,
            &mut rng,
            s.tracker_translation_rms_mm,
            s.tracker_rotation_rms_deg,
        ));
        flange_meas.push(noisy(
            &base_flange,
            &mut rng,
            s.robot_translation_rms_mm,
            s.robot_rotation_rms_deg,
        ));
        let (pose, rms) = pnp_pose(s, &scene, &carm_dev, &mut rng, &mut ctx, "station", i)?;
        progress(i + 1, total_images);
        pnp_poses.push(pose);
        pnp_rms += rms / n as f64;
        truth_carm.push(carm_dev);
    }

    // 3. Needle images.
    let mut observations = Vec::with_capacity(s.needle_images);
    for k in 0..s.needle_images {
        let carm_dev = draw_device_pose(&mut rng, s, &scene)?;
        let (pose, _) = pnp_pose(s, &scene, &carm_dev, &mut rng, &mut ctx, "needle image", k)?;
        progress(n + k + 1, total_images);
        let tip_px = project_noisy(
            &s.camera,
            &carm_dev.transform_point(&scene.tip),
            s.needle_point_noise_px,
            &mut rng,
        );
        let base_px = project_noisy(
            &s.camera,
            &carm_dev.transform_point(&scene.base),
            s.needle_point_noise_px,
            &mut rng,
        );
        observations.push(NeedleObservation {
            tip_px,
            base_px,
            carm_from_device: pose,
        });
    }
    let needle = calibrate_needle(&s.camera, &observations, &s.needle)?;

    // 4. Hand-eye.
    let device =
        handeye::calibrate(&marker_meas, &pnp_poses, &s.hand_eye).map_err(|source| SimulationError::HandEye {
            which: "device",
            source,
        })?;
    let robot = handeye::calibrate(&flange_meas, &marker_meas, &s.hand_eye)
        .map_err(|source| SimulationError::HandEye { which: "robot", source })?;

    // 5. Checks.
    let tip_cal = needle.tip.position;
    let stations: Vec<chain::Station> = pnp_poses.iter().copied().zip(marker_meas.iter().copied()).collect();
    let solver = |d: &HandEyeEstimate<Tracker, DeviceMarker, Carm, Device>,
                  r: &HandEyeEstimate<RobotBase, Flange, Tracker, DeviceMarker>| {
        let errors = chain::eq6_tip_errors(&stations, &d.x, &tip_cal);
        let via_y: Vec<Pose<Carm, Device>> = (0..n)
            .map(|i| chain::carm_from_device_via_tracker(&d.y, &marker_meas[i], &d.x))
            .collect();
        let via_tracker: Vec<f64> = (0..n)
            .map(|i| {
                via_y[i]
                    .transform_point(&tip_cal)
                    .distance(&pnp_poses[i].transform_point(&tip_cal))
            })
            .collect();
        let vs_truth: Vec<f64> = (0..n)
            .map(|i| {
                via_y[i]
                    .transform_point(&tip_cal)
                    .distance(&truth_carm[i].transform_point(&scene.tip))
            })
            .collect();
        let (dr, dt) = pose_error(&d.x, &x_dev);
        let (rr, rt) = pose_error(&r.x, &x_rob);
        SolverReport {
            tip_error_mm: MeanStd::of(&errors),
            tip_error_via_tracker_mm: MeanStd::of(&via_tracker),
            tip_error_vs_truth_mm: MeanStd::of(&vs_truth),
            device_x_rotation_deg: dr,
            device_x_translation_mm: dt,
            robot_x_rotation_deg: rr,
            robot_x_translation_mm: rt,
        }
    };
    let park_martin = solver(&device.park_martin, &robot.park_martin);
    let daniilidis = solver(&device.daniilidis, &robot.daniilidis);
    let refined = match (&device.refined, &robot.refined) {
        (Some(d), Some(r)) => Some(solver(d, r)),
        _ => None,
    };
    // The eq. 6 errors of the estimate the calibration keeps (the refined one, else Daniilidis').
    let kept_tip_errors = chain::eq6_tip_errors(&stations, &device.best().x, &tip_cal);
    let calibration = Calibration::from_results(
        &needle,
        &device,
        &robot,
        Some(&kept_tip_errors),
        Provenance {
            date: s.date.clone(),
            data_source: "simulation".to_string(),
            seeds: vec![s.seed],
            software: format!("foramen-calibration {}", env!("CARGO_PKG_VERSION")),
            notes: "foramen_calibration::simulate::run".to_string(),
        },
    );
    let chain_errors: Vec<f64> = (0..n)
        .map(|i| {
            let predicted = chain::tip_in_robot_base(&flange_meas[i], &calibration);
            let truth = (y_rob * y_dev * truth_carm[i]).transform_point(&scene.tip);
            predicted.distance(&truth)
        })
        .collect();
    Ok(SimulationReport {
        settings: s.clone(),
        needle_tip_residual_mm: MeanStd {
            mean: needle.tip.mean_mm,
            std: needle.tip.std_mm,
            max: needle.tip.max_mm,
        },
        needle_base_residual_mm: MeanStd {
            mean: needle.base.mean_mm,
            std: needle.base.std_mm,
            max: needle.base.max_mm,
        },
        needle_tip_residual_px: MeanStd::of(&needle.tip.residuals_px),
        needle_tip_error_mm: needle.tip.position.distance(&scene.tip),
        needle_base_error_mm: needle.base.position.distance(&scene.base),
        pnp_rms_px: pnp_rms,
        detector: ctx.imager.map(|_| {
            let t = &ctx.tally;
            let rms = libm::sqrt(t.errors.iter().map(|e| e * e).sum::<f64>() / t.errors.len().max(1) as f64);
            DetectorReport {
                visible: t.visible,
                found: t.found,
                wrong: t.wrong,
                centre_error_px: MeanStd::of(&t.errors),
                centre_error_rms_px: rms,
            }
        }),
        park_martin,
        daniilidis,
        refined,
        robot_chain_tip_error_mm: MeanStd::of(&chain_errors),
        calibration,
    })
}
