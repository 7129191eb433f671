//! `foramen register PROBLEM.json`: the intra-operative registration of real or simulated
//! C-arm images (docs/registration.md documents the problem and result formats).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use foramen_geometry::{Carm, Device, Pose, RawPose};
use foramen_imaging::device::{DeviceDesign, DeviceModel, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
use foramen_imaging::image::Image;
use foramen_imaging::xray_io::{PixelMeaning, read_xray};
use foramen_registration::intraop::{
    self, IntraopDevice, IntraopImage, IntraopInit, IntraopProblem, IntraopQuality, IntraopSettings, IntraopSpine,
    SpineInit, SpineObject, StageReport,
};
use foramen_registration::pipeline::Schedule;
use foramen_registration::preprocess::{log_transform, smoothed_gradients};
use foramen_registration::workflows::{AutoInitSettings, VertebraSettings};
use foramen_study::anatomy::Anatomy;
use serde::{Deserialize, Serialize};

/// Arguments of `foramen register`.
#[derive(clap::Args, Debug)]
pub struct RegisterArgs {
    /// The problem (JSON, docs/registration.md).
    problem: PathBuf,
    /// Write the result here (default: `result.json` beside the problem).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Write overlay pictures (registered outlines on each X-ray) into this folder.
    #[arg(long)]
    overlay: Option<PathBuf>,
    /// Score the result against this ground truth (`truth.json` of `foramen study --export`):
    /// the errors go into the result's `accuracy` and the report.
    #[arg(long)]
    truth: Option<PathBuf>,
    /// Override the problem's `settings.preset` (`standard` or `fast`).
    #[arg(long)]
    preset: Option<String>,
    /// Do not register: score this earlier result of the problem against `--truth`, print the
    /// errors and write the result with its `accuracy` to `--out` (default: overwrite it).
    #[arg(long, requires = "truth")]
    rescore: Option<PathBuf>,
}

/// The ground truth `foramen study --export` writes beside a problem.
#[derive(Clone, Debug, Deserialize)]
struct TruthFile {
    /// `T_{C0←D0}`.
    device: Option<[f64; 7]>,
    /// `T_{Ck←C0}` per view.
    #[serde(default)]
    views: Vec<[f64; 7]>,
    /// `T_{C0←CT,m}` per vertebra, in the problem's order.
    #[serde(default)]
    vertebrae: Vec<[f64; 7]>,
}

/// Errors against the ground truth (`--truth`): `δT = T_gt⁻¹ · T_est` of each object's
/// reference frame (the device frame; each vertebra's centroid frame), as a translation length
/// (mm) and a rotation angle (deg).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Accuracy {
    /// The device `(mm, deg)`.
    pub device: Option<(f64, f64)>,
    /// Per side view `k ≥ 1`: how far the recovered `T_{Ck←C0}` moves the spine's true centre
    /// from where the true view puts it (mm), and its rotation error (deg).
    pub views: Vec<(f64, f64)>,
    /// Per vertebra `(mm, deg)`.
    pub vertebrae: Vec<(f64, f64)>,
    /// Mean over the vertebrae `(mm, deg)`.
    pub vertebrae_mean: Option<(f64, f64)>,
}

pub use foramen_registration::intraop::ImageKind;

/// One image of a problem.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageSpec {
    /// The file (`.npy`/`.png` with a JSON sidecar, or DICOM), relative to the problem file.
    pub file: PathBuf,
    /// What it shows.
    pub kind: ImageKind,
    /// C-arm view index (0 = the reference view).
    pub view: usize,
    /// Robot configuration index (device images).
    #[serde(default)]
    pub config: usize,
}

/// The CT and the vertebrae to register.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CtSpec {
    /// Folder with `cxr.nii.gz`, `mask.nii.gz` and `structures.csv` (TotalSegmentator), relative
    /// to the problem file.
    pub dir: PathBuf,
    /// The CT itself, when not `dir/cxr.nii.gz`: a NIfTI file or a folder holding one DICOM CT
    /// series, on the grid of `dir/mask.nii.gz`; relative to the problem file.
    #[serde(default)]
    pub volume: Option<PathBuf>,
    /// Structure names (default: the example CT's vertebrae T11–L3).
    #[serde(default)]
    pub vertebrae: Vec<String>,
}

