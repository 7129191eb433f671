//! The Foramen procedure controller: a deterministic, sans-IO state machine that runs
//! *acquire → register → approach → insert → detach → retract* for every planned target.
//!
//! It must never perform I/O, read a clock, allocate, or panic. Time (`u64` ns) and every
//! device reading arrive as input events through [`Controller::handle_event`] and
//! [`Controller::handle_timeout`]; commands and trace records leave through
//! [`Controller::poll_command`] and [`Controller::poll_trace`]. Because it is a pure function of
//! its inputs, the log of its inputs *is* the procedure, and a replay reproduces every output
//! bit for bit. All transcendental math goes through `libm` (nalgebra `libm-force`), so host and
//! embedded target agree to the bit.
//!
//! Every safety guard is listed in `docs/hazards.md` with its hazard id (H1–H11), threshold
//! ([`config::GuardThresholds`], [`config::RegistrationChecks`]) and tests.
#![no_std]
#![forbid(unsafe_code)]
// `!(x <= limit)` is deliberate throughout: it is true for NaN, so a NaN fails every check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// Joint loops index several parallel 6-arrays; `for i in 0..6` reads best.
#![allow(clippy::needless_range_loop)]

pub mod config;
mod controller;
mod digest;
pub mod event;
pub mod kinematics;
mod linalg;
pub mod output;
pub mod permit;
pub mod phase;

pub use config::{ControllerConfig, Plan, PlanTarget};
pub use controller::{COMMAND_CAPACITY, Controller, EventKind, Route, TRACE_CAPACITY, Timer, route};
pub use event::{Event, Input};
pub use output::{Command, Hazard, Trace};
pub use phase::{Phase, PhaseKind};
