//! Study outputs: per-trial CSV, merging shards, the Table I summary, thresholds, and the
//! Fig. 5 joint histograms.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::StudyError;
use crate::trial::Row;

/// The CSV header of [`to_csv`].
pub const CSV_HEADER: &str =
    "workflow,trial,seed,trans_mm,rot_deg,max_trans_mm,max_rot_deg,init_trans_mm,init_rot_deg,seconds,similarity";

/// Rows as CSV (with header), in the given order.
#[must_use]
pub fn to_csv(rows: &[Row]) -> String {
    let mut s = String::from(CSV_HEADER);
    s.push('\n');
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.3},{:.6}",
            r.workflow,
            r.trial,
            r.seed,
            r.trans_mm,
            r.rot_deg,
            r.max_trans_mm,
            r.max_rot_deg,
            r.init_trans_mm,
            r.init_rot_deg,
            r.seconds,
            r.similarity
        );
    }
    s
}

/// Parses a CSV written by [`to_csv`] (`origin` names it in errors).
///
/// # Errors
/// [`StudyError::Settings`] naming the file, line and field.
pub fn from_csv(text: &str, origin: &str) -> Result<Vec<Row>, StudyError> {
    let mut lines = text.lines();
    match lines.next() {
        Some(h) if h.trim() == CSV_HEADER => {}
        other => {
            return Err(StudyError::Settings(format!(
                "{origin}: line 1 is {:?}, expected the study CSV header",
                other.unwrap_or("")
            )));
        }
    }
    let mut rows = Vec::new();
    for (i, line) in lines.enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != 11 {
            return Err(StudyError::Settings(format!(
                "{origin}: line {}: {} fields, expected 11",
                i + 2,
                f.len()
            )));
        }
        let num = |k: usize| -> Result<f64, StudyError> {
            f[k].parse::<f64>().map_err(|_| {
                StudyError::Settings(format!(
                    "{origin}: line {}: field {} = {:?} is not a number",
                    i + 2,
                    k + 1,
                    f[k]
                ))
            })
        };
        let int = |k: usize| -> Result<u64, StudyError> {
            f[k].parse::<u64>().map_err(|_| {
                StudyError::Settings(format!(
                    "{origin}: line {}: field {} = {:?} is not an integer",
                    i + 2,
                    k + 1,
                    f[k]
                ))
            })
        };
        rows.push(Row {
            workflow: f[0].to_string(),
            trial: int(1)? as usize,
            seed: int(2)?,
            trans_mm: num(3)?,
            rot_deg: num(4)?,
            max_trans_mm: num(5)?,
            max_rot_deg: num(6)?,
            init_trans_mm: num(7)?,
            init_rot_deg: num(8)?,
            seconds: num(9)?,
            similarity: num(10)?,
        });
    }
    Ok(rows)
}

/// Reads and merges shard CSVs, sorted by (workflow, trial); a trial present twice is an error.
///
/// # Errors
/// [`StudyError::Io`] or [`StudyError::Settings`].
pub fn merge(paths: &[&Path]) -> Result<Vec<Row>, StudyError> {
    let mut all: BTreeMap<(String, usize), Row> = BTreeMap::new();
    for p in paths {
        let text = std::fs::read_to_string(p).map_err(|source| StudyError::Io {
            path: p.display().to_string(),
            source,
        })?;
        for r in from_csv(&text, &p.display().to_string())? {
            let key = (r.workflow.clone(), r.trial);
            if all.contains_key(&key) {
                return Err(StudyError::Settings(format!(
                    "{}: trial {} of {} is also in another shard",
                    p.display(),
                    r.trial,
                    r.workflow
                )));
            }
            all.insert(key, r);
        }
    }
    Ok(all.into_values().collect())
}

/// One workflow's summary line (Table I).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Workflow.
    pub workflow: String,
    /// Trials.
    pub n: usize,
    /// Mean translation error (mm).
    pub trans_mean: f64,
    /// Its sample standard deviation.
    pub trans_std: f64,
    /// Mean rotation error (deg).
    pub rot_mean: f64,
    /// Its sample standard deviation.
    pub rot_std: f64,
    /// Fraction of trials that [`succeeded`] (within 2 mm and 2° for every object).
    pub success: f64,
    /// Median seconds per trial.
    pub median_seconds: f64,
}

fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    if v.is_empty() {
        return (f64::NAN, f64::NAN);
    }
    let m = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 {
        v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)
    } else {
        0.0
    };
    (m, var.sqrt())
}

/// Whether a trial of a workflow counts as a success: every object within 2 mm and 2° (the
/// issue's criterion), except the automatic initialisation, which succeeds when it lands in the
/// fine registration's capture range: the vertebrae's mean translation error ≤ 5 mm (its
/// rotation error is the simulated deformation, which no rigid pose can undo; a wrong-level
/// solution is ≥ 25 mm off).
#[must_use]
pub fn succeeded(r: &Row) -> bool {
    if r.workflow.starts_with("auto_init") {
        r.trans_mm <= AUTO_INIT_CAPTURE_MM
    } else {
        r.max_trans_mm <= 2.0 && r.max_rot_deg <= 2.0
    }
}

/// The automatic initialisation's success bound (mm, mean over vertebrae): see [`succeeded`].
pub const AUTO_INIT_CAPTURE_MM: f64 = 5.0;

/// The summary per workflow, in workflow name order.
#[must_use]
pub fn summarise(rows: &[Row]) -> Vec<Summary> {
    let mut by: BTreeMap<&str, Vec<&Row>> = BTreeMap::new();
    for r in rows {
        by.entry(r.workflow.as_str()).or_default().push(r);
    }
    by.into_iter()
        .map(|(w, rs)| {
            let t: Vec<f64> = rs.iter().map(|r| r.trans_mm).collect();
            let a: Vec<f64> = rs.iter().map(|r| r.rot_deg).collect();
            let (tm, ts) = mean_std(&t);
            let (am, as_) = mean_std(&a);
            let ok = rs.iter().filter(|r| succeeded(r)).count();
            let mut secs: Vec<f64> = rs.iter().map(|r| r.seconds).collect();
            secs.sort_by(f64::total_cmp);
            Summary {
                workflow: w.to_string(),
                n: rs.len(),
                trans_mean: tm,
                trans_std: ts,
                rot_mean: am,
                rot_std: as_,
                success: ok as f64 / rs.len() as f64,
                median_seconds: secs[secs.len() / 2],
            }
        })
        .collect()
}

/// The paper's Table I value `(mm mean, mm std, deg mean, deg std)` for a workflow, where it
/// reports one.
#[must_use]
pub fn paper_value(workflow: &str) -> Option<(f64, f64, f64, f64)> {
    Some(match workflow {
        "single_view_vertebra" => (3.5, 2.9, 1.1, 1.9),
        "single_view_device" => (2.2, 1.6, 1.6, 1.4),
        "single_view_joint_device" => (1.7, 1.2, 0.9, 0.9),
        "multi_view_vertebra" => (0.8, 0.3, 0.9, 0.7),
        "multi_view_rigid_spine" => (3.7, 1.6, 2.9, 1.2),
        "multi_view_device" => (0.2, 0.6, 1.2, 1.3),
        _ => return None,
    })
}

/// The accuracy targets `(max mean mm, max mean deg, min success)`; `None` where it
/// sets none.
#[must_use]
pub fn target(workflow: &str) -> Option<(f64, f64, f64)> {
    Some(match workflow {
        "multi_view_vertebra" => (0.5, 0.5, 0.99),
        "multi_view_device" => (0.2, 0.5, 0.99),
        "single_view_vertebra" => (2.0, f64::INFINITY, 0.0),
        "single_view_joint_device" => (1.0, 0.6, 0.0),
        _ => return None,
    })
}

/// The summary as a Markdown table beside the paper's values and the targets.
#[must_use]
pub fn table(summaries: &[Summary]) -> String {
    let mut s = String::from(
        "| workflow | n | translation (mm) | rotation (deg) | success¹ | median s | paper (mm, deg) | target |\n|---|---|---|---|---|---|---|---|\n",
    );
    for m in summaries {
        let paper = paper_value(&m.workflow).map_or("—".to_string(), |p| {
            format!("{:.1} ± {:.1}, {:.1} ± {:.1}", p.0, p.1, p.2, p.3)
        });
        let tgt = target(&m.workflow).map_or("—".to_string(), |t| {
            let mut x = format!("≤ {} mm", t.0);
            if t.1.is_finite() {
                let _ = write!(x, ", ≤ {}°", t.1);
            }
            if t.2 > 0.0 {
                let _ = write!(x, ", ≥ {:.0} %", t.2 * 100.0);
            }
            x
        });
        let _ = writeln!(
            s,
            "| {} | {} | {:.2} ± {:.2} | {:.2} ± {:.2} | {:.1} % | {:.1} | {} | {} |",
            m.workflow,
            m.n,
            m.trans_mean,
            m.trans_std,
            m.rot_mean,
            m.rot_std,
            m.success * 100.0,
            m.median_seconds,
            paper,
            tgt
        );
    }
    let _ = write!(
        s,
        "\n¹ every object within 2 mm and 2°; for `auto_init_*`, the vertebrae's mean translation \
         within {AUTO_INIT_CAPTURE_MM} mm (the fine registration's capture range).\n"
    );
    s
}

