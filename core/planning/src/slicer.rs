//! Interchange with 3D Slicer: Markups JSON (`.mrk.json`) and the legacy fiducial CSV (`.fcsv`).
//!
//! Slicer works in RAS; files may store LPS or RAS (`coordinateSystem` in Markups JSON,
//! `# CoordinateSystem =` in `.fcsv`, where older files write `0` for RAS and `1` for LPS).
//! Everything here is converted to the CT frame, LPS: `(x, y, z)_LPS = (−x, −y, z)_RAS`.
//!
//! A plan is exchanged as one Markups JSON file holding, per target, a `Line` markup whose two
//! control points are the entry (first) and the target (second), labelled `"<label> entry"` and
//! `"<label> target"`, and a `ClosedCurve` markup through the zone's vertices, labelled
//! `"<label> zone <i>"`. On import a target is matched by label; the zone is the convex hull of
//! the zone markup's control points (a `ClosedCurve` or a `Fiducial` point list).
//!
//! Zones may also be exchanged as **planes** (the paper's "closed curves or planes"): one
//! `Plane` markup per zone face (`planeType` `pointNormal`), its control point (the plane's
//! point, on the face) labelled `"<label> zone face <i>"` and its `normal` the face's outward
//! normal, in the markup's coordinate system (RAS normals are converted like points). On import
//! all the face planes of a target, at least four, replace its zone (the intersection of their
//! half-spaces, which must be bounded and non-empty). `--zone-planes` on export writes them.
//! Other markup types are refused with a message naming them.

use std::fmt::Write as _;

use serde_json::{Value, json};

use crate::plan::{PlanFile, Zone};

/// The Markups JSON schema this module writes.
pub const MARKUPS_SCHEMA: &str = "https://raw.githubusercontent.com/slicer/slicer/master/Modules/Loadable/Markups/Resources/Schema/markups-schema-v1.0.3.json#";

/// Which coordinate system a file stores.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum CoordinateSystem {
    /// Left, posterior, superior (the CT frame, DICOM).
    Lps,
    /// Right, anterior, superior (Slicer's world).
    Ras,
}

impl CoordinateSystem {
    /// Converts a point stored in this system to LPS (an involution: also LPS → this).
    #[must_use]
    pub fn to_lps(self, p: [f64; 3]) -> [f64; 3] {
        match self {
            CoordinateSystem::Lps => p,
            CoordinateSystem::Ras => [-p[0], -p[1], p[2]],
        }
    }

    fn name(self) -> &'static str {
        match self {
            CoordinateSystem::Lps => "LPS",
            CoordinateSystem::Ras => "RAS",
        }
    }
}

/// The markup types this module reads.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum MarkupKind {
    /// A point list.
    Fiducial,
    /// A two-point line.
    Line,
    /// A closed curve.
    ClosedCurve,
    /// An open curve.
    Curve,
    /// A plane (point and normal).
    Plane,
}

impl MarkupKind {
    fn name(self) -> &'static str {
        match self {
            MarkupKind::Fiducial => "Fiducial",
            MarkupKind::Line => "Line",
            MarkupKind::ClosedCurve => "ClosedCurve",
            MarkupKind::Curve => "Curve",
            MarkupKind::Plane => "Plane",
        }
    }
}

/// One control point, converted to LPS.
#[derive(Clone, Debug, PartialEq)]
pub struct ControlPoint {
    /// Label.
    pub label: String,
    /// Description (may be empty).
    pub description: String,
    /// Position, LPS mm.
    pub lps: [f64; 3],
}

/// One markup.
#[derive(Clone, Debug, PartialEq)]
pub struct Markup {
    /// Type.
    pub kind: MarkupKind,
    /// Control points, in file order, LPS.
    pub points: Vec<ControlPoint>,
    /// A plane's unit normal (LPS); `None` for the other kinds.
    pub normal: Option<[f64; 3]>,
}

