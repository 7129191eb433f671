//! The report of `foramen simulate` (issue 7, items 5–7): the post-operative evaluation of the
//! simulated procedure, its error budget, pictures, and the statistics of `--runs N`.
//!
//! * **Achieved needles.** Every completed insertion's tip and a point on its shaft (the hub,
//!   the needle length behind the tip), in the plan's CT frame (LPS mm), from the simulator's
//!   truth: the true tip mapped by the true pose of its vertebra, which is what a post-operative
//!   CT registered vertebra by vertebra to the pre-operative one gives
//!   ([`foramen_sim::TargetOutcome`]). Written as the achieved-points file of
//!   `foramen evaluate` (`achieved.json`, `"frame": "ct_lps"`) and evaluated with the same code
//!   ([`foramen_planning::evaluate::evaluate`]): tip error, orientation error, zone verdict with
//!   signed depth, mean ± std and maximum (Table II).
//! * **The plan.** With `--registration pipeline` the shipped plan file; with `perfect` the
//!   simulated procedure's own two-target plan, converted to a plan file
//!   ([`plan_file_of`]; it has no CT, so its `ct` names none). Both are written as `plan.json`,
//!   so that `foramen evaluate DIR/plan.json --achieved DIR/achieved.json` reproduces the table.
//! * **Error budget.** Per target the world's split of the tip error vector into registration,
//!   breathing, calibration, deflection and control ([`foramen_sim::ErrorBudget`]): their lengths, and their signed
//!   shares along the tip error (which add up to it).
//! * **Pictures.** `projection-ap.png` and `projection-lateral.png`: parallel projections of the
//!   CT (a line integral of its HU above 100, i.e. of bone, with `--registration pipeline`; a 10 mm
//!   grid without a CT) over the targets, with the planned needles (green, entry → target), the
//!   targets (red crosses), the zones' outlines (yellow, the outline of their projected
//!   vertices), the achieved needles (magenta, hub → tip) and tips (cyan). AP: image right =
//!   patient left (+x), up = superior (+z); lateral: image right = posterior (+y), up =
//!   superior. With `--registration pipeline` also `overlay-view<k>-spine.png` and
//!   `overlay-view<k>-config<j>.png`: the last acquisition's simulated X-rays (log of the
//!   counts, bright = attenuating) with the registered vertebrae (green) and the registered
//!   device (red) outlined, drawn by the code of `foramen register --overlay`.
//! * **`report.md` and `report.html`** (self-contained: the pictures are embedded).
//! * **`--runs N`** ([`RunsSummary`]): tip error mean/std/max, orientation mean, share of planned
//!   tips inside their zones, completed procedures, each checked against the target next
//!   to the paper's cadaver figures.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use foramen_controller::config::{Plan, Side as CtrlSide};
use foramen_controller::kinematics::RobotModel;
use foramen_geometry::Pose;
use foramen_imaging::drr::DrrObject;
use foramen_imaging::volume::Volume;
use foramen_planning::evaluate::{Achieved, AchievedFrame, AchievedTarget, Evaluation, Stats, evaluate};
use foramen_planning::plan::{CtIdentity, Needle, RobotSetup};
use foramen_planning::polytope::{self, Face};
use foramen_planning::{PLAN_VERSION, PlanFile, Side, Target, Zone};
use foramen_sim::{OperatingRoom, RunOutcome};

/// The targets over the seeded procedures.
pub mod targets {
    /// Mean needle-tip error (mm).
    pub const TIP_MEAN_MM: f64 = 2.0;
    /// Largest needle-tip error (mm).
    pub const TIP_MAX_MM: f64 = 4.0;
    /// Mean orientation error (deg).
    pub const ORIENTATION_MEAN_DEG: f64 = 1.5;
    /// Share of planned tips inside their zones (%).
    pub const IN_ZONE_PERCENT: f64 = 100.0;
}

/// The simulated procedure's plan as a plan file: labels, sides, lines, zones and needles of
/// `plan`, the nominal `T^RB_CT`. The vertebrae are named `vertebra_<index>`; the plan has no
/// CT, so `ct` names a placeholder (`none`, SHA-256 of zeros, a 1-voxel grid).
///
/// # Errors
/// A message naming the target whose zone has no vertices.
pub fn plan_file_of(plan: &Plan, robot: RobotModel) -> Result<PlanFile, String> {
    let mut vertebrae: Vec<String> = Vec::new();
    let mut targets = Vec::new();
    for t in &plan.targets {
        let v = format!("vertebra_{}", t.vertebra);
        if !vertebrae.contains(&v) {
            vertebrae.push(v.clone());
        }
        let faces: Vec<Face> = t
            .zone
            .faces()
            .iter()
            .map(|f| Face {
                normal: f.normal,
                offset: f.offset,
            })
            .collect();
        let vertices = polytope::vertices(&faces).map_err(|e| format!("target {:?}: zone: {e}", t.label.as_str()))?;
        let label = t.label.as_str().to_string();
        targets.push(Target {
            level: label.split(' ').next().unwrap_or_default().to_string(),
            label,
            side: match t.side {
                CtrlSide::Left => Side::Left,
                CtrlSide::Right => Side::Right,
            },
            vertebra: v,
            entry: t.line.entry.to_array(),
            target: t.line.target.to_array(),
            zone: Zone { faces, vertices },
            needle: Needle {
                kind: "simulated".into(),
                gauge: 22,
                length_mm: t.needle_length_mm,
            },
        });
    }
    let plan = PlanFile {
        version: PLAN_VERSION,
        ct: CtIdentity {
            file: "none".into(),
            sha256: "0".repeat(64),
            dims: [1, 1, 1],
            spacing: [1.0, 1.0, 1.0],
        },
        vertebrae,
        robot: RobotSetup {
            model: robot,
            rb_from_ct: plan.nominal_rb_from_ct,
        },
        targets,
        provenance: "the simulated procedure's built-in plan (foramen_sim::Scenario::new), no CT".into(),
    };
    plan.validate().map_err(|e| format!("the simulated plan: {e}"))?;
    Ok(plan)
}

