//! Devices reached over the wire: a [`RobotLink`] puts a real protocol driver and a loopback
//! emulator between the scenario loop and the simulated OR's physics, and [`DeviceSet`] is what
//! the loop reaches through the device traits (the simulated devices, with the robot through its
//! link when one is set).
//!
//! The physics stays one model: the emulator does not own joints of its own; each controller
//! cycle it runs its program on what the host has written and integrates *the scenario's*
//! [`SimDevices`] once ([`RobotLink::cycle`]). The loop still owns the clock: a cycle happens
//! when the simulated robot is due, and the driver then blocks until the state package of that
//! cycle has come through the socket, so an over-the-wire run is as deterministic as an
//! in-process one.

use foramen_controller::event::{InjectorState, RobotState, TrackerSample};
use foramen_drivers::{
    Carm, DeviceError, ErrorKind, ImageRequest, Injector, Nanos, Robot, SimError, Tracker, XrayImage,
};

use super::SimDevices;

/// An error of a device reached over the wire (its driver's or its emulator's), classified.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{device} over the wire: {message}")]
pub struct LinkError {
    /// Which device.
    pub device: &'static str,
    /// The failure's kind (the driver's classification).
    pub kind: ErrorKind,
    /// What failed, in words.
    pub message: String,
}

impl DeviceError for LinkError {
    fn kind(&self) -> ErrorKind {
        self.kind
    }
}

/// A robot reached through its wire protocol (a driver connected to an emulator) whose
/// emulated controller integrates the simulated OR's joints.
pub trait RobotLink: Send {
    /// One line for the report: the protocol, the addresses and the link's counters.
    fn describe(&self) -> String;

    /// The controller cycles run over the link so far.
    fn cycles(&self) -> u64;

    /// One controller cycle at `now`: the emulated controller takes what the host has written,
    /// runs its program's cycle, integrates `plant`'s joints once and publishes its state; the
    /// driver then reads that state package from the wire.
    ///
    /// # Errors
    /// The driver's or the emulator's error (the runtime treats the robot's stream as stale).
    fn cycle(&mut self, plant: &mut SimDevices, now: Nanos) -> Result<Option<RobotState>, LinkError>;

    /// Joint velocities (rad/s) from `now`, held for `hold_ns`, written by the driver.
    ///
    /// # Errors
    /// The driver's error.
    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), LinkError>;

    /// Zero joint velocity from `now`, written by the driver.
    ///
    /// # Errors
    /// The driver's error.
    fn stop(&mut self, now: Nanos) -> Result<(), LinkError>;
}

/// A tracker reached through its wire protocol (a driver connected to an emulator) that
/// serves the simulated OR's measurements.
pub trait TrackerLink: Send {
    /// One line for the report: the protocol, the address and the link's counters.
    fn describe(&self) -> String;

    /// The frames delivered over the link so far.
    fn frames(&self) -> u64;

    /// Delivers the frame the simulated tracker `measured` (its markers, its noise, its
    /// measurement time) and that arrives at `now`: the emulator serves it as its newest
    /// frame and the driver polls it; returns what the driver read.
    ///
    /// # Errors
    /// The driver's or the emulator's error (the runtime treats the tracker's stream as stale).
    fn deliver(&mut self, measured: TrackerSample, now: Nanos) -> Result<Option<TrackerSample>, LinkError>;
}

/// A C-arm reached through its wire protocol: the simulated OR's images pushed by an
/// emulated C-arm to our image receiver.
pub trait CarmLink: Send {
    /// One line for the report: the protocol, the address and the link's counters.
    fn describe(&self) -> String;

    /// The images delivered over the link so far.
    fn images(&self) -> u64;

    /// The C-arm is being moved to view `view` (the receiver prompts the operator; the
    /// emulated C-arm takes its positioner angles from it).
    ///
    /// # Errors
    /// The receiver's error.
    fn position(&mut self, now: Nanos, view: u8) -> Result<(), LinkError>;

    /// An image is requested (the receiver opens the request the next pushed image answers).
    ///
    /// # Errors
    /// The receiver's error.
    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), LinkError>;

    /// The simulated C-arm's image `taken` arrives at `now`: the emulated C-arm pushes it and
    /// the receiver hands back what it received (its own image id, the request it answered,
    /// the pixels and geometry read from the wire).
    ///
    /// # Errors
    /// The push's or the receiver's error (the image counts as lost).
    fn deliver(&mut self, taken: XrayImage, now: Nanos) -> Result<Option<XrayImage>, LinkError>;
}

/// The error of a [`DeviceSet`]: a simulated device's or a linked one's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum DeviceSetError {
    /// A simulated device's error.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// A device reached over the wire failed.
    #[error(transparent)]
    Link(#[from] LinkError),
}

