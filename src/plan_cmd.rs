//! `foramen plan …`: check a plan against its CT, and exchange it with 3D Slicer
//! (docs/planning.md).

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use foramen_controller::config::ControllerConfig;
use foramen_controller::kinematics::RobotModel;
use foramen_imaging::labels::{LabelTable, LabelVolume};
use foramen_imaging::nifti::read_nifti;
use foramen_imaging::volume::Volume;
use foramen_planning::plan::{CtIdentity, sha256_file};
use foramen_planning::propose::{PlanRequest, ProposeConfig, propose_plan};
use foramen_planning::render::render_plan;
use foramen_planning::slicer::{self, CoordinateSystem};
use foramen_planning::{Anatomy, CheckConfig, PlanFile, Side, check_plan};

/// `foramen plan` subcommands.
#[derive(clap::Subcommand, Debug)]
pub enum PlanCmd {
    /// Check every target: inside its safety zone, path clear of bone, needle long enough,
    /// start and target poses reachable. Prints a table; exits non-zero when a check fails.
    Check(CheckArgs),
    /// Propose a plan from the segmentation: per level and side a transforaminal target below
    /// the pedicle, a safety zone (safe/Kambin's triangle prism) and an oblique trajectory
    /// clear of bone (docs/planning.md). A geometric heuristic: review it (`plan render`).
    Propose(ProposeArgs),
    /// Render review pictures (PNG) of every target: CT slices along and across the needle
    /// with the needle, target, entry and zone drawn, and an index.md listing them.
    Render(RenderArgs),
    /// Write the plan's trajectories (Line) and zones (ClosedCurve, or Plane per face) as
    /// Slicer Markups JSON.
    ExportSlicer {
        /// The plan.
        plan: PathBuf,
        /// The `.mrk.json` to write.
        out: PathBuf,
        /// Store RAS coordinates (default LPS).
        #[arg(long)]
        ras: bool,
        /// Write each zone as one Plane markup per face instead of a ClosedCurve.
        #[arg(long)]
        zone_planes: bool,
    },
    /// Replace the plan's trajectories and zones with those of a Slicer Markups JSON file
    /// (matched by label) and write the updated plan.
    ImportSlicer {
        /// The plan.
        plan: PathBuf,
        /// The `.mrk.json` to read.
        markups: PathBuf,
        /// The plan to write.
        out: PathBuf,
    },
}

/// Where the CT, segmentation and label table come from.
#[derive(clap::Args, Debug)]
pub struct CtArgs {
    /// Folder holding `cxr.nii.gz`, `mask.nii.gz` and `structures.csv` (default: the example CT
    /// cache, or `$FORAMEN_CT_DIR`).
    #[arg(long)]
    ct_dir: Option<PathBuf>,
    /// The CT volume (default: `<ct-dir>/cxr.nii.gz`).
    #[arg(long)]
    ct: Option<PathBuf>,
    /// The segmentation (default: `<ct-dir>/mask.nii.gz`).
    #[arg(long)]
    labels: Option<PathBuf>,
    /// The label names table (default: `<ct-dir>/structures.csv`).
    #[arg(long)]
    structures: Option<PathBuf>,
}

/// Arguments of `foramen plan propose`.
#[derive(clap::Args, Debug)]
pub struct ProposeArgs {
    /// The plan to write (JSON).
    out: PathBuf,
    #[command(flatten)]
    input: CtArgs,
    /// Levels, upper/lower vertebra, comma-separated (e.g. `T12/L1,L1/L2,L2/L3`).
    #[arg(long, default_value = "T12/L1,L1/L2,L2/L3")]
    levels: String,
    /// Sides, comma-separated (`left`, `right`).
    #[arg(long, default_value = "left,right")]
    sides: String,
    /// The registration objects, in pose order, comma-separated (default: the levels'
    /// vertebrae, top to bottom).
    #[arg(long)]
    vertebrae: Option<String>,
    /// The robot (`ur10` or `ur10e`).
    #[arg(long, default_value = "ur10")]
    robot: String,
}

/// Arguments of `foramen plan render`.
#[derive(clap::Args, Debug)]
pub struct RenderArgs {
    /// The plan (JSON).
    plan: PathBuf,
    /// The folder to write the PNGs and index.md into.
    out_dir: PathBuf,
    #[command(flatten)]
    input: CtArgs,
    /// Pixel size of the axial views (mm; the zoomed views use half).
    #[arg(long, default_value_t = 0.4)]
    px_mm: f64,
}

