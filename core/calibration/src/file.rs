//! The calibration file: a versioned JSON record of the needle points, the two hand-eye
//! transforms, their residual summaries and where they came from.
//!
//! Poses are written as `{"to": "RB", "from": "Tracker", "translation": [x, y, z],
//! "rotation_wxyz": [w, x, y, z]}` (mm; `to`/`from` the frames' short names,
//! [`foramen_geometry::Frame::NAME`]: the pose maps `from` coordinates into `to`) and points
//! as `[x, y, z]` (mm, device frame), in serde_json's shortest round-trip decimal form.
//! A file written and read back agrees to within a few ulps, not bit for bit: the workspace's
//! serde_json parses floats with its fast (not correctly rounded) parser — its
//! `float_roundtrip` feature is off, and enabling it here would change every crate's parsing
//! through feature unification — and loading renormalises each quaternion exactly.
//! [`Calibration::from_json`] checks,
//! in this order, and names the field and the values on failure:
//!
//! 1. the text is JSON with a `version` this build reads ([`CALIBRATION_VERSION`]), before any
//!    other field is looked at, so that a future format is reported as such;
//! 2. the fields parse;
//! 3. every pose declares the frames its field stands for, so that the file's poses chain
//!    `RB ← Tracker` (robot hand-eye `Y`), `Flange ← DF` (robot hand-eye `X`), `D ← DF`
//!    (device hand-eye `X⁻¹`) and the needle points lie in `D` — an inverted or misplaced
//!    transform is refused by field ([`CalibrationFileError::FramesDoNotChain`]);
//! 4. every pose is a proper rigid transform (finite, unit quaternion within
//!    [`foramen_geometry::pose::UNIT_QUATERNION_TOLERANCE`]) and every point finite;
//! 5. every residual is finite and ≥ 0 and within the [`CalibrationBounds`].
//!
//! [`Calibration::to_controller`] turns a loaded calibration into the controller's
//! [`foramen_controller::config::Calibration`] (typed poses throughout).
//!
//! Version history: 1 — needle, `device_from_marker`, `flange_from_marker`; 2 — adds
//! `robot_base_from_tracker` (without which the controller's chain does not close) and the
//! declared frames of every pose. Version 1 files are refused (recalibrate or add the fields).

use std::path::{Path, PathBuf};

use foramen_geometry::{
    Carm, Device, DeviceMarker, Flange, Frame, NeedleTip, Point, Pose, PoseError, RawPose, RobotBase, Tracker,
};
use serde::{Deserialize, Serialize};

use crate::handeye::{HandEyeCalibration, ResidualSummary};
use crate::needle::{NeedleCalibration, PointEstimate};

/// The calibration file format version this build writes and reads.
pub const CALIBRATION_VERSION: u32 = 2;

/// The calibrated needle in the device frame `D` (mm).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedlePoints {
    /// The needle tip.
    pub tip: Point<Device>,
    /// The needle base.
    pub base: Point<Device>,
}

/// Summary of one needle point's per-image 2D residuals.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleResidualSummary {
    /// Images.
    pub count: usize,
    /// Mean residual at the detector (mm).
    pub mean_mm: f64,
    /// Sample standard deviation (mm).
    pub std_mm: f64,
    /// Largest residual (mm).
    pub max_mm: f64,
    /// Mean residual (pixels).
    pub mean_px: f64,
}

/// Residual summaries of one hand-eye calibration.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct HandEyeResidualSummary {
    /// `A_ij X = X B_ij` per motion.
    pub motions: ResidualSummary,
    /// `A_i X = Y B_i` per station.
    pub poses: ResidualSummary,
}

/// The eq. 6 check: needle-tip distance between the chain's prediction and PnP (mm).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TipErrorSummary {
    /// Stations compared (the reference station excluded).
    pub count: usize,
    /// Mean (mm).
    pub mean_mm: f64,
    /// Sample standard deviation (mm).
    pub std_mm: f64,
    /// Largest (mm).
    pub max_mm: f64,
}

