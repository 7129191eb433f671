//! `foramen evaluate`: post-operative evaluation of achieved needle placements against a plan
//! (the paper's §III-C and Table II).
//!
//! Input, the **achieved-points file** (JSON, version 1):
//!
//! ```text
//! { "version": 1,
//!   "frame": "ct_lps",                    // or "postop_lps"
//!   "targets": [ { "label": "L1/L2 left", "tip": [x, y, z], "base": [x, y, z] }, … ] }
//! ```
//!
//! `tip` is the needle tip, `base` a point further back on the needle's shaft (e.g. where it
//! leaves the skin, or its hub), LPS mm. With `"frame": "ct_lps"` the points are already in the
//! plan's (pre-operative) CT frame: the simulated procedure writes that. With
//! `"frame": "postop_lps"` they are in a post-operative CT, and a **landmarks file** pairs points
//! of each vertebra in the two scans:
//!
//! ```text
//! { "version": 1,
//!   "vertebrae": [ { "name": "vertebrae_L1", "postop": [[x,y,z], …], "preop": [[x,y,z], …] }, … ] }
//! ```
//!
//! Each vertebra is registered post-op → pre-op by the paired-point rigid fit
//! ([`foramen_registration::pnp::rigid_fit`], at least three non-collinear pairs), and each
//! target's points are mapped by the fit of the vertebra that carries it in the plan (the
//! paper's "3D/3D registration of each vertebra from post-op to pre-op CT"). Intensity-based
//! 3D/3D registration is not implemented.
//!
//! Per target: the **tip error** `‖tip − planned target‖` (mm); the **orientation error**, the
//! angle between the achieved `base → tip` and the planned `entry → target` (deg); the
//! **zone verdict**, the tip's signed depth in the zone polytope (negative inside) and whether
//! it is inside (depth ≤ 0). The summary gives mean ± standard deviation (sample, n − 1) and
//! maximum of both errors, and the number of tips inside their zones.

use std::path::Path;

use foramen_geometry::{Ct, Frame, Point};
use foramen_registration::pnp::rigid_fit;
use serde::{Deserialize, Serialize};

use crate::plan::PlanFile;

/// The post-operative CT frame (LPS mm).
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default)]
pub struct PostOp;

impl Frame for PostOp {
    const NAME: &'static str = "CTpost";
}

/// The achieved-points file version.
pub const ACHIEVED_VERSION: u32 = 1;

/// The frame of an achieved-points file.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum AchievedFrame {
    /// The plan's CT frame.
    #[serde(rename = "ct_lps")]
    CtLps,
    /// A post-operative CT (needs landmarks).
    #[serde(rename = "postop_lps")]
    PostopLps,
}

/// One achieved needle placement.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AchievedTarget {
    /// The plan target's label.
    pub label: String,
    /// Needle tip (LPS mm).
    pub tip: [f64; 3],
    /// A point further back on the needle (LPS mm).
    pub base: [f64; 3],
}

/// The achieved-points file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Achieved {
    /// [`ACHIEVED_VERSION`].
    pub version: u32,
    /// The points' frame.
    pub frame: AchievedFrame,
    /// The placements.
    pub targets: Vec<AchievedTarget>,
}

/// Paired landmarks of one vertebra.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct VertebraLandmarks {
    /// The vertebra's name, as in the plan's `vertebrae`.
    pub name: String,
    /// Points in the post-operative CT (LPS mm).
    pub postop: Vec<[f64; 3]>,
    /// The same points in the pre-operative CT (LPS mm), in the same order.
    pub preop: Vec<[f64; 3]>,
}

/// The landmarks file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Landmarks {
    /// [`ACHIEVED_VERSION`].
    pub version: u32,
    /// One entry per vertebra.
    pub vertebrae: Vec<VertebraLandmarks>,
}

/// Why an evaluation cannot be made.
#[derive(Debug, thiserror::Error)]
pub enum EvaluateError {
    /// A file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The problem.
        source: std::io::Error,
    },
    /// A file is not valid JSON of the expected structure.
    #[error("{origin}: {source}")]
    Json {
        /// The file.
        origin: String,
        /// The problem.
        source: serde_json::Error,
    },
    /// A value is unusable.
    #[error("{origin}: {what}")]
    Invalid {
        /// The file.
        origin: String,
        /// What is wrong.
        what: String,
    },
}

fn read_json<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, EvaluateError> {
    let origin = path.display().to_string();
    let text = std::fs::read_to_string(path).map_err(|source| EvaluateError::Io {
        path: origin.clone(),
        source,
    })?;
    serde_json::from_str(&text).map_err(|source| EvaluateError::Json { origin, source })
}

