//! The calibrated chain of frames (paper Fig. 3a) as typed poses.
//!
//! ```text
//! RobotBase ←(forward kinematics)− Flange ←(flange_from_marker)− DF ←(device_from_marker⁻¹)− D ∋ tip, base
//! Tracker ←(tracker measurement)− DF
//! Carm ←(registration / PnP)− D
//! ```
//!
//! Every function here is a composition of [`Pose`]s, so a frame mix-up does not compile.

use foramen_geometry::{Carm, Device, DeviceMarker, Flange, NeedleTip, Point, Pose, RobotBase, Tracker};

use crate::file::Calibration;

/// `T^{Flange}_D`: the device model in the flange frame.
#[must_use]
pub fn flange_from_device(cal: &Calibration) -> Pose<Flange, Device> {
    cal.flange_from_marker * cal.device_from_marker.inverse()
}

/// `T^{RB}_D` for a flange pose `T^{RB}_{Flange}` (forward kinematics).
#[must_use]
pub fn base_from_device(base_from_flange: &Pose<RobotBase, Flange>, cal: &Calibration) -> Pose<RobotBase, Device> {
    *base_from_flange * flange_from_device(cal)
}

/// The needle tip in the robot base for a flange pose.
#[must_use]
pub fn tip_in_robot_base(base_from_flange: &Pose<RobotBase, Flange>, cal: &Calibration) -> Point<RobotBase> {
    base_from_device(base_from_flange, cal).transform_point(&cal.needle.tip)
}

/// `T^{Tracker}_D` for a tracked marker pose `T^{Tracker}_{DF}`.
#[must_use]
pub fn tracker_from_device(
    tracker_from_marker: &Pose<Tracker, DeviceMarker>,
    cal: &Calibration,
) -> Pose<Tracker, Device> {
    *tracker_from_marker * cal.device_from_marker.inverse()
}

/// The needle tip in the tracker frame for a tracked marker pose.
#[must_use]
pub fn tip_in_tracker(tracker_from_marker: &Pose<Tracker, DeviceMarker>, cal: &Calibration) -> Point<Tracker> {
    tracker_from_device(tracker_from_marker, cal).transform_point(&cal.needle.tip)
}

/// The needle tip in the C-arm frame for a device pose `T^{Carm}_D` (registration or PnP).
#[must_use]
pub fn tip_in_carm(carm_from_device: &Pose<Carm, Device>, cal: &Calibration) -> Point<Carm> {
    carm_from_device.transform_point(&cal.needle.tip)
}

/// The needle's pose `T^D_{Tip}` from the calibrated tip and base: origin at the tip, +z from
/// the base towards the tip (roll: the shortest arc from the device z axis). `None` when tip and
/// base coincide.
#[must_use]
pub fn needle_pose(cal: &Calibration) -> Option<Pose<Device, NeedleTip>> {
    let d = cal.needle.tip.coords - cal.needle.base.coords;
    let n = d.norm();
    if !(n > 1e-9) {
        return None;
    }
    let axis = foramen_imaging::device::NeedleAxis {
        entry: cal.needle.base,
        direction: foramen_geometry::Direction::from_unit(nalgebra::Unit::new_unchecked(d / n)),
    };
    Some(axis.needle_pose(n))
}

/// The paper's eq. 6: the device pose in the C-arm at station `i` predicted through the
/// hand-eye chain from a reference station 0 (C-arm and tracker static):
///
/// ```text
/// (T^{Carm}_D)_i = (T^{Carm}_D)_0 · (T^{DF}_D)⁻¹ · (T^{Tracker}_{DF})_0⁻¹ · (T^{Tracker}_{DF})_i · T^{DF}_D
/// ```
#[must_use]
pub fn predict_carm_from_device(
    reference_carm_from_device: &Pose<Carm, Device>,
    reference_tracker_from_marker: &Pose<Tracker, DeviceMarker>,
    tracker_from_marker: &Pose<Tracker, DeviceMarker>,
    marker_from_device: &Pose<DeviceMarker, Device>,
) -> Pose<Carm, Device> {
    *reference_carm_from_device
        * marker_from_device.inverse()
        * reference_tracker_from_marker.inverse()
        * *tracker_from_marker
        * *marker_from_device
}

/// The device pose in the C-arm predicted through an estimated `Y = T^{Tracker}_{Carm}`
/// instead of a reference station: `Y⁻¹ · (T^{Tracker}_{DF})_i · T^{DF}_D`.
#[must_use]
pub fn carm_from_device_via_tracker(
    tracker_from_carm: &Pose<Tracker, Carm>,
    tracker_from_marker: &Pose<Tracker, DeviceMarker>,
    marker_from_device: &Pose<DeviceMarker, Device>,
) -> Pose<Carm, Device> {
    tracker_from_carm.inverse() * *tracker_from_marker * *marker_from_device
}

/// One hand-eye station of the device calibration: the device pose from PnP and the tracked
/// marker pose, taken together.
pub type Station = (Pose<Carm, Device>, Pose<Tracker, DeviceMarker>);

/// The eq. 6 check over stations `(T^{Carm}_D from PnP, T^{Tracker}_{DF})`: for each station
/// `i ≥ 1`, the distance (mm) between `tip` carried through the chain from station 0
/// ([`predict_carm_from_device`]) and `tip` through station `i`'s PnP pose. Station 0 is the
/// reference (its distance is 0 by construction) and is left out; fewer than two stations give
/// an empty list.
#[must_use]
pub fn eq6_tip_errors(
    stations: &[Station],
    marker_from_device: &Pose<DeviceMarker, Device>,
    tip: &Point<Device>,
) -> Vec<f64> {
    let Some((carm0, tracker0)) = stations.first() else {
        return Vec::new();
    };
    stations[1..]
        .iter()
        .map(|(carm, tracker)| {
            let predicted = predict_carm_from_device(carm0, tracker0, tracker, marker_from_device);
            predicted.transform_point(tip).distance(&carm.transform_point(tip))
        })
        .collect()
}