/// All residual summaries of a calibration.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationResiduals {
    /// Needle tip reprojection.
    pub needle_tip: NeedleResidualSummary,
    /// Needle base reprojection.
    pub needle_base: NeedleResidualSummary,
    /// Device hand-eye (`T^{Tracker}_{DF} · T^{DF}_D = Y · T^{Carm}_D`).
    pub device_hand_eye: HandEyeResidualSummary,
    /// Robot hand-eye (`T^{RB}_{Flange} · T^{Flange}_{DF} = Y · T^{Tracker}_{DF}`).
    pub robot_hand_eye: HandEyeResidualSummary,
    /// The eq. 6 tip check, where it was computed.
    pub tip_error: Option<TipErrorSummary>,
}

/// Where a calibration came from. The date is given by the caller (never read from the clock),
/// so the same data give the same file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    /// Date (and time) of the calibration, as given by the caller.
    pub date: String,
    /// The data: a directory, a session id, or `"simulation"`.
    pub data_source: String,
    /// Every seed that entered the result.
    pub seeds: Vec<u64>,
    /// The software that wrote the file.
    pub software: String,
    /// Free text.
    pub notes: String,
}

/// A complete system calibration (paper §II-B).
#[derive(Clone, Debug, PartialEq)]
pub struct Calibration {
    /// File format version ([`CALIBRATION_VERSION`]).
    pub version: u32,
    /// The needle in `D`.
    pub needle: NeedlePoints,
    /// `T^D_{DF}`: the marker body in the device-model frame.
    pub device_from_marker: Pose<Device, DeviceMarker>,
    /// `T^{Flange}_{DF}`: the marker body in the robot flange frame.
    pub flange_from_marker: Pose<Flange, DeviceMarker>,
    /// `T^{RB}_{Tracker}`: the tracker in the robot base (the robot hand-eye's `Y`; valid while
    /// neither moves).
    pub robot_base_from_tracker: Pose<RobotBase, Tracker>,
    /// Residual summaries.
    pub residuals: CalibrationResiduals,
    /// Provenance.
    pub provenance: Provenance,
}

/// A pose as written: its frames' names, then the raw transform.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct FramedPose {
    to: String,
    from: String,
    translation: [f64; 3],
    rotation_wxyz: [f64; 4],
}

impl FramedPose {
    fn of<To: Frame, From: Frame>(p: &Pose<To, From>) -> Self {
        let raw = p.to_raw();
        Self {
            to: To::NAME.to_string(),
            from: From::NAME.to_string(),
            translation: raw.translation,
            rotation_wxyz: raw.rotation_wxyz,
        }
    }
}

#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct WireNeedle {
    frame: String,
    tip: [f64; 3],
    base: [f64; 3],
}

/// The wire form: poses raw with their declared frames, so that a bad one is reported by field.
#[derive(Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
struct CalibrationWire {
    version: u32,
    needle: WireNeedle,
    device_from_marker: FramedPose,
    flange_from_marker: FramedPose,
    robot_base_from_tracker: FramedPose,
    residuals: CalibrationResiduals,
    provenance: Provenance,
}

impl Serialize for Calibration {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        CalibrationWire {
            version: self.version,
            needle: WireNeedle {
                frame: Device::NAME.to_string(),
                tip: self.needle.tip.to_array(),
                base: self.needle.base.to_array(),
            },
            device_from_marker: FramedPose::of(&self.device_from_marker),
            flange_from_marker: FramedPose::of(&self.flange_from_marker),
            robot_base_from_tracker: FramedPose::of(&self.robot_base_from_tracker),
            residuals: self.residuals,
            provenance: self.provenance.clone(),
        }
        .serialize(s)
    }
}

/// The largest residuals a calibration may have to be loaded. The defaults accept the paper's
/// calibration (needle 0.6 ± 0.5 mm, eq. 6 tip error 2.5 ± 1.6 mm) with margin and reject
/// a calibration that is clearly broken.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CalibrationBounds {
    /// Largest mean needle tip or base reprojection residual (mm at the detector).
    pub needle_mean_mm: f64,
    /// Largest single needle reprojection residual (mm).
    pub needle_max_mm: f64,
    /// Largest RMS rotation residual of either hand-eye's station closure (deg).
    pub hand_eye_rotation_rms_deg: f64,
    /// Largest RMS translation residual of either hand-eye's station closure (mm).
    pub hand_eye_translation_rms_mm: f64,
    /// Largest mean eq. 6 tip error (mm).
    pub tip_error_mean_mm: f64,
}

