//! The simulated operating room: a UR-10 with a deliberately wrong kinematic model, an optical
//! tracker with noise and latency, an injector with a load cell, a C-arm that answers image
//! requests, and a scripted operator, all driven by one deterministic discrete-event loop.
//!
//! Ground truth lives here and only here: the controller sees what a real one would see (robot
//! joint states, tracker frames, injector readings, image ids, registration results). Every
//! random number comes from a seeded [`rand::rngs::StdRng`]; the seed is part of
//! [`ScenarioConfig`] and is reported with the result.
//!
//! Registration: [`RegistrationSource::Perfect`] answers a registration request with the true
//! poses (documented as such, to test the controller in isolation);
//! [`RegistrationSource::Pipeline`] ([`Scenario::with_pipeline`]) runs the real intra-operative
//! 2D/3D registration ([`pipeline`]) on X-rays the simulated C-arm ([`carm`]) renders of the
//! example CT and the injector model, from an input that holds no ground truth.
//!
//! Devices: the simulated UR-10, tracker, injector and C-arm ([`SimDevices`]) implement the
//! device traits of [`foramen_drivers`]; the scenario loop reaches them only through those
//! traits, with the configured [`Fault`]s injected by a wrapper over the traits ([`Faulty`]).
#![forbid(unsafe_code)]

pub mod calibration;
pub mod carm;
pub mod pipeline;
pub mod world;

pub use world::{
    CarmLink, DeviceSet, DeviceSetError, DisplayCounts, DisplayLink, ErrorBudget, ExpectedEnd, Fault, FaultRecord,
    FaultScenario, FaultState, Faulty, GATE_JITTER_NS, Input, LinkError, MOUNT_RAD, MOUNT_SD_RAD, NEEDLE_PERIOD_NS,
    NeedleDeflection, ObjectError, Observations, OperatingRoom, OrSettings, RegistrationReport, RegistrationSource,
    RelativeOffset, RespiratoryGate, RobotLink, RunOutcome, SCALE_SD, Scenario, ScenarioConfig, SimDevices,
    SlicerDisplay, StepSink, TargetOutcome, TrackerLink, TrueChain, true_chain,
};
