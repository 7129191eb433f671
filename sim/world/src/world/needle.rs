//! Needle deflection: a bevel-tipped needle bends away from its straight line in tissue.
//!
//! The injector holds the needle's hub, and the tracker sees the injector, so neither the robot
//! nor the controller sees the needle bend. The world's model is the kinematic one used for
//! bevel-tip needles (constant curvature while the needle advances): past the skin entry the tip
//! leaves the shaft's straight line by
//!
//! `δ(L) = κ L² / 2`, towards the bevel, with `κ = 2 δ₆₀ / 60²`,
//!
//! `L` the inserted length (the rigid tip's depth past the planned skin entry, mm), `δ₆₀` the
//! deflection at 60 mm ([`crate::ScenarioConfig::deflection_mm`]) and the bevel's direction, at
//! right angles to the needle's axis, drawn per target (each target gets a new needle) from
//! the run's seed on a stream of its own. The achieved needle the post-operative evaluation
//! scores runs from the hub (on the shaft's line) to the bent tip, so its orientation error
//! tilts by about `δ / needle length` (0.32° for 0.5 mm on a 90 mm needle); the world's own
//! [`crate::TargetOutcome::axis_error_deg`] stays the shaft's.
//!
//! Simplifications: the curvature does not depend on the tissue (fat, muscle, ligament), the
//! needle is not rotated to steer, and the hub's pose is the robot's.

use foramen_geometry::{NeedleTip, PatientRef, Pose};
use nalgebra::Vector3;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Mixed into the run's seed for the bevels' own random stream.
const STREAM: u64 = 0x0DEF_1EC7_B0E1_5EED;
/// The depth at which [`NeedleDeflection::at_60mm`] is given (mm).
const REFERENCE_DEPTH_MM: f64 = 60.0;

/// The needles' deflection in one run (see the module's documentation).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct NeedleDeflection {
    /// Lateral tip deflection at 60 mm inserted (mm; 0: a rigid, straight needle).
    pub at_60mm: f64,
    seed: u64,
}

impl NeedleDeflection {
    /// The run seeded `seed`, `at_60mm` of deflection at 60 mm inserted (a non-finite or
    /// negative value is a straight needle; the CLI rejects it before it gets here).
    #[must_use]
    pub fn new(at_60mm: f64, seed: u64) -> Self {
        let at_60mm = if at_60mm.is_finite() { at_60mm.max(0.0) } else { 0.0 };
        Self { at_60mm, seed }
    }

    /// Whether the needles bend at all.
    #[must_use]
    pub fn bends(&self) -> bool {
        self.at_60mm > 0.0
    }

    /// The bevel's angle about the needle axis for target `target`'s needle (rad, from the
    /// needle-tip frame's `x`).
    #[must_use]
    pub fn bevel_rad(&self, target: u8) -> f64 {
        let mut rng = StdRng::seed_from_u64(self.seed ^ STREAM ^ (u64::from(target) << 32));
        rng.random_range(0.0..core::f64::consts::TAU)
    }

    /// Where target `target`'s needle tip is against the rigid tip `rigid` (the shaft's
    /// straight end) at `inserted_mm` past the skin entry (mm, `SF`).
    #[must_use]
    pub fn offset(&self, rigid: &Pose<PatientRef, NeedleTip>, inserted_mm: f64, target: u8) -> Vector3<f64> {
        if !self.bends() || inserted_mm <= 0.0 {
            return Vector3::zeros();
        }
        let kappa = 2.0 * self.at_60mm / (REFERENCE_DEPTH_MM * REFERENCE_DEPTH_MM);
        let a = self.bevel_rad(target);
        let towards = rigid.rotation() * Vector3::new(libm::cos(a), libm::sin(a), 0.0);
        towards * (0.5 * kappa * inserted_mm * inserted_mm)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::UnitQuaternion;

    #[test]
    fn the_tip_bends_with_the_square_of_the_inserted_length_at_right_angles_to_the_shaft() {
        let r = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let rigid: Pose<PatientRef, NeedleTip> = Pose::from_parts(Vector3::new(1.0, 2.0, 3.0), r);
        let d = NeedleDeflection::new(0.5, 3);
        let axis = r * Vector3::z();
        let at60 = d.offset(&rigid, 60.0, 0);
        assert!((at60.norm() - 0.5).abs() < 1e-12, "{at60:?}");
        assert!(at60.dot(&axis).abs() < 1e-12, "at right angles to the shaft");
        assert!((d.offset(&rigid, 30.0, 0).norm() - 0.125).abs() < 1e-12, "quadratic");
        assert_eq!(d.offset(&rigid, -5.0, 0), Vector3::zeros(), "outside the skin");
        assert_eq!(d.bevel_rad(1), NeedleDeflection::new(0.5, 3).bevel_rad(1), "seeded");
        assert_ne!(d.bevel_rad(0), d.bevel_rad(1), "a new needle per target");
        let straight = NeedleDeflection::new(0.0, 3);
        assert!(!straight.bends());
        assert_eq!(straight.offset(&rigid, 80.0, 0), Vector3::zeros());
        assert!(!NeedleDeflection::new(f64::NAN, 3).bends());
        assert!(!NeedleDeflection::new(-1.0, 3).bends());
    }
}