/// The device model: the parametric one, or files.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSpec {
    /// NIfTI attenuation volume (absent: the parametric model at 0.4 mm).
    #[serde(default)]
    pub nifti: Option<PathBuf>,
    /// Its JSON sidecar (BBs, needle axis, rotation centre).
    #[serde(default)]
    pub sidecar: Option<PathBuf>,
}

/// Initial estimates.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitSpec {
    /// `T_{C0←CT}` as `[tx, ty, tz, qw, qx, qy, qz]` (mm, unit quaternion).
    pub spine: Option<[f64; 7]>,
    /// Per view `k`, the device (configuration 0) in view `k`'s source frame.
    #[serde(default)]
    pub device: Vec<[f64; 7]>,
    /// Without `spine`: initialise the spine automatically from the nominal set-up
    /// (`workflows::automatic_rigid_spine`).
    #[serde(default)]
    pub automatic: Option<AutomaticSpec>,
}

/// The nominal set-up the automatic initialisation starts from: the CT's spine centre (the mean
/// of the listed vertebrae's centroids) at the isocentre, `source_to_iso_mm` along the reference
/// view's beam, in the AP orientation (CT x along the image columns, CT −z down the rows, rays
/// along CT +y).
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AutomaticSpec {
    /// Source to isocentre (mm).
    #[serde(default = "default_source_to_iso")]
    pub source_to_iso_mm: f64,
    /// The multi-start search (default: `AutoInitSettings::default()`).
    #[serde(default)]
    pub search: Option<AutoInitSettings>,
}

fn default_source_to_iso() -> f64 {
    700.0
}

/// Settings.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SettingsSpec {
    /// Seed of every CMA-ES run (logged in the result).
    pub seed: u64,
    /// Border crop at full resolution (px).
    #[serde(default = "default_crop")]
    pub crop_px: usize,
    /// Schedule of the device and rigid spine registrations (default: the standard one).
    #[serde(default)]
    pub schedule: Option<Schedule>,
    /// Vertebra-by-vertebra settings (default: the standard fine level, one sweep).
    #[serde(default)]
    pub vertebra: Option<VertebraSettings>,
    /// DRR step for the device (mm; default 0.5). Given, or with `schedule` or `vertebra`
    /// given, it sets the step of both device schedules.
    #[serde(default)]
    pub device_step_mm: Option<f64>,
    /// The settings the overrides above start from: `standard` (the default,
    /// `IntraopSettings::standard`) or `fast` (`IntraopSettings::fast`).
    #[serde(default)]
    pub preset: Option<String>,
    /// The complete settings (`IntraopSettings` as JSON: every schedule), replacing the preset
    /// and the overrides above (`crop_px` included).
    #[serde(default)]
    pub intraop: Option<IntraopSettings>,
}

fn default_crop() -> usize {
    50
}

/// The device's DRR step (mm) when the problem overrides a schedule without giving one.
const DEFAULT_DEVICE_STEP_MM: f64 = 0.5;

/// A registration problem.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ProblemSpec {
    /// Format version (1).
    pub version: u32,
    /// The CT (needed with spine images).
    #[serde(default)]
    pub ct: Option<CtSpec>,
    /// The device model (needed with device images).
    #[serde(default)]
    pub device: Option<DeviceSpec>,
    /// The images.
    pub images: Vec<ImageSpec>,
    /// `T_{D0←Dj}` per configuration (tracker poses through the hand-eye calibration;
    /// `configs[0]` identity).
    #[serde(default)]
    pub configs: Vec<[f64; 7]>,
    /// Initial estimates.
    pub init: InitSpec,
    /// Settings.
    pub settings: SettingsSpec,
}

