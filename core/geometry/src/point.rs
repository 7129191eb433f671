//! Points, free vectors and unit directions tagged with the frame they are expressed in.

use core::marker::PhantomData;
use core::ops::{Add, Mul, Neg, Sub};

use nalgebra::{Point3, Unit, Vector3};
use serde::{Deserialize, Deserializer, Serialize, Serializer};

use crate::frame::Frame;

/// A position expressed in frame `F` (millimetres).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Point<F: Frame> {
    /// Coordinates in `F`.
    pub coords: Point3<f64>,
    _frame: PhantomData<F>,
}

/// A free vector (a displacement or a velocity) expressed in frame `F`; poses rotate it but do
/// not translate it.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Vector<F: Frame> {
    /// Components in `F`.
    pub v: Vector3<f64>,
    _frame: PhantomData<F>,
}

/// A unit-length direction expressed in frame `F`.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Direction<F: Frame> {
    /// The unit vector in `F`.
    pub u: Unit<Vector3<f64>>,
    _frame: PhantomData<F>,
}

impl<F: Frame> Point<F> {
    /// A point from its coordinates in `F`.
    #[must_use]
    pub fn new(x: f64, y: f64, z: f64) -> Self {
        Self::from(Point3::new(x, y, z))
    }
    /// The origin of `F`.
    #[must_use]
    pub fn origin() -> Self {
        Self::from(Point3::origin())
    }
    /// The coordinates as an array `[x, y, z]`.
    #[must_use]
    pub fn to_array(self) -> [f64; 3] {
        [self.coords.x, self.coords.y, self.coords.z]
    }
    /// A point from `[x, y, z]`.
    #[must_use]
    pub fn from_array(a: [f64; 3]) -> Self {
        Self::new(a[0], a[1], a[2])
    }
    /// Euclidean distance to another point in the same frame.
    #[must_use]
    pub fn distance(&self, other: &Point<F>) -> f64 {
        (self.coords - other.coords).norm()
    }
    /// True when every coordinate is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.coords.iter().all(|c| c.is_finite())
    }
}

impl<F: Frame> From<Point3<f64>> for Point<F> {
    fn from(coords: Point3<f64>) -> Self {
        Self {
            coords,
            _frame: PhantomData,
        }
    }
}

impl<F: Frame> Vector<F> {
    /// A vector from its components in `F`.
    #[must_use]
    pub fn new(x: f64, y: f64, z: f64) -> Self {
        Self::from(Vector3::new(x, y, z))
    }
    /// The zero vector.
    #[must_use]
    pub fn zeros() -> Self {
        Self::from(Vector3::zeros())
    }
    /// Length of the vector.
    #[must_use]
    pub fn norm(&self) -> f64 {
        self.v.norm()
    }
    /// Dot product with another vector of the same frame.
    #[must_use]
    pub fn dot(&self, other: &Vector<F>) -> f64 {
        self.v.dot(&other.v)
    }
    /// The direction of this vector, or `None` if its length is below `min_norm`.
    #[must_use]
    pub fn try_direction(&self, min_norm: f64) -> Option<Direction<F>> {
        Unit::try_new(self.v, min_norm).map(Direction::from_unit)
    }
    /// The components as an array.
    #[must_use]
    pub fn to_array(self) -> [f64; 3] {
        [self.v.x, self.v.y, self.v.z]
    }
}

impl<F: Frame> From<Vector3<f64>> for Vector<F> {
    fn from(v: Vector3<f64>) -> Self {
        Self { v, _frame: PhantomData }
    }
}

impl<F: Frame> Direction<F> {
    /// Wraps an already normalised nalgebra unit vector.
    #[must_use]
    pub fn from_unit(u: Unit<Vector3<f64>>) -> Self {
        Self { u, _frame: PhantomData }
    }
    /// Normalises `v`; `None` if its length is below `min_norm` or it is not finite.
    #[must_use]
    pub fn try_new(v: Vector3<f64>, min_norm: f64) -> Option<Self> {
        if !v.iter().all(|c| c.is_finite()) {
            return None;
        }
        Unit::try_new(v, min_norm).map(Self::from_unit)
    }
    /// The direction as a (unit) free vector.
    #[must_use]
    pub fn as_vector(&self) -> Vector<F> {
        Vector::from(self.u.into_inner())
    }
    /// Angle to another direction in radians, in `[0, π]` (numerically robust `atan2` form).
    #[must_use]
    pub fn angle_to(&self, other: &Direction<F>) -> f64 {
        let c = self.u.dot(&other.u);
        let s = self.u.cross(&other.u).norm();
        libm::atan2(s, c)
    }
}

impl<F: Frame> Sub for Point<F> {
    type Output = Vector<F>;
    fn sub(self, rhs: Point<F>) -> Vector<F> {
        Vector::from(self.coords - rhs.coords)
    }
}

impl<F: Frame> Add<Vector<F>> for Point<F> {
    type Output = Point<F>;
    fn add(self, rhs: Vector<F>) -> Point<F> {
        Point::from(self.coords + rhs.v)
    }
}

impl<F: Frame> Sub<Vector<F>> for Point<F> {
    type Output = Point<F>;
    fn sub(self, rhs: Vector<F>) -> Point<F> {
        Point::from(self.coords - rhs.v)
    }
}

impl<F: Frame> Add for Vector<F> {
    type Output = Vector<F>;
    fn add(self, rhs: Vector<F>) -> Vector<F> {
        Vector::from(self.v + rhs.v)
    }
}

impl<F: Frame> Sub for Vector<F> {
    type Output = Vector<F>;
    fn sub(self, rhs: Vector<F>) -> Vector<F> {
        Vector::from(self.v - rhs.v)
    }
}

impl<F: Frame> Neg for Vector<F> {
    type Output = Vector<F>;
    fn neg(self) -> Vector<F> {
        Vector::from(-self.v)
    }
}

impl<F: Frame> Mul<f64> for Vector<F> {
    type Output = Vector<F>;
    fn mul(self, rhs: f64) -> Vector<F> {
        Vector::from(self.v * rhs)
    }
}

impl<F: Frame> Mul<f64> for Direction<F> {
    type Output = Vector<F>;
    fn mul(self, rhs: f64) -> Vector<F> {
        Vector::from(self.u.into_inner() * rhs)
    }
}

// Serialised as plain `[f64; 3]` so that the wire format does not depend on nalgebra's serde
// representation (notes/replay.md §5); the frame is part of the schema, not of the bytes.
impl<F: Frame> Serialize for Point<F> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_array().serialize(s)
    }
}
impl<'de, F: Frame> Deserialize<'de> for Point<F> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        <[f64; 3]>::deserialize(d).map(Point::from_array)
    }
}
impl<F: Frame> Serialize for Vector<F> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_array().serialize(s)
    }
}
impl<'de, F: Frame> Deserialize<'de> for Vector<F> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        <[f64; 3]>::deserialize(d).map(|a| Vector::new(a[0], a[1], a[2]))
    }
}
