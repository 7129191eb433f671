//! The paper's simulation study (§III-B, Table I, Fig. 5) on the example CT.
//!
//! Each trial draws, from its own seed: the spine's placement, a deformation (independent
//! rotations of every vertebra about its centroid, uniform in ±5° per axis), the two side views
//! (orbital rotations about the isocentre by 20–25° each side), the injection device's pose and
//! its robot configurations, and the initial estimates (translation 0–10 mm in a uniformly random
//! direction, rotation uniform in ±10° per axis). It simulates the X-rays, runs every
//! workflow, and reports each workflow's errors `δT = T_gt⁻¹ · T_regi` of the objects' reference
//! frames (vertebra centroid frames; the device's rotation centre on the guide tube).
#![forbid(unsafe_code)]

pub mod anatomy;
pub mod report;
pub mod trial;

/// Why the study could not run.
#[derive(Debug, thiserror::Error)]
pub enum StudyError {
    /// The CT, its labels or names table could not be read or used.
    #[error("example CT: {0}")]
    Ct(String),
    /// A registration failed to set up or run.
    #[error("trial {trial}, {workflow}: {source}")]
    Registration {
        /// Trial index.
        trial: usize,
        /// Workflow name.
        workflow: &'static str,
        /// The registration's error.
        source: foramen_registration::engine::RegistrationError,
    },
    /// Bad study settings.
    #[error("study settings: {0}")]
    Settings(String),
    /// Writing results failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
}
