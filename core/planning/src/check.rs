//! `foramen plan check`: is every target of a plan safe and feasible?
//!
//! For each target:
//! * **zone**: the target must lie inside its safety zone with at least `zone_margin_mm` to every
//!   face (the signed depth is reported: negative inside);
//! * **bone clearance**: the needle segment from the skin entry to `tip_allowance_mm` short of
//!   the target must stay `min_clearance_mm` from bone. The transforaminal target lies in the
//!   foramen directly below the pedicle, where bone is within a few millimetres of the tip by
//!   design; the last `tip_allowance_mm` are therefore not held to the margin (the clearance at
//!   the target itself is reported for review). Bone is the union of the segmentation's labels in
//!   the `vertebrae`, `ribs` and `skeleton` groups (optionally also CT voxels above a HU
//!   threshold). The clearance is the distance from the path to the nearest bone voxel centre,
//!   less half the voxel diagonal (so that it never exceeds the distance to the bone voxels'
//!   cubes: conservative): an exact Euclidean distance transform ([`crate::edt`]) of the bone
//!   mask on the CT grid, cropped to the path's bounding box plus `crop_margin_mm`, trilinearly
//!   interpolated at samples every `step_mm` along the path. Bone outside the crop is at least
//!   `crop_margin_mm` away, so a clearance that large is reported as "≥ crop margin";
//! * **needle length**: the needle must reach the target from the skin with
//!   `needle_length_margin_mm` to spare: `length ≥ max(entry→target, skin→target) + margin`,
//!   where the skin is found on the CT along the line (the outermost transition from air, HU
//!   below `air_hu`, to tissue);
//! * **reachability**: with the plan's nominal `T^RB_CT`, the needle-tip poses at the start
//!   (`standoff_mm` above the entry, on the line) and at the target must have inverse-kinematics
//!   solutions within the joint limits shrunk by `joint_margin_rad`, with manipulability at least
//!   twice `manipulability_min` (as the controller's own Idle check).

use foramen_controller::config::ControllerConfig;
use foramen_controller::kinematics::{DhParams, JointLimits, Kinematics};
use foramen_geometry::nalgebra::{Unit, UnitQuaternion, Vector3};
use foramen_geometry::{Ct, Flange, Line, NeedleTip, Point, Pose, RobotBase, Voxel};
use foramen_imaging::labels::LabelVolume;
use foramen_imaging::volume::Volume;

use crate::edt::squared_edt;
use crate::plan::{PlanFile, Target};

/// Thresholds of the plan check.
#[derive(Clone, Debug, PartialEq)]
pub struct CheckConfig {
    /// Smallest clearance of the checked path from bone (mm).
    pub min_clearance_mm: f64,
    /// Length before the target not held to the clearance margin (mm).
    pub tip_allowance_mm: f64,
    /// The target must lie this far inside its zone (mm).
    pub zone_margin_mm: f64,
    /// Needle length beyond the insertion depth (mm).
    pub needle_length_margin_mm: f64,
    /// Start pose distance above the entry along the line (mm).
    pub standoff_mm: f64,
    /// Joint-limit margin (rad).
    pub joint_margin_rad: f64,
    /// Manipulability floor (the check requires twice this, as the controller).
    pub manipulability_min: f64,
    /// Sampling step along the path (mm).
    pub step_mm: f64,
    /// Crop margin around the path for the distance transform (mm).
    pub crop_margin_mm: f64,
    /// CT voxels at or above this HU count as bone too (`None`: the segmentation only).
    pub bone_hu: Option<f64>,
    /// CT voxels below this HU are air (skin detection).
    pub air_hu: f64,
}

impl CheckConfig {
    /// The thresholds of a controller configuration (guards H9/H10 and the motion standoff),
    /// with a 10 mm tip allowance, 0.25 mm steps, a 25 mm crop margin, bone from the
    /// segmentation only and air below −400 HU.
    #[must_use]
    pub fn from_controller(c: &ControllerConfig) -> Self {
        Self {
            min_clearance_mm: c.guards.min_bone_clearance_mm,
            tip_allowance_mm: 10.0,
            zone_margin_mm: c.guards.zone_margin_mm,
            needle_length_margin_mm: c.guards.needle_length_margin_mm,
            standoff_mm: c.motion.standoff_mm,
            joint_margin_rad: c.guards.joint_margin_rad,
            manipulability_min: c.guards.manipulability_min,
            step_mm: 0.25,
            crop_margin_mm: 25.0,
            bone_hu: None,
            air_hu: -400.0,
        }
    }
}