/// What `foramen register` writes.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ResultFile {
    /// Format version (1).
    pub version: u32,
    /// The seed used.
    pub seed: u64,
    /// The settings preset used (`standard` or `fast`; `custom` with `settings.intraop`).
    #[serde(default)]
    pub preset: String,
    /// `T_{C0←D0}`.
    pub device: Option<[f64; 7]>,
    /// `T_{Ck←C0}` per view.
    pub views: Vec<[f64; 7]>,
    /// `T_{C0←CT}` of the rigid spine registration.
    pub rigid_spine: Option<[f64; 7]>,
    /// Which start of the automatic initialisation won (with `init.automatic`).
    #[serde(default)]
    pub auto_init_start: Option<usize>,
    /// `T_{C0←CT,m}` per vertebra (vertebra-by-vertebra).
    pub vertebrae: Vec<(String, [f64; 7])>,
    /// Per registration stage: per-level metrics, quality metrics and wall time.
    pub runs: Vec<StageReport>,
    /// The quality metrics over the final stages (what the controller verifies).
    #[serde(default)]
    pub quality: IntraopQuality,
    /// Total wall time (s).
    pub seconds: f64,
    /// Peak resident memory of the process (bytes; `VmHWM`, Linux only).
    #[serde(default)]
    pub peak_resident_bytes: Option<u64>,
    /// Errors against `--truth`.
    #[serde(default)]
    pub accuracy: Option<Accuracy>,
}

/// The estimates [`score`] reads.
struct Estimates<'a> {
    device: Option<Pose<Carm, Device>>,
    views: &'a [Pose<foramen_geometry::CarmView, Carm>],
    vertebrae: Vec<Pose<Carm, foramen_geometry::Ct>>,
}

fn score(truth: &Path, r: &Estimates<'_>, anatomy: Option<&Anatomy>) -> Result<Accuracy, String> {
    use foramen_registration::se3::magnitude;
    let text = std::fs::read_to_string(truth).map_err(|e| format!("{}: {e}", truth.display()))?;
    let t: TruthFile = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", truth.display()))?;
    let deg = |r: f64| r.to_degrees();
    let mut acc = Accuracy::default();
    if let (Some(gt), Some(est)) = (&t.device, &r.device) {
        let gt: Pose<Carm, Device> = pose(gt, "truth device")?;
        let (a, l) = magnitude(&(gt.inverse() * *est));
        acc.device = Some((l, deg(a)));
    }
    let vert_truth: Vec<Pose<Carm, foramen_geometry::Ct>> = t
        .vertebrae
        .iter()
        .enumerate()
        .map(|(m, p)| pose(p, &format!("truth vertebrae[{m}]")))
        .collect::<Result<_, _>>()?;
    if let Some(a) = anatomy {
        if !r.vertebrae.is_empty() && vert_truth.len() != r.vertebrae.len() {
            return Err(format!(
                "{}: {} vertebrae for {} registered",
                truth.display(),
                vert_truth.len(),
                r.vertebrae.len()
            ));
        }
        for ((v, g), e) in a.vertebrae.iter().zip(&vert_truth).zip(&r.vertebrae) {
            let gf = *g * v.centroid_frame;
            let ef = *e * v.centroid_frame;
            let (ang, l) = magnitude(&(gf.inverse() * ef));
            acc.vertebrae.push((l, deg(ang)));
        }
        if !acc.vertebrae.is_empty() {
            let n = acc.vertebrae.len() as f64;
            acc.vertebrae_mean = Some((
                acc.vertebrae.iter().map(|e| e.0).sum::<f64>() / n,
                acc.vertebrae.iter().map(|e| e.1).sum::<f64>() / n,
            ));
        }
        // The spine's true centre in the reference camera.
        if !vert_truth.is_empty() {
            let c = a
                .vertebrae
                .iter()
                .zip(&vert_truth)
                .fold(foramen_geometry::nalgebra::Vector3::zeros(), |s, (v, g)| {
                    s + g.transform_point(&v.centroid_frame.origin()).coords.coords
                })
                / vert_truth.len() as f64;
            let at = foramen_geometry::Point::<Carm>::from(foramen_geometry::nalgebra::Point3::from(c));
            for (k, (gt, est)) in t.views.iter().zip(r.views).enumerate().skip(1) {
                let gt: Pose<foramen_geometry::CarmView, Carm> = pose(gt, &format!("truth views[{k}]"))?;
                let d = gt.transform_point(&at).coords.coords - est.transform_point(&at).coords.coords;
                let (ang, _) = magnitude(&Pose::<Carm, Carm>::from_isometry(*(gt.inverse() * *est).isometry()));
                acc.views.push((d.norm(), deg(ang)));
            }
        }
    }
    Ok(acc)
}

