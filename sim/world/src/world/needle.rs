//! Needle deflection: a bevel-tipped needle bends away from its straight line in tissue, and
//! the host aims around the bend it predicts.
//!
//! The injector holds the needle's hub, and the tracker sees the injector, so neither the robot
//! nor the controller sees the needle bend. The world's model is the kinematic one used for
//! bevel-tip needles (constant curvature while the needle advances): past the skin entry the tip
//! leaves the shaft's straight line by
//!
//! `δ(L) = κ L² / 2`, towards the bevel, with `κ = 2 s δ₆₀ / 60²`,
//!
//! `L` the inserted length (the rigid tip's depth past the planned skin entry, mm), `δ₆₀` the
//! needle type's deflection at 60 mm ([`crate::ScenarioConfig::deflection_mm`], what a bench
//! characterisation of the needle gives) and, per needle (each target gets a new one, drawn
//! from the run's seed on a stream of its own):
//!
//! * `s = max(0, 1 + 0.3 N(0, 1))`: how much this needle, on this path through this tissue,
//!   bends against the type's figure ([`SCALE_SD`], 30 %);
//! * the bevel's direction, at right angles to the needle's axis: the injector's mount
//!   ([`MOUNT_RAD`], the needle-tip frame's `+x`; the needle is loaded with its hub's bevel
//!   notch on the mount's mark) off by `N(0, 10°)` ([`MOUNT_SD_RAD`], the notch lined up by eye).
//!
//! **Compensation** ([`NeedleDeflection::predicted_offset`]): the host knows the type's `δ₆₀`
//! and the mount, never `s` or the mount error. It gives each planned target the bend it
//! predicts at the target's depth (`s = 1`, the mount's direction) as
//! [`foramen_controller::config::PlanTarget::tip_offset_mm`]; the controller then puts that
//! predicted tip on the planned line, so the shaft runs beside the line and the bent tip ends
//! at the target, off by the needle's own spread and the mount error only. Switched off
//! ([`crate::ScenarioConfig::compensate_deflection`]) the offsets are zero and the tip lands
//! the whole bend off.
//!
//! The achieved needle the post-operative evaluation scores runs from the hub (on the shaft's
//! line) to the bent tip, so its orientation error tilts by about `δ / needle length` (0.32°
//! for 0.5 mm on a 90 mm needle), with or without compensation; the world's own
//! [`crate::TargetOutcome::axis_error_deg`] stays the shaft's.
//!
//! Simplifications: the curvature does not depend on the tissue layers (fat, muscle,
//! ligament), the needle is not rotated to steer, and the hub's pose is the robot's.

use foramen_geometry::{NeedleTip, PatientRef, Pose};
use nalgebra::Vector3;
use rand::SeedableRng;
use rand::rngs::StdRng;
use rand_distr::{Distribution, StandardNormal};

/// Mixed into the run's seed for the bevels' own random stream.
const STREAM: u64 = 0x0DEF_1EC7_B0E1_5EED;
/// The depth at which [`NeedleDeflection::at_60mm`] is given (mm).
const REFERENCE_DEPTH_MM: f64 = 60.0;
/// The bevel's direction as the injector mounts it, about the needle axis from the needle-tip
/// frame's `x` (rad).
pub const MOUNT_RAD: f64 = 0.0;
/// Standard deviation of the bevel's true direction about [`MOUNT_RAD`] (rad; 10°).
pub const MOUNT_SD_RAD: f64 = 10.0 * core::f64::consts::PI / 180.0;
/// Standard deviation of one needle's bend against its type's [`NeedleDeflection::at_60mm`]
/// (relative).
pub const SCALE_SD: f64 = 0.3;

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

    /// Target `target`'s needle as it truly is: the bevel's angle about the needle axis (rad,
    /// from the needle-tip frame's `x`) and its bend against the type's (`s`, see the module's
    /// documentation).
    #[must_use]
    pub fn needle(&self, target: u8) -> (f64, f64) {
        let mut rng = StdRng::seed_from_u64(self.seed ^ STREAM ^ (u64::from(target) << 32));
        let mount_error: f64 = StandardNormal.sample(&mut rng);
        let spread: f64 = StandardNormal.sample(&mut rng);
        (
            MOUNT_RAD + MOUNT_SD_RAD * mount_error,
            (1.0 + SCALE_SD * spread).max(0.0),
        )
    }

    /// The bevel's true angle about the needle axis for target `target`'s needle (rad, from
    /// the needle-tip frame's `x`).
    #[must_use]
    pub fn bevel_rad(&self, target: u8) -> f64 {
        self.needle(target).0
    }

    /// Where target `target`'s needle tip truly is against the rigid tip `rigid` (the shaft's
    /// straight end) at `inserted_mm` past the skin entry (mm, `SF`).
    #[must_use]
    pub fn offset(&self, rigid: &Pose<PatientRef, NeedleTip>, inserted_mm: f64, target: u8) -> Vector3<f64> {
        if !self.bends() || inserted_mm <= 0.0 {
            return Vector3::zeros();
        }
        let (a, scale) = self.needle(target);
        rigid.rotation() * bend(self.at_60mm * scale, a, inserted_mm)
    }

    /// The bend the host predicts for a needle of this type inserted `depth_mm` past the skin
    /// entry (the needle-tip frame, mm): the type's figure in the mount's direction, what it
    /// gives the controller as [`foramen_controller::config::PlanTarget::tip_offset_mm`].
    #[must_use]
    pub fn predicted_offset(&self, depth_mm: f64) -> [f64; 3] {
        if !self.bends() || depth_mm.is_nan() || depth_mm <= 0.0 {
            return [0.0; 3];
        }
        let v = bend(self.at_60mm, MOUNT_RAD, depth_mm);
        [v.x, v.y, v.z]
    }
}