impl Default for CalibrationBounds {
    /// Needle mean 1.5 mm, max 3 mm; hand-eye RMS 1° and 3 mm; eq. 6 mean 4 mm.
    fn default() -> Self {
        Self {
            needle_mean_mm: 1.5,
            needle_max_mm: 3.0,
            hand_eye_rotation_rms_deg: 1.0,
            hand_eye_translation_rms_mm: 3.0,
            tip_error_mean_mm: 4.0,
        }
    }
}

/// Why a calibration file could not be written or loaded.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The text is not JSON or its fields do not match the calibration's.
    #[error("{origin}: not a calibration file: {source}")]
    Json {
        /// The file (or `"<string>"`).
        origin: String,
        /// The parser's error (with line and column).
        #[source]
        source: serde_json::Error,
    },
    /// The `version` is missing or not one this build reads.
    #[error("{origin}: calibration file version {found} is not supported (this build reads version {supported})")]
    UnknownVersion {
        /// The file (or `"<string>"`).
        origin: String,
        /// The version field as found (JSON text; `"missing"` when absent).
        found: String,
        /// The version this build reads.
        supported: u32,
    },
    /// A pose field is not a proper rigid transform.
    #[error(
        "{origin}: {field} is not a rigid transform ({reason}): translation {translation:?}, rotation_wxyz {rotation_wxyz:?}"
    )]
    BadPose {
        /// The file (or `"<string>"`).
        origin: String,
        /// The field.
        field: &'static str,
        /// Its translation.
        translation: [f64; 3],
        /// Its quaternion.
        rotation_wxyz: [f64; 4],
        /// What is wrong.
        reason: PoseError,
    },
    /// A pose's declared frames are not those of its field (an inverted or misplaced
    /// transform), or the needle points are not declared in the device frame.
    #[error(
        "{origin}: {field} maps {declared}, but the chain needs {expected} there (inverted or misplaced transform?)"
    )]
    FramesDoNotChain {
        /// The file (or `"<string>"`).
        origin: String,
        /// The field.
        field: &'static str,
        /// The frames as declared (`"from → to"`).
        declared: String,
        /// The frames the chain needs there.
        expected: String,
    },
    /// The needle tip and base coincide, so the needle has no axis.
    #[error("{origin}: needle.tip and needle.base coincide ({tip:?}): the needle has no axis")]
    NeedleWithoutAxis {
        /// The file (or `"<string>"`).
        origin: String,
        /// The tip (mm, `D`).
        tip: [f64; 3],
    },
    /// A point or residual is NaN, infinite or negative.
    #[error("{origin}: {field} = {value} is not a finite, non-negative value")]
    BadValue {
        /// The file (or `"<string>"`).
        origin: String,
        /// The field (dotted path).
        field: String,
        /// The value.
        value: f64,
    },
    /// A residual exceeds its configured bound.
    #[error("{origin}: {field} = {value} exceeds the bound {bound} (CalibrationBounds::{bound_name})")]
    ResidualOutOfBounds {
        /// The file (or `"<string>"`).
        origin: String,
        /// The field (dotted path).
        field: String,
        /// The value.
        value: f64,
        /// The bound.
        bound: f64,
        /// Which bound.
        bound_name: &'static str,
    },
    /// A bound is NaN or negative.
    #[error("invalid calibration bounds: {0}")]
    InvalidBounds(&'static str),
}

