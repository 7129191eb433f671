//! `foramen register PROBLEM.json`: the intra-operative registration of real or simulated
//! C-arm images (docs/registration.md documents the problem and result formats).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use foramen_geometry::{Carm, CarmView, Ct, Device, Pose, RawPose};
use foramen_imaging::device::{DeviceDesign, DeviceModel, RasterSettings};
use foramen_imaging::drr::{DrrObject, DrrSettings, PreparedVolume, render};
use foramen_imaging::image::Image;
use foramen_imaging::xray_io::{PixelMeaning, read_xray};
use foramen_registration::pipeline::{PreparedImage, RunResult, Schedule};
use foramen_registration::preprocess::{log_transform, smoothed_gradients};
use foramen_registration::workflows::{self, AutoInitSettings, VertebraSettings};
use foramen_study::anatomy::Anatomy;
use serde::{Deserialize, Serialize};

/// The pixel pitch (mm) that pyramid factors refer to: the CIOS Fusion detector's.
pub const REFERENCE_PIXEL_MM: f64 = 0.194;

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
}

/// Which image of the problem.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ImageKind {
    /// The spine alone (taken before the device comes into view).
    Spine,
    /// The injection device in one robot configuration.
    Device,
}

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
    /// DRR step for the device (mm).
    #[serde(default = "default_device_step")]
    pub device_step_mm: f64,
}

fn default_crop() -> usize {
    50
}

fn default_device_step() -> f64 {
    0.5
}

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

/// One run's quality metrics.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct RunMetrics {
    /// Which registration.
    pub stage: String,
    /// Per level: generations, evaluations, stop reason, per-shot similarity, population spread.
    pub levels: Vec<foramen_registration::engine::Outcome>,
    /// Wall time (s).
    pub seconds: f64,
}

/// What `foramen register` writes.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ResultFile {
    /// Format version (1).
    pub version: u32,
    /// The seed used.
    pub seed: u64,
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
    /// Per registration run.
    pub runs: Vec<RunMetrics>,
    /// Total wall time (s).
    pub seconds: f64,
    /// Peak resident memory of the process (bytes; `VmHWM`, Linux only).
    #[serde(default)]
    pub peak_resident_bytes: Option<u64>,
}

fn pose<A: foramen_geometry::Frame, B: foramen_geometry::Frame>(
    a: &[f64; 7],
    what: &str,
) -> Result<Pose<A, B>, String> {
    RawPose::<A, B>::new([a[0], a[1], a[2]], [a[3], a[4], a[5], a[6]])
        .validate()
        .map_err(|e| format!("{what}: {e}"))
}

fn metrics(stage: &str, run: &RunResult, seconds: f64) -> RunMetrics {
    RunMetrics {
        stage: stage.to_string(),
        levels: run.levels.clone(),
        seconds,
    }
}

