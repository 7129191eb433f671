//! Convex safety zones as intersections of half-spaces.

use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::point::{Direction, Point};
use crate::pose::Pose;

/// Most faces a [`ConvexZone`] may have.
pub const MAX_ZONE_FACES: usize = 16;

/// The closed half-space `{ p : n · p <= offset }` with unit outward normal `n`.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "")]
pub struct HalfSpace<F: Frame> {
    /// Outward unit normal `[x, y, z]` in `F`.
    pub normal: [f64; 3],
    /// Offset `n · p` of the bounding plane (mm).
    pub offset: f64,
    #[serde(skip)]
    _frame: core::marker::PhantomData<F>,
}

impl<F: Frame> HalfSpace<F> {
    /// The half-space bounded by the plane through `on_plane` with outward normal `outward`.
    #[must_use]
    pub fn through(on_plane: Point<F>, outward: Direction<F>) -> Self {
        let n = outward.u.into_inner();
        Self {
            normal: [n.x, n.y, n.z],
            offset: n.dot(&on_plane.coords.coords),
            _frame: core::marker::PhantomData,
        }
    }

    /// Signed distance from the bounding plane: negative inside, positive outside (mm).
    #[must_use]
    pub fn signed_distance(&self, p: &Point<F>) -> f64 {
        let n = nalgebra::Vector3::from(self.normal);
        n.dot(&p.coords.coords) - self.offset
    }
}

/// Why a zone description is unusable.
#[derive(Copy, Clone, Debug, PartialEq, thiserror::Error)]
pub enum ZoneError {
    /// More faces than [`MAX_ZONE_FACES`].
    #[error("zone has more than {MAX_ZONE_FACES} faces")]
    TooManyFaces,
    /// Fewer than 4 faces cannot bound a 3D region.
    #[error("zone has {0} faces; at least 4 are needed to bound a volume")]
    TooFewFaces(usize),
    /// A face normal is not unit length or not finite.
    #[error("zone face {0} has a non-unit or non-finite normal")]
    BadNormal(usize),
}

/// A bounded convex region (a polytope) given as the intersection of half-spaces, in frame
/// `F`. Used for the per-target safety zone (the combined safe and Kambin's triangles).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "")]
pub struct ConvexZone<F: Frame> {
    faces: heapless::Vec<HalfSpace<F>, MAX_ZONE_FACES>,
}

impl<F: Frame> ConvexZone<F> {
    /// A zone from its faces; checks count and normals.
    pub fn new(faces: &[HalfSpace<F>]) -> Result<Self, ZoneError> {
        if faces.len() < 4 {
            return Err(ZoneError::TooFewFaces(faces.len()));
        }
        let mut v = heapless::Vec::new();
        for (i, f) in faces.iter().enumerate() {
            let n = nalgebra::Vector3::from(f.normal);
            if !n.iter().all(|c| c.is_finite()) || !f.offset.is_finite() || (n.norm() - 1.0).abs() > 1e-9 {
                return Err(ZoneError::BadNormal(i));
            }
            v.push(*f).map_err(|_| ZoneError::TooManyFaces)?;
        }
        Ok(Self { faces: v })
    }

    /// Re-checks a zone that came from outside (e.g. deserialised).
    pub fn validate(&self) -> Result<(), ZoneError> {
        Self::new(&self.faces).map(|_| ())
    }

    /// The faces.
    #[must_use]
    pub fn faces(&self) -> &[HalfSpace<F>] {
        &self.faces
    }

    /// Signed depth of `p` w.r.t. the zone: the largest face signed distance. Negative means
    /// inside with that much margin to the nearest face plane; positive means outside.
    #[must_use]
    pub fn signed_depth(&self, p: &Point<F>) -> f64 {
        self.faces
            .iter()
            .map(|f| f.signed_distance(p))
            .fold(f64::NEG_INFINITY, f64::max)
    }

    /// True when `p` lies inside the zone with at least `margin` mm to every face.
    #[must_use]
    pub fn contains_with_margin(&self, p: &Point<F>, margin: f64) -> bool {
        self.signed_depth(p) <= -margin
    }

    /// The same region expressed in frame `G`, through the pose `T^G_F`.
    #[must_use]
    pub fn transformed<G: Frame>(&self, g_from_f: &Pose<G, F>) -> ConvexZone<G> {
        let r = g_from_f.rotation();
        let t = g_from_f.translation();
        let mut faces = heapless::Vec::new();
        for f in &self.faces {
            let n = r * nalgebra::Vector3::from(f.normal);
            let face = HalfSpace {
                normal: [n.x, n.y, n.z],
                offset: f.offset + n.dot(&t),
                _frame: core::marker::PhantomData,
            };
            let _ = faces.push(face);
        }
        ConvexZone { faces }
    }

    /// An axis-aligned box `[min, max]` as a zone (tests and defaults).
    #[must_use]
    pub fn axis_box(min: Point<F>, max: Point<F>) -> Self {
        let mut faces = heapless::Vec::new();
        for axis in 0..3 {
            let mut n = [0.0; 3];
            n[axis] = 1.0;
            let hi = HalfSpace {
                normal: n,
                offset: max.coords[axis],
                _frame: core::marker::PhantomData,
            };
            n[axis] = -1.0;
            let lo = HalfSpace {
                normal: n,
                offset: -min.coords[axis],
                _frame: core::marker::PhantomData,
            };
            let _ = faces.push(hi);
            let _ = faces.push(lo);
        }
        Self { faces }
    }
}