/// Why a Slicer file cannot be used.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum SlicerError {
    /// Not JSON.
    #[error("{origin}: not JSON: {message}")]
    Json {
        /// Where the text came from.
        origin: String,
        /// Parser message.
        message: String,
    },
    /// A field is missing or has the wrong type or value.
    #[error("{origin}: {what}")]
    Format {
        /// Where the text came from.
        origin: String,
        /// What is wrong, naming the markup and field.
        what: String,
    },
    /// Importing into a plan failed.
    #[error("{origin}: {what}")]
    Plan {
        /// Where the markups came from.
        origin: String,
        /// What does not match the plan, naming the target.
        what: String,
    },
}

fn fmt_err(origin: &str, what: String) -> SlicerError {
    SlicerError::Format {
        origin: origin.to_string(),
        what,
    }
}

/// Reads the markups of a Markups JSON text; `origin` names it in errors.
///
/// # Errors
/// [`SlicerError`] naming the markup and field.
pub fn read_markups_json(text: &str, origin: &str) -> Result<Vec<Markup>, SlicerError> {
    let v: Value = serde_json::from_str(text).map_err(|e| SlicerError::Json {
        origin: origin.to_string(),
        message: e.to_string(),
    })?;
    let markups = v
        .get("markups")
        .and_then(Value::as_array)
        .ok_or_else(|| fmt_err(origin, "no \"markups\" array".into()))?;
    let mut out = Vec::new();
    for (m, mk) in markups.iter().enumerate() {
        let here = format!("markups[{m}]");
        let kind = match mk.get("type").and_then(Value::as_str) {
            Some("Fiducial") => MarkupKind::Fiducial,
            Some("Line") => MarkupKind::Line,
            Some("ClosedCurve") => MarkupKind::ClosedCurve,
            Some("Curve") => MarkupKind::Curve,
            Some("Plane") => MarkupKind::Plane,
            Some(other) => {
                return Err(fmt_err(
                    origin,
                    format!("{here}: markup type {other:?} is not supported"),
                ));
            }
            None => return Err(fmt_err(origin, format!("{here}: no \"type\""))),
        };
        // The schema's default coordinate system is LPS (Slicer ≥ 4.11 writes LPS).
        let cs = match mk.get("coordinateSystem").and_then(Value::as_str) {
            None | Some("LPS") => CoordinateSystem::Lps,
            Some("RAS") => CoordinateSystem::Ras,
            Some(other) => {
                return Err(fmt_err(
                    origin,
                    format!("{here}: coordinateSystem {other:?} is not LPS or RAS"),
                ));
            }
        };
        match mk.get("coordinateUnits").and_then(Value::as_str) {
            None | Some("mm") => {}
            Some(other) => return Err(fmt_err(origin, format!("{here}: coordinateUnits {other:?} is not mm"))),
        }
        let cps = match mk.get("controlPoints") {
            None => &Vec::new(),
            Some(Value::Array(a)) => a,
            Some(_) => return Err(fmt_err(origin, format!("{here}: controlPoints is not an array"))),
        };
        let mut points = Vec::new();
        for (c, cp) in cps.iter().enumerate() {
            let here = format!("{here}.controlPoints[{c}]");
            let pos = cp
                .get("position")
                .and_then(Value::as_array)
                .ok_or_else(|| fmt_err(origin, format!("{here}: no position")))?;
            let xyz: Vec<f64> = pos.iter().filter_map(Value::as_f64).collect();
            if xyz.len() != 3 || pos.len() != 3 || !xyz.iter().all(|x| x.is_finite()) {
                return Err(fmt_err(origin, format!("{here}: position is not three finite numbers")));
            }
            let text = |k: &str| cp.get(k).and_then(Value::as_str).unwrap_or_default().to_string();
            points.push(ControlPoint {
                label: text("label"),
                description: text("description"),
                lps: cs.to_lps([xyz[0], xyz[1], xyz[2]]),
            });
        }
        if kind == MarkupKind::Line && points.len() != 2 {
            return Err(fmt_err(
                origin,
                format!("{here}: a Line has {} control points, not 2", points.len()),
            ));
        }
        let normal = if kind == MarkupKind::Plane {
            if points.len() != 1 {
                return Err(fmt_err(
                    origin,
                    format!(
                        "{here}: a zone-face Plane needs 1 control point (its point), not {}",
                        points.len()
                    ),
                ));
            }
            if let Some(t) = mk.get("planeType").and_then(Value::as_str)
                && !t.eq_ignore_ascii_case("pointNormal")
            {
                return Err(fmt_err(
                    origin,
                    format!("{here}: planeType {t:?} is not supported (use pointNormal)"),
                ));
            }
            let n: Vec<f64> = mk
                .get("normal")
                .and_then(Value::as_array)
                .map(|a| a.iter().filter_map(Value::as_f64).collect())
                .unwrap_or_default();
            let norm = n.iter().map(|x| x * x).sum::<f64>().sqrt();
            if n.len() != 3 || !norm.is_finite() || norm < 1e-9 {
                return Err(fmt_err(
                    origin,
                    format!("{here}: a Plane needs a non-zero \"normal\" of three numbers"),
                ));
            }
            Some(cs.to_lps([n[0] / norm, n[1] / norm, n[2] / norm]))
        } else {
            None
        };
        out.push(Markup { kind, points, normal });
    }
    Ok(out)
}

