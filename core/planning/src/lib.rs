//! Injection planning: the versioned plan file, interchange with 3D Slicer, and the checks of
//! `foramen plan check` (target in its safety zone, bone clearance of the needle path, needle
//! length, robot reachability), the proposal of targets, trajectories and zones from the
//! segmentation ([`propose`]), review pictures ([`render`]) and the post-operative evaluation
//! ([`evaluate`]).
//!
//! Coordinates are the CT frame, LPS, millimetres, throughout; Slicer files in RAS are converted
//! on import and export ([`slicer`]).
#![forbid(unsafe_code)]

pub mod check;
pub mod edt;
pub mod evaluate;
pub mod plan;
pub mod polytope;
pub mod propose;
pub mod render;
pub mod slicer;

pub use check::{Anatomy, CheckConfig, TargetReport, check_plan};
pub use plan::{PLAN_VERSION, PlanError, PlanFile, Side, Target, Zone};
