//! `foramen plan propose`: a transforaminal target, an oblique trajectory and a safety zone for a
//! level and side, from the vertebra segmentation and the CT (the paper's clinician did this by
//! hand in 3D Slicer; this is a documented geometric heuristic, not a clinical judgement).
//!
//! For the level `U/L` (upper vertebra `U`, lower `L`) on side `s`:
//! 1. **Local frame**: superior `ŝ` = from the centroid of `L`'s voxels to `U`'s; lateral `l̂` =
//!    the LPS left axis made perpendicular to `ŝ` (negated for the right side); posterior
//!    `p̂ = ŝ × left`. Coordinates below are `U`-centroid-relative along `(l̂, p̂, ŝ)`.
//! 2. **Pedicle of `U`**: the side's voxels of `U` (lateral offset ≥ [`ProposeConfig::midline_mm`])
//!    are binned every 1 mm along `p̂`; the cross-section count, smoothed over 5 bins, is
//!    largest in the vertebral body (anterior) and in the posterior elements (articular and
//!    transverse processes); the pedicle is the narrowest bin between the two maxima (the neck
//!    between body and lamina). The pedicle slab is that bin ± [`ProposeConfig::pedicle_half_mm`];
//!    its voxels give the pedicle's lateral centre and medial/lateral edges (10th/90th
//!    percentiles of the lateral offset) and its inferior surface (the 3rd percentile of `ŝ`).
//! 3. **Disc**: in the body column (anterior of the pedicle slab, within 15 mm of the midline) the
//!    disc space is the gap between `U`'s lowest voxels and `L`'s highest (3rd/97th percentiles);
//!    the body's posterior wall is the 97th percentile of `p̂` of `U`'s body-column voxels at the
//!    lower endplate level.
//! 4. **Zone** (combined safe triangle and Kambin's triangle, a triangular prism): in the
//!    `(l̂, ŝ)` plane, the triangle's roof is the pedicle's inferior surface (from its medial to
//!    its lateral edge), its lateral side is a line along `ŝ` through the pedicle's lateral edge
//!    (the lateral border of the vertebral body seen AP), and its hypotenuse approximates the
//!    exiting nerve: a straight line from the pedicle's inferior-medial corner running
//!    inferolaterally to the lateral side at the disc's mid-height (height clamped to
//!    [`ProposeConfig::zone_height_mm`]). Along `p̂` the prism spans from the body's posterior
//!    wall (the posterolateral disc margin, Kambin's base) back by [`ProposeConfig::zone_depth_mm`].
//!    Nerves are not segmented: the nerve line is an approximation from bone landmarks.
//! 5. **Target**: the deepest point of a 0.5 mm grid inside the zone (farthest from every face,
//!    at least `zone_margin` deep) that is [`ProposeConfig::target_room_mm`] from bone; among
//!    equally deep points (to 0.01 mm) the one nearest the zone's centroid. The paper's targets
//!    were "at the centre of each safety zone"; the deepest point is the centre that leaves the
//!    most room for a tip error in every direction (the centroid of a thin triangle can be
//!    close to its long side, and the nearest roomy point to the centroid was 1.0 mm from a
//!    face on two of the example CT's zones, so a 1 mm tip error could leave them).
//! 6. **Trajectory**: from posterolateral, `θ` from the sagittal plane (`out = cos θ p̂ + sin θ l̂`),
//!    `θ` tried in [`ProposeConfig::thetas_deg`] order and tilted towards `±(l̂ × p̂)` by
//!    [`ProposeConfig::tilts_deg`] (positive: the entry cranial of the target); the first whose path keeps
//!    [`ProposeConfig::min_clearance_mm`] from bone (as `plan check` measures it, to
//!    `tip_allowance_mm` before the target) is taken. The entry is the skin along that line (the
//!    outermost air→tissue transition on the CT, [`crate::check::skin_depth`]); a line whose
//!    "skin" is the scan's edge ([`ProposeConfig::skin_margin_mm`] beyond it is outside the
//!    grid) is skipped. When no trajectory serves any candidate, the zone's lateral side is
//!    moved out by 4 mm (twice at most) and steps 4–6 repeated; the same widening applies when
//!    no point of the zone has the room of step 5.