/// Writes markups as Markups JSON, storing coordinates in `cs`.
#[must_use]
pub fn write_markups_json(markups: &[Markup], cs: CoordinateSystem) -> String {
    let list: Vec<Value> = markups
        .iter()
        .map(|m| {
            let cps: Vec<Value> = m
                .points
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    json!({
                        "id": (i + 1).to_string(),
                        "label": p.label,
                        "description": p.description,
                        "associatedNodeID": "",
                        "position": cs.to_lps(p.lps),
                        "orientation": [-1.0, -0.0, -0.0, -0.0, -1.0, -0.0, 0.0, 0.0, 1.0],
                        "selected": true,
                        "locked": false,
                        "visibility": true,
                        "positionStatus": "defined"
                    })
                })
                .collect();
            let mut v = json!({
                "type": m.kind.name(),
                "coordinateSystem": cs.name(),
                "coordinateUnits": "mm",
                "locked": false,
                "controlPoints": cps,
            });
            if let (Some(n), Some(obj)) = (m.normal, v.as_object_mut()) {
                obj.insert("planeType".into(), json!("pointNormal"));
                obj.insert("normal".into(), json!(cs.to_lps(n)));
            }
            v
        })
        .collect();
    let doc = json!({ "@schema": MARKUPS_SCHEMA, "markups": list });
    let mut s = serde_json::to_string_pretty(&doc).unwrap_or_default();
    s.push('\n');
    s
}

/// Reads an `.fcsv` point list; `origin` names it in errors.
///
/// # Errors
/// [`SlicerError::Format`] naming the line.
pub fn read_fcsv(text: &str, origin: &str) -> Result<Vec<ControlPoint>, SlicerError> {
    // Slicer < 4.11 files without a CoordinateSystem line are RAS.
    let mut cs = CoordinateSystem::Ras;
    let mut columns: Vec<String> = "id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID"
        .split(',')
        .map(str::to_string)
        .collect();
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let here = format!("line {}", n + 1);
        let line = line.trim_end_matches('\r');
        if let Some(comment) = line.strip_prefix('#') {
            let comment = comment.trim();
            if let Some(v) = comment.strip_prefix("CoordinateSystem =") {
                cs = match v.trim() {
                    "LPS" | "1" => CoordinateSystem::Lps,
                    "RAS" | "0" => CoordinateSystem::Ras,
                    other => {
                        return Err(fmt_err(
                            origin,
                            format!("{here}: CoordinateSystem {other:?} is not LPS or RAS"),
                        ));
                    }
                };
            } else if let Some(v) = comment.strip_prefix("columns =") {
                columns = v.trim().split(',').map(|c| c.trim().to_string()).collect();
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let fields = split_csv(line);
        let col = |name: &str| columns.iter().position(|c| c == name).and_then(|i| fields.get(i));
        let mut xyz = [0.0; 3];
        for (a, name) in ["x", "y", "z"].iter().enumerate() {
            let f = col(name).ok_or_else(|| fmt_err(origin, format!("{here}: no {name} column")))?;
            xyz[a] = f
                .trim()
                .parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| fmt_err(origin, format!("{here}: {name} = {f:?} is not a finite number")))?;
        }
        out.push(ControlPoint {
            label: col("label").cloned().unwrap_or_default(),
            description: col("desc").cloned().unwrap_or_default(),
            lps: cs.to_lps(xyz),
        });
    }
    Ok(out)
}