/// Arguments of `foramen plan check`.
#[derive(clap::Args, Debug)]
pub struct CheckArgs {
    /// The plan (JSON).
    plan: PathBuf,
    /// Folder holding `cxr.nii.gz`, `mask.nii.gz` and `structures.csv` (default: the example CT
    /// cache, or `$FORAMEN_CT_DIR`).
    #[arg(long)]
    ct_dir: Option<PathBuf>,
    /// The CT volume (default: `<ct-dir>/cxr.nii.gz`).
    #[arg(long)]
    ct: Option<PathBuf>,
    /// The segmentation (default: `<ct-dir>/mask.nii.gz`).
    #[arg(long)]
    labels: Option<PathBuf>,
    /// The label names table (default: `<ct-dir>/structures.csv`).
    #[arg(long)]
    structures: Option<PathBuf>,
    /// Also count CT voxels at or above this HU as bone.
    #[arg(long)]
    bone_hu: Option<f64>,
    /// Length before the target not held to the clearance margin (mm).
    #[arg(long, default_value_t = 10.0)]
    tip_allowance_mm: f64,
}

/// Runs a `foramen plan` subcommand.
pub fn plan_cmd(cmd: &PlanCmd) -> ExitCode {
    let r = match cmd {
        PlanCmd::Check(args) => check(args),
        PlanCmd::Propose(args) => propose(args),
        PlanCmd::Render(args) => render(args),
        PlanCmd::ExportSlicer {
            plan,
            out,
            ras,
            zone_planes,
        } => export(plan, out, *ras, *zone_planes),
        PlanCmd::ImportSlicer { plan, markups, out } => import(plan, markups, out),
    };
    match r {
        Ok(code) => code,
        Err(e) => {
            eprintln!("foramen plan: {e}");
            ExitCode::from(2)
        }
    }
}

fn export(plan: &Path, out: &Path, ras: bool, zone_planes: bool) -> Result<ExitCode, String> {
    let p = PlanFile::load(plan).map_err(|e| e.to_string())?;
    let cs = if ras {
        CoordinateSystem::Ras
    } else {
        CoordinateSystem::Lps
    };
    let text = slicer::write_markups_json(&slicer::plan_to_markups_with(&p, zone_planes), cs);
    std::fs::write(out, text).map_err(|e| format!("{}: {e}", out.display()))?;
    println!("wrote {} ({} targets)", out.display(), p.targets.len());
    Ok(ExitCode::SUCCESS)
}

fn import(plan: &Path, markups: &Path, out: &Path) -> Result<ExitCode, String> {
    let mut p = PlanFile::load(plan).map_err(|e| e.to_string())?;
    let origin = markups.display().to_string();
    let text = std::fs::read_to_string(markups).map_err(|e| format!("{origin}: {e}"))?;
    let m = slicer::read_markups_json(&text, &origin).map_err(|e| e.to_string())?;
    let updated = slicer::apply_markups(&mut p, &m, &origin).map_err(|e| e.to_string())?;
    p.save(out).map_err(|e| e.to_string())?;
    println!("wrote {}: updated {}", out.display(), updated.join(", "));
    Ok(ExitCode::SUCCESS)
}

