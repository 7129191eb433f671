//! The chain of frames: the typed compositions agree with the explicit isometry products.

use foramen_calibration::chain;
use foramen_calibration::simulate::{SimulationSettings, run};
use foramen_geometry::{Carm, Device, DeviceMarker, Flange, Point, Pose, RobotBase, Tracker};
use nalgebra::{UnitQuaternion, Vector3};

fn pose<A: foramen_geometry::Frame, B: foramen_geometry::Frame>(t: [f64; 3], axis: [f64; 3], deg: f64) -> Pose<A, B> {
    let q = UnitQuaternion::from_axis_angle(
        &nalgebra::Unit::new_normalize(Vector3::new(axis[0], axis[1], axis[2])),
        deg.to_radians(),
    );
    Pose::from_parts(Vector3::new(t[0], t[1], t[2]), q)
}

#[test]
fn the_tip_in_the_robot_base_is_the_explicit_product() {
    let cal = run(&SimulationSettings::default()).unwrap().calibration;
    let base_from_flange: Pose<RobotBase, Flange> = pose([400.0, -120.0, 650.0], [0.2, 1.0, -0.4], 37.0);
    let got = chain::tip_in_robot_base(&base_from_flange, &cal);
    let iso =
        base_from_flange.isometry() * cal.flange_from_marker.isometry() * cal.device_from_marker.isometry().inverse();
    let want = iso.transform_point(&cal.needle.tip.coords);
    assert!((got.coords - want).norm() < 1e-12);
    let tracker_from_marker: Pose<Tracker, DeviceMarker> = pose([10.0, 20.0, 1500.0], [1.0, 0.0, 0.3], 80.0);
    let t = chain::tip_in_tracker(&tracker_from_marker, &cal);
    let want = (tracker_from_marker.isometry() * cal.device_from_marker.isometry().inverse())
        .transform_point(&cal.needle.tip.coords);
    assert!((t.coords - want).norm() < 1e-12);
    let np = chain::needle_pose(&cal).unwrap();
    assert!(np.origin().distance(&cal.needle.tip) < 1e-12);
}

#[test]
fn eq6_predicts_the_device_pose_exactly_on_exact_data() {
    let marker_from_device: Pose<DeviceMarker, Device> = pose([60.0, -30.0, 20.0], [0.3, 0.4, 1.0], 110.0);
    let tracker_from_carm: Pose<Tracker, Carm> = pose([-300.0, 900.0, 1200.0], [1.0, -1.0, 0.2], 150.0);
    let carm: Vec<Pose<Carm, Device>> = (0..4)
        .map(|i| {
            pose(
                [5.0 * i as f64, -8.0, 700.0 + i as f64],
                [1.0, i as f64, 0.5],
                90.0 + 7.0 * i as f64,
            )
        })
        .collect();
    let tracker: Vec<Pose<Tracker, DeviceMarker>> = carm
        .iter()
        .map(|c| tracker_from_carm * *c * marker_from_device.inverse())
        .collect();
    let tip = Point::<Device>::new(0.0, 0.0, 90.0);
    for i in 1..4 {
        let p = chain::predict_carm_from_device(&carm[0], &tracker[0], &tracker[i], &marker_from_device);
        assert!(p.transform_point(&tip).distance(&carm[i].transform_point(&tip)) < 1e-9);
        let q = chain::carm_from_device_via_tracker(&tracker_from_carm, &tracker[i], &marker_from_device);
        let (dt, dr) = q.difference(&carm[i]);
        assert!(dt < 1e-9 && dr < 1e-12);
    }
}