/// Splits one CSV record; fields may be double-quoted (with `""` for a quote).
fn split_csv(line: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut cur = String::new();
    let mut quoted = false;
    let mut chars = line.chars().peekable();
    while let Some(c) = chars.next() {
        match (c, quoted) {
            ('"', true) if chars.peek() == Some(&'"') => {
                cur.push('"');
                chars.next();
            }
            ('"', _) => quoted = !quoted,
            (',', false) => out.push(std::mem::take(&mut cur)),
            _ => cur.push(c),
        }
    }
    out.push(cur);
    out
}

fn csv_field(s: &str) -> String {
    if s.contains([',', '"', '\n']) {
        format!("\"{}\"", s.replace('"', "\"\""))
    } else {
        s.to_string()
    }
}

/// Writes an `.fcsv` point list (format version 4.11), storing coordinates in `cs`.
#[must_use]
pub fn write_fcsv(points: &[ControlPoint], cs: CoordinateSystem) -> String {
    let mut s = String::new();
    s.push_str("# Markups fiducial file version = 4.11\n");
    let _ = writeln!(s, "# CoordinateSystem = {}", cs.name());
    s.push_str("# columns = id,x,y,z,ow,ox,oy,oz,vis,sel,lock,label,desc,associatedNodeID\n");
    for (i, p) in points.iter().enumerate() {
        let [x, y, z] = cs.to_lps(p.lps);
        let _ = writeln!(
            s,
            "{},{x:?},{y:?},{z:?},0,0,0,1,1,1,0,{},{},",
            i + 1,
            csv_field(&p.label),
            csv_field(&p.description)
        );
    }
    s
}

/// The plan's geometry as markups (see the module docs for the convention), zones as closed
/// curves.
#[must_use]
pub fn plan_to_markups(plan: &PlanFile) -> Vec<Markup> {
    plan_to_markups_with(plan, false)
}

/// The plan's geometry as markups; with `zone_planes` each zone as one `Plane` per face.
#[must_use]
pub fn plan_to_markups_with(plan: &PlanFile, zone_planes: bool) -> Vec<Markup> {
    let mut out = Vec::new();
    for t in &plan.targets {
        let cp = |label: String, lps: [f64; 3]| ControlPoint {
            label,
            description: format!("{} {} ({})", t.level, t.side.name(), t.vertebra),
            lps,
        };
        out.push(Markup {
            kind: MarkupKind::Line,
            points: vec![
                cp(format!("{} entry", t.label), t.entry),
                cp(format!("{} target", t.label), t.target),
            ],
            normal: None,
        });
        if zone_planes {
            for (i, f) in t.zone.faces.iter().enumerate() {
                // The plane's point: the face's vertices' mean (on the face).
                let on: Vec<&[f64; 3]> = t
                    .zone
                    .vertices
                    .iter()
                    .filter(|v| f.signed_distance(v).abs() < 1e-6)
                    .collect();
                let c = if on.is_empty() {
                    f.normal.map(|n| n * f.offset)
                } else {
                    [0, 1, 2].map(|a| on.iter().map(|v| v[a]).sum::<f64>() / on.len() as f64)
                };
                out.push(Markup {
                    kind: MarkupKind::Plane,
                    points: vec![cp(format!("{} zone face {i}", t.label), c)],
                    normal: Some(f.normal),
                });
            }
            continue;
        }
        out.push(Markup {
            kind: MarkupKind::ClosedCurve,
            points: t
                .zone
                .vertices
                .iter()
                .enumerate()
                .map(|(i, v)| cp(format!("{} zone {i}", t.label), *v))
                .collect(),
            normal: None,
        });
    }
    out
}

