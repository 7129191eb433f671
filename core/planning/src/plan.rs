//! The versioned plan file (JSON) and its conversion to the controller's [`Plan`].
//!
//! A plan names the CT it was made on (file name, SHA-256, grid), the registration objects
//! (vertebra labels, in the order the registration reports their poses), the nominal robot set-up
//! used for the reachability check, and the targets: level, side, carrying vertebra, skin entry
//! and target point (CT frame, LPS mm), the safety zone as a polytope (its half-spaces and its
//! vertices, which must agree), and the needle.
//!
//! [`PlanFile::load`] refuses a file it cannot use (unknown version, non-finite numbers, entry
//! equal to target, an empty, flat or unbounded zone, faces and vertices that disagree, an
//! unknown vertebra). Whether the target lies inside its own zone, with margin, is left to
//! [`crate::check`], which reports by how much, so that a plan under review can still be read,
//! exported to Slicer and fixed.

use std::path::{Path, PathBuf};

use foramen_controller::config::{MAX_TARGETS, Plan, PlanTarget, Side as CtrlSide};
use foramen_controller::kinematics::RobotModel;
use foramen_geometry::{ConvexZone, Ct, Direction, HalfSpace, Line, Point, RawPose, RobotBase, ZoneError};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::polytope::{self, Face, PolytopeError};

/// The plan-file version this code reads and writes.
pub const PLAN_VERSION: u32 = 1;
/// Shortest accepted entry→target distance (mm).
pub const MIN_LINE_MM: f64 = 1.0;
/// Largest accepted distance between a listed zone vertex and the faces' vertex (mm).
pub const VERTEX_TOLERANCE_MM: f64 = 0.01;
/// Longest target label the controller stores.
pub const MAX_LABEL_LEN: usize = 24;

/// Side of the spine.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Side {
    /// Patient left.
    Left,
    /// Patient right.
    Right,
}

impl Side {
    /// `"left"` or `"right"`.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Side::Left => "left",
            Side::Right => "right",
        }
    }
}

/// Which CT the plan was made on.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CtIdentity {
    /// File name of the CT volume (no directory), e.g. `cxr.nii.gz`.
    pub file: String,
    /// SHA-256 of the file's bytes, lowercase hex.
    pub sha256: String,
    /// Grid size.
    pub dims: [usize; 3],
    /// Voxel spacing (mm).
    pub spacing: [f64; 3],
}

/// The nominal robot set-up, for the reachability check before registration.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotSetup {
    /// Which arm.
    pub model: RobotModel,
    /// Nominal `T^RB_CT` (robot base from CT).
    pub rb_from_ct: RawPose<RobotBase, Ct>,
}

/// Where [`RobotSetup::prone`] puts the targets' centroid in the robot base frame (mm): the
/// region the simulated procedure's targets occupy (`sim/world`).
pub const PRONE_TARGET_RB: [f64; 3] = [-700.0, -165.0, 150.0];

impl RobotSetup {
    /// The simulated procedure's set-up (`sim/world`): a prone patient with CT left along −x,
    /// posterior along +z and superior along +y of the robot base, translated so that
    /// `centroid_ct` (LPS mm) lands at [`PRONE_TARGET_RB`].
    #[must_use]
    pub fn prone(model: RobotModel, centroid_ct: [f64; 3]) -> Self {
        use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
        let m = Matrix3::new(-1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0);
        let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
        let t = Vector3::from(PRONE_TARGET_RB) - q * Vector3::from(centroid_ct);
        Self {
            model,
            rb_from_ct: RawPose::new([t.x, t.y, t.z], [q.w, q.i, q.j, q.k]),
        }
    }
}

/// The needle.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Needle {
    /// Kind, e.g. `"spinal, Quincke tip"`.
    pub kind: String,
    /// Gauge (G).
    pub gauge: u8,
    /// Usable length (mm).
    pub length_mm: f64,
}

/// A safety zone: the combined safe triangle and Kambin's triangle as a convex polytope, CT
/// frame (LPS mm). The faces define it; the vertices are for display and must agree with them.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Zone {
    /// Half-spaces `normal · p <= offset`, unit outward normals.
    pub faces: Vec<Face>,
    /// The vertices of the region the faces cut out.
    pub vertices: Vec<[f64; 3]>,
}