/// [`workflows::multi_view_device`] step by step (the same calls, seeds and order, so the
/// same result bit for bit), timing each run on its own: the per-view joint registrations,
/// then the multi-view refinement. Returns the result and each run's wall time (s).
#[allow(clippy::too_many_arguments)]
fn multi_view_device_timed(
    images: &[Vec<PreparedImage>],
    model: &PreparedVolume<Device>,
    pivot: &foramen_geometry::Point<Device>,
    initial: &[Pose<Carm, Device>],
    relative: &[Pose<Device, Device>],
    single: &Schedule,
    refine: &Schedule,
    seed: u64,
) -> Result<(workflows::MultiViewDevice, Vec<f64>), foramen_registration::engine::RegistrationError> {
    if images.is_empty() || initial.len() != images.len() {
        return Err(foramen_registration::engine::RegistrationError::Empty);
    }
    let mut per_view = Vec::with_capacity(images.len());
    let mut runs = Vec::new();
    let mut seconds = Vec::new();
    for (k, imgs) in images.iter().enumerate() {
        let t = Instant::now();
        let r = workflows::device(
            imgs,
            model,
            pivot,
            initial[k],
            relative,
            single,
            seed.wrapping_add(100 * k as u64),
        )?;
        seconds.push(t.elapsed().as_secs_f64());
        per_view.push(r.pose);
        runs.push(r.run);
    }
    let t = Instant::now();
    let views: Vec<Pose<CarmView, Carm>> = per_view
        .iter()
        .map(|p| workflows::view_from_ref(p, &per_view[0]))
        .collect();
    let mut all = Vec::new();
    let mut rel = Vec::new();
    for (k, imgs) in images.iter().enumerate() {
        for (j, img) in imgs.iter().enumerate() {
            let mut img = img.clone();
            img.view_from_ref = views[k];
            all.push(img);
            rel.push(relative[j]);
        }
    }
    let r = workflows::device(&all, model, pivot, per_view[0], &rel, refine, seed.wrapping_add(1000))?;
    seconds.push(t.elapsed().as_secs_f64());
    runs.push(r.run);
    Ok((
        workflows::MultiViewDevice {
            device: r.pose,
            views,
            runs,
        },
        seconds,
    ))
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

#[allow(clippy::too_many_lines)]
fn register(args: &RegisterArgs) -> Result<(), String> {
    let t_all = Instant::now();
    let l = load(&args.problem)?;
    let spec = &l.spec;
    let seed = spec.settings.seed;
    let schedule = spec.settings.schedule.clone().unwrap_or_else(Schedule::standard);
    let vertebra = spec.settings.vertebra.clone().unwrap_or_else(|| {
        let mut s = Schedule::standard();
        s.levels.remove(0);
        VertebraSettings { schedule: s, sweeps: 1 }
    });
    let factors = schedule.factors();
    let prep = |i: usize| -> Result<PreparedImage, String> {
        let (img, g) = &l.images[i];
        // Snap to the binning factor the pitch implies (0.194/0.776 = 0.25 up to rounding).
        let scale = ((REFERENCE_PIXEL_MM / g.pixel_mm * 1e6).round() / 1e6).min(1.0);
        PreparedImage::new(img, g, spec.settings.crop_px, &factors, scale, Pose::identity_between())
            .map_err(|e| format!("image {} ({}): {e}", i, spec.images[i].file.display()))
    };
    let mut result = ResultFile {
        version: 1,
        seed,
        device: None,
        views: Vec::new(),
        rigid_spine: None,
        auto_init_start: None,
        vertebrae: Vec::new(),
        runs: Vec::new(),
        seconds: 0.0,
        peak_resident_bytes: None,
    };

    // Device: per view, its configurations in order.
    let n_views = spec.images.iter().map(|i| i.view + 1).max().unwrap_or(0);
    let mut device_images: Vec<Vec<(usize, PreparedImage)>> = vec![Vec::new(); n_views];
    for (i, im) in spec.images.iter().enumerate() {
        if im.kind == ImageKind::Device {
            device_images[im.view].push((im.config, prep(i)?));
        }
    }
    let mut views: Vec<Pose<CarmView, Carm>> = vec![Pose::identity_between()];
    let mut model_keep: Option<DeviceModel> = None;
    let mut device_pose: Option<Pose<Carm, Device>> = None;
    if device_images.iter().any(|v| !v.is_empty()) {
        let model = match &spec.device {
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
        };
        let configs: Vec<Pose<Device, Device>> = spec
            .configs
            .iter()
            .enumerate()
            .map(|(j, c)| pose(c, &format!("configs[{j}]")))
            .collect::<Result<_, _>>()?;
        let used: Vec<&Vec<(usize, PreparedImage)>> = device_images.iter().filter(|v| !v.is_empty()).collect();
        if used.len() != device_images.len() {
            return Err("device images: every view from 0 to the last must have some".into());
        }
        if spec.init.device.len() != device_images.len() {
            return Err(format!(
                "init.device has {} poses for {} views with device images",
                spec.init.device.len(),
                device_images.len()
            ));
        }
        let inits: Vec<Pose<Carm, Device>> = spec
            .init
            .device
            .iter()
            .enumerate()
            .map(|(k, p)| pose(p, &format!("init.device[{k}]")))
            .collect::<Result<_, _>>()?;
        let mut sched = schedule.clone();
        sched.step_mm = spec.settings.device_step_mm;
        let mut refine = vertebra.schedule.clone();
        refine.step_mm = spec.settings.device_step_mm;
        // Each view's images in configuration order, with their relative poses.
        let mut per_view = Vec::new();
        let mut rel = Vec::new();
        for v in &device_images {
            let mut v: Vec<&(usize, PreparedImage)> = v.iter().collect();
            v.sort_by_key(|(c, _)| *c);
            if rel.is_empty() {
                for (c, _) in &v {
                    rel.push(
                        *configs
                            .get(*c)
                            .ok_or_else(|| format!("configuration {c} has no entry in configs"))?,
                    );
                }
            }
            per_view.push(v.into_iter().map(|(_, p)| p.clone()).collect::<Vec<_>>());
        }
        let prepared = PreparedVolume::new(&model.volume);
        let t = Instant::now();
        if per_view.len() == 1 {
            let r = workflows::device(
                &per_view[0],
                &prepared,
                &model.rotation_centre,
                inits[0],
                &rel,
                &sched,
                seed,
            )
            .map_err(|e| format!("device registration: {e}"))?;
            result
                .runs
                .push(metrics("joint_device", &r.run, t.elapsed().as_secs_f64()));
            device_pose = Some(r.pose);
        } else {
            let (r, seconds) = multi_view_device_timed(
                &per_view,
                &prepared,
                &model.rotation_centre,
                &inits,
                &rel,
                &sched,
                &refine,
                seed,
            )
            .map_err(|e| format!("multi-view device registration: {e}"))?;
            for (k, (run, secs)) in r.runs.iter().zip(&seconds).enumerate() {
                let name = if k + 1 == r.runs.len() {
                    "multi_view_device".to_string()
                } else {
                    format!("joint_device_view{k}")
                };
                result.runs.push(metrics(&name, run, *secs));
            }
            views = r.views;
            device_pose = Some(r.device);
        }
        model_keep = Some(model);
    }
    result.device = device_pose.as_ref().map(Pose::to_array);
    result.views = views.iter().map(Pose::to_array).collect();

    // Spine.
    let spine_idx: Vec<usize> = (0..spec.images.len())
        .filter(|&i| spec.images[i].kind == ImageKind::Spine)
        .collect();
    let mut anatomy_keep = None;
    let mut vert_poses = Vec::new();
    if !spine_idx.is_empty() {
        let ct = spec.ct.as_ref().ok_or("spine images need a ct section")?;
        let names: Vec<&str> = ct.vertebrae.iter().map(String::as_str).collect();
        let dir = l.base.join(&ct.dir);
        let volume = ct
            .volume
            .as_ref()
            .map_or_else(|| dir.join("cxr.nii.gz"), |v| l.base.join(v));
        let anatomy = Anatomy::load_with_ct(&dir, &volume, &names).map_err(|e| e.to_string())?;
        let init: Option<Pose<Carm, Ct>> = spec.init.spine.as_ref().map(|p| pose(p, "init.spine")).transpose()?;
        if init.is_none() && spec.init.automatic.is_none() {
            return Err("spine images need init.spine or init.automatic".into());
        }
        let mut by_view: Vec<PreparedImage> = Vec::new();
        for &i in &spine_idx {
            let k = spec.images[i].view;
            let mut p = prep(i)?;
            p.view_from_ref = *views.get(k).ok_or_else(|| {
                format!(
                    "spine image {i} is in view {k}, but only {} views are known (device images recover them)",
                    views.len()
                )
            })?;
            if k == 0 {
                by_view.insert(0, p);
            } else {
                by_view.push(p);
            }
        }
        let verts = anatomy.objects();
        let t = Instant::now();
        let context = &anatomy.prepared_background;
        let rigid = match (init, &spec.init.automatic) {
            (Some(init), _) => workflows::rigid_spine(
                &by_view[..1],
                &verts,
                Some(context),
                init,
                &schedule,
                seed.wrapping_add(1),
            )
            .map_err(|e| format!("rigid spine registration: {e}"))?,
            (None, Some(a)) => {
                if !(a.source_to_iso_mm.is_finite() && a.source_to_iso_mm > 0.0) {
                    return Err(format!(
                        "init.automatic.source_to_iso_mm = {}: must be a positive distance",
                        a.source_to_iso_mm
                    ));
                }
                let n = anatomy.vertebrae.len().max(1) as f64;
                let c = anatomy
                    .vertebrae
                    .iter()
                    .fold(foramen_geometry::nalgebra::Vector3::zeros(), |s, v| {
                        s + v.centroid_frame.translation()
                    })
                    / n;
                let ap = foramen_study::trial::ap_rotation();
                let nominal: Pose<Carm, Ct> = Pose::from_parts(
                    foramen_geometry::nalgebra::Vector3::new(0.0, 0.0, a.source_to_iso_mm) - ap * c,
                    ap,
                );
                let search = a.search.clone().unwrap_or_default();
                let r = workflows::automatic_rigid_spine(
                    &by_view[..1],
                    &verts,
                    Some(context),
                    nominal,
                    &search,
                    &schedule,
                    seed.wrapping_add(1),
                )
                .map_err(|e| format!("automatic spine initialisation: {e}"))?;
                tracing::info!(start = r.start, costs = ?r.start_costs, "automatic initialisation");
                result.auto_init_start = Some(r.start);
                r.registered
            }
            (None, None) => return Err("spine images need init.spine or init.automatic".into()),
        };
        result
            .runs
            .push(metrics("rigid_spine", &rigid.run, t.elapsed().as_secs_f64()));
        result.rigid_spine = Some(rigid.pose.to_array());
        let t = Instant::now();
        let est = vec![rigid.pose; verts.len()];
        let vbv = workflows::vertebra_by_vertebra(
            &by_view,
            &verts,
            Some((context, rigid.pose)),
            &est,
            &vertebra,
            seed.wrapping_add(2),
        )
        .map_err(|e| format!("vertebra-by-vertebra registration: {e}"))?;
        result
            .runs
            .push(metrics("vertebra_by_vertebra", &vbv.run, t.elapsed().as_secs_f64()));
        result.vertebrae = anatomy
            .vertebrae
            .iter()
            .zip(&vbv.pose)
            .map(|(v, p)| (v.name.clone(), p.to_array()))
            .collect();
        vert_poses = vbv.pose;
        anatomy_keep = Some(anatomy);
    }
    result.seconds = t_all.elapsed().as_secs_f64();
    result.peak_resident_bytes = crate::peak_memory::peak_resident_bytes();
    let out = args.out.clone().unwrap_or_else(|| l.base.join("result.json"));
    let text = serde_json::to_string_pretty(&result).map_err(|e| e.to_string())?;
    std::fs::write(&out, text).map_err(|e| format!("{}: {e}", out.display()))?;
    println!(
        "registration: {:.1} s in total ({:.1} s in the registration runs below), peak resident memory {}; result written to {}",
        result.seconds,
        result.runs.iter().map(|r| r.seconds).sum::<f64>(),
        crate::peak_memory::describe_peak(),
        out.display()
    );
    for r in &result.runs {
        let last = r.levels.last();
        println!(
            "  {:24} {:6.1} s  final similarity {}",
            r.stage,
            r.seconds,
            last.map_or("—".to_string(), |o| format!("{:.4?}", o.shot_similarity))
        );
    }
    if let Some(dir) = &args.overlay {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
        for (i, im) in spec.images.iter().enumerate() {
            let (img, g) = &l.images[i];
            let view = views.get(im.view).copied().unwrap_or_else(Pose::identity_between);
            let mut objs: Vec<(DrrObject<'_>, [u8; 3])> = Vec::new();
            if let (ImageKind::Device, Some(m), Some(d)) = (&im.kind, &model_keep, &device_pose) {
                let c = spec
                    .configs
                    .get(im.config)
                    .map(|c| pose::<Device, Device>(c, "configs"))
                    .transpose()?
                    .unwrap_or_else(Pose::identity);
                objs.push((DrrObject::new(&m.volume, *d * c).in_view(&view), [255, 60, 40]));
            }
            if let (ImageKind::Spine, Some(a)) = (&im.kind, &anatomy_keep) {
                for (v, p) in a.vertebrae.iter().zip(&vert_poses) {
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

/// Writes the X-ray (contrast-stretched, bright = attenuating) with each object's outline (the
/// strong edges of its DRR) in its colour, as an 8-bit RGB PNG.
fn write_overlay(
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

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::Voxel;
    use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
    use foramen_imaging::volume::Volume;

    /// A small asymmetric device phantom, 1 mm voxels, centred on its frame.
    fn phantom() -> Volume<Device> {
        let n = 16;
        let data = (0..n * n * n)
            .map(|p| {
                let (i, j, k) = (p % n, (p / n) % n, p / (n * n));
                let rod = (i as f64 - 5.0).powi(2) + (j as f64 - 9.0).powi(2) < 5.0;
                let ball = (i as f64 - 11.0).powi(2) + (j as f64 - 5.0).powi(2) + (k as f64 - 8.0).powi(2) < 7.0;
                0.01 + if rod { 0.05 } else { 0.0 } + if ball { 0.08 } else { 0.0 }
            })
            .collect();
        let c = -(n as f64 - 1.0) / 2.0;
        Volume::new(
            [n; 3],
            [1.0; 3],
            Pose::<Device, Voxel>::from_parts(Vector3::new(c, c, c), UnitQuaternion::identity()),
            data,
        )
        .unwrap()
    }

    #[test]
    fn the_timed_multi_view_device_is_the_workflow_bit_for_bit() {
        let model = phantom();
        let prepared = PreparedVolume::new(&model);
        let pivot = foramen_geometry::Point::<Device>::origin();
        // 1536 CIOS pixels binned 8× = the 0.125 level's scale.
        let g = foramen_imaging::CarmGeometry::centred(192, 192, 0.194 * 8.0, 1020.0);
        let iso = Vector3::new(0.0, 0.0, 700.0);
        let views: Vec<Pose<CarmView, Carm>> = [0.0f64, 0.35]
            .iter()
            .map(|a| {
                let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), *a);
                Pose::<Carm, CarmView>::from_parts(iso - r * iso, r).inverse()
            })
            .collect();
        let truth: Pose<Carm, Device> = Pose::from_parts(
            Vector3::new(-3.0, 4.0, 690.0),
            UnitQuaternion::from_euler_angles(0.4, 0.2, -0.3),
        );
        let configs: Vec<Pose<Device, Device>> = vec![
            Pose::identity(),
            Pose::from_parts(
                Vector3::new(6.0, -3.0, 2.0),
                UnitQuaternion::from_euler_angles(0.1, 0.1, -0.1),
            ),
        ];
        let mut single = Schedule::standard();
        single.levels.truncate(1);
        single.levels[0].population = 6;
        single.levels[0].max_iterations = 3;
        let refine = single.clone();
        let images: Vec<Vec<PreparedImage>> = views
            .iter()
            .map(|v| {
                configs
                    .iter()
                    .map(|c| {
                        let fixed = render(
                            &g,
                            &[DrrObject::new(&model, truth * *c).in_view(v)],
                            &DrrSettings::default(),
                        );
                        PreparedImage::new(&fixed, &g, 8, &single.factors(), 0.125, Pose::identity_between()).unwrap()
                    })
                    .collect()
            })
            .collect();
        let init: Vec<Pose<Carm, Device>> = views
            .iter()
            .map(|v| {
                let t: Pose<CarmView, Device> = *v * truth;
                let t: Pose<Carm, Device> = Pose::from_isometry(*t.isometry());
                Pose::<Carm, Carm>::from_parts(Vector3::new(2.0, -1.0, 3.0), UnitQuaternion::identity()) * t
            })
            .collect();
        let want =
            workflows::multi_view_device(&images, &prepared, &pivot, &init, &configs, &single, &refine, 9).unwrap();
        let (got, seconds) =
            multi_view_device_timed(&images, &prepared, &pivot, &init, &configs, &single, &refine, 9).unwrap();
        assert_eq!(got.device.to_array(), want.device.to_array());
        let arrays = |v: &[Pose<CarmView, Carm>]| v.iter().map(Pose::to_array).collect::<Vec<_>>();
        assert_eq!(arrays(&got.views), arrays(&want.views));
        assert_eq!(got.runs.len(), 3);
        for (a, b) in got.runs.iter().zip(&want.runs) {
            assert_eq!(a.levels, b.levels);
            assert!(a.levels[0].evaluations > 0);
        }
        assert_eq!(seconds.len(), got.runs.len());
        assert!(seconds.iter().all(|s| s.is_finite() && *s >= 0.0), "{seconds:?}");
        // Inconsistent inputs are the workflow's error, not a panic.
        assert!(
            multi_view_device_timed(&images, &prepared, &pivot, &init[..1], &configs, &single, &refine, 9).is_err()
        );
    }
}