use foramen_geometry::nalgebra::{Point3, Vector3};
use foramen_geometry::{Ct, Line, Point, Voxel};
use foramen_imaging::labels::LabelVolume;
use foramen_imaging::volume::Volume;

use crate::check::{BoneField, bone_label_ids, skin_depth};
use crate::plan::{Side, Zone};

/// Settings of the proposal.
#[derive(Clone, Debug, PartialEq)]
pub struct ProposeConfig {
    /// Voxels closer than this to the midline (along `l̂`) are not part of a side's pedicle (mm).
    pub midline_mm: f64,
    /// Half-width of the midline strip searched for the spinal canal (mm).
    pub canal_half_mm: f64,
    /// Half-thickness of the pedicle slab along `p̂` (mm).
    pub pedicle_half_mm: f64,
    /// Range of the zone's height along `ŝ` (mm).
    pub zone_height_mm: [f64; 2],
    /// Largest zone width along `l̂` from the pedicle's medial edge (mm).
    pub max_zone_width_mm: f64,
    /// Depth of the zone along `p̂`, from the body's posterior wall (mm).
    pub zone_depth_mm: f64,
    /// Smallest distance of the target to bone (mm).
    pub target_room_mm: f64,
    /// Target candidates tried by the trajectory search.
    pub max_candidates: usize,
    /// The target must lie this far inside its zone (mm).
    pub zone_margin_mm: f64,
    /// Angles from the sagittal plane to try, in order (deg).
    pub thetas_deg: Vec<f64>,
    /// Cranio-caudal tilts to try for each angle, in order (deg).
    pub tilts_deg: Vec<f64>,
    /// Required path clearance from bone (mm): `plan check`'s 2 mm plus a reserve.
    pub min_clearance_mm: f64,
    /// Length before the target not held to the clearance (mm), as `plan check`.
    pub tip_allowance_mm: f64,
    /// CT voxels below this HU are air (skin).
    pub air_hu: f64,
    /// The point this far beyond the entry must still be inside the scan (mm), so that the
    /// skin is a real air→tissue transition, not the scan's edge.
    pub skin_margin_mm: f64,
}

impl Default for ProposeConfig {
    fn default() -> Self {
        Self {
            midline_mm: 6.0,
            canal_half_mm: 4.0,
            pedicle_half_mm: 2.0,
            zone_height_mm: [6.0, 12.0],
            max_zone_width_mm: 10.0,
            zone_depth_mm: 8.0,
            target_room_mm: 2.0,
            max_candidates: 10,
            zone_margin_mm: 1.0,
            thetas_deg: vec![30.0, 25.0, 35.0, 20.0, 40.0, 45.0, 50.0],
            tilts_deg: vec![0.0, 10.0, -10.0, 20.0, -20.0, 30.0, -30.0],
            min_clearance_mm: 2.5,
            tip_allowance_mm: 10.0,
            air_hu: -400.0,
            skin_margin_mm: 5.0,
        }
    }
}

/// The anatomical landmarks the proposal found (LPS mm), for review.
#[derive(Clone, Debug, PartialEq)]
pub struct Landmarks {
    /// Superior, lateral (towards the side) and posterior unit axes.
    pub axes: [[f64; 3]; 3],
    /// The upper vertebra's centroid.
    pub centroid: [f64; 3],
    /// Pedicle slab centre along `p̂` (mm from the centroid).
    pub pedicle_p_mm: f64,
    /// Pedicle medial and lateral edges along `l̂` (mm from the centroid; the lateral edge may
    /// include the transverse process).
    pub pedicle_l_mm: [f64; 2],
    /// The body's lateral border at its lower endplate along `l̂` (mm).
    pub body_lateral_l_mm: f64,
    /// The zone's lateral side along `l̂` (mm).
    pub zone_lateral_l_mm: f64,
    /// Pedicle inferior surface along `ŝ` (mm from the centroid).
    pub pedicle_inferior_s_mm: f64,
    /// Disc space: `U`'s lower endplate and `L`'s upper endplate along `ŝ` (mm).
    pub disc_s_mm: [f64; 2],
    /// The body's posterior wall along `p̂` (mm).
    pub body_posterior_p_mm: f64,
    /// The approximated exiting nerve: from the pedicle's inferior-medial corner to the zone's
    /// inferior-lateral corner.
    pub nerve: [[f64; 3]; 2],
}

