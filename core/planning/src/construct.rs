//! A simple, deterministic construction of transforaminal targets from a segmentation: a
//! stand-in for the clinician (and for the later `plan propose`), used for the example CT's plan.
//!
//! For the level `U/L` (upper and lower vertebra labels) on one side:
//! 1. **Local frame**: superior `ŝ` = direction from the centroid of `L`'s voxels to `U`'s;
//!    lateral `l̂` = the LPS left axis made perpendicular to `ŝ`, negated for the right side;
//!    posterior `p̂` = `ŝ × left`.
//! 2. **Target**: candidates on a 1 mm grid around the midpoint `m` of the two centroids,
//!    lateral 12–35 mm, posterior −10–25 mm, superior −12–12 mm. A candidate is in the foramen when
//!    it is at least 2.5 mm from bone and bone lies within 14 mm both above and below it along `ŝ`
//!    (the pedicles) and within 20 mm medially along `−l̂`. The target is the candidate at the
//!    most medial lateral offset that has one, and there the one with the most room up to 4 mm
//!    (ties broken by grid order): the foramen is the first free space lateral of the canal
//!    between the pedicles, and the tip sits a few millimetres from the pedicle. When no
//!    trajectory (step 3) serves a candidate, the next is tried (at most 200).
//! 3. **Trajectory**: the needle comes from posterior-lateral, `θ` from the sagittal plane
//!    (`out = cos θ p̂ + sin θ l̂`), `θ` tried in 30°, 25°, 35°, 20°, 40°, 45°, 15°, 50° order and
//!    tilted 0°, +10°, −10°, +20°, −20° about the normal of `l̂` and `p̂`; the first whose path
//!    (to 10 mm before the target) keeps 2 mm plus a 0.5 mm reserve from bone is taken. The entry is the skin along that line
//!    (the outermost air→tissue transition on the CT).
//! 4. **Zone**: a triangular prism around the target: the triangle lies in the `(ŝ, p̂)` plane,
//!    its top edge horizontal under the pedicle and its apex pointing inferior, inradius
//!    `clamp(room − 0.5, 1.5, 4)` mm about the target; half-thickness 3 mm along `l̂`. This is a
//!    geometric stand-in for the clinician-drawn combined safe/Kambin's triangle.

use foramen_geometry::nalgebra::{Point3, Vector3};
use foramen_geometry::{Ct, Line, Point};
use foramen_imaging::labels::LabelVolume;
use foramen_imaging::volume::Volume;

use crate::check::{BoneField, bone_label_ids, skin_depth};
use crate::plan::{Side, Zone};

/// A constructed target.
#[derive(Clone, Debug, PartialEq)]
pub struct Constructed {
    /// Skin entry (LPS mm).
    pub entry: [f64; 3],
    /// Target (LPS mm).
    pub target: [f64; 3],
    /// The zone.
    pub zone: Zone,
    /// Angle from the sagittal plane (deg).
    pub theta_deg: f64,
    /// Cranio-caudal tilt (deg).
    pub tilt_deg: f64,
    /// Distance of the target to bone (mm).
    pub room_mm: f64,
}

fn centroid(labels: &LabelVolume, id: u16) -> Option<Vector3<f64>> {
    let [nx, ny, nz] = labels.dims;
    let mut sum = Vector3::zeros();
    let mut n = 0usize;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                if labels.data[(k * ny + j) * nx + i] == id {
                    sum += Vector3::new(i as f64, j as f64, k as f64);
                    n += 1;
                }
            }
        }
    }
    if n == 0 {
        return None;
    }
    let v = sum / n as f64;
    let p = labels.ct_from_voxel
        * Point::<foramen_geometry::Voxel>::new(
            v.x * labels.spacing[0],
            v.y * labels.spacing[1],
            v.z * labels.spacing[2],
        );
    Some(p.coords.coords)
}

fn pt(v: Vector3<f64>) -> Point<Ct> {
    Point::from(Point3::from(v))
}

