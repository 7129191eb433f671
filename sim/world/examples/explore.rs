use foramen_controller::kinematics::*;
use foramen_geometry::*;
use nalgebra::*;
fn main() {
    let k = Kinematics::nominal(RobotModel::Ur10);
    let tool: Pose<Flange, NeedleTip> = Pose::from_parts(Vector3::new(0.0, 0.0, 200.0), UnitQuaternion::identity());
    for q in [[0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0], [0.0, -1.2, 1.5, -1.9, -1.57, 0.0], [0.3, -1.9, 2.0, -1.7, -1.57, 0.0]] {
        let p = k.tool_pose(&q, &tool);
        let z = p.rotation() * Vector3::z();
        let j = k.jacobian(&q, &tool);
        println!("q={:?} tip={:?} z={:?} w={}", q, p.translation().as_slice(), z.as_slice(), Kinematics::manipulability(&j));
    }
}
