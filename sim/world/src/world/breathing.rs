//! The patient's breathing: the anatomy moves against the patient reference marker.
//!
//! A prone patient breathes freely under local anaesthesia; the lumbar spine moves a little with
//! each breath, mostly anterior–posterior, less cranio-caudal, while the reference marker on the
//! patient's back moves with the skin. The world models what matters to the needle: the
//! anatomy (every vertebra, the planned lines, the safety zones) displaced against `SF` by
//!
//! `d(t) = (0, a, a/2) · sin(2π t / T + φ)` in CT (LPS) coordinates (`+y` posterior, `+z`
//! superior),
//!
//! a zero-mean sinusoid of peak amplitude `a` (mm, [`crate::ScenarioConfig::breathing_mm`]) with
//! a period `T` of 4 s × U(0.85, 1.15) (13–18 breaths a minute) and a phase φ drawn from the
//! run's seed on a stream of its own (a run with `a = 0` draws exactly as before breathing
//! existed). No gating: images are taken, and the needle driven, at whatever phase the patient
//! is in. The registration is scored against the mean position (`d = 0`), which is what the
//! images average over; the tip error is measured against the anatomy where it is when the
//! insertion completes, and the error budget's motion part is that difference.
//!
//! The simplification: a rigid translation of the whole spine (real breathing also bends it
//! slightly, and moves the upper lumbar levels more than the lower ones).

use foramen_geometry::{Ct, Pose};
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

/// Mixed into the run's seed for the breathing's own random stream.
const STREAM: u64 = 0xB4EA_7E5A_11D0_0F1A;
/// Nominal breathing period (ns): 15 breaths a minute.
const NOMINAL_PERIOD_NS: f64 = 4.0e9;

/// One patient's breathing (see the module's documentation).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Breathing {
    /// Peak displacement per CT axis (mm).
    pub amplitude_ct_mm: [f64; 3],
    /// Period (ns).
    pub period_ns: f64,
    /// Phase at `t = 0` (rad).
    pub phase_rad: f64,
}

impl Breathing {
    /// The breathing of the run seeded `seed`, of peak anterior–posterior amplitude
    /// `amplitude_mm` (half of it cranio-caudal). A non-finite or negative amplitude is a
    /// still patient (the CLI rejects it before it gets here).
    #[must_use]
    pub fn draw(amplitude_mm: f64, seed: u64) -> Self {
        let a = if amplitude_mm.is_finite() {
            amplitude_mm.max(0.0)
        } else {
            0.0
        };
        let mut rng = StdRng::seed_from_u64(seed ^ STREAM);
        let period_ns = NOMINAL_PERIOD_NS * rng.random_range(0.85..1.15);
        let phase_rad = rng.random_range(0.0..core::f64::consts::TAU);
        Self {
            amplitude_ct_mm: [0.0, a, 0.5 * a],
            period_ns,
            phase_rad,
        }
    }

    /// Whether the anatomy moves at all.
    #[must_use]
    pub fn moves(&self) -> bool {
        self.amplitude_ct_mm.iter().any(|a| *a != 0.0)
    }

    /// The anatomy's displacement at time `t_ns` (mm, CT coordinates).
    #[must_use]
    pub fn offset_ct(&self, t_ns: u64) -> Vector3<f64> {
        if !self.moves() {
            return Vector3::zeros();
        }
        let s = libm::sin(core::f64::consts::TAU * (t_ns as f64 / self.period_ns) + self.phase_rad);
        Vector3::from(self.amplitude_ct_mm) * s
    }

    /// The anatomy at `t_ns` against the still CT: `T^CT_CT(t)`, a translation by
    /// [`Breathing::offset_ct`] (compose on the right of a `T^X_CT`).
    #[must_use]
    pub fn pose(&self, t_ns: u64) -> Pose<Ct, Ct> {
        Pose::from_parts(self.offset_ct(t_ns), UnitQuaternion::identity())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_still_patient_never_moves_and_a_breathing_one_stays_within_its_amplitude() {
        let still = Breathing::draw(0.0, 7);
        assert!(!still.moves());
        assert_eq!(still.offset_ct(123_456_789), Vector3::zeros());
        let b = Breathing::draw(0.5, 7);
        assert_eq!(b, Breathing::draw(0.5, 7), "seeded");
        assert_ne!(b.phase_rad, Breathing::draw(0.5, 8).phase_rad, "per seed");
        assert!(b.period_ns >= 3.4e9 && b.period_ns <= 4.6e9, "{}", b.period_ns);
        let mut max = [0.0f64; 3];
        let mut sum = Vector3::zeros();
        let n = 4000u64;
        // Over ten whole periods, sampled finely: peak amplitude reached, mean ≈ 0.
        let step = (10.0 * b.period_ns / n as f64) as u64;
        for i in 0..n {
            let d = b.offset_ct(i * step);
            for k in 0..3 {
                max[k] = max[k].max(d[k].abs());
            }
            sum += d;
        }
        assert_eq!(max[0], 0.0, "no left–right motion");
        assert!(max[1] <= 0.5 && max[1] > 0.499, "{max:?}");
        assert!(max[2] <= 0.25 && max[2] > 0.249, "{max:?}");
        assert!((sum / n as f64).norm() < 1e-3, "zero mean: {sum:?}");
        assert!(Breathing::draw(f64::NAN, 1).amplitude_ct_mm == [0.0; 3]);
        assert!(Breathing::draw(-1.0, 1).amplitude_ct_mm == [0.0; 3]);
    }
}