/// Replaces the entry, target and zone of every plan target named in `markups` with the
/// markups' geometry, and re-validates the plan. Returns the labels of the targets updated.
/// Targets not named keep their geometry; a markup naming no target is an error.
///
/// # Errors
/// [`SlicerError::Plan`] naming the target or markup.
pub fn apply_markups(plan: &mut PlanFile, markups: &[Markup], origin: &str) -> Result<Vec<String>, SlicerError> {
    let perr = |what: String| SlicerError::Plan {
        origin: origin.to_string(),
        what,
    };
    let mut updated = Vec::new();
    // Zone faces from Plane markups, per target label, in file order.
    let mut planes: Vec<(String, Vec<crate::polytope::Face>)> = Vec::new();
    for (m, mk) in markups.iter().enumerate() {
        let first = mk.points.first().map(|p| p.label.as_str()).unwrap_or_default();
        match mk.kind {
            MarkupKind::Line => {
                let label = first.strip_suffix(" entry").ok_or_else(|| {
                    perr(format!(
                        "markups[{m}]: Line's first point {first:?} is not \"<target> entry\""
                    ))
                })?;
                let t = plan
                    .targets
                    .iter_mut()
                    .find(|t| t.label == label)
                    .ok_or_else(|| perr(format!("markups[{m}]: no target {label:?} in the plan")))?;
                t.entry = mk.points[0].lps;
                t.target = mk.points[1].lps;
                updated.push(label.to_string());
            }
            MarkupKind::ClosedCurve | MarkupKind::Fiducial => {
                let label = first.rsplit_once(" zone").map(|(l, _)| l).ok_or_else(|| {
                    perr(format!(
                        "markups[{m}]: zone point {first:?} is not \"<target> zone <i>\""
                    ))
                })?;
                let pts: Vec<[f64; 3]> = mk.points.iter().map(|p| p.lps).collect();
                let zone = Zone::from_points(&pts).map_err(|e| perr(format!("target {label:?}: zone: {e}")))?;
                let t = plan
                    .targets
                    .iter_mut()
                    .find(|t| t.label == label)
                    .ok_or_else(|| perr(format!("markups[{m}]: no target {label:?} in the plan")))?;
                t.zone = zone;
                updated.push(label.to_string());
            }
            MarkupKind::Curve => {
                return Err(perr(format!(
                    "markups[{m}]: an open Curve is neither a trajectory nor a zone"
                )));
            }
            MarkupKind::Plane => {
                let label = first.rsplit_once(" zone face").map(|(l, _)| l).ok_or_else(|| {
                    perr(format!(
                        "markups[{m}]: plane point {first:?} is not \"<target> zone face <i>\""
                    ))
                })?;
                let (n, p) = (mk.normal.unwrap_or([0.0, 0.0, 1.0]), mk.points[0].lps);
                let face = crate::polytope::Face {
                    normal: n,
                    offset: (0..3).map(|a| n[a] * p[a]).sum(),
                };
                match planes.iter_mut().find(|(l, _)| l == label) {
                    Some((_, f)) => f.push(face),
                    None => planes.push((label.to_string(), vec![face])),
                }
            }
        }
    }
    for (label, faces) in planes {
        let vertices =
            crate::polytope::vertices(&faces).map_err(|e| perr(format!("target {label:?}: zone planes: {e}")))?;
        let t = plan
            .targets
            .iter_mut()
            .find(|t| t.label == label)
            .ok_or_else(|| perr(format!("zone planes: no target {label:?} in the plan")))?;
        t.zone = Zone { faces, vertices };
        updated.push(label);
    }
    plan.validate().map_err(perr)?;
    let mut seen: Vec<String> = Vec::new();
    updated.retain(|l| {
        let new = !seen.contains(l);
        seen.push(l.clone());
        new
    });
    Ok(updated)
}
