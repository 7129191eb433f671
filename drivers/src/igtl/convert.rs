//! Conversions between the project's typed geometry (`foramen-geometry`, `f64`, mm) and the
//! OpenIGTLink TRANSFORM (`f32`, mm).

use foramen_geometry::nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use foramen_geometry::{Frame, Pose};

use super::codec::Transform;

/// How far `RᵀR` may be from the identity (largest element) for a TRANSFORM to be taken as a
/// rotation: `f32` rounding alone stays below 1e-6.
pub const ROTATION_TOLERANCE: f64 = 1e-4;

/// Why a TRANSFORM is not a rigid pose.
#[derive(Copy, Clone, Debug, PartialEq, thiserror::Error)]
pub enum PoseConversionError {
    /// A value of the matrix is NaN or infinite.
    #[error("TRANSFORM has a non-finite value")]
    NonFinite,
    /// The 3×3 part is not a rotation (scaled, sheared or mirrored).
    #[error(
        "TRANSFORM's 3x3 part is not a rotation: max |RᵀR − I| = {deviation:.3e} (tolerance {ROTATION_TOLERANCE:e}), det = {det:.6}"
    )]
    NotRotation {
        /// Largest element of `|RᵀR − I|`.
        deviation: f64,
        /// The determinant.
        det: f64,
    },
}

impl Transform {
    /// The TRANSFORM of a pose `T^To_From`: its rotation and translation (mm), rounded to `f32`.
    #[must_use]
    pub fn from_pose<To: Frame, From: Frame>(pose: &Pose<To, From>) -> Self {
        let r = pose.rotation().to_rotation_matrix();
        let t = pose.translation();
        let mut rows = [[0.0f32; 4]; 3];
        for (i, row) in rows.iter_mut().enumerate() {
            for (j, v) in row.iter_mut().take(3).enumerate() {
                // `+ 0.0`: a zero goes out as 0.0, never -0.0.
                *v = r[(i, j)] as f32 + 0.0;
            }
            row[3] = t[i] as f32 + 0.0;
        }
        Self { rows }
    }

    /// The pose this TRANSFORM describes, its rotation re-orthonormalised to the nearest
    /// rotation.
    ///
    /// # Errors
    /// A non-finite value, or a 3×3 part that is not a rotation within
    /// [`ROTATION_TOLERANCE`].
    pub fn to_pose<To: Frame, From: Frame>(&self) -> Result<Pose<To, From>, PoseConversionError> {
        if !self.is_finite() {
            return Err(PoseConversionError::NonFinite);
        }
        let m = Matrix3::from_fn(|i, j| f64::from(self.rows[i][j]));
        let deviation = (m.transpose() * m - Matrix3::identity()).abs().max();
        let det = m.determinant();
        if deviation > ROTATION_TOLERANCE || det <= 0.0 {
            return Err(PoseConversionError::NotRotation { deviation, det });
        }
        let rotation = Rotation3::from_matrix_eps(&m, 1e-12, 100, Rotation3::identity());
        let t = Vector3::new(
            f64::from(self.rows[0][3]),
            f64::from(self.rows[1][3]),
            f64::from(self.rows[2][3]),
        );
        Ok(Pose::from_parts(t, UnitQuaternion::from_rotation_matrix(&rotation)))
    }
}

#[cfg(test)]
mod tests {
    use foramen_geometry::nalgebra::{UnitQuaternion, Vector3};
    use foramen_geometry::{Ct, NeedleTip, Pose};

    use super::{PoseConversionError, Transform};

    #[test]
    fn a_pose_survives_the_round_trip_through_f32() {
        let pose: Pose<Ct, NeedleTip> = Pose::from_parts(
            Vector3::new(12.5, -30.0, 250.0),
            UnitQuaternion::from_euler_angles(0.3, -1.1, 2.0),
        );
        let t = Transform::from_pose(&pose);
        let back: Pose<Ct, NeedleTip> = t.to_pose().unwrap();
        let (dt, dr) = back.difference(&pose);
        assert!(dt < 1e-4 && dr < 1e-6, "{dt} mm, {dr} rad");
    }

    #[test]
    fn a_scaled_or_mirrored_matrix_is_not_a_pose() {
        let mut t = Transform::identity();
        t.rows[0][0] = 2.0;
        assert!(matches!(
            t.to_pose::<Ct, NeedleTip>(),
            Err(PoseConversionError::NotRotation { .. })
        ));
        let mut m = Transform::identity();
        m.rows[2][2] = -1.0;
        assert!(matches!(
            m.to_pose::<Ct, NeedleTip>(),
            Err(PoseConversionError::NotRotation { .. })
        ));
        let mut n = Transform::identity();
        n.rows[1][3] = f32::NAN;
        assert_eq!(n.to_pose::<Ct, NeedleTip>(), Err(PoseConversionError::NonFinite));
    }
}
