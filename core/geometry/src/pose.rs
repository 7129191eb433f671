//! Rigid transforms between typed frames.

use core::marker::PhantomData;
use core::ops::Mul;

use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion, Vector3};
use serde::{Deserialize, Serialize};

use crate::frame::Frame;
use crate::point::{Direction, Point, Vector};

/// The rigid transform `T^To_From`: it maps coordinates expressed in `From` into `To`.
///
/// `Pose<Carm, Device>` is the pose of the device model in the C-arm frame, i.e.
/// `p_carm = T * p_device`. Composition chains frames:
///
/// ```
/// use foramen_geometry::{Carm, Device, DeviceMarker, Pose};
/// let carm_from_device: Pose<Carm, Device> = Pose::identity_between();
/// let device_from_marker: Pose<Device, DeviceMarker> = Pose::identity_between();
/// let carm_from_marker: Pose<Carm, DeviceMarker> = carm_from_device * device_from_marker;
/// let _back: Pose<DeviceMarker, Carm> = carm_from_marker.inverse();
/// ```
///
/// and frames that do not chain are rejected at compile time:
///
/// ```compile_fail
/// use foramen_geometry::{Carm, Device, DeviceMarker, Pose};
/// let a: Pose<Carm, Device> = Pose::identity_between();
/// let b: Pose<DeviceMarker, Device> = Pose::identity_between();
/// let _ = a * b; // Device != DeviceMarker
/// ```
///
/// The underlying value is an `f64` [`Isometry3`] (rotation, then translation), lengths in mm.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Pose<To: Frame, From: Frame> {
    iso: Isometry3<f64>,
    _frames: PhantomData<(To, From)>,
}

/// Why a raw pose could not become a [`Pose`].
#[derive(Copy, Clone, Debug, PartialEq, thiserror::Error)]
pub enum PoseError {
    /// A translation or quaternion component is NaN or infinite.
    #[error("pose has a non-finite component")]
    NonFinite,
    /// The quaternion's norm differs from one by more than the tolerance.
    #[error("pose quaternion is not unit length (norm {norm})")]
    NonUnitQuaternion {
        /// The norm that was found.
        norm: f64,
    },
}

/// A pose as it arrives from a device or a file: translation (mm) and quaternion
/// `[w, x, y, z]`, not yet validated. [`RawPose::validate`] turns it into a [`Pose`].
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "")]
pub struct RawPose<To: Frame, From: Frame> {
    /// Translation in millimetres, expressed in `To`.
    pub translation: [f64; 3],
    /// Rotation quaternion `[w, x, y, z]`.
    pub rotation_wxyz: [f64; 4],
    #[serde(skip)]
    _frames: PhantomData<(To, From)>,
}

/// How far from one a quaternion's norm may be before [`RawPose::validate`] rejects it.
pub const UNIT_QUATERNION_TOLERANCE: f64 = 1e-6;

impl<To: Frame, From: Frame> RawPose<To, From> {
    /// A raw pose from its parts.
    #[must_use]
    pub fn new(translation: [f64; 3], rotation_wxyz: [f64; 4]) -> Self {
        Self {
            translation,
            rotation_wxyz,
            _frames: PhantomData,
        }
    }

    /// Checks finiteness and unit norm (within [`UNIT_QUATERNION_TOLERANCE`]) and returns the
    /// pose, renormalising the quaternion exactly.
    pub fn validate(&self) -> Result<Pose<To, From>, PoseError> {
        let t = self.translation;
        let q = self.rotation_wxyz;
        if !t.iter().chain(q.iter()).all(|c| c.is_finite()) {
            return Err(PoseError::NonFinite);
        }
        let quat = Quaternion::new(q[0], q[1], q[2], q[3]);
        let norm = quat.norm();
        if (norm - 1.0).abs() > UNIT_QUATERNION_TOLERANCE {
            return Err(PoseError::NonUnitQuaternion { norm });
        }
        Ok(Pose::from_parts(
            Vector3::new(t[0], t[1], t[2]),
            UnitQuaternion::new_normalize(quat),
        ))
    }
}

impl<To: Frame, From: Frame> Pose<To, From> {
    /// Wraps an isometry that maps `From` coordinates into `To`.
    #[must_use]
    pub fn from_isometry(iso: Isometry3<f64>) -> Self {
        Self {
            iso,
            _frames: PhantomData,
        }
    }