/// One residual check: the field, its value, and its bound with the bound's name (if bounded).
type Check = (String, f64, Option<(f64, &'static str)>);

fn needle_summary(p: &PointEstimate) -> NeedleResidualSummary {
    NeedleResidualSummary {
        count: p.residuals_mm.len(),
        mean_mm: p.mean_mm,
        std_mm: p.std_mm,
        max_mm: p.max_mm,
        mean_px: p.mean_px,
    }
}

impl Calibration {
    /// Assembles a calibration from the three calibrations' results, keeping each hand-eye's
    /// [`HandEyeCalibration::best`] estimate: `device_from_marker` is the inverse of the device
    /// calibration's `X = T^{DF}_D`, `flange_from_marker` the robot calibration's `X`,
    /// `robot_base_from_tracker` its `Y`.
    /// `tip_errors` are the eq. 6 distances of the kept device estimate
    /// ([`crate::chain::eq6_tip_errors`]), where they were computed.
    #[must_use]
    pub fn from_results(
        needle: &NeedleCalibration,
        device: &HandEyeCalibration<Tracker, DeviceMarker, Carm, Device>,
        robot: &HandEyeCalibration<RobotBase, Flange, Tracker, DeviceMarker>,
        tip_errors: Option<&[f64]>,
        provenance: Provenance,
    ) -> Self {
        let d = device.best();
        let r = robot.best();
        let tip_error = tip_errors.map(|e| {
            let s = crate::linalg::stats(e);
            TipErrorSummary {
                count: e.len(),
                mean_mm: s.mean,
                std_mm: s.std,
                max_mm: s.max,
            }
        });
        Self {
            version: CALIBRATION_VERSION,
            needle: NeedlePoints {
                tip: needle.tip.position,
                base: needle.base.position,
            },
            device_from_marker: d.x.inverse(),
            flange_from_marker: r.x,
            robot_base_from_tracker: r.y,
            residuals: CalibrationResiduals {
                needle_tip: needle_summary(&needle.tip),
                needle_base: needle_summary(&needle.base),
                device_hand_eye: HandEyeResidualSummary {
                    motions: d.motion_residuals.summary,
                    poses: d.pose_residuals.summary,
                },
                robot_hand_eye: HandEyeResidualSummary {
                    motions: r.motion_residuals.summary,
                    poses: r.pose_residuals.summary,
                },
                tip_error,
            },
            provenance,
        }
    }

    /// The controller's calibration of the chain (paper Fig. 3a) from this file, typed
    /// throughout: `rb_from_tracker` = `robot_base_from_tracker`, `flange_from_marker` as is,
    /// `marker_from_device` = `device_from_marker⁻¹`, and `marker_from_tip` =
    /// `marker_from_device · T^D_{Tip}` with `T^D_{Tip}` the calibrated needle
    /// ([`crate::chain::needle_pose`]: origin at the tip, +z from the base to the tip).
    ///
    /// # Errors
    ///
    /// [`CalibrationFileError::NeedleWithoutAxis`] when the needle tip and base coincide.
    pub fn to_controller(&self) -> Result<foramen_controller::config::Calibration, CalibrationFileError> {
        let device_from_tip: Pose<Device, NeedleTip> =
            crate::chain::needle_pose(self).ok_or_else(|| CalibrationFileError::NeedleWithoutAxis {
                origin: self.provenance.data_source.clone(),
                tip: self.needle.tip.to_array(),
            })?;
        let marker_from_device: Pose<DeviceMarker, Device> = self.device_from_marker.inverse();
        Ok(foramen_controller::config::Calibration {
            rb_from_tracker: self.robot_base_from_tracker.to_raw(),
            flange_from_marker: self.flange_from_marker.to_raw(),
            marker_from_device: marker_from_device.to_raw(),
            marker_from_tip: (marker_from_device * device_from_tip).to_raw(),
        })
    }

    /// The JSON text (pretty-printed).
    #[must_use]
    pub fn to_json(&self) -> String {
        // Serialising plain structs of numbers, strings and vectors cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Writes the JSON file.
    ///
    /// # Errors
    ///
    /// [`CalibrationFileError::Io`] when the file cannot be written.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), CalibrationFileError> {
        let path = path.as_ref();
        std::fs::write(path, self.to_json() + "\n").map_err(|source| CalibrationFileError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads and checks a calibration file (see the module docs).
    ///
    /// # Errors
    ///
    /// Any [`CalibrationFileError`].
    pub fn load(path: impl AsRef<Path>, bounds: &CalibrationBounds) -> Result<Self, CalibrationFileError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| CalibrationFileError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string(), bounds)
    }

    /// Checks a calibration given as JSON text (see the module docs).
    ///
    /// # Errors
    ///
    /// Any [`CalibrationFileError`] but `Io`.
    pub fn from_json(text: &str, bounds: &CalibrationBounds) -> Result<Self, CalibrationFileError> {
        Self::parse(text, "<string>", bounds)
    }

    /// [`Calibration::from_json`] with the errors naming `origin` (e.g. the file the text was
    /// read from) instead of `"<string>"`.
    ///
    /// # Errors
    ///
    /// Any [`CalibrationFileError`] but `Io`.
    pub fn from_json_named(text: &str, origin: &str, bounds: &CalibrationBounds) -> Result<Self, CalibrationFileError> {
        Self::parse(text, origin, bounds)
    }

    fn parse(text: &str, origin: &str, bounds: &CalibrationBounds) -> Result<Self, CalibrationFileError> {
        check_bounds(bounds)?;
        let json_err = |source| CalibrationFileError::Json {
            origin: origin.to_string(),
            source,
        };
        let value: serde_json::Value = serde_json::from_str(text).map_err(json_err)?;
        let version = value.get("version");
        if version.and_then(serde_json::Value::as_u64) != Some(u64::from(CALIBRATION_VERSION)) {
            return Err(CalibrationFileError::UnknownVersion {
                origin: origin.to_string(),
                found: version.map_or_else(|| "missing".to_string(), ToString::to_string),
                supported: CALIBRATION_VERSION,
            });
        }
        let wire: CalibrationWire = serde_json::from_value(value).map_err(json_err)?;
        let device_from_marker = framed(origin, "device_from_marker", &wire.device_from_marker)?;
        let flange_from_marker = framed(origin, "flange_from_marker", &wire.flange_from_marker)?;
        let robot_base_from_tracker = framed(origin, "robot_base_from_tracker", &wire.robot_base_from_tracker)?;
        if wire.needle.frame != Device::NAME {
            return Err(CalibrationFileError::FramesDoNotChain {
                origin: origin.to_string(),
                field: "needle.frame",
                declared: format!("points in {}", wire.needle.frame),
                expected: format!("points in {}", Device::NAME),
            });
        }
        let bad = |field: String, value: f64| CalibrationFileError::BadValue {
            origin: origin.to_string(),
            field,
            value,
        };
        for (name, p) in [("needle.tip", wire.needle.tip), ("needle.base", wire.needle.base)] {
            for (k, v) in p.iter().enumerate() {
                if !v.is_finite() {
                    return Err(bad(format!("{name}[{k}]"), *v));
                }
            }
        }
        let cal = Self {
            version: wire.version,
            needle: NeedlePoints {
                tip: Point::from_array(wire.needle.tip),
                base: Point::from_array(wire.needle.base),
            },
            device_from_marker,
            flange_from_marker,
            robot_base_from_tracker,
            residuals: wire.residuals,
            provenance: wire.provenance,
        };
        cal.check_residuals(origin, bounds)?;
        Ok(cal)
    }

    /// Checks the residuals against the bounds (also usable on a freshly computed calibration).
    ///
    /// # Errors
    ///
    /// [`CalibrationFileError::BadValue`] or [`CalibrationFileError::ResidualOutOfBounds`]
    /// naming the field.
    pub fn check_residuals(&self, origin: &str, bounds: &CalibrationBounds) -> Result<(), CalibrationFileError> {
        check_bounds(bounds)?;
        let r = &self.residuals;
        let mut checks: Vec<Check> = Vec::new();
        for (name, n) in [("needle_tip", &r.needle_tip), ("needle_base", &r.needle_base)] {
            checks.push((
                format!("residuals.{name}.mean_mm"),
                n.mean_mm,
                Some((bounds.needle_mean_mm, "needle_mean_mm")),
            ));
            checks.push((format!("residuals.{name}.std_mm"), n.std_mm, None));
            checks.push((
                format!("residuals.{name}.max_mm"),
                n.max_mm,
                Some((bounds.needle_max_mm, "needle_max_mm")),
            ));
            checks.push((format!("residuals.{name}.mean_px"), n.mean_px, None));
        }
        for (name, h) in [
            ("device_hand_eye", &r.device_hand_eye),
            ("robot_hand_eye", &r.robot_hand_eye),
        ] {
            for (part, s) in [("motions", &h.motions), ("poses", &h.poses)] {
                let is_poses = part == "poses";
                checks.push((
                    format!("residuals.{name}.{part}.rotation_rms_deg"),
                    s.rotation_rms_deg,
                    is_poses.then_some((bounds.hand_eye_rotation_rms_deg, "hand_eye_rotation_rms_deg")),
                ));
                checks.push((
                    format!("residuals.{name}.{part}.rotation_max_deg"),
                    s.rotation_max_deg,
                    None,
                ));
                checks.push((
                    format!("residuals.{name}.{part}.translation_rms_mm"),
                    s.translation_rms_mm,
                    is_poses.then_some((bounds.hand_eye_translation_rms_mm, "hand_eye_translation_rms_mm")),
                ));
                checks.push((
                    format!("residuals.{name}.{part}.translation_max_mm"),
                    s.translation_max_mm,
                    None,
                ));
            }
        }
        if let Some(t) = &r.tip_error {
            checks.push((
                "residuals.tip_error.mean_mm".to_string(),
                t.mean_mm,
                Some((bounds.tip_error_mean_mm, "tip_error_mean_mm")),
            ));
            checks.push(("residuals.tip_error.std_mm".to_string(), t.std_mm, None));
            checks.push(("residuals.tip_error.max_mm".to_string(), t.max_mm, None));
        }
        for (field, value, bound) in checks {
            if !(value.is_finite() && value >= 0.0) {
                return Err(CalibrationFileError::BadValue {
                    origin: origin.to_string(),
                    field,
                    value,
                });
            }
            if let Some((b, bound_name)) = bound
                && value > b
            {
                return Err(CalibrationFileError::ResidualOutOfBounds {
                    origin: origin.to_string(),
                    field,
                    value,
                    bound: b,
                    bound_name,
                });
            }
        }
        Ok(())
    }
}

/// A pose field: its declared frames checked against the field's, then its rigidity.
fn framed<To: Frame, From: Frame>(
    origin: &str,
    field: &'static str,
    p: &FramedPose,
) -> Result<Pose<To, From>, CalibrationFileError> {
    if p.to != To::NAME || p.from != From::NAME {
        return Err(CalibrationFileError::FramesDoNotChain {
            origin: origin.to_string(),
            field,
            declared: format!("{} → {}", p.from, p.to),
            expected: format!("{} → {}", From::NAME, To::NAME),
        });
    }
    RawPose::<To, From>::new(p.translation, p.rotation_wxyz)
        .validate()
        .map_err(|reason| CalibrationFileError::BadPose {
            origin: origin.to_string(),
            field,
            translation: p.translation,
            rotation_wxyz: p.rotation_wxyz,
            reason,
        })
}

fn check_bounds(b: &CalibrationBounds) -> Result<(), CalibrationFileError> {
    let all = [
        (b.needle_mean_mm, "needle_mean_mm must be ≥ 0 (and not NaN)"),
        (b.needle_max_mm, "needle_max_mm must be ≥ 0 (and not NaN)"),
        (
            b.hand_eye_rotation_rms_deg,
            "hand_eye_rotation_rms_deg must be ≥ 0 (and not NaN)",
        ),
        (
            b.hand_eye_translation_rms_mm,
            "hand_eye_translation_rms_mm must be ≥ 0 (and not NaN)",
        ),
        (b.tip_error_mean_mm, "tip_error_mean_mm must be ≥ 0 (and not NaN)"),
    ];
    for (v, msg) in all {
        if !(v >= 0.0) {
            return Err(CalibrationFileError::InvalidBounds(msg));
        }
    }
    Ok(())
}
