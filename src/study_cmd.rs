//! `foramen study`: the paper's simulation study (Table I, Fig. 5).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use foramen_geometry::{Device, Pose};
use foramen_imaging::device::{DeviceDesign, RasterSettings};
use foramen_imaging::drr::PreparedVolume;
use foramen_imaging::image::Image;
use foramen_imaging::xray_io::{PngScale, write_png};
use foramen_registration::neldermead::NelderMeadSettings;
use foramen_study::StudyError;
use foramen_study::anatomy::{Anatomy, default_ct_dir};
use foramen_study::report::{self, Summary};
use foramen_study::trial::{Row, StudyConfig, Workflows, run_trial};
use indicatif::{ProgressBar, ProgressStyle};

/// Arguments of `foramen study`.
#[derive(clap::Args, Debug)]
pub struct StudyArgs {
    /// Trials in the whole study (the paper: 1000); this run does its shard of them.
    #[arg(long, default_value_t = 1000)]
    trials: usize,
    /// Study seed: trial `i` draws from a seed derived from it and `i` (logged per row).
    #[arg(long, default_value_t = 20221101)]
    seed: u64,
    /// Run shard `i/n` (trials `i, i+n, i+2n, …`, `0 ≤ i < n`); merge shards with `--merge`.
    #[arg(long, default_value = "0/1")]
    shard: String,
    /// Output folder (CSV per trial, summary table and JSON, histograms).
    #[arg(long, default_value = "study-out")]
    out: PathBuf,
    /// The example CT folder (default `.cache/diffdrr/example-ct` or `FORAMEN_CT_DIR`).
    #[arg(long)]
    ct: Option<PathBuf>,
    /// Read the CT itself from here instead of `cxr.nii.gz` in the `--ct` folder: a NIfTI file
    /// or a folder holding one DICOM CT series (on the grid of the folder's `mask.nii.gz`).
    #[arg(long)]
    ct_volume: Option<PathBuf>,
    /// Simulated image resolution relative to the 1536² detector (1 = full, 0.5 = 768²).
    #[arg(long)]
    detector_scale: Option<f64>,
    /// End the last level of every registration with a Nelder–Mead search of at most this
    /// many cost evaluations (0: CMA-ES alone, the default).
    #[arg(long, default_value_t = 0)]
    local_evals: usize,
    /// Fail (exit 1) when a workflow misses its threshold: `targets` (the accuracy
    /// targets, times `--slack`) or `ci` (the regression gate of the CI preset, README).
    #[arg(long)]
    check: Option<String>,
    /// Factor on the error thresholds of `--check` (1 = the targets).
    #[arg(long, default_value_t = 1.0)]
    slack: f64,
    /// Do not run: merge these shard CSVs into the output folder's summary.
    #[arg(long, num_args = 1..)]
    merge: Vec<PathBuf>,
    /// Do not run: write trial `--export-trial`'s simulated images, a `foramen register`
    /// problem (`problem.json`) and its ground truth (`truth.json`) into this folder.
    #[arg(long)]
    export: Option<PathBuf>,
    /// Settings preset: `full` (the study as documented) or `ci` (the reduced configuration CI
    /// runs: 384² images, two device configurations, smaller searches).
    #[arg(long, default_value = "full")]
    preset: String,
    /// Which workflows, a comma-separated list of groups: `all`; `single` (single-view device,
    /// rigid spine, vertebra-by-vertebra); `multi` (joint device and the multi-view device and
    /// spine workflows of Table I, in the simulated C-arm views); `device`; `spine`; `auto` (the
    /// automatic initialisation); `recovered` (the views recovered from the device, and the
    /// device registered in them).
    #[arg(long, default_value = "all")]
    workflows: String,
    /// The trial `--export` writes.
    #[arg(long, default_value_t = 0)]
    export_trial: usize,
}