fn pose<A: foramen_geometry::Frame, B: foramen_geometry::Frame>(
    a: &[f64; 7],
    what: &str,
) -> Result<Pose<A, B>, String> {
    RawPose::<A, B>::new([a[0], a[1], a[2]], [a[3], a[4], a[5], a[6]])
        .validate()
        .map_err(|e| format!("{what}: {e}"))
}

/// Runs `foramen register`.
pub fn register_cmd(args: &RegisterArgs) -> ExitCode {
    match register(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("foramen register: {e}");
            ExitCode::from(2)
        }
    }
}

struct Loaded {
    spec: ProblemSpec,
    base: PathBuf,
    /// Line-integral images with their geometry, per spec image.
    images: Vec<(Image, foramen_imaging::camera::CarmGeometry)>,
}

fn load(path: &Path) -> Result<Loaded, String> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let spec: ProblemSpec = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if spec.version != 1 {
        return Err(format!(
            "{}: version {} (this build reads 1)",
            path.display(),
            spec.version
        ));
    }
    let base = path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let mut images = Vec::new();
    for im in &spec.images {
        let f = base.join(&im.file);
        let x = read_xray(&f).map_err(|e| e.to_string())?;
        let li = match x.metadata.values {
            PixelMeaning::LineIntegral => x.image,
            PixelMeaning::Intensity => log_transform(&x.image)
                .ok_or_else(|| format!("{}: no pixel above 1e-6, cannot log-transform", f.display()))?,
        };
        images.push((li, x.geometry));
    }
    Ok(Loaded { spec, base, images })
}

/// The library's settings for a problem's `settings` section: the preset, then the problem's
/// overrides (`schedule` for the device and the rigid spine, `vertebra` for the vertebrae and
/// the multi-view device refinement, `device_step_mm` for both device schedules).
fn intraop_settings(spec: &ProblemSpec) -> Result<IntraopSettings, String> {
    let s = &spec.settings;
    if let Some(all) = &s.intraop {
        return Ok(all.clone());
    }
    let mut out = match s.preset.as_deref().unwrap_or("standard") {
        "standard" => IntraopSettings::standard(),
        "fast" => IntraopSettings::fast(),
        p => return Err(format!("settings.preset {p:?}: expected \"standard\" or \"fast\"")),
    };
    out.crop_px = s.crop_px;
    if let Some(sc) = &s.schedule {
        out.device = sc.clone();
        out.rigid_spine = sc.clone();
    }
    if let Some(v) = &s.vertebra {
        out.vertebra = v.clone();
        out.device_refine = v.schedule.clone();
    }
    if s.schedule.is_some() || s.vertebra.is_some() || s.device_step_mm.is_some() {
        let step = s.device_step_mm.unwrap_or(DEFAULT_DEVICE_STEP_MM);
        out.device.step_mm = step;
        out.device_refine.step_mm = step;
    }
    if let Some(a) = spec.init.automatic.as_ref().and_then(|a| a.search.clone()) {
        out.auto_init = a;
    }
    Ok(out)
}

