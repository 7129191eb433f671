//! The procedure controller.
#![no_std]
#![forbid(unsafe_code)]

pub mod kinematics;