impl Achieved {
    /// Reads an achieved-points file.
    ///
    /// # Errors
    /// [`EvaluateError`] naming the file and the problem.
    pub fn load(path: &Path) -> Result<Self, EvaluateError> {
        let a: Self = read_json(path)?;
        let origin = path.display().to_string();
        a.validate().map_err(|what| EvaluateError::Invalid { origin, what })?;
        Ok(a)
    }

    /// Checks the version, finiteness, distinct labels and `tip ≠ base`.
    ///
    /// # Errors
    /// A description naming the target.
    pub fn validate(&self) -> Result<(), String> {
        if self.version != ACHIEVED_VERSION {
            return Err(format!(
                "version {} is not supported (this build reads {ACHIEVED_VERSION})",
                self.version
            ));
        }
        if self.targets.is_empty() {
            return Err("no targets".into());
        }
        for (i, t) in self.targets.iter().enumerate() {
            if self.targets[..i].iter().any(|u| u.label == t.label) {
                return Err(format!("target {:?} is listed twice", t.label));
            }
            if !t.tip.iter().chain(&t.base).all(|v| v.is_finite()) {
                return Err(format!("target {:?}: tip or base is not finite", t.label));
            }
            if dist(&t.tip, &t.base) < 1.0 {
                return Err(format!(
                    "target {:?}: tip and base are {:.3} mm apart (at least 1 mm needed for a direction)",
                    t.label,
                    dist(&t.tip, &t.base)
                ));
            }
        }
        Ok(())
    }
}

impl Landmarks {
    /// Reads a landmarks file.
    ///
    /// # Errors
    /// [`EvaluateError`] naming the file and the problem.
    pub fn load(path: &Path) -> Result<Self, EvaluateError> {
        let l: Self = read_json(path)?;
        if l.version != ACHIEVED_VERSION {
            return Err(EvaluateError::Invalid {
                origin: path.display().to_string(),
                what: format!(
                    "version {} is not supported (this build reads {ACHIEVED_VERSION})",
                    l.version
                ),
            });
        }
        Ok(l)
    }
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt()
}

/// One target's evaluation.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct TargetEvaluation {
    /// The target's label.
    pub label: String,
    /// Tip and base in the plan's CT frame (after registration, when post-op).
    pub tip_ct: [f64; 3],
    /// See `tip_ct`.
    pub base_ct: [f64; 3],
    /// `‖tip − target‖` (mm).
    pub tip_error_mm: f64,
    /// Angle between `base → tip` and `entry → target` (deg).
    pub orientation_error_deg: f64,
    /// Signed depth of the tip in the zone (mm, negative inside).
    pub zone_depth_mm: f64,
    /// Tip inside the zone (depth ≤ 0).
    pub inside: bool,
    /// RMS residual of the vertebra's post-op → pre-op fit (mm), `None` for CT-frame input.
    pub registration_rms_mm: Option<f64>,
}

/// Mean, standard deviation (n − 1) and maximum.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Stats {
    /// Mean.
    pub mean: f64,
    /// Sample standard deviation (0 for one value).
    pub std: f64,
    /// Maximum.
    pub max: f64,
}

impl Stats {
    /// The statistics of `v` (non-empty).
    #[must_use]
    pub fn of(v: &[f64]) -> Self {
        let n = v.len().max(1) as f64;
        let mean = v.iter().sum::<f64>() / n;
        let std = if v.len() > 1 {
            (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
        } else {
            0.0
        };
        Self {
            mean,
            std,
            max: v.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        }
    }
}

/// The evaluation of a plan.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Evaluation {
    /// Per target, in the achieved file's order.
    pub targets: Vec<TargetEvaluation>,
    /// Tip error statistics (mm).
    pub tip_error_mm: Stats,
    /// Orientation error statistics (deg).
    pub orientation_error_deg: Stats,
    /// Tips inside their zones.
    pub inside: usize,
}

impl Evaluation {
    /// The per-target table as CSV (header line first).
    #[must_use]
    pub fn to_csv(&self) -> String {
        let mut s = String::from(
            "label,tip_error_mm,orientation_error_deg,zone_depth_mm,inside,registration_rms_mm,tip_x,tip_y,tip_z,base_x,base_y,base_z\n",
        );
        for t in &self.targets {
            s.push_str(&format!(
                "{},{:.4},{:.4},{:.4},{},{},{:.4},{:.4},{:.4},{:.4},{:.4},{:.4}\n",
                t.label,
                t.tip_error_mm,
                t.orientation_error_deg,
                t.zone_depth_mm,
                t.inside,
                t.registration_rms_mm.map_or(String::new(), |r| format!("{r:.4}")),
                t.tip_ct[0],
                t.tip_ct[1],
                t.tip_ct[2],
                t.base_ct[0],
                t.base_ct[1],
                t.base_ct[2]
            ));
        }
        s
    }

