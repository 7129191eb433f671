//! `foramen calibrate`: the system calibration (paper §II-B) from files — `needle` (eq. 5)
//! and `hand-eye` (both hand-eye calibrations, with the needle result the calibration file) —
//! and `--simulate`, the full calibration in the simulated operating room with the paper's
//! figures beside ours. docs/calibration.md documents the file formats.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};
use std::process::ExitCode;

use foramen_calibration::bb::{BbObservation, BbPnpSettings, device_pose_from_bbs};
use foramen_calibration::chain;
use foramen_calibration::detect::{DetectSettings, detect_bbs};
use foramen_calibration::file::{Calibration, Provenance};
use foramen_calibration::handeye::{self, HandEyeCalibration, HandEyeEstimate, HandEyeSettings};
use foramen_calibration::needle::{NeedleCalibration, NeedleObservation, NeedleSettings, calibrate_needle};
use foramen_calibration::simulate::{BbSource, SimulationReport, SimulationSettings, run_with_progress};
use foramen_calibration::synthetic::Background;
use foramen_geometry::{Carm, Device, DeviceMarker, Flange, Frame, Point, Pose, RobotBase, Tracker};
use foramen_imaging::CarmGeometry;
use foramen_imaging::device::{DeviceDesign, DeviceSidecar};
use foramen_imaging::xray_io::{PixelMeaning, read_xray};
use indicatif::{ProgressBar, ProgressStyle};
use serde::{Deserialize, Serialize};

/// The input file format version this build reads.
pub const INPUT_VERSION: u32 = 1;

/// Arguments of `foramen calibrate`.
#[derive(clap::Args, Debug)]
#[command(args_conflicts_with_subcommands = true)]
pub struct CalibrateArgs {
    #[command(subcommand)]
    command: Option<CalibrateCmd>,
    /// Run the full calibration in the simulated operating room (tracker 0.25 mm RMS, robot
    /// 0.05 mm, 30 stations, 6 needle images) and print the paper's figures beside ours.
    #[arg(long)]
    simulate: bool,
    /// Seed of the simulation.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Where the BB centres come from: `gaussian` (projections + 0.5 px noise), `images`
    /// (rendered images, automatic detection) or `both` (both runs; the file from `images`).
    #[arg(long, default_value = "both")]
    bbs: String,
    /// Write the calibration file (JSON) here.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(clap::Subcommand, Debug)]
enum CalibrateCmd {
    /// Needle calibration (eq. 5) from ≥ 6 images: writes the needle points (JSON).
    Needle {
        /// The needle images file (docs/calibration.md).
        input: PathBuf,
        /// Write the result here (default `needle.json` beside the input).
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Both hand-eye calibrations from the stations; with `--needle`, the calibration file.
    HandEye {
        /// The stations file (docs/calibration.md).
        input: PathBuf,
        /// The needle result of `foramen calibrate needle`.
        #[arg(long)]
        needle: Option<PathBuf>,
        /// Write the calibration file here (default `calibration.json` beside the input; needs
        /// `--needle`).
        #[arg(long)]
        out: Option<PathBuf>,
    },
}

/// Why a calibration from files failed.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// A file is not valid JSON of its format (serde names the field, line and column).
    #[error("{path}: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error.
        #[source]
        source: serde_json::Error,
    },
    /// A file parses but its content is unusable; the text names the field.
    #[error("{path}: {reason}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A calibration step failed.
    #[error("{0}")]
    Calibration(String),
}

/// BBs of one image: given centres, or an X-ray file whose BBs are detected.
#[derive(Clone, Debug)]
pub enum BbSourceSpec {
    /// Annotated or detected elsewhere.
    Bbs(Vec<BbObservation>),
    /// An X-ray file (`.npy`/`.png` with its JSON sidecar, or DICOM), relative to the input
    /// file; its BBs are detected automatically.
    Image(PathBuf),
}

/// Exactly one of `bbs` and `image`.
fn bb_source(
    bbs: &Option<Vec<BbObservation>>,
    image: &Option<PathBuf>,
    what: &str,
    file: &Path,
) -> Result<BbSourceSpec, CalibrateError> {
    match (bbs, image) {
        (Some(b), None) => Ok(BbSourceSpec::Bbs(b.clone())),
        (None, Some(p)) => Ok(BbSourceSpec::Image(p.clone())),
        _ => Err(CalibrateError::Invalid {
            path: file.to_path_buf(),
            reason: format!("{what}: give exactly one of `bbs` and `image`"),
        }),
    }
}

