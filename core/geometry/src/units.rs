//! Unit newtypes for values that cross module boundaries.

use serde::{Deserialize, Serialize};

/// A length in millimetres.
#[derive(Copy, Clone, Debug, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
pub struct Millimetres(pub f64);

/// An angle in radians.
#[derive(Copy, Clone, Debug, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
pub struct Radians(pub f64);

/// An angle in degrees (configuration files and reports; computation uses [`Radians`]).
#[derive(Copy, Clone, Debug, PartialEq, PartialOrd, Default, Serialize, Deserialize)]
pub struct Degrees(pub f64);

/// A point in time or a duration in nanoseconds of the procedure's monotonic clock.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Hash, Default, Serialize, Deserialize)]
pub struct Nanos(pub u64);

impl Degrees {
    /// The same angle in radians.
    #[must_use]
    pub fn to_radians(self) -> Radians {
        Radians(self.0 * (core::f64::consts::PI / 180.0))
    }
}

impl Radians {
    /// The same angle in degrees.
    #[must_use]
    pub fn to_degrees(self) -> Degrees {
        Degrees(self.0 * (180.0 / core::f64::consts::PI))
    }
}

impl Nanos {
    /// Nanoseconds in one millisecond.
    pub const PER_MS: u64 = 1_000_000;
    /// Nanoseconds in one second.
    pub const PER_S: u64 = 1_000_000_000;

    /// `self - earlier`, saturating at zero: a reading "from the future" has age zero rather
    /// than underflowing (the Hubris thermal-loop rule).
    #[must_use]
    pub fn saturating_since(self, earlier: Nanos) -> Nanos {
        Nanos(self.0.saturating_sub(earlier.0))
    }

    /// This duration in seconds.
    #[must_use]
    pub fn as_secs_f64(self) -> f64 {
        self.0 as f64 / Self::PER_S as f64
    }
}