#[allow(clippy::too_many_lines)]
fn register(args: &RegisterArgs) -> Result<(), String> {
    let t_all = Instant::now();
    let l = load(&args.problem)?;
    let spec = &l.spec;
    if let (Some(res), Some(truth)) = (&args.rescore, &args.truth) {
        return rescore(&l, res, truth, args.out.as_deref());
    }
    let spec_owned = args.preset.as_ref().map(|p| {
        let mut s = spec.clone();
        s.settings.preset = Some(p.clone());
        s
    });
    let spec = spec_owned.as_ref().unwrap_or(spec);
    let settings = intraop_settings(spec)?;

    // The device model, when any image shows the device.
    let model = if spec.images.iter().any(|i| i.kind == ImageKind::Device) {
        Some(match &spec.device {
            Some(DeviceSpec {
                nifti: Some(n),
                sidecar: Some(s),
            }) => DeviceModel::read(l.base.join(n), l.base.join(s)).map_err(|e| e.to_string())?,
            Some(DeviceSpec {
                nifti: None,
                sidecar: None,
            })
            | None => DeviceDesign::default()
                .build(&RasterSettings::default())
                .map_err(|e| format!("device model: {e}"))?,
            Some(_) => return Err("device: give both nifti and sidecar, or neither".into()),
        })
    } else {
        None
    };
    let prepared_model = model.as_ref().map(|m| PreparedVolume::new(&m.volume));
    let configs: Vec<Pose<Device, Device>> = spec
        .configs
        .iter()
        .enumerate()
        .map(|(j, c)| pose(c, &format!("configs[{j}]")))
        .collect::<Result<_, _>>()?;
    let device_init: Vec<Pose<Carm, Device>> = spec
        .init
        .device
        .iter()
        .enumerate()
        .map(|(k, p)| pose(p, &format!("init.device[{k}]")))
        .collect::<Result<_, _>>()?;

    // The spine, when any image shows it.
    let anatomy = if spec.images.iter().any(|i| i.kind == ImageKind::Spine) {
        let ct = spec.ct.as_ref().ok_or("spine images need a ct section")?;
        let names: Vec<&str> = ct.vertebrae.iter().map(String::as_str).collect();
        let dir = l.base.join(&ct.dir);
        let volume = ct
            .volume
            .as_ref()
            .map_or_else(|| dir.join("cxr.nii.gz"), |v| l.base.join(v));
        Some(Anatomy::load_with_ct(&dir, &volume, &names).map_err(|e| e.to_string())?)
    } else {
        None
    };
    let spine_init = match (&spec.init.spine, &spec.init.automatic) {
        (Some(p), _) => Some(SpineInit::Manual(pose(p, "init.spine")?)),
        (None, Some(a)) => Some(SpineInit::Automatic {
            source_to_iso_mm: a.source_to_iso_mm,
        }),
        (None, None) => None,
    };
    let problem = IntraopProblem {
        images: spec
            .images
            .iter()
            .zip(&l.images)
            .map(|(s, (img, g))| IntraopImage {
                image: img,
                geometry: *g,
                kind: s.kind,
                view: s.view,
                config: s.config,
            })
            .collect(),
        device: model.as_ref().zip(prepared_model.as_ref()).map(|(m, p)| IntraopDevice {
            volume: p,
            rotation_centre: m.rotation_centre,
        }),
        configs,
        spine: anatomy.as_ref().map(|a| IntraopSpine {
            vertebrae: a
                .vertebrae
                .iter()
                .zip(a.objects())
                .map(|(v, object)| SpineObject {
                    name: v.name.clone(),
                    object,
                })
                .collect(),
            context: Some(&a.prepared_background),
        }),
        init: IntraopInit {
            device: device_init,
            spine: spine_init,
            reported_views: Vec::new(),
        },
        seed: spec.settings.seed,
    };
    let r = intraop::register(&problem, &settings, &mut |s| {
        tracing::info!(stage = %s.stage, seconds = s.seconds, evaluations = s.evaluations, "stage done");
    })
    .map_err(|e| {
        // Name the file of an image the library refers to by index.
        let msg = e.to_string();
        match msg.strip_prefix("image ").and_then(|m| m.split_once(':')) {
            Some((i, rest)) if i.parse::<usize>().is_ok_and(|i| i < spec.images.len()) => {
                let i: usize = i.parse().unwrap_or(0);
                format!("image {i} ({}):{rest}", spec.images[i].file.display())
            }
            _ => msg,
        }
    })?;
    let result = ResultFile {
        version: 1,
        seed: spec.settings.seed,
        preset: if spec.settings.intraop.is_some() {
            "custom (settings.intraop)".into()
        } else {
            spec.settings.preset.clone().unwrap_or_else(|| "standard".into())
        },
        device: r.device.as_ref().map(Pose::to_array),
        views: r.views.iter().map(Pose::to_array).collect(),
        rigid_spine: r.rigid_spine.as_ref().map(Pose::to_array),
        auto_init_start: r.auto_init.as_ref().map(|a| a.0),
        vertebrae: r.vertebrae.iter().map(|(n, p)| (n.clone(), p.to_array())).collect(),
        runs: r.stages.clone(),
        quality: r.quality.clone(),
        seconds: t_all.elapsed().as_secs_f64(),
        peak_resident_bytes: crate::peak_memory::peak_resident_bytes(),
        accuracy: args
            .truth
            .as_ref()
            .map(|t| {
                let est = Estimates {
                    device: r.device,
                    views: &r.views,
                    vertebrae: r.vertebrae.iter().map(|v| v.1).collect(),
                };
                score(t, &est, anatomy.as_ref())
            })
            .transpose()?,
    };
    let out = args.out.clone().unwrap_or_else(|| l.base.join("result.json"));
    let text = serde_json::to_string_pretty(&result).map_err(|e| e.to_string())?;
    std::fs::write(&out, text).map_err(|e| format!("{}: {e}", out.display()))?;
    println!(
        "registration ({} settings): {:.1} s in total ({:.1} s in the registration stages below), peak resident memory {}; result written to {}",
        result.preset,
        result.seconds,
        result.runs.iter().map(|r| r.seconds).sum::<f64>(),
        crate::peak_memory::describe_peak(),
        out.display()
    );
    for s in &result.runs {
        let last = s.levels.last();
        println!(
            "  {:24} {:6.1} s  {:6} evaluations  final similarity {}",
            s.stage,
            s.seconds,
            s.evaluations,
            last.map_or("—".to_string(), |o| format!("{:.4?}", o.shot_similarity))
        );
    }
    if let Some(a) = &result.accuracy {
        print_accuracy(a);
    }
    if let Some(dir) = &args.overlay {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        for (i, im) in spec.images.iter().enumerate() {
            let (img, g) = &l.images[i];
            let view = r.views.get(im.view).copied().unwrap_or_else(Pose::identity_between);
            let mut objs: Vec<(DrrObject<'_>, [u8; 3])> = Vec::new();
            if let (ImageKind::Device, Some(m), Some(d)) = (&im.kind, &model, &r.device) {
                let c = spec
                    .configs
                    .get(im.config)
                    .map(|c| pose::<Device, Device>(c, "configs"))
                    .transpose()?
                    .unwrap_or_else(Pose::identity);
                objs.push((DrrObject::new(&m.volume, *d * c).in_view(&view), [255, 60, 40]));
            }
            if let (ImageKind::Spine, Some(a)) = (&im.kind, &anatomy) {
                for (v, (_, p)) in a.vertebrae.iter().zip(&r.vertebrae) {
                    objs.push((DrrObject::new(&v.volume, *p).in_view(&view), [60, 230, 60]));
                }
            }
            let path = dir.join(format!("overlay_{i:02}_{:?}_view{}.png", im.kind, im.view).to_lowercase());
            write_overlay(&path, img, g, &objs)?;
            println!("  overlay {}", path.display());
        }
    }
    Ok(())
}

fn print_accuracy(a: &Accuracy) {
    let f = |e: &(f64, f64)| format!("{:.3} mm {:.3}°", e.0, e.1);
    if let Some(d) = &a.device {
        println!("  error: device {}", f(d));
    }
    for (k, v) in a.views.iter().enumerate() {
        println!("  error: view {} at the spine centre {}", k + 1, f(v));
    }
    if let Some(m) = &a.vertebrae_mean {
        let worst = a
            .vertebrae
            .iter()
            .fold((0.0f64, 0.0f64), |w, e| (w.0.max(e.0), w.1.max(e.1)));
        println!("  error: vertebrae mean {}, worst {}", f(m), f(&worst));
    }
}

/// `--rescore`: scores an earlier result of the problem against the truth.
fn rescore(l: &Loaded, result: &Path, truth: &Path, out: Option<&Path>) -> Result<(), String> {
    let text = std::fs::read_to_string(result).map_err(|e| format!("{}: {e}", result.display()))?;
    let mut res: ResultFile = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", result.display()))?;
    let anatomy = match &l.spec.ct {
        Some(ct) if !res.vertebrae.is_empty() => {
            let names: Vec<&str> = ct.vertebrae.iter().map(String::as_str).collect();
            let dir = l.base.join(&ct.dir);
            let volume = ct
                .volume
                .as_ref()
                .map_or_else(|| dir.join("cxr.nii.gz"), |v| l.base.join(v));
            Some(Anatomy::load_with_ct(&dir, &volume, &names).map_err(|e| e.to_string())?)
        }
        _ => None,
    };
    let views = res
        .views
        .iter()
        .enumerate()
        .map(|(k, v)| pose(v, &format!("{}: views[{k}]", result.display())))
        .collect::<Result<Vec<_>, _>>()?;
    let est = Estimates {
        device: res
            .device
            .as_ref()
            .map(|d| pose(d, &format!("{}: device", result.display())))
            .transpose()?,
        views: &views,
        vertebrae: res
            .vertebrae
            .iter()
            .map(|(n, p)| pose(p, &format!("{}: vertebra {n}", result.display())))
            .collect::<Result<_, _>>()?,
    };
    let acc = score(truth, &est, anatomy.as_ref())?;
    print_accuracy(&acc);
    res.accuracy = Some(acc);
    let out = out.unwrap_or(result);
    let text = serde_json::to_string_pretty(&res).map_err(|e| e.to_string())?;
    std::fs::write(out, text).map_err(|e| format!("{}: {e}", out.display()))
}

/// Writes the X-ray (contrast-stretched, bright = attenuating) with each object's outline (the
/// strong edges of its DRR) in its colour, as an 8-bit RGB PNG.
pub(crate) fn write_overlay(
    path: &Path,
    img: &Image,
    g: &foramen_imaging::camera::CarmGeometry,
    objects: &[(DrrObject<'_>, [u8; 3])],
) -> Result<(), String> {
    let (w, h) = (img.width, img.height);
    let mut sorted: Vec<f32> = img.pixels.iter().copied().filter(|v| v.is_finite()).collect();
    sorted.sort_by(f32::total_cmp);
    let lo = sorted.get(sorted.len() / 100).copied().unwrap_or(0.0);
    let hi = sorted
        .get(sorted.len() * 99 / 100)
        .copied()
        .unwrap_or(1.0)
        .max(lo + 1e-6);
    let mut rgb: Vec<u8> = img
        .pixels
        .iter()
        .flat_map(|&v| {
            let x = (((v - lo) / (hi - lo)).clamp(0.0, 1.0) * 255.0) as u8;
            [x, x, x]
        })
        .collect();
    for (o, colour) in objects {
        let drr = render(g, std::slice::from_ref(o), &DrrSettings { step_mm: 0.5 });
        let (gx, gy) = smoothed_gradients(&drr, 5);
        let mags: Vec<f32> = gx
            .pixels
            .iter()
            .zip(&gy.pixels)
            .map(|(a, b)| (a * a + b * b).sqrt())
            .collect();
        let max = mags.iter().copied().fold(0.0f32, f32::max);
        if max <= 0.0 {
            continue;
        }
        for (p, &m) in mags.iter().enumerate() {
            if m > 0.25 * max {
                rgb[3 * p..3 * p + 3].copy_from_slice(colour);
            }
        }
    }
    let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
    let mut enc = png::Encoder::new(std::io::BufWriter::new(file), w as u32, h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut wr = enc.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
    wr.write_image_data(&rgb)
        .map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(())
}