/// One hand-eye station.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationSpec {
    /// The robot's flange pose `T^{RB}_{Flange}` (forward kinematics).
    pub flange: Pose<RobotBase, Flange>,
    /// The tracker's marker pose `T^{Tracker}_{DF}`.
    pub marker: Pose<Tracker, DeviceMarker>,
    /// The BBs seen in this station's X-ray (or `image`).
    #[serde(default)]
    pub bbs: Option<Vec<BbObservation>>,
    /// The station's X-ray file, whose BBs are detected (or `bbs`).
    #[serde(default)]
    pub image: Option<PathBuf>,
}

/// One needle image.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeedleImageSpec {
    /// The needle tip in the image (pixels).
    pub tip_px: [f64; 2],
    /// The needle base (where it leaves the guide tube) in the image (pixels).
    pub base_px: [f64; 2],
    /// The BBs seen in the image (or `image`).
    #[serde(default)]
    pub bbs: Option<Vec<BbObservation>>,
    /// The X-ray file, whose BBs are detected (or `bbs`).
    #[serde(default)]
    pub image: Option<PathBuf>,
}

/// What both input files share.
#[derive(Clone, Debug)]
struct Common {
    /// The C-arm intrinsics (required unless every image is a file, whose sidecar gives them).
    camera: Option<CarmGeometry>,
    /// A device-model sidecar (BB centres and radius, device frame), relative to the input
    /// file; default: the default design.
    device_sidecar: Option<PathBuf>,
}

/// The `hand-eye` input.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct StationsFile {
    /// The format version ([`INPUT_VERSION`]).
    pub version: u32,
    /// The C-arm intrinsics.
    #[serde(default)]
    pub camera: Option<CarmGeometry>,
    /// A device-model sidecar.
    #[serde(default)]
    pub device_sidecar: Option<PathBuf>,
    /// The stations (≥ 3; the paper used 30).
    pub stations: Vec<StationSpec>,
}

/// The `needle` input.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NeedleFile {
    /// The format version ([`INPUT_VERSION`]).
    pub version: u32,
    /// The C-arm intrinsics.
    #[serde(default)]
    pub camera: Option<CarmGeometry>,
    /// A device-model sidecar.
    #[serde(default)]
    pub device_sidecar: Option<PathBuf>,
    /// The images (≥ 6 by default).
    pub images: Vec<NeedleImageSpec>,
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, CalibrateError> {
    let text = std::fs::read_to_string(path).map_err(|source| CalibrateError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // The version first, so a future format is reported as such.
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|source| CalibrateError::Json {
        path: path.to_path_buf(),
        source,
    })?;
    match v.get("version").and_then(serde_json::Value::as_u64) {
        Some(n) if n == u64::from(INPUT_VERSION) => {}
        other => {
            return Err(CalibrateError::Invalid {
                path: path.to_path_buf(),
                reason: format!("field `version`: {other:?}, this build reads {INPUT_VERSION}"),
            });
        }
    }
    // Parsed again from the text, so that errors carry the line and column.
    serde_json::from_str(&text).map_err(|source| CalibrateError::Json {
        path: path.to_path_buf(),
        source,
    })
}

fn write_text(path: &Path, text: &str) -> Result<(), CalibrateError> {
    std::fs::write(path, text).map_err(|source| CalibrateError::Io {
        path: path.to_path_buf(),
        source,
    })
}

/// The model BBs and radius.
fn model_bbs(common: &Common, dir: &Path, file: &Path) -> Result<(Vec<Point<Device>>, f64), CalibrateError> {
    match &common.device_sidecar {
        None => {
            let d = DeviceDesign::default();
            Ok((
                d.bb_centres.iter().map(|c| Point::from_array(*c)).collect(),
                d.bb_radius_mm,
            ))
        }
        Some(p) => {
            let s = DeviceSidecar::read(&dir.join(p)).map_err(|e| CalibrateError::Invalid {
                path: file.to_path_buf(),
                reason: format!("field `device_sidecar`: {e}"),
            })?;
            Ok((
                s.bb_centres_mm.iter().map(|c| Point::from_array(*c)).collect(),
                s.bb_radius_mm,
            ))
        }
    }
}

