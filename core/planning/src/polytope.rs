//! Small convex polytopes: half-spaces ↔ vertices, by exhaustive enumeration.
//!
//! Safety zones have a handful of faces (at most [`foramen_geometry::zone::MAX_ZONE_FACES`]) and
//! a handful of vertices, so the brute-force algorithms here (every triple of planes for the
//! vertices, every triple of points for the hull faces) are exact, deterministic and fast enough.

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// Distance (mm) within which a point counts as on a plane, and two vertices as the same.
pub const GEOMETRY_TOLERANCE_MM: f64 = 1e-6;

/// One face: the closed half-space `{ p : normal · p <= offset }`, unit outward `normal`, LPS mm.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Face {
    /// Outward unit normal.
    pub normal: [f64; 3],
    /// Plane offset `normal · p` (mm).
    pub offset: f64,
}

impl Face {
    /// Signed distance of `p` from the plane (negative inside, mm).
    #[must_use]
    pub fn signed_distance(&self, p: &[f64; 3]) -> f64 {
        Vector3::from(self.normal).dot(&Vector3::from(*p)) - self.offset
    }
}

/// Why a set of faces or points is not a usable bounded convex region.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PolytopeError {
    /// Fewer than four faces cannot bound a volume.
    #[error("{0} faces; at least 4 are needed to bound a volume")]
    TooFewFaces(usize),
    /// A face normal is not finite or not of unit length.
    #[error("face {0}: normal is not a finite unit vector (norm {1})")]
    BadNormal(usize, f64),
    /// A value is not finite.
    #[error("a coordinate or offset is not finite")]
    NotFinite,
    /// The half-spaces leave a region that extends to infinity along `direction`.
    #[error("the region is unbounded (it extends along [{:.3}, {:.3}, {:.3}])", .0[0], .0[1], .0[2])]
    Unbounded([f64; 3]),
    /// The half-spaces have no common point, or only a flat one (no volume).
    #[error("the region is empty or flat (its vertices do not span a volume)")]
    Empty,
    /// The points lie on one plane or line: they bound no volume.
    #[error("the {0} points are coplanar or collinear: their hull has no volume")]
    Degenerate(usize),
    /// Fewer than four points cannot span a volume.
    #[error("{0} points; at least 4 are needed to span a volume")]
    TooFewPoints(usize),
}

/// The half-space description of the convex hull of `points`, faces in a deterministic order
/// (by the first point triple that spans them), coplanar facets merged.
///
/// # Errors
/// [`PolytopeError::TooFewPoints`], [`PolytopeError::NotFinite`], [`PolytopeError::Degenerate`].
pub fn hull_faces(points: &[[f64; 3]]) -> Result<Vec<Face>, PolytopeError> {
    if points.len() < 4 {
        return Err(PolytopeError::TooFewPoints(points.len()));
    }
    if !points.iter().flatten().all(|v| v.is_finite()) {
        return Err(PolytopeError::NotFinite);
    }
    let p: Vec<Vector3<f64>> = points.iter().map(|a| Vector3::from(*a)).collect();
    let scale = p.iter().map(|v| (v - p[0]).norm()).fold(1.0_f64, f64::max);
    let tol = 1e-9 * scale.max(1.0) + GEOMETRY_TOLERANCE_MM;
    let mut faces: Vec<Face> = Vec::new();
    let n = p.len();
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let c = (p[j] - p[i]).cross(&(p[k] - p[i]));
                let norm = c.norm();
                if norm <= 1e-9 * scale * scale {
                    continue;
                }
                let u = c / norm;
                let off = u.dot(&p[i]);
                let d: Vec<f64> = p.iter().map(|q| u.dot(q) - off).collect();
                let normal = if d.iter().all(|x| *x <= tol) {
                    Some(u)
                } else if d.iter().all(|x| *x >= -tol) {
                    Some(-u)
                } else {
                    None
                };
                if let Some(nv) = normal {
                    let face = Face {
                        normal: [nv.x, nv.y, nv.z],
                        offset: nv.dot(&p[i]),
                    };
                    let dup = faces
                        .iter()
                        .any(|f| (Vector3::from(f.normal) - nv).norm() < 1e-7 && (f.offset - face.offset).abs() < tol);
                    if !dup {
                        faces.push(face);
                    }
                }
            }
        }
    }
    // A flat point set yields only the two faces of its plane (or none).
    if faces.len() < 4 {
        return Err(PolytopeError::Degenerate(n));
    }
    Ok(faces)
}

