//! The injector: an axial load cell and the needle release.

use foramen_controller::event::InjectorState;

use crate::{DeviceError, Nanos};

/// The injection device on the robot's flange: a load cell on the needle's axis and a syringe
/// mount that releases the needle on command.
///
/// Contract: each reading carries its sampling time, its force (N, positive = resistance to
/// insertion) and whether the needle is still held; a release is reported by the readings
/// (`needle_attached` turning false), not by the command's return.
pub trait Injector {
    /// The driver's error.
    type Error: DeviceError;

    /// When the next reading is due, if the driver knows (a simulated injector does).
    fn next_due(&self) -> Option<Nanos>;

    /// The reading due at or before `now`, if any.
    ///
    /// # Errors
    /// The driver's error (the runtime treats the injector's stream as stale).
    fn poll_state(&mut self, now: Nanos) -> Result<Option<InjectorState>, Self::Error>;

    /// Releases the needle (it takes the mount a moment; the readings show when it is free).
    ///
    /// # Errors
    /// The driver's error: the command did not reach the injector.
    fn release_needle(&mut self, now: Nanos) -> Result<(), Self::Error>;
}