/// The device pose of one image (given BBs or detection in the file), and its camera.
fn device_pose(
    spec: &BbSourceSpec,
    common: &Common,
    (bbs, radius): (&[Point<Device>], f64),
    (dir, file, what): (&Path, &Path, &str),
) -> Result<(Pose<Carm, Device>, CarmGeometry, usize), CalibrateError> {
    let invalid = |reason: String| CalibrateError::Invalid {
        path: file.to_path_buf(),
        reason: format!("{what}: {reason}"),
    };
    let (observations, camera) = match spec {
        BbSourceSpec::Bbs(obs) => {
            let camera = common
                .camera
                .ok_or_else(|| invalid("`bbs` given but the file has no `camera`".to_string()))?;
            (obs.clone(), camera)
        }
        BbSourceSpec::Image(p) => {
            let path = dir.join(p);
            let x = read_xray(&path).map_err(|e| invalid(format!("image: {e}")))?;
            let mut image = x.image;
            if x.metadata.values == PixelMeaning::Intensity {
                let n0 = x
                    .metadata
                    .photons_per_pixel
                    .or_else(|| {
                        image
                            .pixels
                            .iter()
                            .copied()
                            .fold(None, |m: Option<f32>, v| Some(m.map_or(v, |m| m.max(v))))
                            .map(f64::from)
                    })
                    .unwrap_or(1.0);
                for v in &mut image.pixels {
                    *v = (-(f64::from(*v).max(1.0) / n0).ln()) as f32;
                }
            }
            let det = detect_bbs(&image, &x.geometry, bbs, radius, None, &DetectSettings::default())
                .map_err(|e| invalid(format!("image {}: BB detection: {e}", path.display())))?;
            tracing::info!(
                image = %path.display(),
                found = det.observations.len(),
                missing = det.missing.len(),
                rms_px = det.rms_px,
                "BBs detected"
            );
            (det.observations, x.geometry)
        }
    };
    let r = device_pose_from_bbs(&camera, bbs, &observations, &BbPnpSettings::default())
        .map_err(|e| invalid(format!("BB PnP: {e}")))?;
    Ok((r.pose, camera, r.num_inliers))
}

/// `foramen calibrate needle`: the needle calibration from a needle file.
///
/// # Errors
/// [`CalibrateError`] naming the file and the field.
pub fn needle_from_file(input: &Path) -> Result<NeedleCalibration, CalibrateError> {
    let f: NeedleFile = read_json(input)?;
    let dir = input.parent().unwrap_or(Path::new("."));
    let common = Common {
        camera: f.camera,
        device_sidecar: f.device_sidecar.clone(),
    };
    let (bbs, radius) = model_bbs(&common, dir, input)?;
    let mut observations = Vec::new();
    let mut camera = None;
    for (i, im) in f.images.iter().enumerate() {
        let what = format!("images[{i}]");
        let spec = bb_source(&im.bbs, &im.image, &what, input)?;
        let (pose, cam, _) = device_pose(&spec, &common, (&bbs, radius), (dir, input, &what))?;
        if camera.is_some_and(|c| c != cam) {
            return Err(CalibrateError::Invalid {
                path: input.to_path_buf(),
                reason: format!("images[{i}]: camera differs from images[0]'s"),
            });
        }
        camera = Some(cam);
        observations.push(NeedleObservation {
            tip_px: im.tip_px,
            base_px: im.base_px,
            carm_from_device: pose,
        });
    }
    let camera = camera.ok_or_else(|| CalibrateError::Invalid {
        path: input.to_path_buf(),
        reason: "field `images` is empty".to_string(),
    })?;
    calibrate_needle(&camera, &observations, &NeedleSettings::default())
        .map_err(|e| CalibrateError::Calibration(format!("{}: needle calibration: {e}", input.display())))
}

/// Both hand-eye calibrations of a stations file.
#[derive(Debug)]
pub struct HandEyeResults {
    /// `T^{DF}_D`, `T^{Tracker}_{Carm}`.
    pub device: HandEyeCalibration<Tracker, DeviceMarker, Carm, Device>,
    /// `T^{Flange}_{DF}`, `T^{RB}_{Tracker}`.
    pub robot: HandEyeCalibration<RobotBase, Flange, Tracker, DeviceMarker>,
    /// The PnP and marker poses per station (for the eq. 6 check).
    pub stations: Vec<chain::Station>,
}