/// `δ(L)` of the module's documentation in the needle-tip frame: `at_60mm` at 60 mm, growing with
/// the square of `inserted_mm`, towards `bevel_rad` about the axis.
fn bend(at_60mm: f64, bevel_rad: f64, inserted_mm: f64) -> Vector3<f64> {
    let kappa = 2.0 * at_60mm / (REFERENCE_DEPTH_MM * REFERENCE_DEPTH_MM);
    Vector3::new(libm::cos(bevel_rad), libm::sin(bevel_rad), 0.0) * (0.5 * kappa * inserted_mm * inserted_mm)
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
        let (bevel, scale) = d.needle(0);
        let at60 = d.offset(&rigid, 60.0, 0);
        assert!((at60.norm() - 0.5 * scale).abs() < 1e-12, "{at60:?} {scale}");
        assert!(at60.dot(&axis).abs() < 1e-12, "at right angles to the shaft");
        let towards = r * Vector3::new(bevel.cos(), bevel.sin(), 0.0);
        assert!((at60.normalize() - towards).norm() < 1e-12, "towards the bevel");
        assert!(
            (d.offset(&rigid, 30.0, 0).norm() - 0.125 * scale).abs() < 1e-12,
            "quadratic"
        );
        assert_eq!(d.offset(&rigid, -5.0, 0), Vector3::zeros(), "outside the skin");
        assert_eq!(d.needle(1), NeedleDeflection::new(0.5, 3).needle(1), "seeded");
        assert_ne!(d.needle(0), d.needle(1), "a new needle per target");
        let straight = NeedleDeflection::new(0.0, 3);
        assert!(!straight.bends());
        assert_eq!(straight.offset(&rigid, 80.0, 0), Vector3::zeros());
        assert_eq!(straight.predicted_offset(80.0), [0.0; 3]);
        assert!(!NeedleDeflection::new(f64::NAN, 3).bends());
        assert!(!NeedleDeflection::new(-1.0, 3).bends());
    }

    #[test]
    fn the_prediction_is_the_types_bend_in_the_mounts_direction() {
        let d = NeedleDeflection::new(0.5, 3);
        let p = d.predicted_offset(60.0);
        assert!((p[0] - 0.5 * MOUNT_RAD.cos()).abs() < 1e-12 && (p[1] - 0.5 * MOUNT_RAD.sin()).abs() < 1e-12);
        assert_eq!(p[2], 0.0, "at right angles to the shaft");
        assert!((d.predicted_offset(90.0)[0] - 0.5 * 2.25 * MOUNT_RAD.cos()).abs() < 1e-12);
        assert_eq!(d.predicted_offset(-1.0), [0.0; 3]);
        assert_eq!(d.predicted_offset(f64::NAN), [0.0; 3]);
    }

    #[test]
    fn needles_spread_about_the_prediction_as_documented() {
        // 1200 needles: their bend against the type's and their bevel against the mount.
        let (mut scales, mut bevels) = (Vec::new(), Vec::new());
        for seed in 0..200 {
            let d = NeedleDeflection::new(0.5, seed);
            for t in 0..6 {
                let (b, s) = d.needle(t);
                scales.push(s);
                bevels.push(b - MOUNT_RAD);
            }
        }
        let stats = |v: &[f64]| {
            let n = v.len() as f64;
            let m = v.iter().sum::<f64>() / n;
            (m, (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)).sqrt())
        };
        let (m, sd) = stats(&scales);
        assert!(
            (m - 1.0).abs() < 0.03 && (sd - SCALE_SD).abs() < 0.03,
            "scale {m} ± {sd}"
        );
        let (m, sd) = stats(&bevels);
        assert!(
            m.abs() < 0.02 && (sd - MOUNT_SD_RAD).abs() < 0.015,
            "bevel {m} ± {sd} rad"
        );
    }
}