/// The anatomy a plan is checked against.
#[derive(Clone, Debug)]
pub struct Anatomy<'a> {
    /// The segmentation (with its names table).
    pub labels: &'a LabelVolume,
    /// The CT (HU), on the same grid; needed for the skin and the optional HU bone threshold.
    pub ct: Option<&'a Volume>,
}

/// Label ids that count as bone: every entry of the groups `vertebrae`, `ribs` and `skeleton`.
#[must_use]
pub fn bone_label_ids(labels: &LabelVolume) -> Vec<u16> {
    labels
        .table
        .entries()
        .iter()
        .filter(|e| matches!(e.group.as_deref(), Some("vertebrae" | "ribs" | "skeleton")))
        .map(|e| e.id)
        .collect()
}

/// The distance-to-bone field on a crop of the CT grid.
#[derive(Clone, Debug)]
pub struct BoneField {
    lo: [usize; 3],
    dims: [usize; 3],
    spacing: [f64; 3],
    voxel_from_ct: Pose<Voxel, Ct>,
    /// Distance (mm) of each crop voxel centre to the nearest bone voxel centre.
    dist: Vec<f64>,
    bone: Vec<u16>,
    /// Bone beyond this distance may lie outside the crop (mm).
    pub valid_up_to_mm: f64,
}

/// The clearance of one path.
#[derive(Clone, Debug, PartialEq)]
pub struct Clearance {
    /// Smallest clearance (mm), conservative ([`BoneField::distance_at`]); when `at_least`,
    /// the crop margin less half a voxel diagonal.
    pub min_mm: f64,
    /// True when no bone lies within the crop margin (the clearance is at least `min_mm`).
    pub at_least: bool,
    /// Depth of the tightest point from the entry (mm).
    pub depth_mm: f64,
    /// The tightest point (LPS mm).
    pub point: [f64; 3],
    /// The label of the nearest bone there (0 when none is near).
    pub structure: u16,
}