/// `foramen calibrate hand-eye`: both hand-eye calibrations from a stations file.
///
/// # Errors
/// [`CalibrateError`] naming the file and the field.
pub fn hand_eye_from_file(input: &Path) -> Result<HandEyeResults, CalibrateError> {
    let f: StationsFile = read_json(input)?;
    let dir = input.parent().unwrap_or(Path::new("."));
    let common = Common {
        camera: f.camera,
        device_sidecar: f.device_sidecar.clone(),
    };
    let (bbs, radius) = model_bbs(&common, dir, input)?;
    let mut pnp = Vec::new();
    for (i, st) in f.stations.iter().enumerate() {
        let what = format!("stations[{i}]");
        let spec = bb_source(&st.bbs, &st.image, &what, input)?;
        let (pose, _, _) = device_pose(&spec, &common, (&bbs, radius), (dir, input, &what))?;
        pnp.push(pose);
    }
    let markers: Vec<Pose<Tracker, DeviceMarker>> = f.stations.iter().map(|s| s.marker).collect();
    let flanges: Vec<Pose<RobotBase, Flange>> = f.stations.iter().map(|s| s.flange).collect();
    let settings = HandEyeSettings::default();
    let device = handeye::calibrate(&markers, &pnp, &settings).map_err(|e| {
        CalibrateError::Calibration(format!("{}: device hand-eye (markers, PnP): {e}", input.display()))
    })?;
    let robot = handeye::calibrate(&flanges, &markers, &settings).map_err(|e| {
        CalibrateError::Calibration(format!("{}: robot hand-eye (flanges, markers): {e}", input.display()))
    })?;
    Ok(HandEyeResults {
        device,
        robot,
        stations: pnp.into_iter().zip(markers).collect(),
    })
}

fn describe<A: Frame, B: Frame, C: Frame, D: Frame>(name: &str, e: &HandEyeEstimate<A, B, C, D>) -> String {
    let t = e.x.translation();
    let (axis, angle) =
        e.x.rotation()
            .axis_angle()
            .map_or(([0.0; 3], 0.0), |(a, g)| ([a.x, a.y, a.z], g));
    format!(
        "{name}: X translation [{:.3}, {:.3}, {:.3}] mm, rotation {:.3}° about [{:.3}, {:.3}, {:.3}]; AX=YB residual RMS {:.3} mm / {:.4}°",
        t.x,
        t.y,
        t.z,
        angle.to_degrees(),
        axis[0],
        axis[1],
        axis[2],
        e.pose_residuals.summary.translation_rms_mm,
        e.pose_residuals.summary.rotation_rms_deg
    )
}