/// A proposed target.
#[derive(Clone, Debug, PartialEq)]
pub struct Proposal {
    /// Skin entry (LPS mm).
    pub entry: [f64; 3],
    /// Target (LPS mm).
    pub target: [f64; 3],
    /// The safety zone.
    pub zone: Zone,
    /// Angle from the sagittal plane (deg).
    pub theta_deg: f64,
    /// Cranio-caudal tilt (deg).
    pub tilt_deg: f64,
    /// Distance of the target to bone (mm, voxel centres).
    pub room_mm: f64,
    /// Path clearance (mm, as `plan check`).
    pub clearance_mm: f64,
    /// How far the zone's lateral side was moved out (mm; see the module docs).
    pub widened_mm: f64,
    /// The landmarks.
    pub landmarks: Landmarks,
}

/// Why no proposal could be made.
#[derive(Debug, PartialEq, thiserror::Error)]
pub enum ProposeError {
    /// A vertebra name is not in the label table.
    #[error("no label {0:?} in the segmentation's table")]
    UnknownLabel(String),
    /// A vertebra has no (or too few) voxels.
    #[error("{0}: too few voxels in the segmentation")]
    Empty(String),
    /// The pedicle could not be found on the mask.
    #[error("{level} {side}: {what}")]
    Anatomy {
        /// The level.
        level: String,
        /// The side.
        side: &'static str,
        /// What was not found.
        what: String,
    },
    /// No trajectory kept the clearance.
    #[error(
        "{level} {side}: no trajectory (θ {thetas:?}°, tilt {tilts:?}°) keeps {clearance} mm from bone \
         (best {:.2} mm at θ {}°, tilt {}°)", best.0, best.1, best.2
    )]
    NoTrajectory {
        /// The level.
        level: String,
        /// The side.
        side: &'static str,
        /// The angles tried.
        thetas: Vec<f64>,
        /// The tilts tried.
        tilts: Vec<f64>,
        /// The clearance required (mm).
        clearance: f64,
        /// The best clearance seen (mm) and its angle and tilt (deg).
        best: (f64, f64, f64),
    },
}

/// Voxel centres of one label in CT coordinates (LPS mm).
fn label_points(labels: &LabelVolume, id: u16) -> Vec<Vector3<f64>> {
    let [nx, ny, nz] = labels.dims;
    let mut out = Vec::new();
    for k in 0..nz {
        for j in 0..ny {
            let row = (k * ny + j) * nx;
            for i in 0..nx {
                if labels.data[row + i] == id {
                    let p = labels.ct_from_voxel
                        * Point::<Voxel>::new(
                            i as f64 * labels.spacing[0],
                            j as f64 * labels.spacing[1],
                            k as f64 * labels.spacing[2],
                        );
                    out.push(p.coords.coords);
                }
            }
        }
    }
    out
}

fn mean(v: &[Vector3<f64>]) -> Vector3<f64> {
    v.iter().fold(Vector3::zeros(), |a, b| a + b) / v.len().max(1) as f64
}

/// The `q`-quantile (0..1) of `v` (sorted copy, nearest rank).
fn quantile(v: &[f64], q: f64) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let i = ((s.len() - 1) as f64 * q).round() as usize;
    Some(s[i.min(s.len() - 1)])
}

fn pt(v: Vector3<f64>) -> Point<Ct> {
    Point::from(Point3::from(v))
}