fn check(args: &CheckArgs) -> Result<ExitCode, String> {
    let plan = PlanFile::load(&args.plan).map_err(|e| e.to_string())?;
    let dir = args
        .ct_dir
        .clone()
        .unwrap_or_else(foramen_study::anatomy::default_ct_dir);
    let ct_path = args.ct.clone().unwrap_or_else(|| dir.join("cxr.nii.gz"));
    let labels_path = args.labels.clone().unwrap_or_else(|| dir.join("mask.nii.gz"));
    let table_path = args.structures.clone().unwrap_or_else(|| dir.join("structures.csv"));
    let ct = read_nifti(&ct_path).map_err(|e| format!("{}: {e}", ct_path.display()))?;
    plan.check_ct(&ct_path, ct.dims, ct.spacing)
        .map_err(|e| e.to_string())?;
    let table = LabelTable::read_csv(&table_path).map_err(|e| e.to_string())?;
    let labels = LabelVolume::read_nifti(&labels_path)
        .map_err(|e| e.to_string())?
        .with_table(table);
    labels
        .check_same_grid(&ct)
        .map_err(|e| format!("{}: {e}", labels_path.display()))?;
    let controller = match plan.robot.model {
        RobotModel::Ur10 => ControllerConfig::ur10(),
        RobotModel::Ur10e => ControllerConfig::ur10e(),
    };
    let mut cfg = CheckConfig::from_controller(&controller);
    cfg.bone_hu = args.bone_hu;
    cfg.tip_allowance_mm = args.tip_allowance_mm;
    let anatomy = Anatomy {
        labels: &labels,
        ct: Some(&ct),
    };
    let reports = check_plan(&plan, &anatomy, &cfg, &controller)?;
    println!(
        "plan {} on {} ({} targets); clearance ≥ {:.1} mm up to {:.1} mm before the target, zone margin {:.1} mm, needle margin {:.1} mm",
        args.plan.display(),
        plan.ct.file,
        reports.len(),
        cfg.min_clearance_mm,
        cfg.tip_allowance_mm,
        cfg.zone_margin_mm,
        cfg.needle_length_margin_mm
    );
    println!(
        "{:<14} {:>9} {:>10} {:>8} {:<16} {:>9} {:>8} {:>8} {:>8} {:>10} {:>10}  result",
        "target",
        "zone mm",
        "clear mm",
        "at mm",
        "nearest bone",
        "tip clr",
        "path mm",
        "skin mm",
        "needle",
        "start jnt°",
        "target jnt°"
    );
    let mut failed = 0;
    for r in &reports {
        let c = &r.clearance;
        let clear = if c.at_least {
            format!("≥{:.2}", c.min_mm)
        } else {
            format!("{:.2}", c.min_mm)
        };
        let jm = |k: usize| {
            r.reach[k].joint_margin.map_or("unreach".to_string(), |(j, m)| {
                format!("{:.1} (j{})", m.to_degrees(), j + 1)
            })
        };
        println!(
            "{:<14} {:>9.2} {:>10} {:>8.1} {:<16} {:>9.2} {:>8.1} {:>8} {:>4.0}/{:<3.0} {:>10} {:>10}  {}",
            r.label,
            r.zone_depth_mm,
            clear,
            c.depth_mm,
            r.structure,
            r.target_clearance_mm,
            r.path_mm,
            r.skin_depth_mm.map_or("-".to_string(), |d| format!("{d:.1}")),
            r.needle_mm,
            r.needle_needed_mm,
            jm(0),
            jm(1),
            if r.passed() { "ok" } else { "FAIL" }
        );
        if !r.passed() {
            failed += 1;
        }
    }
    for r in &reports {
        for f in &r.failures {
            println!("FAIL {f}");
        }
    }
    if failed == 0 {
        println!("all {} targets pass", reports.len());
        Ok(ExitCode::SUCCESS)
    } else {
        println!("{failed} of {} targets fail", reports.len());
        Ok(ExitCode::from(1))
    }
}

/// The CT, the segmentation (with its table) and the CT's path, checked to share a grid.
fn load_inputs(a: &CtArgs) -> Result<(Volume, LabelVolume, PathBuf), String> {
    let dir = a.ct_dir.clone().unwrap_or_else(foramen_study::anatomy::default_ct_dir);
    let ct_path = a.ct.clone().unwrap_or_else(|| dir.join("cxr.nii.gz"));
    let labels_path = a.labels.clone().unwrap_or_else(|| dir.join("mask.nii.gz"));
    let table_path = a.structures.clone().unwrap_or_else(|| dir.join("structures.csv"));
    let ct = read_nifti(&ct_path).map_err(|e| format!("{}: {e}", ct_path.display()))?;
    let table = LabelTable::read_csv(&table_path).map_err(|e| e.to_string())?;
    let labels = LabelVolume::read_nifti(&labels_path)
        .map_err(|e| e.to_string())?
        .with_table(table);
    labels
        .check_same_grid(&ct)
        .map_err(|e| format!("{}: {e}", labels_path.display()))?;
    Ok((ct, labels, ct_path))
}

/// `T12` → `vertebrae_T12`; a name already carrying the prefix is kept.
fn vertebra_name(s: &str) -> String {
    let s = s.trim();
    if s.starts_with("vertebrae_") {
        s.to_string()
    } else {
        format!("vertebrae_{s}")
    }
}