/// The plan file at `plan` and, with `with_ct`, the CT it names in `ct_dir` (for the pictures).
///
/// # Errors
/// The plan's or the CT's message, naming the file.
pub fn load_plan_and_ct(plan: &Path, ct_dir: &Path, with_ct: bool) -> Result<(PlanFile, Option<Volume>), String> {
    let p = PlanFile::load(plan).map_err(|e| e.to_string())?;
    let ct = if with_ct {
        let path = ct_dir.join(&p.ct.file);
        Some(foramen_imaging::nifti::read_nifti(&path).map_err(|e| format!("{}: {e}", path.display()))?)
    } else {
        None
    };
    Ok((p, ct))
}

/// The achieved-points file of a run: one entry per completed insertion, labelled by the plan.
#[must_use]
pub fn achieved_of(outcome: &RunOutcome, plan: &Plan) -> Achieved {
    Achieved {
        version: foramen_planning::evaluate::ACHIEVED_VERSION,
        frame: AchievedFrame::CtLps,
        targets: outcome
            .targets
            .iter()
            .filter_map(|t| {
                plan.targets.get(usize::from(t.target)).map(|p| AchievedTarget {
                    label: p.label.as_str().to_string(),
                    tip: t.tip_ct,
                    base: t.base_ct,
                })
            })
            .collect(),
    }
}

/// The post-operative evaluation of one run.
#[derive(Clone, Debug)]
pub struct PostOp {
    /// The achieved-points file.
    pub achieved: Achieved,
    /// Its evaluation against the plan (`None`: no insertion completed).
    pub evaluation: Option<Evaluation>,
}

/// Evaluates `outcome` against `plan_file` (the plan the controller ran, `plan`) with
/// `foramen evaluate`'s code.
///
/// # Errors
/// The evaluation's message (an achieved label not in the plan file, a degenerate needle).
pub fn post_op(outcome: &RunOutcome, plan: &Plan, plan_file: &PlanFile) -> Result<PostOp, String> {
    let achieved = achieved_of(outcome, plan);
    let evaluation = if achieved.targets.is_empty() {
        None
    } else {
        Some(evaluate(plan_file, &achieved, None, "the simulated procedure").map_err(|e| e.to_string())?)
    };
    Ok(PostOp { achieved, evaluation })
}

/// Everything one run's report shows.
pub struct RunReport<'a> {
    /// The run.
    pub outcome: &'a RunOutcome,
    /// The controller's plan.
    pub plan: &'a Plan,
    /// The plan file evaluated against.
    pub plan_file: &'a PlanFile,
    /// Its evaluation.
    pub post_op: &'a PostOp,
    /// `perfect` or `pipeline`.
    pub registration: &'a str,
    /// The calibration's description.
    pub calibration: String,
    /// Wall time of the procedure (s).
    pub wall_s: f64,
    /// The simulated OR (pipeline registration).
    pub or: Option<&'a OperatingRoom>,
    /// The CT the plan was made on, for the projections.
    pub ct: Option<&'a Volume>,
    /// The log and its replay verdict (`true`: bit-exact).
    pub log: Option<(PathBuf, bool)>,
}

/// A table for Markdown and HTML.
struct Table {
    header: Vec<&'static str>,
    rows: Vec<Vec<String>>,
}

impl Table {
    fn md(&self) -> String {
        let mut s = format!(
            "| {} |\n|{}\n",
            self.header.join(" | "),
            "---|".repeat(self.header.len())
        );
        for r in &self.rows {
            let _ = writeln!(s, "| {} |", r.join(" | "));
        }
        s
    }

    fn html(&self) -> String {
        let mut s = String::from("<table>\n<tr>");
        for h in &self.header {
            let _ = write!(s, "<th>{}</th>", esc(h));
        }
        s.push_str("</tr>\n");
        for r in &self.rows {
            s.push_str("<tr>");
            for c in r {
                let _ = write!(s, "<td>{}</td>", esc(c));
            }
            s.push_str("</tr>\n");
        }
        s.push_str("</table>\n");
        s
    }
}

/// A section: a title, paragraphs, tables and pictures (file names in the report folder).
struct Section {
    title: String,
    text: Vec<String>,
    tables: Vec<Table>,
    pictures: Vec<(String, String)>,
}

fn section(title: &str) -> Section {
    Section {
        title: title.into(),
        text: Vec::new(),
        tables: Vec::new(),
        pictures: Vec::new(),
    }
}

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn stats_cell(s: &Stats, unit: &str) -> String {
    format!("{:.3} ± {:.3} {unit} (max {:.3})", s.mean, s.std, s.max)
}

/// The per-target evaluation table.
fn evaluation_table(ev: &Evaluation) -> Table {
    Table {
        header: vec![
            "target",
            "tip error (mm)",
            "orientation error (°)",
            "zone depth (mm)",
            "inside",
        ],
        rows: ev
            .targets
            .iter()
            .map(|t| {
                vec![
                    t.label.clone(),
                    format!("{:.3}", t.tip_error_mm),
                    format!("{:.3}", t.orientation_error_deg),
                    format!("{:.3}", t.zone_depth_mm),
                    if t.inside { "yes" } else { "NO" }.into(),
                ]
            })
            .collect(),
    }
}

/// The error-budget table: lengths of the five parts and their signed shares along the tip
/// error (which add up to it).
fn budget_table(r: &RunReport<'_>) -> Table {
    let rows = r
        .outcome
        .targets
        .iter()
        .map(|t| {
            let b = &t.budget;
            let e = b.total();
            let n = norm(e).max(1e-12);
            let share = |v: [f64; 3]| dot(v, e) / n;
            let label = r
                .plan
                .targets
                .get(usize::from(t.target))
                .map_or_else(|| t.target.to_string(), |p| p.label.as_str().to_string());
            vec![
                label,
                format!("{:.3}", norm(e)),
                format!("{:.3} ({:+.3})", norm(b.registration), share(b.registration)),
                format!("{:.3} ({:+.3})", norm(b.motion), share(b.motion)),
                format!("{:.3} ({:+.3})", norm(b.calibration), share(b.calibration)),
                format!("{:.3} ({:+.3})", norm(b.deflection), share(b.deflection)),
                format!("{:.3} ({:+.3})", norm(b.control), share(b.control)),
                format!(
                    "{:.3} / {:.3} / {:.3}",
                    b.registration_deg, b.calibration_deg, b.control_deg
                ),
            ]
        })
        .collect();
    Table {
        header: vec![
            "target",
            "tip error (mm)",
            "registration mm (share)",
            "breathing mm (share)",
            "calibration mm (share)",
            "deflection mm (share)",
            "control mm (share)",
            "angles reg / cal / ctrl (°)",
        ],
        rows,
    }
}

