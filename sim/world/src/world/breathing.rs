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
//! existed). The needle is driven at whatever phase the patient is in. The images are taken
//! either at whatever phase the patient is in (free breathing) or respiratory-gated
//! ([`RespiratoryGate`]): each exposure triggered as the anatomy passes its mean position on
//! the way out (`sin(·) = 0`, falling), so every view sees the spine in the same place.
//! The registration is scored against the mean position (`d = 0`), which is what gated images
//! hold and what free-breathing images average over; the tip error is measured against the
//! anatomy where it is when the insertion completes, and the error budget's motion part is that
//! difference.
//!
//! The simplification: a rigid translation of the whole spine (real breathing also bends it
//! slightly, and moves the upper lumbar levels more than the lower ones).

use core::f64::consts::TAU;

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

/// Mixed into the run's seed for the gate's trigger jitter (a stream of its own, so a gated
/// run draws everything else exactly as a free-breathing one).
const GATE_STREAM: u64 = 0x6A7E_D0C5_E11A_B0A7;
/// The gate's trigger jitter, uniform within ± this (ns): the respiratory sensor's sampling
/// and the generator's trigger latency, left after the mean latency is compensated.
pub const GATE_JITTER_NS: u64 = 40_000_000;

/// A respiratory-gated C-arm trigger (the exposures of
/// [`crate::ScenarioConfig::respiratory_gating`]).
///
/// A respiratory sensor (a belt, or the tracker on a marker on the patient's flank) gives the
/// generator the breathing phase; the gate holds each requested exposure until the anatomy next
/// passes its mean position on the way out (the falling zero of [`Breathing::offset_ct`]) and
/// fires there, up to [`GATE_JITTER_NS`] early or late. The wait is at most one breath
/// (4.6 s), within the controller's image timeout. Gating at the mean rather than at
/// end-expiration puts the registered anatomy where, on average, it is while the needle goes
/// in: in this sinusoidal model the time-averaged position.
///
/// The model's idealisation: its breathing is an exact sinusoid, so the only error the gate
/// leaves is its jitter (at 0.5 mm and 4 s, ≤ 0.04 mm from the mean). Real breath-to-breath variation and
/// baseline drift would add to it.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct RespiratoryGate {
    seed: u64,
}

impl RespiratoryGate {
    /// The gate of the run seeded `seed` (its jitter drawn from a stream of its own).
    #[must_use]
    pub fn new(seed: u64) -> Self {
        Self {
            seed: seed ^ GATE_STREAM,
        }
    }

    /// When the exposure requested at `now` is taken: `now` itself for a still patient, else
    /// the first gate time at least [`GATE_JITTER_NS`] after `now`, moved by the `exposure`-th
    /// jitter (so never before `now`).
    #[must_use]
    pub fn exposure_time(&self, breathing: &Breathing, now: u64, exposure: u32) -> u64 {
        if !breathing.moves() {
            return now;
        }
        let earliest = now.saturating_add(GATE_JITTER_NS);
        let cycles = earliest as f64 / breathing.period_ns + breathing.phase_rad / TAU;
        // The argument 2πt/T + φ is π (mod 2π) at a falling zero: the first such t ≥ earliest.
        let k = libm::ceil(cycles - 0.5);
        let gate = ((k + 0.5 - breathing.phase_rad / TAU) * breathing.period_ns).max(earliest as f64);
        let mut rng = StdRng::seed_from_u64(self.seed.wrapping_add(u64::from(exposure)));
        let jitter = rng.random_range(-(GATE_JITTER_NS as f64)..=GATE_JITTER_NS as f64);
        libm::round(gate + jitter).max(now as f64) as u64
    }
}

#[cfg(test)]
mod tests {
    use core::f64::consts::PI;

    use super::*;

    #[test]
    fn the_gate_fires_at_the_mean_position_on_the_way_out_within_one_breath() {
        let gate = RespiratoryGate::new(3);
        let still = Breathing::draw(0.0, 3);
        assert_eq!(
            gate.exposure_time(&still, 5_000_000_000, 0),
            5_000_000_000,
            "a still patient is not waited for"
        );
        for seed in 1..40u64 {
            let b = Breathing::draw(0.5, seed);
            let gate = RespiratoryGate::new(seed);
            let rate = TAU / b.period_ns; // rad per ns
            for (i, now) in [0u64, 1, 1_234_567_890, 17_000_000_000, 61_500_000_000]
                .into_iter()
                .enumerate()
            {
                let t = gate.exposure_time(&b, now, i as u32);
                assert!(t >= now, "never before the request");
                assert!(
                    t - now <= b.period_ns as u64 + 2 * GATE_JITTER_NS,
                    "within one breath: waited {} ns of a {} ns breath",
                    t - now,
                    b.period_ns
                );
                assert_eq!(t, gate.exposure_time(&b, now, i as u32), "seeded");
                // Within the jitter of a falling zero: the phase is π ± rate·jitter.
                let arg = libm::fmod(rate * t as f64 + b.phase_rad, TAU);
                let off = (arg - PI).abs();
                assert!(
                    off <= rate * GATE_JITTER_NS as f64 + 1e-9,
                    "seed {seed}: phase {arg} off π by {off}"
                );
                // So the anatomy is within the jitter's travel of its mean position.
                let d = b.offset_ct(t).norm();
                assert!(
                    d <= 0.56 * rate * GATE_JITTER_NS as f64 + 1e-9,
                    "seed {seed}: {d} mm from the mean"
                );
            }
        }
        // The jitter differs per exposure and spans both sides of the gate.
        let b = Breathing::draw(0.5, 9);
        let gate = RespiratoryGate::new(9);
        let rate = TAU / b.period_ns;
        let signs: Vec<f64> = (0..64u32)
            .map(|i| {
                libm::fmod(
                    rate * gate.exposure_time(&b, 20_000_000_000, i) as f64 + b.phase_rad,
                    TAU,
                ) - PI
            })
            .collect();
        assert!(
            signs.iter().any(|s| *s > 0.0) && signs.iter().any(|s| *s < 0.0),
            "{signs:?}"
        );
    }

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