impl Zone {
    /// The zone spanned by `points` (their convex hull).
    ///
    /// # Errors
    /// [`PolytopeError`] when the points span no volume.
    pub fn from_points(points: &[[f64; 3]]) -> Result<Self, PolytopeError> {
        let faces = polytope::hull_faces(points)?;
        let vertices = polytope::vertices(&faces)?;
        Ok(Self { faces, vertices })
    }

    /// Signed depth of `p` (negative inside by that margin, mm).
    #[must_use]
    pub fn signed_depth(&self, p: &[f64; 3]) -> f64 {
        polytope::signed_depth(&self.faces, p)
    }

    /// The controller's zone.
    ///
    /// # Errors
    /// [`ZoneError`] (too many faces, a bad normal).
    pub fn to_controller(&self) -> Result<ConvexZone<Ct>, ZoneError> {
        let faces: Vec<HalfSpace<Ct>> = self
            .faces
            .iter()
            .map(|f| {
                let n = nalgebra::Vector3::from(f.normal);
                let on_plane = Point::<Ct>::from(nalgebra::Point3::from(n * f.offset));
                // Normals were checked to be unit; `try_new` re-checks.
                let d =
                    Direction::try_new(n, 1e-12).unwrap_or_else(|| Direction::from_unit(nalgebra::Vector3::z_axis()));
                HalfSpace::through(on_plane, d)
            })
            .collect();
        ConvexZone::new(&faces)
    }
}

/// One planned injection.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Target {
    /// Label, e.g. `"L1/L2 left"` (unique in the plan, at most [`MAX_LABEL_LEN`] bytes).
    pub label: String,
    /// Level, e.g. `"L1/L2"`.
    pub level: String,
    /// Side.
    pub side: Side,
    /// The vertebra whose registered pose carries the target (a name in [`PlanFile::vertebrae`]).
    pub vertebra: String,
    /// Skin entry, CT frame (LPS mm).
    pub entry: [f64; 3],
    /// Target point, CT frame (LPS mm).
    pub target: [f64; 3],
    /// The safety zone.
    pub zone: Zone,
    /// The needle.
    pub needle: Needle,
}

impl Target {
    /// The line entry → target.
    #[must_use]
    pub fn line(&self) -> Line<Ct> {
        Line {
            entry: Point::from_array(self.entry),
            target: Point::from_array(self.target),
        }
    }
}

/// The plan file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanFile {
    /// File format version ([`PLAN_VERSION`]).
    pub version: u32,
    /// The CT the plan was made on.
    pub ct: CtIdentity,
    /// The registration objects, in the order the registration reports their poses; a target's
    /// controller vertebra index is its vertebra's position here.
    pub vertebrae: Vec<String>,
    /// Nominal robot set-up.
    pub robot: RobotSetup,
    /// Targets, injected in this order.
    pub targets: Vec<Target>,
    /// How the plan was made (free text).
    #[serde(default)]
    pub provenance: String,
}

/// Why a plan file is unusable.
#[derive(Debug, thiserror::Error)]
pub enum PlanError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The problem.
        source: std::io::Error,
    },
    /// The file is not a plan (JSON syntax or structure).
    #[error("{origin}: not a plan file: {source}")]
    Json {
        /// Where the text came from.
        origin: String,
        /// The problem.
        source: serde_json::Error,
    },
    /// The plan's version is not [`PLAN_VERSION`].
    #[error("{origin}: plan version {found} is not supported (this build reads version {PLAN_VERSION})")]
    Version {
        /// Where the text came from.
        origin: String,
        /// The version found.
        found: u32,
    },
    /// A field's value is unusable.
    #[error("{origin}: {what}")]
    Invalid {
        /// Where the text came from.
        origin: String,
        /// What is wrong, naming the target and field.
        what: String,
    },
    /// The CT given is not the one the plan was made on.
    #[error("the plan was made on CT {expected}, but {path} {problem}")]
    WrongCt {
        /// The CT given.
        path: PathBuf,
        /// The plan's CT file name.
        expected: String,
        /// What differs.
        problem: String,
    },
    /// The plan does not fit the controller's plan.
    #[error("plan does not fit the controller: {0}")]
    Controller(String),
}