fn sections(r: &RunReport<'_>, pictures: &[(String, String)], overlays: &[(String, String)]) -> Vec<Section> {
    let o = r.outcome;
    let mut out = Vec::new();
    let mut s = section(&format!("Foramen simulated procedure (seed {})", o.seed));
    s.text.push(format!(
        "Registration: {}. Final phase **{:?}**; {} of {} targets inserted; simulated time {:.1} s; {} controller inputs; wall time {:.2} s.",
        r.registration,
        o.final_phase,
        o.targets.len(),
        r.plan.targets.len(),
        o.end_time_ns as f64 * 1e-9,
        o.inputs,
        r.wall_s
    ));
    let b = &o.breathing;
    s.text.push(if b.moves() {
        format!(
            "Patient: breathing, the anatomy moving against the reference marker by up to {:.2} mm anterior–posterior and {:.2} mm cranio-caudal, period {:.2} s; {}.",
            b.amplitude_ct_mm[1],
            b.amplitude_ct_mm[2],
            b.period_ns * 1e-9,
            if o.respiratory_gated {
                "the exposures respiratory-gated, each taken as the anatomy passed its mean position"
            } else {
                "the exposures not gated, taken at whatever phase the patient was in"
            }
        )
    } else {
        "Patient: still (no breathing motion).".into()
    });
    s.text.push(if o.deflection.bends() {
        format!(
            "Needle: bends in tissue, {:.2} mm off its straight line at 60 mm inserted for the needle type (quadratic in depth, towards its bevel; each needle ±30 %, its bevel ±10° off the mount); {}.",
            o.deflection.at_60mm,
            if o.deflection_compensated {
                "the controller aimed around the bend the host predicted at each target's depth"
            } else {
                "not compensated: the straight shaft was aimed at each target"
            }
        )
    } else {
        "Needle: straight (no deflection).".into()
    });
    s.text.push(format!(
        "Calibration: {}",
        r.calibration.trim_start_matches("calibration: ").trim()
    ));
    if let Some((path, exact)) = &r.log {
        s.text.push(format!(
            "Log `{}`, replayed: {}.",
            path.display(),
            if *exact { "bit-exact" } else { "NOT bit-exact" }
        ));
    }
    out.push(s);

    let mut s = section("Post-operative evaluation (Table II metrics)");
    s.text.push(
        "Achieved needles (`achieved.json`, CT frame) from the simulator's truth, evaluated against `plan.json` by the code of `foramen evaluate` (reproduce: `foramen evaluate plan.json --achieved achieved.json` in this folder)."
            .into(),
    );
    match &r.post_op.evaluation {
        Some(ev) => {
            s.tables.push(evaluation_table(ev));
            s.text.push(format!(
                "Tip error {}; orientation error {}; {} of {} tips inside their safety zones ({} planned).",
                stats_cell(&ev.tip_error_mm, "mm"),
                stats_cell(&ev.orientation_error_deg, "°"),
                ev.inside,
                ev.targets.len(),
                r.plan.targets.len()
            ));
        }
        None => s.text.push("No insertion completed: nothing to evaluate.".into()),
    }
    out.push(s);

    let mut s = section("Error budget");
    s.text.push(
        "Per target, the tip error vector split by its source (measured in the simulator against its truth, never given to the controller): registration = the believed minus the true target on the still anatomy (registered vs true vertebra pose at its mean position, at the target); breathing = that target minus where the breathing has it when the insertion completes; calibration = the true rigid tip (the shaft's straight end, where the robot holds it) minus the tip the controller's calibration puts at the true marker pose (at the tip, both moved by the predicted bend); deflection = the needle's true tip minus its rigid tip, less the bend the host predicted and the controller aimed around (how far it bent beyond the compensation; the whole bend without it); control = that tip minus the believed target (tracker noise, filtering, the closed loop). Lengths in mm, in brackets the signed share along the tip error (the shares add up to it); angles: believed vs true line, calibrated vs true needle axis, calibrated axis vs believed line."
            .into(),
    );
    if !o.targets.is_empty() {
        s.tables.push(budget_table(r));
    }
    out.push(s);

    if let Some(reg) = &o.registration {
        let mut s = section("Registration against the simulated truth");
        if let Some(e) = &reg.error {
            s.text.push(format!("The registration failed: {e}"));
        }
        s.tables.push(Table {
            header: vec!["object", "translation (mm)", "rotation (°)"],
            rows: reg
                .vertebrae
                .iter()
                .chain(&reg.device)
                .chain(&reg.views)
                .map(|e| vec![e.name.clone(), format!("{:.3}", e.mm), format!("{:.3}", e.deg)])
                .collect(),
        });
        if !reg.relative_to_device.is_empty() {
            s.text.push(
                "Each vertebra's position error relative to the device's in the reference view C0 (centroid against the device's rotation centre): the part that survives the chain through the device and the tracker into the patient frame. Depth is along C0's central ray; the side views' angles act there."
                    .into(),
            );
            s.tables.push(Table {
                header: vec!["vertebra", "depth (mm)", "across the ray (mm)"],
                rows: reg
                    .relative_to_device
                    .iter()
                    .map(|o| {
                        vec![
                            o.name.clone(),
                            format!("{:+.3}", o.depth_mm),
                            format!("{:.3}", o.in_plane_mm),
                        ]
                    })
                    .collect(),
            });
        }
        if let Some(res) = &reg.result {
            let m = &res.metrics;
            s.text.push(format!(
                "Metrics sent: view cost {:.3?}, converged {}, spread {:.3} mm / {:.3}°.",
                m.view_cost.as_slice(),
                m.converged,
                m.spread_mm,
                m.spread_rad.to_degrees()
            ));
        }
        s.pictures.extend(overlays.iter().cloned());
        out.push(s);
    }

    let mut s = section("Pictures: planned vs achieved needles");
    s.text.push(
        "Green: planned needle entry → target; red cross: target; yellow: zone outline (projected); magenta: achieved needle hub → tip; cyan: achieved tip. AP: image right = patient left, up = superior; lateral: image right = posterior, up = superior."
            .into(),
    );
    if r.ct.is_none() {
        s.text.push("No CT behind this plan: drawn on a 10 mm grid.".into());
    }
    s.pictures.extend(pictures.iter().cloned());
    out.push(s);

    let mut s = section("Guards");
    let stops: Vec<_> = o
        .guard_events
        .iter()
        .filter(|g| {
            !matches!(
                g.2,
                foramen_controller::output::Decision::Limit | foramen_controller::output::Decision::Warn
            )
        })
        .collect();
    let limits = o.guard_events.len() - stops.len();
    s.text.push(format!(
        "{} guard decisions stopped, held or rejected; {limits} limit/warn records; max true tip speed past the skin {:.2} mm/s (limit 2.0); moved while the tracker was stale: {}.",
        stops.len(),
        o.max_tissue_speed_mm_s,
        if o.moved_while_stale { "YES" } else { "no" }
    ));
    if !stops.is_empty() {
        s.tables.push(Table {
            header: vec!["t (s)", "hazard", "decision", "value", "threshold"],
            rows: stops
                .iter()
                .map(|(t, h, d, v, th)| {
                    vec![
                        format!("{:.3}", *t as f64 * 1e-9),
                        format!("{h:?}"),
                        format!("{d:?}"),
                        format!("{v:.4}"),
                        format!("{th:.4}"),
                    ]
                })
                .collect(),
        });
    }
    out.push(s);

    let mut s = section("Timings");
    let mut rows = vec![
        vec!["procedure (wall)".to_string(), format!("{:.2}", r.wall_s)],
        vec![
            "procedure (simulated)".to_string(),
            format!("{:.1}", o.end_time_ns as f64 * 1e-9),
        ],
    ];
    if let Some(or) = r.or {
        rows.push(vec!["registration (wall)".into(), format!("{:.1}", or.wall_s)]);
        for (n, t) in &or.stage_seconds {
            rows.push(vec![format!("  {n}"), format!("{t:.1}")]);
        }
    }
    let phases: Vec<String> = o
        .transitions
        .iter()
        .filter(|(_, a, b)| a != b)
        .map(|(t, a, b)| format!("{:.1} s {a:?} → {b:?}", *t as f64 * 1e-9))
        .collect();
    s.tables.push(Table {
        header: vec!["what", "seconds"],
        rows,
    });
    s.text.push(format!("Phase changes: {}.", phases.join("; ")));
    out.push(s);
    out
}