    /// A pose from a translation (mm, in `To`) and a rotation.
    #[must_use]
    pub fn from_parts(translation: Vector3<f64>, rotation: UnitQuaternion<f64>) -> Self {
        Self::from_isometry(Isometry3::from_parts(Translation3::from(translation), rotation))
    }

    /// The transform that leaves coordinates unchanged, used where two distinct frames are
    /// known to coincide (e.g. a nominal calibration).
    #[must_use]
    pub fn identity_between() -> Self {
        Self::from_isometry(Isometry3::identity())
    }

    /// The underlying isometry.
    #[must_use]
    pub fn isometry(&self) -> &Isometry3<f64> {
        &self.iso
    }

    /// Translation part: the origin of `From` expressed in `To` (mm).
    #[must_use]
    pub fn translation(&self) -> Vector3<f64> {
        self.iso.translation.vector
    }

    /// Rotation part.
    #[must_use]
    pub fn rotation(&self) -> UnitQuaternion<f64> {
        self.iso.rotation
    }

    /// The origin of `From`, as a point of `To`.
    #[must_use]
    pub fn origin(&self) -> Point<To> {
        Point::from(nalgebra::Point3::from(self.translation()))
    }

    /// The inverse transform `T^From_To`.
    #[must_use = "inverse() returns a new pose"]
    pub fn inverse(&self) -> Pose<From, To> {
        Pose::from_isometry(self.iso.inverse())
    }

    /// Maps a point of `From` into `To`.
    #[must_use]
    pub fn transform_point(&self, p: &Point<From>) -> Point<To> {
        Point::from(self.iso.transform_point(&p.coords))
    }

    /// Rotates a free vector of `From` into `To`.
    #[must_use]
    pub fn transform_vector(&self, v: &Vector<From>) -> Vector<To> {
        Vector::from(self.iso.rotation.transform_vector(&v.v))
    }

    /// Rotates a direction of `From` into `To`.
    #[must_use]
    pub fn transform_direction(&self, d: &Direction<From>) -> Direction<To> {
        Direction::from_unit(self.iso.rotation * d.u)
    }

    /// The raw (wire) form of this pose.
    #[must_use]
    pub fn to_raw(&self) -> RawPose<To, From> {
        let t = self.translation();
        let q = self.rotation();
        RawPose::new([t.x, t.y, t.z], [q.w, q.i, q.j, q.k])
    }

    /// The pose as `[tx, ty, tz, qw, qx, qy, qz]` (mm, unit quaternion), the array form of
    /// [`Pose::to_raw`] that the JSON files of the CLI use.
    #[must_use]
    pub fn to_array(&self) -> [f64; 7] {
        let t = self.translation();
        let q = self.rotation();
        [t.x, t.y, t.z, q.w, q.i, q.j, q.k]
    }

    /// Translation distance (mm) and rotation angle (rad) between two poses of the same pair of
    /// frames: the magnitude of `self⁻¹ · other`'s parts.
    #[must_use]
    pub fn difference(&self, other: &Pose<To, From>) -> (f64, f64) {
        let d = self.iso.inverse() * other.iso;
        (d.translation.vector.norm(), d.rotation.angle())
    }

    /// True when every component is finite.
    #[must_use]
    pub fn is_finite(&self) -> bool {
        self.iso.translation.vector.iter().all(|c| c.is_finite())
            && self.iso.rotation.coords.iter().all(|c| c.is_finite())
    }
}

impl<F: Frame> Pose<F, F> {
    /// The identity transform of a frame onto itself.
    #[must_use]
    pub fn identity() -> Self {
        Self::identity_between()
    }
}

impl<A: Frame, B: Frame, C: Frame> Mul<Pose<B, C>> for Pose<A, B> {
    type Output = Pose<A, C>;
    fn mul(self, rhs: Pose<B, C>) -> Pose<A, C> {
        Pose::from_isometry(self.iso * rhs.iso)
    }
}

impl<A: Frame, B: Frame> Mul<Point<B>> for Pose<A, B> {
    type Output = Point<A>;
    fn mul(self, rhs: Point<B>) -> Point<A> {
        self.transform_point(&rhs)
    }
}

impl<To: Frame, From: Frame> Serialize for Pose<To, From> {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        self.to_raw().serialize(s)
    }
}

impl<'de, To: Frame, From: Frame> Deserialize<'de> for Pose<To, From> {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let raw = RawPose::<To, From>::deserialize(d)?;
        raw.validate().map_err(serde::de::Error::custom)
    }
}