impl DeviceError for DeviceSetError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Sim(e) => e.kind(),
            Self::Link(e) => e.kind(),
        }
    }
}

/// The devices the scenario loop reaches: the simulated ones, with the robot and the tracker
/// through their links when set.
pub struct DeviceSet<'a> {
    /// The simulated devices (and the physics every link integrates).
    pub sim: &'a mut SimDevices,
    /// The robot over the wire, if set.
    pub robot: Option<&'a mut (dyn RobotLink + 'static)>,
    /// The tracker over the wire, if set.
    pub tracker: Option<&'a mut (dyn TrackerLink + 'static)>,
    /// The C-arm over the wire, if set.
    pub carm: Option<&'a mut (dyn CarmLink + 'static)>,
}

impl<'a> DeviceSet<'a> {
    /// The simulated devices only.
    pub fn simulated(sim: &'a mut SimDevices) -> Self {
        Self {
            sim,
            robot: None,
            tracker: None,
            carm: None,
        }
    }
}

impl Robot for DeviceSet<'_> {
    type Error = DeviceSetError;

    fn period_ns(&self) -> Nanos {
        Robot::period_ns(self.sim)
    }

    /// The simulated robot's schedule, over the wire too (the emulated controller cycles when
    /// the simulated robot would).
    fn next_due(&self) -> Option<Nanos> {
        Robot::next_due(self.sim)
    }

    fn poll_state(&mut self, now: Nanos) -> Result<Option<RobotState>, DeviceSetError> {
        match self.robot.as_deref_mut() {
            None => Ok(Robot::poll_state(self.sim, now)?),
            Some(link) => {
                if !self.sim.robot_due(now) {
                    return Ok(None);
                }
                self.sim.advance_robot_schedule();
                Ok(link.cycle(self.sim, now)?)
            }
        }
    }

    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), DeviceSetError> {
        match self.robot.as_deref_mut() {
            None => Ok(self.sim.command_joint_velocity(now, qd, hold_ns)?),
            Some(link) => Ok(link.command_joint_velocity(now, qd, hold_ns)?),
        }
    }

    fn stop(&mut self, now: Nanos) -> Result<(), DeviceSetError> {
        match self.robot.as_deref_mut() {
            None => Ok(Robot::stop(self.sim, now)?),
            Some(link) => Ok(link.stop(now)?),
        }
    }
}

impl Tracker for DeviceSet<'_> {
    type Error = DeviceSetError;

    fn next_due(&self) -> Option<Nanos> {
        Tracker::next_due(self.sim)
    }

    /// The simulated tracker's frame due now, through the tracker's link when one is set.
    fn poll_frame(&mut self, now: Nanos) -> Result<Option<TrackerSample>, DeviceSetError> {
        let Some(measured) = self.sim.poll_frame(now)? else {
            return Ok(None);
        };
        match self.tracker.as_deref_mut() {
            None => Ok(Some(measured)),
            Some(link) => Ok(link.deliver(measured, now)?),
        }
    }
}

impl Injector for DeviceSet<'_> {
    type Error = DeviceSetError;

    fn next_due(&self) -> Option<Nanos> {
        Injector::next_due(self.sim)
    }

    fn poll_state(&mut self, now: Nanos) -> Result<Option<InjectorState>, DeviceSetError> {
        Ok(Injector::poll_state(self.sim, now)?)
    }

    fn release_needle(&mut self, now: Nanos) -> Result<(), DeviceSetError> {
        Ok(self.sim.release_needle(now)?)
    }
}

impl Carm for DeviceSet<'_> {
    type Error = DeviceSetError;

    fn position(&mut self, now: Nanos, view: u8) -> Result<(), DeviceSetError> {
        self.sim.position(now, view)?;
        if let Some(link) = self.carm.as_deref_mut() {
            link.position(now, view)?;
        }
        Ok(())
    }

    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), DeviceSetError> {
        self.sim.request_image(now, request)?;
        if let Some(link) = self.carm.as_deref_mut() {
            link.request_image(now, request)?;
        }
        Ok(())
    }

    fn next_due(&self) -> Option<Nanos> {
        Carm::next_due(self.sim)
    }

    /// The simulated C-arm's image due now, through the C-arm's link when one is set; the
    /// registration then works on the pixels that came over the wire.
    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, DeviceSetError> {
        let Some(taken) = self.sim.poll_image(now)? else {
            return Ok(None);
        };
        match self.carm.as_deref_mut() {
            None => Ok(Some(taken)),
            Some(link) => {
                let got = link.deliver(taken, now)?;
                if let Some(img) = &got {
                    self.sim.store_delivered(img);
                }
                Ok(got)
            }
        }
    }
}