/// Standard base64 (RFC 4648, with padding), for the HTML's embedded pictures.
#[must_use]
pub fn base64(bytes: &[u8]) -> String {
    const A: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut s = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for c in bytes.chunks(3) {
        let b = [c[0], c.get(1).copied().unwrap_or(0), c.get(2).copied().unwrap_or(0)];
        let n = (u32::from(b[0]) << 16) | (u32::from(b[1]) << 8) | u32::from(b[2]);
        for k in 0..4 {
            if k <= c.len() {
                s.push(A[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                s.push('=');
            }
        }
    }
    s
}

fn write(path: &Path, text: &str) -> Result<(), String> {
    std::fs::write(path, text).map_err(|e| format!("{}: {e}", path.display()))
}

/// Writes one run's report into `dir`: `plan.json`, `achieved.json`, `evaluation.csv`, the
/// pictures, `report.md` and `report.html`. Returns the files written.
///
/// # Errors
/// A message naming the file that could not be written.
pub fn write_run_report(dir: &Path, r: &RunReport<'_>) -> Result<Vec<PathBuf>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut files = Vec::new();
    let p = dir.join("plan.json");
    r.plan_file.save(&p).map_err(|e| e.to_string())?;
    files.push(p);
    let p = dir.join("achieved.json");
    let text = serde_json::to_string_pretty(&r.post_op.achieved).map_err(|e| e.to_string())?;
    write(&p, &(text + "\n"))?;
    files.push(p);
    if let Some(ev) = &r.post_op.evaluation {
        let p = dir.join("evaluation.csv");
        write(&p, &ev.to_csv())?;
        files.push(p);
    }
    let mut pictures = Vec::new();
    for (name, caption, axes) in [
        ("projection-ap.png", "AP projection", Axes::AP),
        ("projection-lateral.png", "lateral projection", Axes::LATERAL),
    ] {
        let px_mm = if r.ct.is_some() { 0.5 } else { 0.25 };
        let img = projection(r.ct, r.plan_file, &r.post_op.achieved, axes, px_mm);
        let p = dir.join(name);
        img.write_png(&p)?;
        files.push(p);
        pictures.push((name.to_string(), caption.to_string()));
    }
    let overlays = match r.or {
        Some(or) => write_overlays(dir, or)?,
        None => Vec::new(),
    };
    files.extend(overlays.iter().map(|(n, _)| dir.join(n)));
    let secs = sections(r, &pictures, &overlays);
    let p = dir.join("report.md");
    write(&p, &markdown(&secs))?;
    files.push(p);
    let p = dir.join("report.html");
    write(&p, &html(&secs, dir)?)?;
    files.push(p);
    Ok(files)
}

fn markdown(secs: &[Section]) -> String {
    let mut s = String::new();
    for (i, sec) in secs.iter().enumerate() {
        let _ = writeln!(s, "{} {}\n", if i == 0 { "#" } else { "##" }, sec.title);
        for t in &sec.text {
            // A line break inside a paragraph stays one (two trailing spaces).
            let _ = writeln!(s, "{}\n", t.replace('\n', "  \n"));
        }
        for t in &sec.tables {
            let _ = writeln!(s, "{}", t.md());
        }
        for (file, caption) in &sec.pictures {
            let _ = writeln!(s, "![{caption}]({file})\n");
        }
    }
    s
}

/// `**bold**` and `` `code` `` of the Markdown text, as HTML.
fn inline(t: &str) -> String {
    let mut out = String::new();
    let (mut bold, mut code) = (false, false);
    let e = esc(t);
    let mut rest = e.as_str();
    while !rest.is_empty() {
        if let Some(r) = rest.strip_prefix("**") {
            out.push_str(if bold { "</b>" } else { "<b>" });
            bold = !bold;
            rest = r;
        } else if let Some(r) = rest.strip_prefix('`') {
            out.push_str(if code { "</code>" } else { "<code>" });
            code = !code;
            rest = r;
        } else {
            let c = rest.chars().next().unwrap_or(' ');
            if c == '\n' {
                out.push_str("<br>");
            } else {
                out.push(c);
            }
            rest = &rest[c.len_utf8()..];
        }
    }
    out
}

fn html(secs: &[Section], dir: &Path) -> Result<String, String> {
    let title = secs.first().map_or("Foramen report", |s| s.title.as_str());
    let mut s = format!(
        "<!DOCTYPE html>\n<html><head><meta charset=\"utf-8\"><title>{}</title>\n<style>body{{font-family:sans-serif;max-width:70em;margin:2em auto}}table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #999;padding:2px 8px;text-align:right}}td:first-child{{text-align:left}}figure{{display:inline-block;margin:0.5em}}img{{image-rendering:pixelated;max-width:100%}}</style></head><body>\n",
        esc(title)
    );
    for (i, sec) in secs.iter().enumerate() {
        let h = if i == 0 { "h1" } else { "h2" };
        let _ = writeln!(s, "<{h}>{}</{h}>", esc(&sec.title));
        for t in &sec.text {
            let _ = writeln!(s, "<p>{}</p>", inline(t));
        }
        for t in &sec.tables {
            s.push_str(&t.html());
        }
        for (file, caption) in &sec.pictures {
            let p = dir.join(file);
            let bytes = std::fs::read(&p).map_err(|e| format!("{}: {e}", p.display()))?;
            let _ = writeln!(
                s,
                "<figure><img alt=\"{c}\" src=\"data:image/png;base64,{}\"><figcaption>{c}</figcaption></figure>",
                base64(&bytes),
                c = esc(caption)
            );
        }
    }
    s.push_str("</body></html>\n");
    Ok(s)
}

/// A projection's axes in the CT frame (LPS): image right, image down, depth.
#[derive(Copy, Clone, Debug)]
pub struct Axes {
    right: [f64; 3],
    down: [f64; 3],
    depth: [f64; 3],
}

impl Axes {
    /// AP: right = patient left (+x), down = inferior (−z), depth = +y (anterior → posterior).
    pub const AP: Self = Self {
        right: [1.0, 0.0, 0.0],
        down: [0.0, 0.0, -1.0],
        depth: [0.0, 1.0, 0.0],
    };
    /// Lateral: right = posterior (+y), down = inferior (−z), depth = −x (from the left).
    pub const LATERAL: Self = Self {
        right: [0.0, 1.0, 0.0],
        down: [0.0, 0.0, -1.0],
        depth: [-1.0, 0.0, 0.0],
    };
}

/// An RGB canvas.
struct Canvas {
    w: usize,
    h: usize,
    data: Vec<u8>,
}

impl Canvas {
    fn put(&mut self, x: i64, y: i64, c: [u8; 3]) {
        if x >= 0 && y >= 0 && (x as usize) < self.w && (y as usize) < self.h {
            let i = (y as usize * self.w + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    fn line(&mut self, a: [f64; 2], b: [f64; 2], c: [u8; 3], thick: i64) {
        let n = ((a[0] - b[0]).abs().max((a[1] - b[1]).abs()).ceil() as usize).max(1);
        for k in 0..=n {
            let t = k as f64 / n as f64;
            let (x, y) = (a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t);
            for d in 0..thick {
                self.put(x.round() as i64 + d - thick / 2, y.round() as i64, c);
                self.put(x.round() as i64, y.round() as i64 + d - thick / 2, c);
            }
        }
    }

    fn into_rgb(self) -> foramen_planning::render::Rgb {
        foramen_planning::render::Rgb {
            width: self.w,
            height: self.h,
            data: self.data,
        }
    }
}

/// The 2D convex hull (monotone chain), counter-clockwise.
fn hull(mut p: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
    p.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]);
    let mut lower: Vec<[f64; 2]> = Vec::new();
    for &q in &p {
        while lower.len() >= 2 && cross(lower[lower.len() - 2], lower[lower.len() - 1], q) <= 0.0 {
            lower.pop();
        }
        lower.push(q);
    }
    let mut upper: Vec<[f64; 2]> = Vec::new();
    for &q in p.iter().rev() {
        while upper.len() >= 2 && cross(upper[upper.len() - 2], upper[upper.len() - 1], q) <= 0.0 {
            upper.pop();
        }
        upper.push(q);
    }
    lower.pop();
    upper.pop();
    lower.extend(upper);
    lower
}

/// A parallel projection over the plan's targets (every entry, target, zone vertex and achieved
/// point, 15 mm margin) at `px_mm` per pixel: the CT's HU above 100 (bone) integrated along
/// the depth over the points' depth range ± 40 mm (bright = dense), or a 10 mm grid without a
/// CT; the plan and the achieved needles drawn over it (module docs).
#[must_use]
pub fn projection(
    ct: Option<&Volume>,
    plan: &PlanFile,
    achieved: &Achieved,
    axes: Axes,
    px_mm: f64,
) -> foramen_planning::render::Rgb {
    let mut pts: Vec<[f64; 3]> = Vec::new();
    for t in &plan.targets {
        pts.push(t.entry);
        pts.push(t.target);
        pts.extend(t.zone.vertices.iter().copied());
    }
    for a in &achieved.targets {
        pts.push(a.tip);
        pts.push(a.base);
    }
    let coord = |p: &[f64; 3]| [dot(*p, axes.right), dot(*p, axes.down), dot(*p, axes.depth)];
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in &pts {
        let c = coord(p);
        for k in 0..3 {
            lo[k] = lo[k].min(c[k]);
            hi[k] = hi[k].max(c[k]);
        }
    }
    if pts.is_empty() {
        lo = [0.0; 3];
        hi = [1.0; 3];
    }
    let margin = 15.0;
    let (u0, v0) = (lo[0] - margin, lo[1] - margin);
    let w = (((hi[0] - lo[0] + 2.0 * margin) / px_mm).ceil() as usize).clamp(16, 2000);
    let h = (((hi[1] - lo[1] + 2.0 * margin) / px_mm).ceil() as usize).clamp(16, 2000);
    let to_px = |p: &[f64; 3]| {
        let c = coord(p);
        [(c[0] - u0) / px_mm, (c[1] - v0) / px_mm]
    };
    let mut canvas = Canvas {
        w,
        h,
        data: vec![0; w * h * 3],
    };
    match ct {
        Some(ct) => {
            let (d0, d1) = (lo[2] - 40.0, hi[2] + 40.0);
            let step = 1.0;
            let n = ((d1 - d0) / step).ceil() as usize;
            let mut acc = vec![0.0f64; w * h];
            for r in 0..h {
                for c in 0..w {
                    let (u, v) = (u0 + (c as f64 + 0.5) * px_mm, v0 + (r as f64 + 0.5) * px_mm);
                    let mut sum = 0.0;
                    for k in 0..n {
                        let d = d0 + (k as f64 + 0.5) * step;
                        let p = foramen_geometry::nalgebra::Vector3::new(
                            axes.right[0] * u + axes.down[0] * v + axes.depth[0] * d,
                            axes.right[1] * u + axes.down[1] * v + axes.depth[1] * d,
                            axes.right[2] * u + axes.down[2] * v + axes.depth[2] * d,
                        );
                        // Above soft tissue only, so that bone stands out.
                        sum += (foramen_planning::render::sample_ct(ct, &p) - 100.0).max(0.0) * step;
                    }
                    acc[r * w + c] = sum;
                }
            }
            let mut sorted = acc.clone();
            sorted.sort_by(f64::total_cmp);
            let a = sorted[sorted.len() / 100];
            let b = sorted[sorted.len() * 995 / 1000].max(a + 1e-9);
            for (i, v) in acc.iter().enumerate() {
                let g = (((v - a) / (b - a)).clamp(0.0, 1.0) * 255.0).round() as u8;
                canvas.data[3 * i..3 * i + 3].copy_from_slice(&[g, g, g]);
            }
        }
        None => {
            canvas.data.fill(24);
            let grid = 10.0;
            let first_u = (u0 / grid).ceil() as i64;
            let first_v = (v0 / grid).ceil() as i64;
            for k in first_u.. {
                let x = (k as f64 * grid - u0) / px_mm;
                if x >= w as f64 {
                    break;
                }
                canvas.line([x, 0.0], [x, h as f64], [70, 70, 70], 1);
            }
            for k in first_v.. {
                let y = (k as f64 * grid - v0) / px_mm;
                if y >= h as f64 {
                    break;
                }
                canvas.line([0.0, y], [w as f64, y], [70, 70, 70], 1);
            }
        }
    }
    const GREEN: [u8; 3] = [40, 230, 40];
    const RED: [u8; 3] = [255, 30, 30];
    const YELLOW: [u8; 3] = [255, 230, 0];
    const MAGENTA: [u8; 3] = [255, 60, 255];
    const CYAN: [u8; 3] = [0, 230, 255];
    for t in &plan.targets {
        let hp = hull(t.zone.vertices.iter().map(&to_px).collect());
        for (i, a) in hp.iter().enumerate() {
            canvas.line(*a, hp[(i + 1) % hp.len()], YELLOW, 1);
        }
        canvas.line(to_px(&t.entry), to_px(&t.target), GREEN, 2);
        let p = to_px(&t.target);
        for k in -5..=5 {
            canvas.put(p[0].round() as i64 + k, p[1].round() as i64, RED);
            canvas.put(p[0].round() as i64, p[1].round() as i64 + k, RED);
        }
    }
    for a in &achieved.targets {
        canvas.line(to_px(&a.base), to_px(&a.tip), MAGENTA, 1);
        let p = to_px(&a.tip);
        for dy in -2i64..=2 {
            for dx in -2i64..=2 {
                if dx * dx + dy * dy <= 4 {
                    canvas.put(p[0].round() as i64 + dx, p[1].round() as i64 + dy, CYAN);
                }
            }
        }
    }
    canvas.into_rgb()
}

/// The registration overlays of the last acquisition (module docs); returns (file, caption).
fn write_overlays(dir: &Path, or: &OperatingRoom) -> Result<Vec<(String, String)>, String> {
    let Some(out) = &or.output else {
        return Ok(Vec::new());
    };
    let g = or.settings().carm.detector();
    let assets = or.assets();
    let mut files = Vec::new();
    let counts_to_li = |img: &foramen_imaging::image::Image| {
        let mut li = img.clone();
        for p in &mut li.pixels {
            *p = -(p.max(1.0)).ln();
        }
        li
    };
    for (k, img) in or.observations.spine.iter().enumerate() {
        let Some(img) = img else { continue };
        let view = out.views.get(k).copied().unwrap_or_else(Pose::identity_between);
        let objs: Vec<(DrrObject<'_>, [u8; 3])> = assets
            .anatomy
            .prepared
            .iter()
            .zip(&out.vertebrae)
            .map(|(v, p)| (DrrObject::prepared(v, *p).in_view(&view), [60, 230, 60]))
            .collect();
        let name = format!("overlay-view{k}-spine.png");
        crate::register_cmd::write_overlay(&dir.join(&name), &counts_to_li(img), &g, &objs)?;
        files.push((name, format!("view {k}: spine image, registered vertebrae (green)")));
    }
    for (k, imgs) in or.observations.device.iter().enumerate() {
        let view = out.views.get(k).copied().unwrap_or_else(Pose::identity_between);
        for (j, img) in imgs.iter().enumerate() {
            let (Some(img), Some(p)) = (img, out.device_per_config.get(j)) else {
                continue;
            };
            let objs = [(
                DrrObject::prepared(&assets.device_prepared, *p).in_view(&view),
                [255, 60, 40],
            )];
            let name = format!("overlay-view{k}-config{j}.png");
            crate::register_cmd::write_overlay(&dir.join(&name), &counts_to_li(img), &g, &objs)?;
            files.push((name, format!("view {k}, configuration {j}: registered device (red)")));
        }
    }
    Ok(files)
}

/// One check of [`RunsSummary`].
#[derive(Clone, Debug, PartialEq)]
pub struct Check {
    /// What is measured.
    pub what: &'static str,
    /// The measured figure.
    pub measured: String,
    /// The target.
    pub target: String,
    /// The paper's cadaver figure (robot).
    pub paper: &'static str,
    /// Whether the target is met.
    pub pass: bool,
}

/// The statistics over `--runs N` procedures.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct RunsSummary {
    /// Procedures run.
    pub procedures: usize,
    /// Procedures that ended in Done with every planned target inserted.
    pub completed: usize,
    /// Planned targets over all procedures.
    pub planned: usize,
    /// Every evaluated insertion's tip error (mm).
    pub tip_mm: Vec<f64>,
    /// Every evaluated insertion's orientation error (deg).
    pub orientation_deg: Vec<f64>,
    /// Tips inside their zones.
    pub inside: usize,
    /// Every completed insertion's error budget: lengths of registration, breathing,
    /// calibration, deflection and control (mm).
    pub budget_mm: Vec<[f64; 5]>,
    /// Registrations the controller rejected (H1 holds), over all procedures.
    pub rejected: usize,
    /// Procedures with at least one rejected registration.
    pub rejected_procedures: usize,
}

impl RunsSummary {
    /// Adds a procedure's error budgets ([`foramen_sim::ErrorBudget`]) and its rejected
    /// registrations.
    pub fn add_budgets(&mut self, outcome: &RunOutcome) {
        let rejected = outcome
            .guard_events
            .iter()
            .filter(|g| {
                g.1 == foramen_controller::Hazard::H1Registration && g.2 == foramen_controller::output::Decision::Hold
            })
            .count();
        self.rejected += rejected;
        self.rejected_procedures += usize::from(rejected > 0);
        self.budget_mm.extend(outcome.targets.iter().map(|t| {
            [
                norm(t.budget.registration),
                norm(t.budget.motion),
                norm(t.budget.calibration),
                norm(t.budget.deflection),
                norm(t.budget.control),
            ]
        }));
    }

    /// Adds one procedure: its evaluation, whether it completed, its planned target count.
    pub fn add(&mut self, evaluation: Option<&Evaluation>, completed: bool, planned: usize) {
        self.procedures += 1;
        self.completed += usize::from(completed);
        self.planned += planned;
        if let Some(ev) = evaluation {
            self.tip_mm.extend(ev.targets.iter().map(|t| t.tip_error_mm));
            self.orientation_deg
                .extend(ev.targets.iter().map(|t| t.orientation_error_deg));
            self.inside += ev.inside;
        }
    }

    /// The checks against the targets (an empty sample fails every error check).
    #[must_use]
    pub fn checks(&self) -> Vec<Check> {
        let tip = Stats::of(&self.tip_mm);
        let ori = Stats::of(&self.orientation_deg);
        let any = !self.tip_mm.is_empty();
        let in_zone = if self.planned == 0 {
            0.0
        } else {
            100.0 * self.inside as f64 / self.planned as f64
        };
        vec![
            Check {
                what: "tip error, mean ± std (mm)",
                measured: if any {
                    format!("{:.3} ± {:.3}", tip.mean, tip.std)
                } else {
                    "—".into()
                },
                target: format!("≤ {:.1}", targets::TIP_MEAN_MM),
                paper: "5.1 ± 2.4",
                pass: any && tip.mean <= targets::TIP_MEAN_MM,
            },
            Check {
                what: "tip error, max (mm)",
                measured: if any { format!("{:.3}", tip.max) } else { "—".into() },
                target: format!("≤ {:.1}", targets::TIP_MAX_MM),
                paper: "8.0",
                pass: any && tip.max <= targets::TIP_MAX_MM,
            },
            Check {
                what: "orientation error, mean ± std (°)",
                measured: if any {
                    format!("{:.3} ± {:.3}", ori.mean, ori.std)
                } else {
                    "—".into()
                },
                target: format!("≤ {:.1}", targets::ORIENTATION_MEAN_DEG),
                paper: "3.6 ± 1.9",
                pass: any && ori.mean <= targets::ORIENTATION_MEAN_DEG,
            },
            Check {
                what: "planned tips inside their zones (%)",
                measured: format!("{in_zone:.1} ({} of {})", self.inside, self.planned),
                target: format!("{:.0}", targets::IN_ZONE_PERCENT),
                paper: "—",
                pass: self.planned > 0 && self.inside == self.planned,
            },
            Check {
                what: "completed procedures",
                measured: format!("{} of {}", self.completed, self.procedures),
                target: "all".into(),
                paper: "—",
                pass: self.procedures > 0 && self.completed == self.procedures,
            },
        ]
    }

    /// Whether every check passes.
    #[must_use]
    pub fn passes(&self) -> bool {
        self.checks().iter().all(|c| c.pass)
    }

    /// The checks as a Markdown table with a heading line.
    #[must_use]
    pub fn to_markdown(&self) -> String {
        let mut s = format!(
            "{} procedures, {} insertions evaluated:\n\n",
            self.procedures,
            self.tip_mm.len()
        );
        let t = Table {
            header: vec!["", "measured", "target", "paper, cadaver (robot)", "verdict"],
            rows: self
                .checks()
                .into_iter()
                .map(|c| {
                    vec![
                        c.what.to_string(),
                        c.measured,
                        c.target,
                        c.paper.to_string(),
                        if c.pass { "PASS" } else { "FAIL" }.to_string(),
                    ]
                })
                .collect(),
        };
        s.push_str(&t.md());
        if !self.budget_mm.is_empty() {
            let n = self.budget_mm.len() as f64;
            let m = [0, 1, 2, 3, 4].map(|k| self.budget_mm.iter().map(|b| b[k]).sum::<f64>() / n);
            let mx = [0, 1, 2, 3, 4].map(|k| self.budget_mm.iter().map(|b| b[k]).fold(0.0, f64::max));
            let _ = write!(
                s,
                "\nerror budget over {} insertions, mean (max) length: registration {:.3} ({:.3}) mm, breathing {:.3} ({:.3}) mm, calibration {:.3} ({:.3}) mm, deflection {:.3} ({:.3}) mm, control {:.3} ({:.3}) mm\n",
                self.budget_mm.len(),
                m[0],
                mx[0],
                m[1],
                mx[1],
                m[2],
                mx[2],
                m[3],
                mx[3],
                m[4],
                mx[4]
            );
        }
        let _ = writeln!(
            s,
            "\nregistrations rejected by the controller's check (H1): {} in {} of {} procedures (the scripted operator re-acquires after a rejection, up to its limit)",
            self.rejected, self.rejected_procedures, self.procedures
        );
        s.push_str("\n(paper, cadaver, clinician: 7.6 ± 2.8 mm and 9.9 ± 4.7°)\n");
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc4648_vectors() {
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
        assert_eq!(base64(&[0xff, 0xfe, 0x00]), "//4A");
    }

    fn eval_of(tips: &[f64], ori: &[f64], inside: usize) -> Evaluation {
        Evaluation {
            targets: tips
                .iter()
                .zip(ori)
                .enumerate()
                .map(|(i, (t, o))| foramen_planning::evaluate::TargetEvaluation {
                    label: format!("t{i}"),
                    tip_ct: [0.0; 3],
                    base_ct: [0.0, 0.0, 1.0],
                    tip_error_mm: *t,
                    orientation_error_deg: *o,
                    zone_depth_mm: -1.0,
                    inside: i < inside,
                    registration_rms_mm: None,
                })
                .collect(),
            tip_error_mm: Stats::of(tips),
            orientation_error_deg: Stats::of(ori),
            inside,
        }
    }

    #[test]
    fn the_runs_checks_fail_above_each_threshold() {
        let mut ok = RunsSummary::default();
        ok.add(Some(&eval_of(&[1.0, 1.5], &[1.0, 1.2], 2)), true, 2);
        assert!(ok.passes(), "{:?}", ok.checks());
        let fail = |s: &RunsSummary, what: &str| {
            let c = s.checks();
            assert!(!s.passes());
            assert!(c.iter().any(|c| !c.pass && c.what.starts_with(what)), "{c:?}");
        };
        // Mean tip error above 2 mm.
        let mut s = RunsSummary::default();
        s.add(Some(&eval_of(&[2.1, 2.2], &[1.0, 1.0], 2)), true, 2);
        fail(&s, "tip error, mean");
        // One tip beyond 4 mm, the mean still under 2 mm.
        let mut s = RunsSummary::default();
        s.add(Some(&eval_of(&[0.1, 0.1, 0.1, 4.1], &[1.0; 4], 4)), true, 4);
        assert!(Stats::of(&s.tip_mm).mean < 2.0);
        fail(&s, "tip error, max");
        // Orientation.
        let mut s = RunsSummary::default();
        s.add(Some(&eval_of(&[1.0], &[1.6], 1)), true, 1);
        fail(&s, "orientation");
        // A tip outside its zone.
        let mut s = RunsSummary::default();
        s.add(Some(&eval_of(&[1.0, 1.0], &[1.0, 1.0], 1)), true, 2);
        fail(&s, "planned tips");
        // A procedure that did not complete (one of two targets missing).
        let mut s = RunsSummary::default();
        s.add(Some(&eval_of(&[1.0], &[1.0], 1)), false, 2);
        fail(&s, "completed");
        // Nothing inserted at all.
        let mut s = RunsSummary::default();
        s.add(None, false, 2);
        assert!(s.checks().iter().all(|c| !c.pass));
    }

    /// The projections on the example CT with the shipped plan, the achieved needles on the
    /// plan's lines 1 mm off: writes `target/report-projection-{ap,lateral}.png` to look at.
    /// Skips when the CT is not cached (`scripts/fetch-ct.sh`).
    #[test]
    #[ignore = "reads the 34 MB example CT (a few seconds)"]
    fn projections_on_the_example_ct() {
        let dir = foramen_study::anatomy::default_ct_dir();
        let ct_path = dir.join("cxr.nii.gz");
        if !ct_path.is_file() {
            eprintln!("skipped: no {}", ct_path.display());
            return;
        }
        let plan = PlanFile::load("plans/example-ct.plan.json").expect("plan");
        let ct = foramen_imaging::nifti::read_nifti(&ct_path).expect("ct");
        let achieved = Achieved {
            version: 1,
            frame: AchievedFrame::CtLps,
            targets: plan
                .targets
                .iter()
                .map(|t| AchievedTarget {
                    label: t.label.clone(),
                    tip: [t.target[0] + 1.0, t.target[1], t.target[2]],
                    base: [t.entry[0] + 1.0, t.entry[1], t.entry[2]],
                })
                .collect(),
        };
        for (name, axes) in [("ap", Axes::AP), ("lateral", Axes::LATERAL)] {
            let img = projection(Some(&ct), &plan, &achieved, axes, 0.5);
            assert!(img.width > 100 && img.height > 100);
            // The CT shows: the picture is not one grey level.
            let grey: Vec<u8> = img.data.chunks(3).map(|p| p[0]).collect();
            let (lo, hi) = (grey.iter().min().copied(), grey.iter().max().copied());
            assert!(hi.unwrap_or(0) > lo.unwrap_or(0).saturating_add(100));
            img.write_png(Path::new(&format!("target/report-projection-{name}.png")))
                .expect("png");
        }
    }

    #[test]
    fn hull_of_a_square_with_an_inner_point() {
        let h = hull(vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0], [0.5, 0.5]]);
        assert_eq!(h.len(), 4);
        assert!(!h.contains(&[0.5, 0.5]));
    }

    #[test]
    fn the_simulated_plan_converts_to_a_valid_plan_file_with_the_same_zones() {
        let s = foramen_sim::Scenario::new(foramen_sim::ScenarioConfig::default());
        let f = plan_file_of(s.plan(), RobotModel::Ur10).expect("converts");
        let text = f.to_json();
        let back = PlanFile::parse(&text, "test").expect("reloads");
        assert_eq!(back.targets.len(), s.plan().targets.len());
        for (a, b) in back.targets.iter().zip(&s.plan().targets) {
            assert_eq!(a.label, b.label.as_str());
            for p in [a.target, a.entry, [a.target[0] + 2.9, a.target[1], a.target[2]]] {
                let want = b.zone.signed_depth(&foramen_geometry::Point::from_array(p));
                assert!((a.zone.signed_depth(&p) - want).abs() < 1e-9);
            }
        }
    }
}