/// Proposes the target of level `upper/lower` (label names, e.g. `vertebrae_L1`,
/// `vertebrae_L2`) on `side` (see the module docs).
///
/// # Errors
/// [`ProposeError`] naming the level, side and what failed.
pub fn propose_target(
    labels: &LabelVolume,
    ct: &Volume,
    upper: &str,
    lower: &str,
    side: Side,
    cfg: &ProposeConfig,
) -> Result<Proposal, ProposeError> {
    let mut widen = 0.0;
    let (site, t) = loop {
        let site = propose_site(labels, upper, lower, side, widen, cfg)?;
        match plan_trajectory(labels, ct, &site, cfg) {
            Ok(t) => break (site, t),
            Err(e) if site.widened_mm >= 8.0 => return Err(e),
            Err(_) => widen = site.widened_mm + 4.0,
        }
    };
    Ok(Proposal {
        entry: t.entry,
        target: t.target,
        zone: site.zone,
        theta_deg: t.theta_deg,
        tilt_deg: t.tilt_deg,
        room_mm: t.room_mm,
        clearance_mm: t.clearance_mm,
        widened_mm: site.widened_mm,
        landmarks: site.landmarks,
    })
}

/// The target, zone and landmarks of a level and side (steps 1–5 of the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct Site {
    /// The level, e.g. `L1/L2`.
    pub level: String,
    /// The side.
    pub side: Side,
    /// Target (LPS mm).
    pub target: [f64; 3],
    /// The zone.
    pub zone: Zone,
    /// Distance of the target to bone (mm, voxel centres).
    pub room_mm: f64,
    /// Target candidates (the first is `target`) with their room (mm), tried in order by
    /// [`plan_trajectory`].
    pub candidates: Vec<([f64; 3], f64)>,
    /// How far the zone's lateral side was moved out (0, 4 or 8 mm; see the module docs).
    pub widened_mm: f64,
    /// The landmarks.
    pub landmarks: Landmarks,
}