fn simulate_cmd(args: &CalibrateArgs) -> Result<String, CalibrateError> {
    let sources: Vec<BbSource> = match args.bbs.as_str() {
        "gaussian" => vec![BbSource::Gaussian],
        "images" => vec![BbSource::Images {
            background: Background::SoftTissue,
        }],
        "both" => vec![
            BbSource::Gaussian,
            BbSource::Images {
                background: Background::SoftTissue,
            },
        ],
        other => {
            return Err(CalibrateError::Calibration(format!(
                "--bbs {other}: expected gaussian, images or both"
            )));
        }
    };
    let mut out = String::new();
    let mut last: Option<SimulationReport> = None;
    for source in sources {
        let settings = SimulationSettings {
            seed: args.seed,
            bb_source: source,
            ..SimulationSettings::default()
        };
        tracing::info!(seed = args.seed, ?source, "simulated calibration starting");
        let total = (settings.configurations + settings.needle_images) as u64;
        let bar = ProgressBar::new(total);
        bar.set_style(
            ProgressStyle::with_template("{bar:40} {pos}/{len} images, {elapsed} elapsed, eta {eta}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        if source == BbSource::Gaussian {
            bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
        }
        let report = run_with_progress(&settings, &mut |done, _| bar.set_position(done as u64))
            .map_err(|e| CalibrateError::Calibration(format!("simulated calibration (seed {}): {e}", args.seed)))?;
        bar.finish_and_clear();
        let _ = writeln!(out, "{report}");
        last = Some(report);
    }
    if let (Some(path), Some(r)) = (&args.out, &last) {
        r.calibration
            .save(path)
            .map_err(|e| CalibrateError::Calibration(e.to_string()))?;
        let _ = writeln!(out, "calibration written to {}", path.display());
    }
    Ok(out)
}

fn needle_cmd(input: &Path, out: Option<&Path>) -> Result<String, CalibrateError> {
    let n = needle_from_file(input)?;
    let path = out.map_or_else(|| input.with_file_name("needle.json"), Path::to_path_buf);
    let json = serde_json::to_string_pretty(&n).map_err(|source| CalibrateError::Json {
        path: path.clone(),
        source,
    })?;
    write_text(&path, &json)?;
    Ok(format!(
        "needle tip {:?} mm, base {:?} mm (device frame)\n2D residuals at the detector: tip {:.3} ± {:.3} mm, base {:.3} ± {:.3} mm (paper: 0.6 ± 0.5, 0.6 ± 0.4)\nwritten to {}\n",
        n.tip.position.to_array(),
        n.base.position.to_array(),
        n.tip.mean_mm,
        n.tip.std_mm,
        n.base.mean_mm,
        n.base.std_mm,
        path.display()
    ))
}

fn hand_eye_cmd(input: &Path, needle: Option<&Path>, out: Option<&Path>) -> Result<String, CalibrateError> {
    let r = hand_eye_from_file(input)?;
    let mut s = String::new();
    let _ = writeln!(s, "device hand-eye (X = T^DF_D, {} stations):", r.stations.len());
    let _ = writeln!(s, "  {}", describe("refined/best", r.device.best()));
    let _ = writeln!(s, "robot hand-eye (X = T^Flange_DF):");
    let _ = writeln!(s, "  {}", describe("refined/best", r.robot.best()));
    let Some(needle_path) = needle else {
        if out.is_some() {
            return Err(CalibrateError::Calibration(
                "--out needs --needle (the calibration file holds the needle points)".to_string(),
            ));
        }
        return Ok(s);
    };
    let text = std::fs::read_to_string(needle_path).map_err(|source| CalibrateError::Io {
        path: needle_path.to_path_buf(),
        source,
    })?;
    let n: NeedleCalibration = serde_json::from_str(&text).map_err(|source| CalibrateError::Json {
        path: needle_path.to_path_buf(),
        source,
    })?;
    let tips = chain::eq6_tip_errors(&r.stations, &r.device.best().x, &n.tip.position);
    let ms = foramen_calibration_stats(&tips);
    let _ = writeln!(
        s,
        "eq. 6 tip error (chain from station 0 vs PnP): {:.3} ± {:.3} mm over {} stations (paper 2.5 ± 1.6 mm)",
        ms.0,
        ms.1,
        tips.len()
    );
    let cal = Calibration::from_results(
        &n,
        &r.device,
        &r.robot,
        Some(&tips),
        Provenance {
            date: String::new(),
            data_source: input.display().to_string(),
            seeds: Vec::new(),
            software: format!("foramen {}", env!("CARGO_PKG_VERSION")),
            notes: format!("foramen calibrate hand-eye --needle {}", needle_path.display()),
        },
    );
    let path = out.map_or_else(|| input.with_file_name("calibration.json"), Path::to_path_buf);
    cal.save(&path)
        .map_err(|e| CalibrateError::Calibration(e.to_string()))?;
    let _ = writeln!(s, "calibration written to {}", path.display());
    Ok(s)
}

/// Mean and sample standard deviation.
fn foramen_calibration_stats(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0).max(1.0);
    (mean, var.sqrt())
}

