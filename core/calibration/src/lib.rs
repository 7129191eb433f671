//! System calibration for Foramen (paper §II-B and §III-A): the hand-eye calibrations that tie
//! the injection device model `D` and its optical marker `DF` to the robot and to the C-arm,
//! the needle calibration (eq. 5), the typed chain of frames with its versioned calibration
//! file, and a seeded simulated calibration that reports the paper's eq. 6 check.
//!
//! * [`bb`]: the device pose from BB observations (the hook for a BB detector), by the
//!   existing PnP;
//! * [`detect`]: automatic BB detection in X-ray images (LoG blobs, a sub-pixel sphere fit,
//!   matching to the model by RANSAC over correspondences and PnP);
//! * [`synthetic`]: simulated calibration images (device DRR, background, Poisson noise);
//! * [`handeye`]: `AX = XB` / `AX = YB` — Park–Martin, Daniilidis' dual quaternions and a
//!   joint Levenberg–Marquardt refinement, with degenerate input rejected;
//! * [`needle`]: the needle tip and base in `D` from K ≥ 6 images (ray triangulation, then
//!   reprojection refinement);
//! * [`chain`]: the calibrated chain as typed poses (needle tip in the robot base, in the
//!   C-arm, the eq. 6 prediction);
//! * [`file`](mod@file): [`file::Calibration`], its JSON form and the checks on loading;
//! * [`simulate`]: a simulated calibration with realistic tracker, robot and BB noise, using
//!   the existing PnP (`foramen_registration::pnp`).
#![forbid(unsafe_code)]
// `!(x >= limit)` is deliberate throughout: it is true for NaN, so a NaN fails every check.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// The small dense solvers index several parallel arrays; `for j in k..N` reads best.
#![allow(clippy::needless_range_loop)]

pub mod bb;
pub mod chain;
pub mod detect;
pub mod file;
pub mod handeye;
mod linalg;
pub mod needle;
pub mod simulate;
pub mod synthetic;

pub use bb::{BbObservation, BbPnpSettings};
pub use detect::{DetectError, DetectSettings, Detection, detect_bbs};
pub use file::{Calibration, CalibrationBounds, CalibrationFileError};
pub use handeye::{HandEyeCalibration, HandEyeError, HandEyeSettings, MotionPairs, RefineMode};
pub use needle::{NeedleCalibration, NeedleError, NeedleObservation, NeedleSettings};
pub use simulate::{SimulationReport, SimulationSettings};