/// The workflows whose summary misses its target, with why (empty when all pass). Thresholds
/// may be scaled (`slack` ≥ 1 loosens the error bounds, for reduced CI runs).
#[must_use]
pub fn failures(summaries: &[Summary], slack: f64) -> Vec<String> {
    let mut out = Vec::new();
    for m in summaries {
        if let Some((mm, deg, succ)) = target(&m.workflow) {
            if m.trans_mean.is_nan() || m.trans_mean > mm * slack {
                out.push(format!(
                    "{}: mean translation {:.3} mm > {:.3}",
                    m.workflow,
                    m.trans_mean,
                    mm * slack
                ));
            }
            if m.rot_mean.is_nan() || m.rot_mean > deg * slack {
                out.push(format!(
                    "{}: mean rotation {:.3}° > {:.3}",
                    m.workflow,
                    m.rot_mean,
                    deg * slack
                ));
            }
            if m.success < succ {
                out.push(format!(
                    "{}: success {:.1} % < {:.1} %",
                    m.workflow,
                    m.success * 100.0,
                    succ * 100.0
                ));
            }
        }
    }
    out
}

/// CI's regression gate for the reduced study (`--preset ci --workflows
/// single,joint_device,multi_device`): per workflow `(max mean mm, max mean deg)`. Mostly *not*
/// the targets: they sit above what the CI preset measured (README) so that a regression
/// fails CI while the full-size study is what is compared with the paper. The multi-view device
/// meets its target at the reduced size, so its gate is the target.
#[must_use]
pub fn ci_threshold(workflow: &str) -> Option<(f64, f64)> {
    Some(match workflow {
        "single_view_rigid_spine" => (4.5, 7.0),
        "single_view_vertebra" => (3.5, 1.0),
        "single_view_device" => (8.0, 12.0),
        "single_view_joint_device" => (6.0, 1.5),
        // The issue's own target: the reduced preset meets it.
        "multi_view_device" => (0.2, 0.5),
        _ => return None,
    })
}

/// CI's gate on the success rate of the reduced study's automatic initialisation
/// (`--preset ci --workflows auto`): below what CI measured (README), so that a regression fails.
#[must_use]
pub fn ci_success_gate(workflow: &str) -> Option<f64> {
    Some(match workflow {
        "auto_init_rigid_spine" => CI_AUTO_INIT_SUCCESS,
        _ => return None,
    })
}

/// The automatic initialisation's success-rate gate in CI (see [`ci_success_gate`]).
pub const CI_AUTO_INIT_SUCCESS: f64 = 0.5;

/// The workflows whose summary misses [`ci_threshold`] or [`ci_success_gate`].
#[must_use]
pub fn ci_failures(summaries: &[Summary]) -> Vec<String> {
    let mut out = Vec::new();
    for m in summaries {
        if let Some((mm, deg)) = ci_threshold(&m.workflow) {
            if m.trans_mean.is_nan() || m.trans_mean > mm {
                out.push(format!(
                    "{}: mean translation {:.3} mm > CI gate {mm}",
                    m.workflow, m.trans_mean
                ));
            }
            if m.rot_mean.is_nan() || m.rot_mean > deg {
                out.push(format!(
                    "{}: mean rotation {:.3}° > CI gate {deg}",
                    m.workflow, m.rot_mean
                ));
            }
        }
    }
    for m in summaries {
        if let Some(min) = ci_success_gate(&m.workflow)
            && (m.success.is_nan() || m.success < min)
        {
            out.push(format!(
                "{}: success {:.1} % < CI gate {:.1} %",
                m.workflow,
                m.success * 100.0,
                min * 100.0
            ));
        }
    }
    if summaries.is_empty() {
        out.push("no workflow ran".to_string());
    }
    out
}
