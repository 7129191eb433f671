//! Intra-operative 2D/3D registration for Foramen: image preprocessing, the patch
//! gradient-NCC similarity, the CMA-ES optimiser with a Nelder–Mead local refiner, and PnP (EPnP + refinement + RANSAC) with the
//! paired-point 3D/3D fit.
//!
//! Deterministic by construction: every random number comes from a seeded RNG passed in, and
//! parallel evaluation reduces in a fixed order, so results do not depend on the thread count.
#![forbid(unsafe_code)]

pub mod cmaes;
pub mod engine;
pub mod intraop;
pub mod neldermead;
pub mod pipeline;
pub mod pnp;
pub mod preprocess;
pub mod se3;
pub mod similarity;
pub mod workflows;