    /// The Table II summary line: `mean ± std (max)` of both errors and the count inside.
    #[must_use]
    pub fn summary(&self) -> String {
        let (t, o) = (&self.tip_error_mm, &self.orientation_error_deg);
        format!(
            "tip error {:.2} ± {:.2} mm (max {:.2}); orientation error {:.2} ± {:.2}° (max {:.2}); {} of {} tips inside their safety zones",
            t.mean,
            t.std,
            t.max,
            o.mean,
            o.std,
            o.max,
            self.inside,
            self.targets.len()
        )
    }
}

/// Evaluates `achieved` against `plan`; `landmarks` are needed for post-op input.
/// `origin` names the achieved file in errors.
///
/// # Errors
/// [`EvaluateError::Invalid`]: an unknown label, post-op input without landmarks, a vertebra
/// without landmarks or with an unusable fit.
pub fn evaluate(
    plan: &PlanFile,
    achieved: &Achieved,
    landmarks: Option<&Landmarks>,
    origin: &str,
) -> Result<Evaluation, EvaluateError> {
    let bad = |what: String| EvaluateError::Invalid {
        origin: origin.to_string(),
        what,
    };
    achieved.validate().map_err(bad)?;
    let mut out = Vec::new();
    for a in &achieved.targets {
        let Some(t) = plan.targets.iter().find(|t| t.label == a.label) else {
            return Err(bad(format!(
                "target {:?} is not in the plan (its targets: {:?})",
                a.label,
                plan.targets.iter().map(|t| t.label.as_str()).collect::<Vec<_>>()
            )));
        };
        let (tip, base, rms) = match achieved.frame {
            AchievedFrame::CtLps => (a.tip, a.base, None),
            AchievedFrame::PostopLps => {
                let Some(lm) = landmarks else {
                    return Err(bad(
                        "the points are in the post-op frame (\"postop_lps\"): paired landmarks per vertebra are needed (--postop-points)".into(),
                    ));
                };
                let Some(v) = lm.vertebrae.iter().find(|v| v.name == t.vertebra) else {
                    return Err(bad(format!(
                        "target {:?} rides on {}, which has no landmarks",
                        a.label, t.vertebra
                    )));
                };
                if v.postop.len() != v.preop.len() {
                    return Err(bad(format!(
                        "{}: {} post-op and {} pre-op landmarks (they must pair up)",
                        v.name,
                        v.postop.len(),
                        v.preop.len()
                    )));
                }
                let src: Vec<Point<PostOp>> = v.postop.iter().map(|p| Point::from_array(*p)).collect();
                let dst: Vec<Point<Ct>> = v.preop.iter().map(|p| Point::from_array(*p)).collect();
                let fit = rigid_fit(&src, &dst).map_err(|e| bad(format!("{}: landmark fit: {e}", v.name)))?;
                let map = |p: [f64; 3]| (fit.pose * Point::<PostOp>::from_array(p)).to_array();
                (map(a.tip), map(a.base), Some(fit.rms_mm))
            }
        };
        let tip_error_mm = dist(&tip, &t.target);
        let d_a: [f64; 3] = [0, 1, 2].map(|k| tip[k] - base[k]);
        let d_p: [f64; 3] = [0, 1, 2].map(|k| t.target[k] - t.entry[k]);
        let dot: f64 = (0..3).map(|k| d_a[k] * d_p[k]).sum();
        let na = d_a.iter().map(|x| x * x).sum::<f64>().sqrt();
        let np = d_p.iter().map(|x| x * x).sum::<f64>().sqrt();
        let cross = [
            d_a[1] * d_p[2] - d_a[2] * d_p[1],
            d_a[2] * d_p[0] - d_a[0] * d_p[2],
            d_a[0] * d_p[1] - d_a[1] * d_p[0],
        ];
        let sin = cross.iter().map(|x| x * x).sum::<f64>().sqrt() / (na * np);
        // atan2 of |a×b| and a·b: accurate at small angles, unlike acos.
        let orientation_error_deg = libm::atan2(sin, dot / (na * np)).to_degrees();
        let zone_depth_mm = t.zone.signed_depth(&tip);
        out.push(TargetEvaluation {
            label: a.label.clone(),
            tip_ct: tip,
            base_ct: base,
            tip_error_mm,
            orientation_error_deg,
            zone_depth_mm,
            inside: zone_depth_mm <= 0.0,
            registration_rms_mm: rms,
        });
    }
    let tips: Vec<f64> = out.iter().map(|t| t.tip_error_mm).collect();
    let oris: Vec<f64> = out.iter().map(|t| t.orientation_error_deg).collect();
    Ok(Evaluation {
        tip_error_mm: Stats::of(&tips),
        orientation_error_deg: Stats::of(&oris),
        inside: out.iter().filter(|t| t.inside).count(),
        targets: out,
    })
}