/// Steps 1–5 of the module docs: landmarks, zone and target.
///
/// # Errors
/// [`ProposeError`] naming the level, side and what failed.
pub fn propose_site(
    labels: &LabelVolume,
    upper: &str,
    lower: &str,
    side: Side,
    min_widen_mm: f64,
    cfg: &ProposeConfig,
) -> Result<Site, ProposeError> {
    let level = format!("{}/{}", short(upper), short(lower));
    let anat = |what: String| ProposeError::Anatomy {
        level: level.clone(),
        side: side.name(),
        what,
    };
    let id = |n: &str| labels.table.id(n).ok_or_else(|| ProposeError::UnknownLabel(n.into()));
    let (iu, il) = (id(upper)?, id(lower)?);
    let pu = label_points(labels, iu);
    let pl = label_points(labels, il);
    for (n, p) in [(upper, &pu), (lower, &pl)] {
        if p.len() < 100 {
            return Err(ProposeError::Empty(n.into()));
        }
    }
    let (cu, cl) = (mean(&pu), mean(&pl));
    let s = (cu - cl)
        .try_normalize(1e-9)
        .ok_or_else(|| anat("the two vertebrae have the same centroid".into()))?;
    let left = (Vector3::x() - s * s.x)
        .try_normalize(1e-9)
        .ok_or_else(|| anat("the spine axis is along the left-right axis".into()))?;
    let post = s.cross(&left);
    let lat = if side == Side::Left { left } else { -left };
    let local = |v: &Vector3<f64>| {
        let d = v - cu;
        (d.dot(&lat), d.dot(&post), d.dot(&s))
    };
    let lu: Vec<(f64, f64, f64)> = pu.iter().map(local).collect();
    let ll: Vec<(f64, f64, f64)> = pl.iter().map(local).collect();

    // 2. Pedicle: beside the spinal canal. Along the midline the mask is the body (anterior),
    // then the canal (a gap), then the posterior arch; the pedicle slab is the canal's middle.
    let mid: Vec<&(f64, f64, f64)> = lu.iter().filter(|q| q.0.abs() <= cfg.canal_half_mm).collect();
    let pmin = mid.iter().map(|q| q.1).fold(f64::INFINITY, f64::min);
    let pmax = mid.iter().map(|q| q.1).fold(f64::NEG_INFINITY, f64::max);
    if pmax - pmin <= 10.0 || (pmax - pmin).is_nan() {
        return Err(anat(format!("{upper} has no extent along the midline")));
    }
    let nb = (pmax - pmin).floor() as usize + 1;
    let mut count = vec![0usize; nb];
    // Bins centred on whole millimetres from the most anterior voxel (robust to voxel rows
    // that fall on bin edges).
    for q in &mid {
        count[((q.1 - pmin + 0.5).floor() as usize).min(nb - 1)] += 1;
    }
    let occupied = |b: usize| count[b] >= 3;
    let wall_bin = (0..nb).find(|&b| !occupied(b));
    let arch_bin = wall_bin.and_then(|w| (w..nb).find(|&b| occupied(b)));
    let (Some(wall_bin), Some(arch_bin)) = (wall_bin, arch_bin) else {
        return Err(anat(format!("{upper}: no spinal canal along the midline")));
    };
    if arch_bin - wall_bin < 5 {
        return Err(anat(format!(
            "{upper}: the midline gap behind the body is only {} mm (no spinal canal)",
            arch_bin - wall_bin
        )));
    }
    let body_post = pmin + wall_bin as f64 - 0.5;
    let p_ped = pmin + 0.5 * (wall_bin + arch_bin) as f64 - 0.5;
    let side_pts: Vec<&(f64, f64, f64)> = lu.iter().filter(|q| q.0 >= cfg.midline_mm).collect();
    let slab: Vec<&&(f64, f64, f64)> = side_pts
        .iter()
        .filter(|q| (q.1 - p_ped).abs() <= cfg.pedicle_half_mm)
        .collect();
    let sl: Vec<f64> = slab.iter().map(|q| q.0).collect();
    let ss: Vec<f64> = slab.iter().map(|q| q.2).collect();
    let (Some(l_med), Some(ped_lat), Some(s_inf)) = (quantile(&sl, 0.1), quantile(&sl, 0.9), lowest_run(&ss)) else {
        return Err(anat(format!("{upper}: empty pedicle slab")));
    };
    if ped_lat - l_med < 3.0 {
        return Err(anat(format!(
            "{upper}: pedicle only {:.1} mm wide on the {} side",
            ped_lat - l_med,
            side.name()
        )));
    }

    // 3. Disc: the gap between the bodies (anterior of the pedicle, near the midline).
    let body = |q: &&(f64, f64, f64)| q.1 < body_post && q.1 >= body_post - 10.0 && q.0 >= 0.0 && q.0 <= 15.0;
    let bu: Vec<&(f64, f64, f64)> = lu.iter().filter(body).collect();
    let bl: Vec<&(f64, f64, f64)> = ll.iter().filter(body).collect();
    let u_low = quantile(&bu.iter().map(|q| q.2).collect::<Vec<_>>(), 0.03);
    let l_high = quantile(&bl.iter().map(|q| q.2).collect::<Vec<_>>(), 0.97);
    let (Some(u_low), Some(l_high)) = (u_low, l_high) else {
        return Err(anat("no vertebral body voxels anterior of the pedicle".into()));
    };
    if l_high >= u_low {
        return Err(anat(format!(
            "no disc space between {upper} and {lower} (endplates at {u_low:.1} and {l_high:.1} mm)"
        )));
    }

    // 4. Zone: triangle (l̂, ŝ) × depth along p̂.
    // The body's lateral border at its lower endplate (posterior half of the body, towards the
    // side); the zone's lateral side, capped at `max_zone_width_mm` lateral of the pedicle's
    // medial edge (the side's pedicle slab also holds the transverse process).
    let border: Vec<f64> = lu
        .iter()
        .filter(|q| q.1 < body_post && q.1 >= body_post - 15.0 && q.2 <= u_low + 6.0 && q.0 >= 0.0)
        .map(|q| q.0)
        .collect();
    let body_lat = quantile(&border, 0.95).ok_or_else(|| anat("no body voxels at the lower endplate".into()))?;
    // When no point of the zone has room, the lateral side is moved out by 4 mm, twice.
    let at = |l: f64, p: f64, sv: f64| cu + lat * l + post * p + s * sv;
    let mut found = None;
    for widen in [0.0, 4.0, 8.0].into_iter().filter(|w| *w >= min_widen_mm) {
        let l_lat = (body_lat + widen)
            .min(l_med + cfg.max_zone_width_mm + widen)
            .max(l_med + 4.0);
        let disc_mid = 0.5 * (u_low + l_high);
        let h = (s_inf - disc_mid).clamp(cfg.zone_height_mm[0], cfg.zone_height_mm[1]);

        let tri = [(l_med, s_inf), (l_lat, s_inf), (l_lat, s_inf - h)];
        let (p0, p1) = (body_post, body_post + cfg.zone_depth_mm);
        let mut pts = Vec::new();
        for &(l, sv) in &tri {
            for p in [p0, p1] {
                let q = at(l, p, sv);
                pts.push([q.x, q.y, q.z]);
            }
        }
        let zone = Zone::from_points(&pts).map_err(|e| anat(format!("zone: {e}")))?;

        // 5. Target: the zone's centroid, or the nearest roomy point inside.
        let bone = bone_label_ids(labels);
        let corners: Vec<Point<Ct>> = pts.iter().map(|p| Point::from_array(*p)).collect();
        let field = BoneField::build(labels, &bone, None, &corners, 10.0);
        let centre_l = (l_med + 2.0 * l_lat) / 3.0;
        let centre_s = s_inf - h / 3.0;
        let centre_p = 0.5 * (p0 + p1);
        let centre = at(centre_l, centre_p, centre_s);
        let mut cands: Vec<(f64, f64, Vector3<f64>, f64)> = Vec::new();
        let span = |a: f64, b: f64| {
            let k = ((b - a) / 0.5).ceil() as i32;
            (0..=k).map(move |i| a + f64::from(i) * 0.5)
        };
        for l in span(l_med, l_lat) {
            for p in span(p0, p1) {
                for sv in span(s_inf - h, s_inf) {
                    let q = at(l, p, sv);
                    let signed = zone.signed_depth(&[q.x, q.y, q.z]);
                    if signed > -cfg.zone_margin_mm {
                        continue;
                    }
                    let room = field.centre_distance_at(&pt(q));
                    if room >= cfg.target_room_mm {
                        // Depth to 0.01 mm, so that points equally deep up to rounding (e.g.
                        // along the prism's axis) are ordered by their distance to the centroid.
                        let depth = (-signed * 100.0).round();
                        cands.push((depth, (q - centre).norm(), q, room));
                    }
                }
            }
        }
        // Deepest first (the most room for a tip error in every direction), then nearest to
        // the centroid; the grid order breaks exact ties (the sort is stable).
        cands.sort_by(|x, y| y.0.total_cmp(&x.0).then(x.1.total_cmp(&y.1)));
        // Candidates at least 1.5 mm apart, deepest first.
        let mut picked: Vec<(Vector3<f64>, f64)> = Vec::new();
        for c in &cands {
            if picked.len() < cfg.max_candidates && picked.iter().all(|(q, _)| (q - c.2).norm() >= 1.5) {
                picked.push((c.2, c.3));
            }
        }
        if !picked.is_empty() {
            found = Some((l_lat, h, zone, centre_p, picked, widen));
            break;
        }
    }
    let Some((l_lat, h, zone, centre_p, picked, widened_mm)) = found else {
        return Err(anat(format!(
            "no point of the zone is {} mm inside it and {} mm from bone",
            cfg.zone_margin_mm, cfg.target_room_mm
        )));
    };
    let (target, room) = picked[0];
    let a = |v: Vector3<f64>| [v.x, v.y, v.z];
    Ok(Site {
        level,
        side,
        target: a(target),
        zone,
        room_mm: room,
        candidates: picked.iter().map(|(q, r)| (a(*q), *r)).collect(),
        widened_mm,
        landmarks: Landmarks {
            axes: [a(s), a(lat), a(post)],
            centroid: a(cu),
            pedicle_p_mm: p_ped,
            pedicle_l_mm: [l_med, ped_lat],
            body_lateral_l_mm: body_lat,
            zone_lateral_l_mm: l_lat,
            pedicle_inferior_s_mm: s_inf,
            disc_s_mm: [u_low, l_high],
            body_posterior_p_mm: body_post,
            nerve: [a(at(l_med, centre_p, s_inf)), a(at(l_lat, centre_p, s_inf - h))],
        },
    })
}

