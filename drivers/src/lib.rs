//! The device traits the procedure is driven through: a robot ([`Robot`]), an optical tracker
//! ([`Tracker`]), a C-arm ([`Carm`]) and an injector ([`Injector`]).
//!
//! The runtime (the host event loop: `foramen simulate`'s scenario loop today, the real OR's
//! later) reaches every device only through these traits, so that a simulated device and a real
//! one are interchangeable. Readings are the controller's own event types
//! ([`foramen_controller::event`]); time is `u64` nanoseconds on the procedure clock
//! ([`Nanos`]): a driver maps its device's clock onto it and stamps each reading with the time
//! the device measured it. A driver never sees the controller and never decides anything about
//! safety: it reports what the device says (a protective stop is a [`RobotMode`], a hidden
//! marker is a `None` pose, a broken connection is an error whose [`ErrorKind`] the runtime
//! turns into a stale stream) and carries out commands.
//!
//! Each trait has the same shape: `next_due` says when the device will next have something to
//! report (a simulated device knows; a real one returns `None` and is polled when its transport
//! is readable), `poll_*` returns what has arrived by `now`, and commands take `now`.
//!
//! Implementations: the simulated OR (`foramen-sim`); the real protocols (UR RTDE + URScript,
//! NDI Combined API, DICOM C-STORE, OpenIGTLink) live beside these traits, each a sans-I/O
//! codec plus a driver generic over its byte transport ([`transport`]); their emulators are in
//! `foramen-emulators` (`sim/emulators`).
//!
//! [`RobotMode`]: foramen_controller::event::RobotMode
#![forbid(unsafe_code)]

pub mod carm;
pub mod dicom;
pub mod error;
pub mod igtl;
pub mod injector;
pub mod ndi;
pub mod robot;
pub mod tracker;
pub mod transport;
pub mod ur;

pub use carm::{Carm, ImageRequest, XrayImage};
pub use error::{DeviceError, ErrorKind, SimError};
pub use injector::Injector;
pub use robot::Robot;
pub use tracker::Tracker;

/// Time on the procedure clock (ns).
pub type Nanos = u64;