/// Checks the faces (count, unit normals, finiteness, boundedness) and returns the region's
/// vertices in a deterministic order.
///
/// # Errors
/// Any [`PolytopeError`] but the point-set ones.
pub fn vertices(faces: &[Face]) -> Result<Vec<[f64; 3]>, PolytopeError> {
    if faces.len() < 4 {
        return Err(PolytopeError::TooFewFaces(faces.len()));
    }
    for (i, f) in faces.iter().enumerate() {
        if !f.offset.is_finite() || !f.normal.iter().all(|v| v.is_finite()) {
            return Err(PolytopeError::NotFinite);
        }
        let norm = Vector3::from(f.normal).norm();
        if (norm - 1.0).abs() > 1e-9 {
            return Err(PolytopeError::BadNormal(i, norm));
        }
    }
    if let Some(d) = recession_direction(faces) {
        return Err(PolytopeError::Unbounded(d));
    }
    let scale = faces.iter().map(|f| f.offset.abs()).fold(1.0_f64, f64::max);
    let tol = 1e-9 * scale + GEOMETRY_TOLERANCE_MM;
    let mut out: Vec<[f64; 3]> = Vec::new();
    let m = faces.len();
    for i in 0..m {
        for j in i + 1..m {
            for k in j + 1..m {
                let a = Matrix3::from_rows(&[
                    Vector3::from(faces[i].normal).transpose(),
                    Vector3::from(faces[j].normal).transpose(),
                    Vector3::from(faces[k].normal).transpose(),
                ]);
                if a.determinant().abs() < 1e-9 {
                    continue;
                }
                let Some(inv) = a.try_inverse() else { continue };
                let x = inv * Vector3::new(faces[i].offset, faces[j].offset, faces[k].offset);
                let v = [x.x, x.y, x.z];
                if faces.iter().all(|f| f.signed_distance(&v) <= tol) && !out.iter().any(|w| dist(w, &v) < 10.0 * tol) {
                    out.push(v);
                }
            }
        }
    }
    if out.len() < 4 || hull_faces(&out).is_err() {
        return Err(PolytopeError::Empty);
    }
    Ok(out)
}

/// A direction `d ≠ 0` with `n_i · d <= 0` for every face (the region, if non-empty, is then
/// unbounded along `d`), or `None` when the faces bound every non-empty region they cut out.
///
/// The recession cone `{d : N d <= 0}` is `{0}` exactly when it has no extreme ray and contains
/// no line. With normals spanning 3D it is pointed, and its extreme rays lie on the intersection
/// of two face planes through the origin: `±(n_i × n_j)`. With normals spanning less than 3D
/// the cone contains a line (perpendicular to their span).
fn recession_direction(faces: &[Face]) -> Option<[f64; 3]> {
    let n: Vec<Vector3<f64>> = faces.iter().map(|f| Vector3::from(f.normal)).collect();
    let mut any_pair = false;
    let mut spans_3d = false;
    for i in 0..n.len() {
        for j in i + 1..n.len() {
            let c = n[i].cross(&n[j]);
            if c.norm() < 1e-9 {
                continue;
            }
            any_pair = true;
            let c = c.normalize();
            if n.iter().any(|m| m.dot(&c).abs() > 1e-9) {
                spans_3d = true;
            }
            for d in [c, -c] {
                if n.iter().all(|m| m.dot(&d) <= 1e-12) {
                    return Some([d.x, d.y, d.z]);
                }
            }
        }
    }
    if !any_pair || !spans_3d {
        // All normals parallel, or all in one plane: a line of directions is free.
        let d = if any_pair {
            let (a, b) = (0..n.len())
                .flat_map(|i| (i + 1..n.len()).map(move |j| (i, j)))
                .find(|&(i, j)| n[i].cross(&n[j]).norm() >= 1e-9)
                .unwrap_or((0, 0));
            n[a].cross(&n[b]).normalize()
        } else {
            n[0].cross(&Vector3::x()).try_normalize(1e-9).unwrap_or_else(Vector3::y)
        };
        return Some([d.x, d.y, d.z]);
    }
    None
}

fn dist(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    (Vector3::from(*a) - Vector3::from(*b)).norm()
}

/// Largest face signed distance of `p`: negative inside (the margin to the nearest face plane),
/// positive outside (mm).
#[must_use]
pub fn signed_depth(faces: &[Face], p: &[f64; 3]) -> f64 {
    faces
        .iter()
        .map(|f| f.signed_distance(p))
        .fold(f64::NEG_INFINITY, f64::max)
}