/// A trajectory found by [`plan_trajectory`].
#[derive(Clone, Debug, PartialEq)]
pub struct Trajectory {
    /// The target candidate it serves (LPS mm).
    pub target: [f64; 3],
    /// That candidate's distance to bone (mm, voxel centres).
    pub room_mm: f64,
    /// Skin entry (LPS mm).
    pub entry: [f64; 3],
    /// Angle from the sagittal plane (deg).
    pub theta_deg: f64,
    /// Cranio-caudal tilt (deg).
    pub tilt_deg: f64,
    /// Path clearance (mm, as `plan check`).
    pub clearance_mm: f64,
}

/// Step 6 of the module docs: for each target candidate in turn, every angle and tilt in order;
/// the first trajectory that keeps the clearance.
///
/// # Errors
/// [`ProposeError::NoTrajectory`] with the best clearance seen.
pub fn plan_trajectory(
    labels: &LabelVolume,
    ct: &Volume,
    site: &Site,
    cfg: &ProposeConfig,
) -> Result<Trajectory, ProposeError> {
    let [sup, lat, post] = site.landmarks.axes.map(Vector3::from);
    let bone = bone_label_ids(labels);
    let mut best: Option<(f64, f64, f64)> = None;
    for &(tgt, room_mm) in &site.candidates {
        let target = Vector3::from(tgt);
        // Positive tilt puts the entry cranial of the target, on either side.
        let normal = {
            let n = lat.cross(&post).normalize();
            if n.dot(&sup) < 0.0 { -n } else { n }
        };
        for &theta in &cfg.thetas_deg {
            for &tilt in &cfg.tilts_deg {
                let (th, ti) = (theta.to_radians(), tilt.to_radians());
                let out = (post * th.cos() + lat * th.sin()) * ti.cos() + normal * ti.sin();
                let far = Line {
                    entry: pt(target + out * 250.0),
                    target: pt(target),
                };
                let Some(depth) = skin_depth(ct, &far, cfg.air_hu) else {
                    continue;
                };
                // The air beyond the skin must be in the scan (not the scan's edge taken for air).
                if !inside_scan(ct, &(target + out * (depth + cfg.skin_margin_mm))) {
                    continue;
                }
                let line = Line {
                    entry: pt(target + out * depth),
                    target: pt(target),
                };
                let f = BoneField::build(labels, &bone, None, &[line.entry, line.target], 25.0);
                let c = f.clearance(&line, cfg.tip_allowance_mm, 0.25);
                if c.min_mm >= cfg.min_clearance_mm {
                    return Ok(Trajectory {
                        target: tgt,
                        room_mm,
                        entry: line.entry.to_array(),
                        theta_deg: theta,
                        tilt_deg: tilt,
                        clearance_mm: c.min_mm,
                    });
                }
                if best.is_none_or(|b| c.min_mm > b.0) {
                    best = Some((c.min_mm, theta, tilt));
                }
            }
        }
    }
    Err(ProposeError::NoTrajectory {
        level: site.level.clone(),
        side: site.side.name(),
        best: best.unwrap_or((0.0, 0.0, 0.0)),
        thetas: cfg.thetas_deg.clone(),
        tilts: cfg.tilts_deg.clone(),
        clearance: cfg.min_clearance_mm,
    })
}