impl BoneField {
    /// Builds the field around the box `[min, max]` (LPS mm) plus `margin_mm`. `bone_ids` are
    /// the segmentation labels that count as bone; with `ct_hu` = `(ct, hu)`, CT voxels at or
    /// above `hu` count too.
    #[must_use]
    pub fn build(
        labels: &LabelVolume,
        bone_ids: &[u16],
        ct_hu: Option<(&Volume, f64)>,
        points: &[Point<Ct>],
        margin_mm: f64,
    ) -> Self {
        let voxel_from_ct = labels.ct_from_voxel.inverse();
        let mut lo = [usize::MAX; 3];
        let mut hi = [0usize; 3];
        for p in points {
            let v = voxel_from_ct * *p;
            for a in 0..3 {
                let s = labels.spacing[a];
                let n = labels.dims[a];
                let l = ((v.coords[a] - margin_mm) / s).floor().clamp(0.0, (n - 1) as f64) as usize;
                let h = ((v.coords[a] + margin_mm) / s).ceil().clamp(0.0, (n - 1) as f64) as usize;
                lo[a] = lo[a].min(l);
                hi[a] = hi[a].max(h);
            }
        }
        if points.is_empty() {
            lo = [0; 3];
        }
        let dims = [0, 1, 2].map(|a| hi[a].saturating_sub(lo[a]) + 1);
        let [nx, ny, nz] = dims;
        let mut bone = vec![0u16; nx * ny * nz];
        let mut mask = vec![false; nx * ny * nz];
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    let (gi, gj, gk) = (i + lo[0], j + lo[1], k + lo[2]);
                    let l = labels.get(gi, gj, gk).unwrap_or(0);
                    let idx = (k * ny + j) * nx + i;
                    if l != 0 && bone_ids.contains(&l) {
                        bone[idx] = l;
                        mask[idx] = true;
                    } else if let Some((ct, hu)) = ct_hu
                        && ct.get(gi, gj, gk).is_some_and(|v| f64::from(v) >= hu)
                    {
                        // HU bone without a label: reported as label u16::MAX.
                        bone[idx] = u16::MAX;
                        mask[idx] = true;
                    }
                }
            }
        }
        let dist = squared_edt(&mask, dims, labels.spacing)
            .into_iter()
            .map(f64::sqrt)
            .collect();
        Self {
            lo,
            dims,
            spacing: labels.spacing,
            voxel_from_ct,
            dist,
            bone,
            valid_up_to_mm: margin_mm,
        }
    }

    /// Continuous crop-grid index of a CT point.
    fn crop_index(&self, p: &Point<Ct>) -> [f64; 3] {
        let v = self.voxel_from_ct * *p;
        [0, 1, 2].map(|a| v.coords[a] / self.spacing[a] - self.lo[a] as f64)
    }

    /// Half the voxel diagonal (mm): how far a bone voxel's cube reaches beyond its centre.
    #[must_use]
    pub fn half_diagonal_mm(&self) -> f64 {
        0.5 * self.spacing.iter().map(|s| s * s).sum::<f64>().sqrt()
    }

    /// Conservative distance to bone at `p` (mm): [`BoneField::centre_distance_at`] less half
    /// the voxel diagonal (so never more than the distance to the bone voxels' cubes), at
    /// least 0.
    #[must_use]
    pub fn distance_at(&self, p: &Point<Ct>) -> f64 {
        (self.centre_distance_at(p) - self.half_diagonal_mm()).max(0.0)
    }

    /// Distance from `p` to the nearest bone voxel centre (mm), trilinear between voxel
    /// centres, capped at [`BoneField::valid_up_to_mm`]; points off the crop get the cap.
    #[must_use]
    pub fn centre_distance_at(&self, p: &Point<Ct>) -> f64 {
        let c = self.crop_index(p);
        let cap = self.valid_up_to_mm;
        if (0..3).any(|a| c[a] < 0.0 || c[a] > (self.dims[a] - 1) as f64) {
            return cap;
        }
        let i0 = c.map(|x| x.floor() as usize);
        let i0 = [0, 1, 2].map(|a| i0[a].min(self.dims[a].saturating_sub(2)));
        let t = [0, 1, 2].map(|a| c[a] - i0[a] as f64);
        let [nx, ny, _] = self.dims;
        let mut acc = 0.0;
        for dz in 0..2 {
            for dy in 0..2 {
                for dx in 0..2 {
                    let (i, j, k) = (i0[0] + dx, i0[1] + dy, i0[2] + dz);
                    let w = [dx, dy, dz]
                        .iter()
                        .enumerate()
                        .map(|(a, &d)| if d == 1 { t[a] } else { 1.0 - t[a] })
                        .product::<f64>();
                    if w == 0.0 {
                        continue;
                    }
                    let idx = (k.min(self.dims[2] - 1) * ny + j.min(ny - 1)) * nx + i.min(nx - 1);
                    acc += w * self.dist[idx].min(cap);
                }
            }
        }
        acc.min(cap)
    }

    /// The bone voxel nearest to `p` within `radius_mm`: its label and distance (mm).
    #[must_use]
    pub fn nearest_bone(&self, p: &Point<Ct>, radius_mm: f64) -> Option<(u16, f64)> {
        let c = self.crop_index(p);
        let mut best: Option<(u16, f64)> = None;
        let range = |a: usize| {
            let r = radius_mm / self.spacing[a];
            let lo = (c[a] - r).floor().max(0.0) as usize;
            let hi = ((c[a] + r).ceil().max(0.0) as usize).min(self.dims[a] - 1);
            lo..=hi
        };
        let [nx, ny, _] = self.dims;
        for k in range(2) {
            for j in range(1) {
                for i in range(0) {
                    let l = self.bone[(k * ny + j) * nx + i];
                    if l == 0 {
                        continue;
                    }
                    let d2: f64 = [i, j, k]
                        .iter()
                        .enumerate()
                        .map(|(a, &x)| ((x as f64 - c[a]) * self.spacing[a]).powi(2))
                        .sum();
                    let d = d2.sqrt();
                    if best.is_none_or(|(_, b)| d < b) {
                        best = Some((l, d));
                    }
                }
            }
        }
        best
    }

    /// The clearance of the segment `line` from its entry to `allowance_mm` short of its target,
    /// sampled at most every `step_mm`.
    #[must_use]
    pub fn clearance(&self, line: &Line<Ct>, allowance_mm: f64, step_mm: f64) -> Clearance {
        let len = (line.length() - allowance_mm).max(0.0);
        let n = ((len / step_mm.max(1e-3)).ceil() as usize).max(1);
        let mut best = (f64::INFINITY, 0.0);
        for s in 0..=n {
            let depth = len * s as f64 / n as f64;
            let d = self.centre_distance_at(&line.point_at(depth));
            if d < best.0 {
                best = (d, depth);
            }
        }
        let point = line.point_at(best.1);
        let structure = self
            .nearest_bone(
                &point,
                best.0 + 2.0 * self.spacing.iter().fold(0.0_f64, |m, s| m.max(*s)),
            )
            .map_or(0, |(l, _)| l);
        Clearance {
            min_mm: (best.0 - self.half_diagonal_mm()).max(0.0),
            at_least: best.0 >= self.valid_up_to_mm,
            depth_mm: best.1,
            point: point.to_array(),
            structure,
        }
    }
}