/// True when the two vertex sets are the same set within `tol_mm` (each point of one has a
/// point of the other that close).
#[must_use]
pub fn same_vertex_set(a: &[[f64; 3]], b: &[[f64; 3]], tol_mm: f64) -> bool {
    a.iter().all(|p| b.iter().any(|q| dist(p, q) <= tol_mm)) && b.iter().all(|q| a.iter().any(|p| dist(p, q) <= tol_mm))
}

#[cfg(test)]
mod tests {
    use super::{Face, PolytopeError, hull_faces, same_vertex_set, signed_depth, vertices};

    fn cube(h: f64) -> Vec<[f64; 3]> {
        let mut v = Vec::new();
        for x in [-h, h] {
            for y in [-h, h] {
                for z in [-h, h] {
                    v.push([x, y, z]);
                }
            }
        }
        v
    }

    #[test]
    fn cube_hull_has_six_faces_and_round_trips() {
        let pts = cube(2.0);
        let faces = hull_faces(&pts).unwrap();
        assert_eq!(faces.len(), 6);
        let back = vertices(&faces).unwrap();
        assert_eq!(back.len(), 8);
        assert!(same_vertex_set(&pts, &back, 1e-9));
        // Depth at the centre is −2 (2 mm to every face); on a face 0; outside positive.
        assert!((signed_depth(&faces, &[0.0, 0.0, 0.0]) + 2.0).abs() < 1e-12);
        assert!((signed_depth(&faces, &[0.5, 2.0, 0.0])).abs() < 1e-12);
        assert!((signed_depth(&faces, &[0.0, 0.0, 3.5]) - 1.5).abs() < 1e-12);
    }

    #[test]
    fn tetrahedron_round_trips_and_depth_is_exact() {
        let pts = [[0.0, 0.0, 0.0], [6.0, 0.0, 0.0], [0.0, 6.0, 0.0], [0.0, 0.0, 6.0]];
        let faces = hull_faces(&pts).unwrap();
        assert_eq!(faces.len(), 4);
        assert!(same_vertex_set(&pts, &vertices(&faces).unwrap(), 1e-9));
        // The incentre of this tetrahedron is at r·(1,1,1) with r = 6 / (3 + √3).
        let r = 6.0 / (3.0 + 3f64.sqrt());
        assert!((signed_depth(&faces, &[r, r, r]) + r).abs() < 1e-9);
        // Interior points next to the slanted face and beyond it.
        assert!(signed_depth(&faces, &[1.9, 1.9, 1.9]) < 0.0);
        assert!(signed_depth(&faces, &[2.1, 2.1, 2.1]) > 0.0);
    }

    #[test]
    fn interior_points_do_not_add_faces() {
        let mut pts = cube(1.0);
        pts.push([0.1, 0.2, -0.3]);
        pts.push([1.0, 0.0, 0.0]); // on a face
        assert_eq!(hull_faces(&pts).unwrap().len(), 6);
    }

    #[test]
    fn flat_and_small_point_sets_are_refused() {
        let flat = [[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1.0, 1.0, 0.0]];
        assert_eq!(hull_faces(&flat), Err(PolytopeError::Degenerate(4)));
        assert_eq!(hull_faces(&flat[..3]), Err(PolytopeError::TooFewPoints(3)));
    }

    #[test]
    fn unbounded_and_empty_face_sets_are_refused() {
        let f = |n: [f64; 3], o: f64| Face { normal: n, offset: o };
        // Four faces with no bound in +z.
        let open = [
            f([1.0, 0.0, 0.0], 1.0),
            f([-1.0, 0.0, 0.0], 1.0),
            f([0.0, 1.0, 0.0], 1.0),
            f([0.0, -1.0, 0.0], 1.0),
        ];
        assert!(matches!(vertices(&open), Err(PolytopeError::Unbounded(_))));
        let mut five = open.to_vec();
        five.push(f([0.0, 0.0, -1.0], 1.0));
        assert!(matches!(vertices(&five), Err(PolytopeError::Unbounded(d)) if d[2] > 0.99));
        // A closed box whose x range is empty (x <= -1 and x >= 1).
        let mut empty = five.clone();
        empty.push(f([0.0, 0.0, 1.0], 1.0));
        empty[0].offset = -1.0;
        empty[1].offset = -1.0;
        assert_eq!(vertices(&empty), Err(PolytopeError::Empty));
        // Non-unit normal.
        let mut bad = five.clone();
        bad.push(f([0.0, 0.0, 2.0], 1.0));
        assert!(matches!(vertices(&bad), Err(PolytopeError::BadNormal(5, _))));
    }
}
