//! The simulated operating room: a UR-10 with a deliberately wrong kinematic model, an optical
//! tracker with noise and latency, an injector with a load cell, a C-arm that answers image
//! requests, and a scripted operator, all driven by one deterministic discrete-event loop.
//!
//! Ground truth lives here and only here: the controller sees what a real one would see (robot
//! joint states, tracker frames, injector readings, image ids, registration results). Every
//! random number comes from a seeded [`rand::rngs::StdRng`]; the seed is part of
//! [`ScenarioConfig`] and is reported with the result.
//!
//! The registration worker is not simulated here yet: [`RegistrationSource::Perfect`] answers a
//! registration request with the true poses (documented as such); the intra-operative 2D/3D
//! registration replaces it.
#![forbid(unsafe_code)]

pub mod calibration;
pub mod world;

pub use world::{
    Fault, Input, RegistrationSource, RunOutcome, Scenario, ScenarioConfig, StepSink, TargetOutcome, TrueChain,
    true_chain,
};
