//! `foramen evaluate PLAN --achieved FILE [--postop-points FILE] [--csv OUT]`: post-operative
//! evaluation of achieved needle placements (docs/planning.md, "Post-operative evaluation").

use std::path::PathBuf;
use std::process::ExitCode;

use foramen_planning::PlanFile;
use foramen_planning::evaluate::{Achieved, Landmarks, evaluate};

/// Arguments of `foramen evaluate`.
#[derive(clap::Args, Debug)]
pub struct EvaluateArgs {
    /// The plan (JSON).
    plan: PathBuf,
    /// The achieved needle tip and base points (JSON, docs/planning.md).
    #[arg(long)]
    achieved: PathBuf,
    /// Paired landmarks per vertebra, post-op and pre-op (JSON), for post-op points.
    #[arg(long)]
    postop_points: Option<PathBuf>,
    /// Write the per-target table as CSV here.
    #[arg(long)]
    csv: Option<PathBuf>,
}

/// Runs `foramen evaluate`: exit 0 when every tip is inside its zone, 1 when one is not, 2 for
/// unusable input.
pub fn evaluate_cmd(a: &EvaluateArgs) -> ExitCode {
    match run(a) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("foramen evaluate: {e}");
            ExitCode::from(2)
        }
    }
}

fn run(a: &EvaluateArgs) -> Result<ExitCode, String> {
    let plan = PlanFile::load(&a.plan).map_err(|e| e.to_string())?;
    let achieved = Achieved::load(&a.achieved).map_err(|e| e.to_string())?;
    let landmarks = match &a.postop_points {
        Some(p) => Some(Landmarks::load(p).map_err(|e| e.to_string())?),
        None => None,
    };
    let ev =
        evaluate(&plan, &achieved, landmarks.as_ref(), &a.achieved.display().to_string()).map_err(|e| e.to_string())?;
    println!(
        "{:<14} {:>10} {:>10} {:>10} {:>7} {:>9}",
        "target", "tip mm", "orient °", "zone mm", "inside", "reg rms"
    );
    for t in &ev.targets {
        println!(
            "{:<14} {:>10.2} {:>10.2} {:>10.2} {:>7} {:>9}",
            t.label,
            t.tip_error_mm,
            t.orientation_error_deg,
            t.zone_depth_mm,
            if t.inside { "yes" } else { "NO" },
            t.registration_rms_mm.map_or("-".to_string(), |r| format!("{r:.2}"))
        );
    }
    println!("{}", ev.summary());
    if let Some(csv) = &a.csv {
        std::fs::write(csv, ev.to_csv()).map_err(|e| format!("{}: {e}", csv.display()))?;
        println!("wrote {}", csv.display());
    }
    Ok(if ev.inside == ev.targets.len() {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(1)
    })
}
