//! Typed coordinate frames for Foramen: poses, points, directions, lines and convex zones.
//!
//! Every geometric quantity says which frame it lives in. A [`Pose<To, From>`] is the rigid
//! transform `T^To_From` that maps coordinates expressed in `From` into `To` (read it as
//! "`To` from `From`"), so `Pose<Carm, Device>` is the paper's `T^Carm_D`. Composition only
//! type-checks where the frames chain (`Pose<A, B> * Pose<B, C> = Pose<A, C>`), and
//! [`Pose::inverse`] swaps the parameters, so confusing `T^DF_D` with `T^D_DF` is a compile error.
//!
//! Lengths are millimetres and angles radians everywhere in Foramen; the unit newtypes in
//! [`units`] are used where values cross module boundaries.
//!
//! This crate is `no_std`, never allocates, and uses `libm` (through nalgebra's `libm-force`) for
//! every transcendental function so that its results are bit-identical on the host and on the
//! embedded target.
#![no_std]
#![forbid(unsafe_code)]

pub mod frame;
pub mod line;
pub mod point;
pub mod pose;
pub mod units;
pub mod zone;

pub use frame::{
    Carm, CarmView, Ct, Device, DeviceMarker, Flange, Frame, NeedleTip, PatientRef, RobotBase, Tracker, Vertebra, Voxel,
};
pub use line::Line;
pub use point::{Direction, Point, Vector};
pub use pose::{Pose, PoseError, RawPose};
pub use units::{Degrees, Millimetres, Nanos, Radians};
pub use zone::{ConvexZone, HalfSpace, ZoneError};

/// nalgebra, re-exported so that dependants use the same version.
pub use nalgebra;