impl PlanFile {
    /// Reads and validates a plan file.
    ///
    /// # Errors
    /// [`PlanError`] naming the file and the problem.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, PlanError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|source| PlanError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string())
    }

    /// Parses and validates plan JSON; `origin` names the text in errors.
    ///
    /// # Errors
    /// [`PlanError`].
    pub fn parse(text: &str, origin: &str) -> Result<Self, PlanError> {
        // Read the version first so that a newer file is refused for its version, not for a
        // field this build does not know.
        #[derive(Deserialize)]
        struct VersionOnly {
            version: u32,
        }
        let v: VersionOnly = serde_json::from_str(text).map_err(|source| PlanError::Json {
            origin: origin.to_string(),
            source,
        })?;
        if v.version != PLAN_VERSION {
            return Err(PlanError::Version {
                origin: origin.to_string(),
                found: v.version,
            });
        }
        let plan: Self = serde_json::from_str(text).map_err(|source| PlanError::Json {
            origin: origin.to_string(),
            source,
        })?;
        plan.validate().map_err(|what| PlanError::Invalid {
            origin: origin.to_string(),
            what,
        })?;
        Ok(plan)
    }

    /// Validates and writes the plan as pretty JSON.
    ///
    /// # Errors
    /// [`PlanError::Invalid`] for an invalid plan, [`PlanError::Io`] for a write failure.
    pub fn save(&self, path: impl AsRef<Path>) -> Result<(), PlanError> {
        let path = path.as_ref();
        self.validate().map_err(|what| PlanError::Invalid {
            origin: path.display().to_string(),
            what,
        })?;
        let mut text = self.to_json();
        text.push('\n');
        std::fs::write(path, text).map_err(|source| PlanError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// The plan as pretty JSON.
    #[must_use]
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Checks everything [`PlanFile::load`] promises; the message names the target and field.
    ///
    /// # Errors
    /// A description of the first problem.
    pub fn validate(&self) -> Result<(), String> {
        if self.version != PLAN_VERSION {
            return Err(format!("version {} is not {PLAN_VERSION}", self.version));
        }
        let c = &self.ct;
        if c.file.is_empty() || c.file.contains('/') {
            return Err(format!("ct.file {:?} must be a bare file name", c.file));
        }
        if c.sha256.len() != 64
            || !c
                .sha256
                .bytes()
                .all(|b| b.is_ascii_hexdigit() && !b.is_ascii_uppercase())
        {
            return Err(format!("ct.sha256 {:?} is not 64 lowercase hex digits", c.sha256));
        }
        if c.dims.contains(&0) || !c.spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return Err(format!("ct grid {:?} × {:?} mm is not a grid", c.dims, c.spacing));
        }
        if self.robot.rb_from_ct.validate().is_err() {
            return Err("robot.rb_from_ct is not a rigid pose (non-finite or non-unit quaternion)".into());
        }
        if self.targets.is_empty() {
            return Err("the plan has no targets".into());
        }
        for (i, t) in self.targets.iter().enumerate() {
            let name = format!("target {i} ({:?})", t.label);
            if t.label.is_empty() {
                return Err(format!("{name}: empty label"));
            }
            if self.targets[..i].iter().any(|u| u.label == t.label) {
                return Err(format!("{name}: label used twice"));
            }
            if !self.vertebrae.contains(&t.vertebra) {
                return Err(format!(
                    "{name}: vertebra {:?} is not one of the plan's vertebrae {:?}",
                    t.vertebra, self.vertebrae
                ));
            }
            if !t.entry.iter().chain(&t.target).all(|v| v.is_finite()) {
                return Err(format!("{name}: entry or target is not finite"));
            }
            let len = t.line().length();
            if len < MIN_LINE_MM {
                return Err(format!(
                    "{name}: entry and target are {len:.3} mm apart (at least {MIN_LINE_MM} mm needed)"
                ));
            }
            if !(t.needle.length_mm.is_finite() && t.needle.length_mm > 0.0) {
                return Err(format!(
                    "{name}: needle length {} mm is not positive",
                    t.needle.length_mm
                ));
            }
            let verts = polytope::vertices(&t.zone.faces).map_err(|e| format!("{name}: zone: {e}"))?;
            if !polytope::same_vertex_set(&verts, &t.zone.vertices, VERTEX_TOLERANCE_MM) {
                return Err(format!(
                    "{name}: zone: the {} listed vertices are not the {} vertices of its faces (tolerance {VERTEX_TOLERANCE_MM} mm)",
                    t.zone.vertices.len(),
                    verts.len()
                ));
            }
        }
        Ok(())
    }

    /// The index of a target's vertebra in [`PlanFile::vertebrae`].
    #[must_use]
    pub fn vertebra_index(&self, target: &Target) -> Option<usize> {
        self.vertebrae.iter().position(|v| *v == target.vertebra)
    }

    /// Checks that `ct_path` (with its grid `dims`, `spacing`) is the plan's CT: same file name,
    /// grid and SHA-256.
    ///
    /// # Errors
    /// [`PlanError::WrongCt`] saying what differs, [`PlanError::Io`] when it cannot be read.
    pub fn check_ct(&self, ct_path: &Path, dims: [usize; 3], spacing: [f64; 3]) -> Result<(), PlanError> {
        let wrong = |problem: String| PlanError::WrongCt {
            path: ct_path.to_path_buf(),
            expected: self.ct.file.clone(),
            problem,
        };
        let name = ct_path
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default();
        if name != self.ct.file {
            return Err(wrong(format!("is named {name:?}")));
        }
        if dims != self.ct.dims {
            return Err(wrong(format!("has grid {dims:?}, the plan {:?}", self.ct.dims)));
        }
        if (0..3).any(|a| (spacing[a] - self.ct.spacing[a]).abs() > 1e-6) {
            return Err(wrong(format!(
                "has spacing {spacing:?} mm, the plan {:?}",
                self.ct.spacing
            )));
        }
        let sha = sha256_file(ct_path)?;
        if sha != self.ct.sha256 {
            return Err(wrong(format!("has SHA-256 {sha}, the plan {}", self.ct.sha256)));
        }
        Ok(())
    }

    /// The controller's plan; `bone_clearance_mm[i]` is target `i`'s measured clearance
    /// ([`crate::check`]).
    ///
    /// # Errors
    /// [`PlanError::Controller`] naming what does not fit (too many targets, a label too long,
    /// a zone with too many faces, a vertebra index out of range, a bad pose).
    pub fn to_controller(&self, bone_clearance_mm: &[f64]) -> Result<Plan, PlanError> {
        let err = |s: String| PlanError::Controller(s);
        if self.targets.len() > MAX_TARGETS {
            return Err(err(format!("{} targets (at most {MAX_TARGETS})", self.targets.len())));
        }
        if bone_clearance_mm.len() != self.targets.len() {
            return Err(err(format!(
                "{} clearances for {} targets",
                bone_clearance_mm.len(),
                self.targets.len()
            )));
        }
        let mut targets = heapless::Vec::new();
        for (t, &clearance) in self.targets.iter().zip(bone_clearance_mm) {
            let label = heapless::String::try_from(t.label.as_str()).map_err(|_| {
                err(format!(
                    "target {:?}: label is {} bytes (at most {MAX_LABEL_LEN})",
                    t.label,
                    t.label.len()
                ))
            })?;
            let vertebra = self
                .vertebra_index(t)
                .and_then(|v| u8::try_from(v).ok())
                .filter(|v| usize::from(*v) < MAX_TARGETS)
                .ok_or_else(|| err(format!("target {:?}: vertebra index out of range", t.label)))?;
            let zone = t
                .zone
                .to_controller()
                .map_err(|e| err(format!("target {:?}: zone: {e}", t.label)))?;
            let side = match t.side {
                Side::Left => CtrlSide::Left,
                Side::Right => CtrlSide::Right,
            };
            let target = PlanTarget {
                label,
                side,
                vertebra,
                line: t.line(),
                zone,
                bone_clearance_mm: clearance,
                needle_length_mm: t.needle.length_mm,
                // The plan file knows the needle, not how it bends in this patient: a straight
                // needle here; the host that runs the procedure sets the bend it predicts.
                tip_offset_mm: [0.0; 3],
            };
            targets
                .push(target)
                .map_err(|_| err(format!("more than {MAX_TARGETS} targets")))?;
        }
        Ok(Plan {
            targets,
            nominal_rb_from_ct: self.robot.rb_from_ct,
        })
    }
}

/// SHA-256 of a file's bytes, lowercase hex.
///
/// # Errors
/// [`PlanError::Io`].
pub fn sha256_file(path: &Path) -> Result<String, PlanError> {
    let bytes = std::fs::read(path).map_err(|source| PlanError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let digest = Sha256::digest(&bytes);
    Ok(digest.iter().map(|b| format!("{b:02x}")).collect())
}