/// Distance from the target to the skin along the line, outward through the entry (mm): the
/// outermost sample (every 0.5 mm, up to 150 mm beyond the entry) that is tissue (HU ≥ `air_hu`)
/// right after air. `None` when the line never leaves the body within that range.
#[must_use]
pub fn skin_depth(ct: &Volume, line: &Line<Ct>, air_hu: f64) -> Option<f64> {
    let voxel_from_ct = ct.frame_from_voxel.inverse();
    let hu = |p: &Point<Ct>| {
        let v = voxel_from_ct * *p;
        let idx = [0, 1, 2].map(|a| (v.coords[a] / ct.spacing[a]).round());
        if (0..3).any(|a| idx[a] < 0.0 || idx[a] >= ct.dims[a] as f64) {
            return f64::NEG_INFINITY; // outside the scan: air
        }
        ct.get(idx[0] as usize, idx[1] as usize, idx[2] as usize)
            .map_or(f64::NEG_INFINITY, f64::from)
    };
    let len = line.length();
    let step = 0.5;
    let steps = ((len + 150.0) / step).ceil() as usize;
    // Walk outward from the target: depth from the target = s · step.
    let mut last_tissue: Option<f64> = None;
    for s in 0..=steps {
        let from_target = s as f64 * step;
        let p = line.point_at(len - from_target);
        if hu(&p) >= air_hu {
            last_tissue = Some(from_target);
        } else if last_tissue.is_some() && hu(&line.point_at(len - from_target - 5.0)) < air_hu {
            // Air here and 5 mm further out: the last tissue sample was the skin.
            return last_tissue;
        }
    }
    None
}

/// Reachability of one pose.
#[derive(Clone, Debug, PartialEq)]
pub struct PoseReach {
    /// The joint solution, `None` when none within limits was found.
    pub q: Option<[f64; 6]>,
    /// Smallest distance of a joint to its (margin-shrunk) limit (rad), and which joint.
    pub joint_margin: Option<(usize, f64)>,
    /// Manipulability at the solution.
    pub manipulability: Option<f64>,
}

/// The robot as the reachability check sees it.
#[derive(Clone, Debug)]
pub struct RobotCheck {
    /// Kinematics (nominal DH).
    pub kin: Kinematics,
    /// Joint limits, shrunk by the margin.
    pub limits: JointLimits,
    /// Needle tip on the flange.
    pub flange_from_tip: Pose<Flange, NeedleTip>,
    /// IK seed (the first taught acquisition configuration).
    pub seed: [f64; 6],
}

impl RobotCheck {
    /// The robot of a controller configuration for `model`.
    #[must_use]
    pub fn from_controller(c: &ControllerConfig, joint_margin_rad: f64) -> Option<Self> {
        let cal = &c.calibration;
        let flange_from_marker = cal.flange_from_marker.validate().ok()?;
        let marker_from_tip = cal.marker_from_tip.validate().ok()?;
        Some(Self {
            kin: Kinematics::new(DhParams::nominal(c.robot)),
            limits: c.joint_limits.with_margin(joint_margin_rad),
            flange_from_tip: flange_from_marker * marker_from_tip,
            seed: c.acquisition.configs.first().copied().unwrap_or([0.0; 6]),
        })
    }