/// Runs `foramen calibrate`.
pub fn calibrate_cmd(args: &CalibrateArgs) -> ExitCode {
    let result = match (&args.command, args.simulate) {
        (Some(CalibrateCmd::Needle { input, out }), _) => needle_cmd(input, out.as_deref()),
        (Some(CalibrateCmd::HandEye { input, needle, out }), _) => {
            hand_eye_cmd(input, needle.as_deref(), out.as_deref())
        }
        (None, true) => simulate_cmd(args),
        (None, false) => Err(CalibrateError::Calibration(
            "nothing to do: give `needle FILE`, `hand-eye FILE` or `--simulate`".to_string(),
        )),
    };
    match result {
        Ok(text) => {
            use std::io::Write as _;
            let _ = write!(std::io::stdout(), "{text}");
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn temp_dir(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("foramen-calibrate-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    fn pose<A: Frame, B: Frame>(t: [f64; 3], w: [f64; 3]) -> Pose<A, B> {
        Pose::from_parts(Vector3::from(t), UnitQuaternion::from_scaled_axis(Vector3::from(w)))
    }

    /// The device pose of view `i`: the nominal view (device +y along the beam) turned by a
    /// few degrees about varied axes, 700 mm from the source.
    fn carm_from_device(i: usize) -> Pose<Carm, Device> {
        let a = i as f64;
        let turn = UnitQuaternion::from_scaled_axis(Vector3::new(
            0.3 * (1.3 * a).sin(),
            0.3 * (0.7 * a + 1.0).cos(),
            0.25 * (2.1 * a).sin(),
        ));
        let nominal = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::FRAC_PI_2);
        let rot = turn * nominal;
        let centre = Vector3::new(20.0, 0.0, 10.0);
        Pose::from_parts(Vector3::new(5.0 * a.sin(), 0.0, 700.0) - rot * centre, rot)
    }

    fn bbs_of(pose: &Pose<Carm, Device>, camera: &CarmGeometry) -> Vec<BbObservation> {
        DeviceDesign::default()
            .bb_centres
            .iter()
            .enumerate()
            .map(|(k, c)| BbObservation {
                centre_px: camera.project(&pose.transform_point(&Point::from_array(*c))).unwrap(),
                bb_index: Some(k),
                confidence: 1.0,
            })
            .collect()
    }

    #[test]
    fn needle_and_hand_eye_from_files_recover_the_truth_and_write_a_loadable_calibration() {
        let dir = temp_dir("files");
        let camera = CarmGeometry::cios_fusion();
        let x_dev: Pose<DeviceMarker, Device> = pose([60.0, -40.0, 30.0], [0.4, -1.2, 0.3]);
        let y_dev: Pose<Tracker, Carm> = pose([900.0, 300.0, -1100.0], [2.0, 0.5, -0.4]);
        let x_rob: Pose<Flange, DeviceMarker> = pose([10.0, 120.0, 80.0], [-0.6, 0.2, 1.9]);
        let y_rob: Pose<RobotBase, Tracker> = pose([-1500.0, 800.0, 600.0], [0.1, 0.2, 2.8]);
        let stations: Vec<StationSpec> = (0..12)
            .map(|i| {
                let cd = carm_from_device(i);
                let marker = y_dev * cd * x_dev.inverse();
                StationSpec {
                    flange: y_rob * marker * x_rob.inverse(),
                    marker,
                    bbs: Some(bbs_of(&cd, &camera)),
                    image: None,
                }
            })
            .collect();
        let file = StationsFile {
            version: INPUT_VERSION,
            camera: Some(camera),
            device_sidecar: None,
            stations,
        };
        let stations_path = dir.join("stations.json");
        std::fs::write(&stations_path, serde_json::to_string_pretty(&file).unwrap()).unwrap();
        let axis = DeviceDesign::default().needle_axis();
        let (tip, base) = (axis.point_at(50.0), axis.entry);
        let images: Vec<NeedleImageSpec> = (20..26)
            .map(|i| {
                let cd = carm_from_device(i);
                NeedleImageSpec {
                    tip_px: camera.project(&cd.transform_point(&tip)).unwrap(),
                    base_px: camera.project(&cd.transform_point(&base)).unwrap(),
                    bbs: Some(bbs_of(&cd, &camera)),
                    image: None,
                }
            })
            .collect();
        let needle_path = dir.join("needle_images.json");
        let nf = NeedleFile {
            version: INPUT_VERSION,
            camera: Some(camera),
            device_sidecar: None,
            images,
        };
        std::fs::write(&needle_path, serde_json::to_string_pretty(&nf).unwrap()).unwrap();

        let text = needle_cmd(&needle_path, None).unwrap();
        assert!(text.contains("needle tip"), "{text}");
        let n: NeedleCalibration =
            serde_json::from_str(&std::fs::read_to_string(dir.join("needle.json")).unwrap()).unwrap();
        assert!(n.tip.position.distance(&tip) < 1e-6 && n.base.position.distance(&base) < 1e-6);

        let r = hand_eye_from_file(&stations_path).unwrap();
        let (t, a) = r.device.best().x.difference(&x_dev);
        assert!(t < 1e-6 && a < 1e-8, "{t} {a}");
        let (t, a) = r.robot.best().x.difference(&x_rob);
        assert!(t < 1e-6 && a < 1e-8, "{t} {a}");

        let out = dir.join("calibration.json");
        let text = hand_eye_cmd(&stations_path, Some(&dir.join("needle.json")), Some(&out)).unwrap();
        assert!(text.contains("eq. 6 tip error"), "{text}");
        let cal = Calibration::load(&out, &Default::default()).unwrap();
        let (t, a) = cal.device_from_marker.difference(&x_dev.inverse());
        assert!(t < 1e-6 && a < 1e-8, "{t} {a}");
        // --out without --needle is refused.
        assert!(hand_eye_cmd(&stations_path, None, Some(&out)).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn an_image_station_is_detected() {
        use foramen_calibration::synthetic::ImageSimulator;
        use foramen_imaging::xray_io::{XrayImage, XrayMetadata, write_xray};
        let dir = temp_dir("image");
        let camera = CarmGeometry::cios_fusion();
        let sim = ImageSimulator::new(Background::SoftTissue).unwrap();
        let truth = carm_from_device(3);
        let image = sim.image(&camera, &truth, 5).unwrap();
        write_xray(
            dir.join("station.npy"),
            &XrayImage {
                image,
                geometry: camera,
                metadata: XrayMetadata::new(PixelMeaning::LineIntegral),
            },
        )
        .unwrap();
        let common = Common {
            camera: None,
            device_sidecar: None,
        };
        let (bbs, radius) = model_bbs(&common, &dir, &dir.join("x.json")).unwrap();
        let spec = BbSourceSpec::Image(PathBuf::from("station.npy"));
        let (pose, cam, used) = device_pose(
            &spec,
            &common,
            (&bbs, radius),
            (&dir, &dir.join("x.json"), "stations[0]"),
        )
        .unwrap();
        assert_eq!(cam, camera);
        assert!(used >= 8, "{used}");
        let (t, a) = pose.difference(&truth);
        assert!(t < 1.0 && a.to_degrees() < 0.5, "{t} mm {} deg", a.to_degrees());
        // A missing image is named with its station.
        let missing = BbSourceSpec::Image(PathBuf::from("nope.npy"));
        let e = device_pose(
            &missing,
            &common,
            (&bbs, radius),
            (&dir, &dir.join("x.json"), "stations[4]"),
        )
        .unwrap_err();
        assert!(
            e.to_string().contains("stations[4]") && e.to_string().contains("nope"),
            "{e}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn bad_files_are_named() {
        let dir = temp_dir("bad");
        let p = dir.join("s.json");
        let e = hand_eye_from_file(&p).unwrap_err();
        assert!(
            matches!(e, CalibrateError::Io { .. }) && e.to_string().contains("s.json"),
            "{e}"
        );
        std::fs::write(&p, "{\"version\": 2, \"stations\": []}").unwrap();
        let e = hand_eye_from_file(&p).unwrap_err().to_string();
        assert!(e.contains("version") && e.contains("s.json"), "{e}");
        std::fs::write(&p, "{\"version\": 1, \"stations\": [{\"flange\": 3}]}").unwrap();
        let e = hand_eye_from_file(&p).unwrap_err().to_string();
        assert!(e.contains("s.json") && e.contains("line"), "{e}");
        let id = "{\"translation\": [0, 0, 0], \"rotation_wxyz\": [1, 0, 0, 0]}";
        std::fs::write(
            &p,
            format!("{{\"version\": 1, \"stations\": [{{\"flange\": {id}, \"marker\": {id}}}]}}"),
        )
        .unwrap();
        let e = hand_eye_from_file(&p).unwrap_err().to_string();
        assert!(
            e.contains("stations[0]") && e.contains("exactly one of `bbs` and `image`"),
            "{e}"
        );
        std::fs::write(
            &p,
            format!("{{\"version\": 1, \"stations\": [{{\"flange\": {id}, \"marker\": {id}, \"bbs\": []}}]}}"),
        )
        .unwrap();
        let e = hand_eye_from_file(&p).unwrap_err().to_string();
        assert!(e.contains("stations[0]") && e.contains("camera"), "{e}");
        let bad_q = "{\"translation\": [0, 0, 0], \"rotation_wxyz\": [2, 0, 0, 0]}";
        std::fs::write(
            &p,
            format!("{{\"version\": 1, \"stations\": [{{\"flange\": {bad_q}, \"marker\": {id}, \"bbs\": []}}]}}"),
        )
        .unwrap();
        let e = hand_eye_from_file(&p).unwrap_err().to_string();
        assert!(e.contains("s.json"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// What `foramen simulate --calibration` gives the controller.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum CalibrationSpec {
    /// The simulated OR's true chain (no calibration error).
    Truth,
    /// core/calibration's simulated calibration against the OR's true chain, BB centres with
    /// Gaussian noise (0.5 px), seeded from the scenario seed.
    Simulate,
    /// The same with the BBs detected in simulated images (about a minute per procedure).
    SimulateImages,
    /// A calibration file.
    File(PathBuf),
}

impl std::str::FromStr for CalibrationSpec {
    type Err = std::convert::Infallible;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Ok(match s {
            "truth" => Self::Truth,
            "simulate" => Self::Simulate,
            "simulate-images" => Self::SimulateImages,
            path => Self::File(PathBuf::from(path)),
        })
    }
}

/// The controller's calibration for a simulated procedure (`None`: the truth).
///
/// # Errors
///
/// The file's or the simulation's error, naming the file and the field.
pub fn procedure_calibration(
    spec: &CalibrationSpec,
    cfg: &foramen_sim::ScenarioConfig,
) -> Result<Option<foramen_sim::calibration::ControllerCalibration>, foramen_sim::calibration::CalibrationError> {
    let bounds = foramen_calibration::CalibrationBounds::default();
    let gaussian = BbSource::Gaussian;
    let images = BbSource::Images {
        background: Background::SoftTissue,
    };
    Ok(Some(match spec {
        CalibrationSpec::Truth => return Ok(None),
        CalibrationSpec::Simulate => foramen_sim::calibration::simulated_calibration(cfg, gaussian, &bounds)?,
        CalibrationSpec::SimulateImages => foramen_sim::calibration::simulated_calibration(cfg, images, &bounds)?,
        CalibrationSpec::File(path) => foramen_sim::calibration::load_calibration_file(path, &bounds)?,
    }))
}

/// The calibration's lines in the `foramen simulate` report: where it came from, its SHA-256,
/// its eq. 6 residual, and how far its needle tip is from the OR's true tip.
#[must_use]
pub fn describe_procedure_calibration(c: Option<&foramen_sim::calibration::ControllerCalibration>) -> String {
    let Some(c) = c else {
        return "calibration: the simulated OR's true chain (no calibration error)".to_string();
    };
    let mut s = format!("calibration: {} (sha256 {})", c.source, c.sha256);
    let r = &c.file.residuals;
    let _ = write!(
        s,
        "\n  needle tip / base 2D residual {:.3} / {:.3} mm mean",
        r.needle_tip.mean_mm, r.needle_base.mean_mm
    );
    if let Some(t) = &r.tip_error {
        let _ = write!(
            s,
            ", eq. 6 tip error {:.3} ± {:.3} mm (max {:.3}, {} stations)",
            t.mean_mm, t.std_mm, t.max_mm, t.count
        );
    }
    let truth = foramen_sim::true_chain();
    if let (Ok(mft), Ok(ffm)) = (
        c.controller.marker_from_tip.validate(),
        c.controller.flange_from_marker.validate(),
    ) {
        let tip = (ffm * mft).origin();
        let _ = write!(
            s,
            "\n  calibrated tip vs the true tip, in the flange: {:.3} mm",
            tip.distance(&truth.flange_from_tip.origin())
        );
    }
    if let Some(rep) = &c.report {
        let _ = write!(
            s,
            "\n  simulated calibration (seed {}): tip in the robot base through the whole chain vs truth {:.3} ± {:.3} mm",
            rep.settings.seed, rep.robot_chain_tip_error_mm.mean, rep.robot_chain_tip_error_mm.std
        );
    }
    s
}

/// Records the calibration in the procedure log's provenance: the file attached as
/// `calibration.json` (its exact text), its SHA-256 and source in `calibration.sha256` and
/// `calibration.source`, and a simulated calibration's seed as `seed.calibration`.
pub fn record_procedure_calibration(
    meta: &mut foramen_logs::LogMeta,
    c: Option<&foramen_sim::calibration::ControllerCalibration>,
) {
    let Some(c) = c else {
        meta.extra.insert("calibration.source".into(), "truth".into());
        return;
    };
    meta.extra.insert("calibration.source".into(), c.source.clone());
    meta.extra.insert("calibration.sha256".into(), c.sha256.clone());
    if let Some(r) = &c.report {
        meta.seeds.insert("calibration".into(), r.settings.seed.to_string());
    }
    meta.attachments.push((
        "calibration.json".into(),
        "application/json".into(),
        c.json.clone().into_bytes(),
    ));
}