/// True when `p` (LPS mm) lies inside the CT's grid.
fn inside_scan(ct: &Volume, p: &Vector3<f64>) -> bool {
    let v = ct.frame_from_voxel.inverse() * pt(*p);
    (0..3).all(|a| {
        let c = v.coords[a] / ct.spacing[a];
        c >= 0.0 && c <= (ct.dims[a] - 1) as f64
    })
}

/// The inferior surface of a set of heights (mm): the lowest 1 mm bin that, with the bin above
/// it, holds at least a quarter of the median occupied bin's count (so that a few stray voxels
/// below do not count).
fn lowest_run(s: &[f64]) -> Option<f64> {
    let lo = s.iter().copied().fold(f64::INFINITY, f64::min);
    if !lo.is_finite() {
        return None;
    }
    let hi = s.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let nb = (hi - lo).floor() as usize + 1;
    let mut count = vec![0usize; nb + 1];
    for v in s {
        count[((v - lo + 0.5).floor() as usize).min(nb)] += 1;
    }
    let mut occ: Vec<usize> = count.iter().copied().filter(|c| *c > 0).collect();
    occ.sort_unstable();
    let thr = occ[occ.len() / 2] as f64 * 0.25;
    (0..nb)
        .find(|&b| count[b] as f64 >= thr && count[b + 1] as f64 >= thr)
        .map(|b| lo + b as f64 - 0.5)
}