    /// Start (`standoff_mm` above the entry) and target pose reachability of `line` (in RB).
    #[must_use]
    pub fn reach(&self, line: &Line<RobotBase>, standoff_mm: f64) -> [PoseReach; 2] {
        let mut q = self.seed;
        let mut out = [None, None];
        for (k, depth) in [-standoff_mm, line.length()].into_iter().enumerate() {
            let flange = self.flange_on_line(line, depth, &q);
            let sol = self.kin.inverse(&flange, &q, &self.limits, 300, 1e-3, 1e-5);
            out[k] = Some(match sol {
                Some(s) => {
                    q = s;
                    PoseReach {
                        q: Some(s),
                        joint_margin: Some(self.limits.position_margin(&s)),
                        manipulability: Some(Kinematics::manipulability(
                            &self.kin.jacobian(&s, &self.flange_from_tip),
                        )),
                    }
                }
                None => PoseReach {
                    q: None,
                    joint_margin: None,
                    manipulability: None,
                },
            });
        }
        out.map(|o| {
            o.unwrap_or(PoseReach {
                q: None,
                joint_margin: None,
                manipulability: None,
            })
        })
    }

    /// The flange pose that puts the needle on `line` at `depth`, rolled as little as possible
    /// from the tip orientation at `seed` (as the controller does).
    fn flange_on_line(&self, line: &Line<RobotBase>, depth: f64, seed: &[f64; 6]) -> Pose<RobotBase, Flange> {
        let tip_seed = self.kin.forward(seed) * self.flange_from_tip;
        let z_seed = tip_seed.rotation() * Vector3::z();
        let dir = line.direction().u.into_inner();
        let align = UnitQuaternion::rotation_between(&z_seed, &dir).unwrap_or_else(|| {
            let perp = if z_seed.x.abs() < 0.9 {
                Vector3::x()
            } else {
                Vector3::y()
            };
            UnitQuaternion::from_axis_angle(&Unit::new_normalize(z_seed.cross(&perp)), core::f64::consts::PI)
        });
        let p = line.point_at(depth);
        let tip: Pose<RobotBase, NeedleTip> = Pose::from_parts(p.coords.coords, align * tip_seed.rotation());
        tip * self.flange_from_tip.inverse()
    }
}

/// The result of checking one target.
#[derive(Clone, Debug, PartialEq)]
pub struct TargetReport {
    /// Target label.
    pub label: String,
    /// Signed depth of the target in its zone (negative inside, mm).
    pub zone_depth_mm: f64,
    /// Clearance of the checked path.
    pub clearance: Clearance,
    /// Name of the nearest bone structure at the tightest point.
    pub structure: String,
    /// Clearance at the target itself (for review, not checked; mm).
    pub target_clearance_mm: f64,
    /// Entry → target (mm).
    pub path_mm: f64,
    /// Skin → target along the line (mm), when a CT was given and the skin found.
    pub skin_depth_mm: Option<f64>,
    /// Needle length needed (mm).
    pub needle_needed_mm: f64,
    /// Needle length planned (mm).
    pub needle_mm: f64,
    /// Start and target pose reachability.
    pub reach: [PoseReach; 2],
    /// Every failed check, as a message naming the target and the numbers.
    pub failures: Vec<String>,
}

impl TargetReport {
    /// True when every check passed.
    #[must_use]
    pub fn passed(&self) -> bool {
        self.failures.is_empty()
    }
}

/// Checks every target of `plan` against `anatomy`.
///
/// # Errors
/// A message when the plan's robot pose or the controller configuration is unusable.
pub fn check_plan(
    plan: &PlanFile,
    anatomy: &Anatomy<'_>,
    cfg: &CheckConfig,
    controller: &ControllerConfig,
) -> Result<Vec<TargetReport>, String> {
    let rb_from_ct = plan
        .robot
        .rb_from_ct
        .validate()
        .map_err(|e| format!("robot.rb_from_ct: {e}"))?;
    let robot = RobotCheck::from_controller(controller, cfg.joint_margin_rad)
        .ok_or("the controller calibration poses are not rigid poses")?;
    let bone_ids = bone_label_ids(anatomy.labels);
    let ct_hu = match (anatomy.ct, cfg.bone_hu) {
        (Some(ct), Some(hu)) => Some((ct, hu)),
        _ => None,
    };
    let mut out = Vec::new();
    for t in &plan.targets {
        let line = t.line();
        let field = BoneField::build(
            anatomy.labels,
            &bone_ids,
            ct_hu,
            &[line.entry, line.target],
            cfg.crop_margin_mm,
        );
        out.push(check_target(t, &field, anatomy, cfg, &robot, &rb_from_ct));
    }
    Ok(out)
}