/// Writes one trial as a `foramen register` problem with its truth.
fn export(
    dir: &Path,
    anatomy: &Anatomy,
    model: &PreparedVolume<Device>,
    config: &StudyConfig,
    args: &StudyArgs,
) -> Result<(), StudyError> {
    use foramen_imaging::xray_io::{PixelMeaning, XrayImage, XrayMetadata, write_xray};
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    let setup = foramen_study::trial::sample(anatomy, config, args.seed, args.export_trial);
    let images = foramen_study::trial::simulate(anatomy, model, &setup, config);
    let g = foramen_study::trial::detector(config);
    let mut specs = Vec::new();
    let mut write = |name: String, img: &Image, kind: &str, view: usize, cfg: usize| -> Result<(), StudyError> {
        let path = dir.join(&name);
        let mut meta = XrayMetadata::new(PixelMeaning::LineIntegral);
        meta.description = Some(format!("foramen study seed {} trial {}", args.seed, args.export_trial));
        write_xray(
            &path,
            &XrayImage {
                image: img.clone(),
                geometry: g,
                metadata: meta,
            },
        )
        .map_err(|e| StudyError::Settings(e.to_string()))?;
        specs.push(serde_json::json!({"file": name, "kind": kind, "view": view, "config": cfg}));
        Ok(())
    };
    for (k, img) in images.spine.iter().enumerate() {
        write(format!("spine_view{k}.npy"), img, "spine", k, 0)?;
    }
    for (k, v) in images.device.iter().enumerate() {
        for (j, img) in v.iter().enumerate() {
            write(format!("device_view{k}_config{j}.npy"), img, "device", k, j)?;
        }
    }
    let ct_dir = std::fs::canonicalize(&anatomy.dir).unwrap_or_else(|_| anatomy.dir.clone());
    let mut problem = serde_json::json!({
        "version": 1,
        "ct": {"dir": ct_dir, "vertebrae": anatomy.vertebrae.iter().map(|v| v.name.clone()).collect::<Vec<_>>()},
        "device": {},
        "images": specs,
        "configs": setup.configs.iter().map(Pose::to_array).collect::<Vec<_>>(),
        "init": {"spine": setup.spine_init.to_array(), "device": setup.device_init.iter().map(Pose::to_array).collect::<Vec<_>>()},
        "settings": {"seed": args.seed},
    });
    if let Some(v) = &args.ct_volume {
        problem["ct"]["volume"] = serde_json::json!(std::fs::canonicalize(v).unwrap_or_else(|_| v.clone()));
    }
    let truth = serde_json::json!({
        "device": setup.device.to_array(),
        "views": setup.views.iter().map(Pose::to_array).collect::<Vec<_>>(),
        "vertebrae": setup.vertebrae.iter().map(Pose::to_array).collect::<Vec<_>>(),
        "spine_undeformed": setup.spine.to_array(),
    });
    for (name, v) in [("problem.json", problem), ("truth.json", truth)] {
        let p = dir.join(name);
        let text = serde_json::to_string_pretty(&v).map_err(|e| StudyError::Settings(e.to_string()))?;
        std::fs::write(&p, text).map_err(io(&p))?;
    }
    println!("exported trial {} to {}", args.export_trial, dir.display());
    Ok(())
}

fn parse_shard(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once('/')
        .ok_or_else(|| format!("--shard {s:?}: expected i/n, e.g. 0/4"))?;
    let i: usize = a.parse().map_err(|_| format!("--shard {s:?}: {a:?} is not a number"))?;
    let n: usize = b.parse().map_err(|_| format!("--shard {s:?}: {b:?} is not a number"))?;
    if n == 0 || i >= n {
        return Err(format!("--shard {s:?}: need 0 ≤ i < n"));
    }
    Ok((i, n))
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> StudyError + '_ {
    move |source| StudyError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// The Fig. 5 joint histogram of translation (x, 0–`tmax` mm) and rotation (y, 0–`rmax`°)
/// errors: 40 × 40 bins, 5 px each, darker = more trials.
fn histogram(rows: &[&Row], tmax: f64, rmax: f64) -> Image {
    const BINS: usize = 40;
    const PX: usize = 5;
    let mut counts = [[0u32; BINS]; BINS];
    for r in rows {
        let bx = ((r.trans_mm / tmax) * BINS as f64)
            .floor()
            .clamp(0.0, (BINS - 1) as f64) as usize;
        let by = ((r.rot_deg / rmax) * BINS as f64).floor().clamp(0.0, (BINS - 1) as f64) as usize;
        counts[by][bx] += 1;
    }
    let max = counts.iter().flatten().copied().max().unwrap_or(1).max(1);
    let n = BINS * PX;
    let mut img = Image::zeros(n, n);
    for v in 0..n {
        for u in 0..n {
            // Rotation grows upwards.
            let c = counts[BINS - 1 - v / PX][u / PX];
            img.pixels[v * n + u] = 1.0 - f32::from(u16::try_from(c * 1000 / max).unwrap_or(1000)) / 1000.0;
        }
    }
    img
}

fn write_outputs(rows: &[Row], out: &Path, csv_name: &str) -> Result<Vec<Summary>, StudyError> {
    std::fs::create_dir_all(out).map_err(io(out))?;
    let csv = out.join(csv_name);
    std::fs::write(&csv, report::to_csv(rows)).map_err(io(&csv))?;
    let summaries = report::summarise(rows);
    let md = out.join("summary.md");
    std::fs::write(&md, report::table(&summaries)).map_err(io(&md))?;
    let js = out.join("summary.json");
    let text = serde_json::to_string_pretty(&summaries).map_err(|e| StudyError::Settings(e.to_string()))?;
    std::fs::write(&js, text).map_err(io(&js))?;
    for s in &summaries {
        let of: Vec<&Row> = rows.iter().filter(|r| r.workflow == s.workflow).collect();
        let path = out.join(format!("hist_{}.png", s.workflow));
        write_png(
            &path,
            &histogram(&of, 4.0, 4.0),
            PngScale {
                offset: 0.0,
                scale: 1.0 / 65535.0,
            },
        )
        .map_err(|e| StudyError::Settings(e.to_string()))?;
    }
    Ok(summaries)
}

fn finish(summaries: &[Summary], args: &StudyArgs) -> ExitCode {
    println!("{}", report::table(summaries));
    println!("written to {}", args.out.display());
    if let Some(which) = &args.check {
        let f = match which.as_str() {
            "targets" => report::failures(summaries, args.slack),
            "ci" => report::ci_failures(summaries),
            w => vec![format!("--check {w:?}: expected targets or ci")],
        };
        if !f.is_empty() {
            for x in &f {
                eprintln!("study check FAILED: {x}");
            }
            return ExitCode::from(1);
        }
        println!("study check ({which}): every workflow within its threshold");
    }
    ExitCode::SUCCESS
}

/// Runs `foramen study`.
pub fn study_cmd(args: &StudyArgs) -> ExitCode {
    match run(args) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("foramen study: {e}");
            ExitCode::from(2)
        }
    }
}