/// Constructs the target of level `upper/lower` on `side` (see the module docs).
///
/// # Errors
/// A message naming the level when a label is missing or no candidate qualifies.
pub fn construct_target(
    labels: &LabelVolume,
    ct: &Volume,
    upper: &str,
    lower: &str,
    side: Side,
) -> Result<Constructed, String> {
    let id = |n: &str| labels.table.id(n).ok_or(format!("no label {n:?} in the table"));
    let (iu, il) = (id(upper)?, id(lower)?);
    let cu = centroid(labels, iu).ok_or(format!("{upper} has no voxels"))?;
    let cl = centroid(labels, il).ok_or(format!("{lower} has no voxels"))?;
    let s = (cu - cl).normalize();
    let left = (Vector3::x() - s * s.x).normalize();
    let post = s.cross(&left);
    let lat = if side == Side::Left { left } else { -left };
    let m = 0.5 * (cu + cl);
    let bone = bone_label_ids(labels);
    let corners: Vec<Point<Ct>> = [-1.0, 1.0]
        .iter()
        .flat_map(|&a| [-1.0, 1.0].map(move |b| (a, b)))
        .flat_map(|(a, b)| [-1.0, 1.0].map(move |c| (a, b, c)))
        .map(|(a, b, c)| pt(m + left * 40.0 * a + post * 40.0 * b + s * 30.0 * c))
        .collect();
    let field = BoneField::build(labels, &bone, None, &corners, 60.0);
    let is_bone = |p: Vector3<f64>| field.centre_distance_at(&pt(p)) < 0.6;
    let hits = |p: Vector3<f64>, d: Vector3<f64>, max: f64| {
        (1..=(max * 2.0) as usize).any(|k| is_bone(p + d * (k as f64 * 0.5)))
    };
    // Candidates in order of preference: the most medial lateral offset first; there, the most
    // room (up to 4 mm: a tip in the foramen sits a few millimetres from the pedicle).
    let mut cands: Vec<(i32, f64, usize, f64, Vector3<f64>)> = Vec::new();
    for la in 12..=35 {
        for sup in -12..=12 {
            for po in -10..=25 {
                let p = m + lat * f64::from(la) + post * f64::from(po) + s * f64::from(sup);
                let room = field.centre_distance_at(&pt(p));
                if room >= 2.5 && hits(p, s, 14.0) && hits(p, -s, 14.0) && hits(p, -lat, 20.0) {
                    let n = cands.len();
                    cands.push((la, -room.min(4.0), n, room, p));
                }
            }
        }
    }
    cands.sort_by(|x, y| x.0.cmp(&y.0).then(x.1.total_cmp(&y.1)).then(x.2.cmp(&y.2)));
    if cands.is_empty() {
        return Err(format!("{upper}/{lower} {}: no foramen candidate found", side.name()));
    }
    // The first 200 candidates are tried in that order.
    for &(_, _, _, room, target) in cands.iter().take(200) {
        let normal = lat.cross(&post).normalize();
        for theta in [30.0_f64, 25.0, 35.0, 20.0, 40.0, 45.0, 15.0, 50.0] {
            for tilt in [0.0_f64, 10.0, -10.0, 20.0, -20.0] {
                let (th, ti) = (theta.to_radians(), tilt.to_radians());
                let out = (post * th.cos() + lat * th.sin()) * ti.cos() + normal * ti.sin();
                let far = Line {
                    entry: pt(target + out * 200.0),
                    target: pt(target),
                };
                let Some(depth) = skin_depth(ct, &far, -400.0) else {
                    continue;
                };
                let line = Line {
                    entry: pt(target + out * depth),
                    target: pt(target),
                };
                let f = BoneField::build(labels, &bone, None, &[line.entry, line.target], 25.0);
                let c = f.clearance(&line, 10.0, 0.25);
                if c.min_mm >= 2.5 {
                    let r = (room - 0.5).clamp(1.5, 4.0);
                    // Equilateral triangle with inradius r: vertices at 2r from the centre; top edge
                    // (the pedicle side) horizontal, apex inferior.
                    let up = s;
                    let fwd = post;
                    let tri = [
                        target + up * r + fwd * (r * 3f64.sqrt()),
                        target + up * r - fwd * (r * 3f64.sqrt()),
                        target - up * (2.0 * r),
                    ];
                    let mut pts = Vec::new();
                    for v in tri {
                        for h in [-3.0, 3.0] {
                            let q = v + lat * h;
                            pts.push([q.x, q.y, q.z]);
                        }
                    }
                    let zone = Zone::from_points(&pts).map_err(|e| format!("{upper}/{lower}: zone: {e}"))?;
                    let e = line.entry.to_array();
                    return Ok(Constructed {
                        entry: e,
                        target: [target.x, target.y, target.z],
                        zone,
                        theta_deg: theta,
                        tilt_deg: tilt,
                        room_mm: room,
                    });
                }
            }
        }
    }
    Err(format!(
        "{upper}/{lower} {}: no trajectory keeps 2.5 mm from bone",
        side.name()
    ))
}