fn propose(a: &ProposeArgs) -> Result<ExitCode, String> {
    let mut levels = Vec::new();
    for lv in a.levels.split(',').filter(|s| !s.trim().is_empty()) {
        let Some((u, l)) = lv.split_once('/') else {
            return Err(format!("--levels: {lv:?} is not UPPER/LOWER (e.g. L1/L2)"));
        };
        levels.push((vertebra_name(u), vertebra_name(l)));
    }
    if levels.is_empty() {
        return Err("--levels: no level given".into());
    }
    let mut sides = Vec::new();
    for s in a.sides.split(',').filter(|s| !s.trim().is_empty()) {
        sides.push(match s.trim() {
            "left" => Side::Left,
            "right" => Side::Right,
            other => return Err(format!("--sides: {other:?} is not left or right")),
        });
    }
    if sides.is_empty() {
        return Err("--sides: no side given".into());
    }
    let model = match a.robot.as_str() {
        "ur10" => RobotModel::Ur10,
        "ur10e" => RobotModel::Ur10e,
        other => return Err(format!("--robot: {other:?} is not ur10 or ur10e")),
    };
    let (ct, labels, ct_path) = load_inputs(&a.input)?;
    let vertebrae: Vec<String> = match &a.vertebrae {
        Some(v) => v
            .split(',')
            .filter(|s| !s.trim().is_empty())
            .map(vertebra_name)
            .collect(),
        None => {
            let mut v: Vec<String> = Vec::new();
            for (u, l) in &levels {
                for n in [u, l] {
                    if !v.contains(n) {
                        v.push(n.clone());
                    }
                }
            }
            v
        }
    };
    for (u, _) in &levels {
        if !vertebrae.contains(u) {
            return Err(format!("--vertebrae: {u} carries a target but is not listed"));
        }
    }
    let identity = CtIdentity {
        file: ct_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        sha256: sha256_file(&ct_path).map_err(|e| e.to_string())?,
        dims: ct.dims,
        spacing: ct.spacing,
    };
    let cfg = ProposeConfig::default();
    let request = PlanRequest {
        ct: identity,
        vertebrae,
        levels,
        sides,
        model,
    };
    let (plan, props) = propose_plan(&labels, &ct, request, &cfg).map_err(|e| e.to_string())?;
    println!(
        "{:<14} {:>26} {:>26} {:>6} {:>6} {:>8} {:>8} {:>7} {:>8}",
        "target", "target (LPS mm)", "entry (LPS mm)", "θ°", "tilt°", "room mm", "clear mm", "path mm", "widen mm"
    );
    for (t, p) in plan.targets.iter().zip(&props) {
        let f = |v: [f64; 3]| format!("{:.1}, {:.1}, {:.1}", v[0], v[1], v[2]);
        println!(
            "{:<14} {:>26} {:>26} {:>6.0} {:>6.0} {:>8.2} {:>8.2} {:>7.1} {:>8.0}",
            t.label,
            f(t.target),
            f(t.entry),
            p.theta_deg,
            p.tilt_deg,
            p.room_mm,
            p.clearance_mm,
            t.line().length(),
            p.widened_mm
        );
    }
    plan.save(&a.out).map_err(|e| e.to_string())?;
    println!(
        "wrote {} ({} targets); review it: foramen plan render {} DIR",
        a.out.display(),
        plan.targets.len(),
        a.out.display()
    );
    Ok(ExitCode::SUCCESS)
}

fn render(a: &RenderArgs) -> Result<ExitCode, String> {
    if !(a.px_mm.is_finite() && a.px_mm >= 0.05 && a.px_mm <= 5.0) {
        return Err(format!("--px-mm: {} is not between 0.05 and 5 mm", a.px_mm));
    }
    let plan = PlanFile::load(&a.plan).map_err(|e| e.to_string())?;
    let (ct, labels, ct_path) = load_inputs(&a.input)?;
    plan.check_ct(&ct_path, ct.dims, ct.spacing)
        .map_err(|e| e.to_string())?;
    let ids: Vec<u16> = plan.vertebrae.iter().filter_map(|v| labels.table.id(v)).collect();
    let names = render_plan(&ct, Some((&labels, &ids)), &plan, &a.out_dir, a.px_mm)?;
    println!("wrote {} pictures and index.md to {}", names.len(), a.out_dir.display());
    Ok(ExitCode::SUCCESS)
}