fn check_target(
    t: &Target,
    field: &BoneField,
    anatomy: &Anatomy<'_>,
    cfg: &CheckConfig,
    robot: &RobotCheck,
    rb_from_ct: &Pose<RobotBase, Ct>,
) -> TargetReport {
    let name = &t.label;
    let line = t.line();
    let mut failures = Vec::new();
    let zone_depth_mm = t.zone.signed_depth(&t.target);
    if !ge(-zone_depth_mm, cfg.zone_margin_mm) {
        failures.push(if zone_depth_mm > 0.0 {
            format!(
                "{name}: target is {zone_depth_mm:.2} mm outside its safety zone (must be ≥ {:.2} mm inside)",
                cfg.zone_margin_mm
            )
        } else {
            format!(
                "{name}: target is only {:.2} mm inside its safety zone (must be ≥ {:.2} mm)",
                -zone_depth_mm, cfg.zone_margin_mm
            )
        });
    }
    let clearance = field.clearance(&line, cfg.tip_allowance_mm, cfg.step_mm);
    let structure = match clearance.structure {
        0 => "none".to_string(),
        u16::MAX => format!("CT ≥ {} HU", cfg.bone_hu.unwrap_or(f64::NAN)),
        l => anatomy
            .labels
            .table
            .name(l)
            .map_or_else(|| format!("label {l}"), str::to_string),
    };
    if !ge(clearance.min_mm, cfg.min_clearance_mm) {
        let p = clearance.point;
        failures.push(format!(
            "{name}: the path passes {:.2} mm from bone ({structure}) at {:.1} mm from the entry, LPS [{:.1}, {:.1}, {:.1}] (must be ≥ {:.2} mm)",
            clearance.min_mm, clearance.depth_mm, p[0], p[1], p[2], cfg.min_clearance_mm
        ));
    }
    let target_clearance_mm = field.distance_at(&line.target);
    let path_mm = line.length();
    let skin_depth_mm = anatomy.ct.and_then(|ct| skin_depth(ct, &line, cfg.air_hu));
    let needle_needed_mm = path_mm.max(skin_depth_mm.unwrap_or(0.0)) + cfg.needle_length_margin_mm;
    if !ge(t.needle.length_mm, needle_needed_mm) {
        failures.push(format!(
            "{name}: needle of {:.1} mm is too short: {needle_needed_mm:.1} mm needed (depth {:.1} mm + margin {:.1} mm)",
            t.needle.length_mm,
            needle_needed_mm - cfg.needle_length_margin_mm,
            cfg.needle_length_margin_mm
        ));
    }
    let line_rb = Line {
        entry: *rb_from_ct * line.entry,
        target: *rb_from_ct * line.target,
    };
    let reach = robot.reach(&line_rb, cfg.standoff_mm);
    for (k, what) in ["start", "target"].iter().enumerate() {
        let r = &reach[k];
        match (r.q, r.manipulability) {
            (None, _) | (_, None) => failures.push(format!(
                "{name}: the {what} pose is not reachable within the joint limits (margin {:.1}°)",
                cfg.joint_margin_rad.to_degrees()
            )),
            (Some(_), Some(w)) if !ge(w, 2.0 * cfg.manipulability_min) => failures.push(format!(
                "{name}: the {what} pose is near a singularity (manipulability {w:.4}, must be ≥ {:.4})",
                2.0 * cfg.manipulability_min
            )),
            _ => {}
        }
    }
    TargetReport {
        label: t.label.clone(),
        zone_depth_mm,
        clearance,
        structure,
        target_clearance_mm,
        path_mm,
        skin_depth_mm,
        needle_needed_mm,
        needle_mm: t.needle.length_mm,
        reach,
        failures,
    }
}

/// `a >= b`, false when either is NaN (so that `!ge(..)` fails a check on NaN).
fn ge(a: f64, b: f64) -> bool {
    a >= b
}