/// `vertebrae_L1` → `L1`.
#[must_use]
pub fn short(name: &str) -> &str {
    name.strip_prefix("vertebrae_").unwrap_or(name)
}

/// One requested level, e.g. `("vertebrae_L1", "vertebrae_L2")`.
pub type Level = (String, String);

/// What [`propose_plan`] is asked for.
#[derive(Clone, Debug, PartialEq)]
pub struct PlanRequest {
    /// The CT the plan is made on.
    pub ct: crate::plan::CtIdentity,
    /// The registration objects, in pose order.
    pub vertebrae: Vec<String>,
    /// The levels, in injection order.
    pub levels: Vec<Level>,
    /// The sides, for every level, in this order.
    pub sides: Vec<Side>,
    /// The robot.
    pub model: foramen_controller::kinematics::RobotModel,
}

/// Proposes a whole plan: every level on every side, in that order (levels outer). The carrying
/// vertebra of a target is the level's upper vertebra; the needle is the shortest standard
/// spinal needle (89, 127, 178 mm) at least 15 mm longer than the path; the robot set-up is
/// [`crate::plan::RobotSetup::prone`] about the targets' centroid.
///
/// # Errors
/// The first target's [`ProposeError`].
pub fn propose_plan(
    labels: &LabelVolume,
    ct: &Volume,
    request: PlanRequest,
    cfg: &ProposeConfig,
) -> Result<(crate::PlanFile, Vec<Proposal>), ProposeError> {
    use crate::plan::{Needle, RobotSetup};
    let PlanRequest {
        ct: ct_identity,
        vertebrae,
        levels,
        sides,
        model,
    } = request;
    let mut targets = Vec::new();
    let mut proposals = Vec::new();
    for (upper, lower) in &levels {
        for &side in &sides {
            let p = propose_target(labels, ct, upper, lower, side, cfg)?;
            let level = format!("{}/{}", short(upper), short(lower));
            let depth = (0..3).map(|a| (p.entry[a] - p.target[a]).powi(2)).sum::<f64>().sqrt();
            let length_mm = [89.0, 127.0, 178.0]
                .into_iter()
                .find(|l| *l >= depth + 15.0)
                .unwrap_or(178.0);
            targets.push(crate::Target {
                label: format!("{level} {}", side.name()),
                level,
                side,
                vertebra: upper.clone(),
                entry: p.entry,
                target: p.target,
                zone: p.zone.clone(),
                needle: Needle {
                    kind: "spinal, Quincke tip".into(),
                    gauge: 22,
                    length_mm,
                },
            });
            proposals.push(p);
        }
    }
    let n = targets.len().max(1) as f64;
    let centroid = [0, 1, 2].map(|a| targets.iter().map(|t| t.target[a]).sum::<f64>() / n);
    let plan = crate::PlanFile {
        version: crate::PLAN_VERSION,
        ct: ct_identity,
        vertebrae,
        robot: RobotSetup::prone(model, centroid),
        targets,
        provenance: "foramen plan propose (foramen_planning::propose: pedicle neck, disc gap, safe/Kambin's \
                     triangle prism, oblique trajectory; a geometric heuristic, not a clinician's plan); \
                     robot: RobotSetup::prone"
            .into(),
    };
    Ok((plan, proposals))
}
