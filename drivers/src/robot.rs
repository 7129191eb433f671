//! The robot: it reports its joint state and mode at its own rate and takes joint-velocity
//! commands that it holds for a short time only.

use foramen_controller::event::RobotState;

use crate::{DeviceError, Nanos};

/// A velocity-controlled arm (a UR-10 or UR10e through RTDE and a `speedj` URScript loop).
///
/// Contract:
/// - state reports arrive at the robot's own rate ([`Robot::period_ns`]: 8 ms CB3, 2 ms
///   e-Series); each carries the time the robot sampled it, and a report is never older than
///   the one before it (a driver that receives one drops it);
/// - the robot's safety system is reported, never hidden: a protective stop or an emergency
///   stop is the report's [`mode`](RobotState::mode), with the robot not moving;
/// - a joint-velocity command holds for `hold_ns` only (`speedj`'s time argument): if no new
///   command comes, the robot stops by itself, so a host that goes quiet cannot leave it moving.
pub trait Robot {
    /// The driver's error.
    type Error: DeviceError;

    /// The state-report period (ns).
    fn period_ns(&self) -> Nanos;

    /// When the next state report is due, if the driver knows (a simulated robot does).
    fn next_due(&self) -> Option<Nanos>;

    /// The state report due at or before `now`, if any.
    ///
    /// # Errors
    /// The driver's error (the runtime treats the robot's stream as stale).
    fn poll_state(&mut self, now: Nanos) -> Result<Option<RobotState>, Self::Error>;

    /// Joint velocities (rad/s) from `now`, held for `hold_ns`.
    ///
    /// # Errors
    /// The driver's error: the command did not reach the robot, or it refused it.
    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), Self::Error>;

    /// Zero joint velocity from `now`.
    ///
    /// # Errors
    /// The driver's error: the stop did not reach the robot (the robot's own `speedj` timeout
    /// still stops it).
    fn stop(&mut self, now: Nanos) -> Result<(), Self::Error>;
}