fn run(args: &StudyArgs) -> Result<ExitCode, StudyError> {
    if !args.merge.is_empty() {
        let paths: Vec<&Path> = args.merge.iter().map(PathBuf::as_path).collect();
        let rows = report::merge(&paths)?;
        let s = write_outputs(&rows, &args.out, "trials.csv")?;
        return Ok(finish(&s, args));
    }
    let (shard, shards) = parse_shard(&args.shard).map_err(StudyError::Settings)?;
    let mut config = match args.preset.as_str() {
        "full" => StudyConfig::default(),
        "ci" => StudyConfig::ci(),
        p => return Err(StudyError::Settings(format!("--preset {p:?}: expected full or ci"))),
    };
    if let Some(s) = args.detector_scale {
        if !(s.is_finite() && (0.25..=1.0).contains(&s)) {
            return Err(StudyError::Settings(format!(
                "--detector-scale {s}: must be in [0.25, 1]"
            )));
        }
        config.detector_scale = s;
    }
    config.validate()?;
    if args.local_evals > 0 {
        let local = NelderMeadSettings {
            max_evaluations: args.local_evals,
            ..NelderMeadSettings::default()
        };
        for s in [
            &mut config.schedule,
            &mut config.rigid_spine,
            &mut config.vertebra.schedule,
            &mut config.device_refine,
        ] {
            if let Some(l) = s.levels.last_mut() {
                l.local = Some(local.clone());
            }
        }
    }
    config.workflows = Workflows::parse(&args.workflows).map_err(StudyError::Settings)?;
    let dir = args.ct.clone().unwrap_or_else(default_ct_dir);
    let t0 = Instant::now();
    let volume = args.ct_volume.clone().unwrap_or_else(|| dir.join("cxr.nii.gz"));
    let anatomy = Anatomy::load_with_ct(&dir, &volume, &[])?;
    let model = DeviceDesign::default()
        .build(&RasterSettings::default())
        .map_err(|e| StudyError::Settings(format!("device model: {e}")))?;
    let prepared = PreparedVolume::new(&model.volume);
    tracing::info!(
        seconds = t0.elapsed().as_secs_f64(),
        vertebrae = anatomy.vertebrae.len(),
        "anatomy and device model ready"
    );
    if let Some(dir) = &args.export {
        export(dir, &anatomy, &prepared, &config, args)?;
        return Ok(ExitCode::SUCCESS);
    }
    let mine: Vec<usize> = (shard..args.trials).step_by(shards).collect();
    println!(
        "study: seed {}, shard {shard}/{shards}: {} of {} trials, detector {}², CT {}",
        args.seed,
        mine.len(),
        args.trials,
        foramen_study::trial::detector(&config).width,
        volume.display()
    );
    let bar = ProgressBar::new(mine.len() as u64);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} trials, {elapsed} elapsed, eta {eta}")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    let mut rows = Vec::new();
    for &i in &mine {
        rows.extend(run_trial(&anatomy, &model, &prepared, &config, args.seed, i)?);
        bar.inc(1);
    }
    bar.finish_and_clear();
    let name = if shards == 1 {
        "trials.csv".to_string()
    } else {
        format!("trials-shard-{shard}-of-{shards}.csv")
    };
    let s = write_outputs(&rows, &args.out, &name)?;
    println!(
        "study time: {:.1} s for {} trials, peak resident memory {}",
        t0.elapsed().as_secs_f64(),
        mine.len(),
        crate::peak_memory::describe_peak()
    );
    Ok(finish(&s, args))
}
