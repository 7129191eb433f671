//! Straight needle lines and distances to them.

use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::point::{Direction, Point, Vector};

/// A planned needle line in frame `F`: from `entry` (skin entry) to `target`, with depth
/// measured from the entry along the unit direction `entry → target`.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "")]
pub struct Line<F: Frame> {
    /// The skin entry point.
    pub entry: Point<F>,
    /// The target point (where the tip must stop).
    pub target: Point<F>,
}

impl<F: Frame> Line<F> {
    /// A line from entry to target; `None` if the two points are closer than `min_len` mm or not
    /// finite.
    #[must_use]
    pub fn new(entry: Point<F>, target: Point<F>, min_len: f64) -> Option<Self> {
        if !entry.is_finite() || !target.is_finite() || entry.distance(&target) < min_len {
            return None;
        }
        Some(Self { entry, target })
    }

    /// Unit direction from entry to target (the insertion direction).
    ///
    /// # Panics
    /// Never for a line built by [`Line::new`]; a hand-built degenerate line yields +z.
    #[must_use]
    pub fn direction(&self) -> Direction<F> {
        (self.target - self.entry)
            .try_direction(1e-12)
            .unwrap_or_else(|| Direction::from_unit(nalgebra::Vector3::z_axis()))
    }

    /// Distance from entry to target (mm).
    #[must_use]
    pub fn length(&self) -> f64 {
        self.entry.distance(&self.target)
    }

    /// The point at signed depth `d` (mm) from the entry along the direction.
    #[must_use]
    pub fn point_at(&self, depth: f64) -> Point<F> {
        self.entry + self.direction() * depth
    }

    /// Signed depth of `p`'s projection onto the line, measured from the entry (mm).
    #[must_use]
    pub fn depth_of(&self, p: &Point<F>) -> f64 {
        (*p - self.entry).dot(&self.direction().as_vector())
    }

    /// The component of `p - foot` perpendicular to the line.
    #[must_use]
    pub fn lateral_offset(&self, p: &Point<F>) -> Vector<F> {
        let rel = *p - self.entry;
        let d = self.direction().as_vector();
        rel - d * rel.dot(&d)
    }

    /// Perpendicular distance from `p` to the (infinite) line (mm).
    #[must_use]
    pub fn lateral_distance(&self, p: &Point<F>) -> f64 {
        self.lateral_offset(p).norm()
    }
}
