//! Algebraic laws of typed poses, as proptests (nalgebra-style, with tolerances).

use foramen_geometry::{Carm, ConvexZone, Device, DeviceMarker, HalfSpace, Line, Point, Pose, RawPose, Tracker};
use nalgebra::{UnitQuaternion, Vector3};
use proptest::prelude::*;

fn pose<A: foramen_geometry::Frame, B: foramen_geometry::Frame>() -> impl Strategy<Value = Pose<A, B>> {
    (
        prop::array::uniform3(-500.0f64..500.0),
        prop::array::uniform3(-3.2f64..3.2),
    )
        .prop_map(|(t, r)| Pose::from_parts(Vector3::from(t), UnitQuaternion::from_scaled_axis(Vector3::from(r))))
}

fn point<F: foramen_geometry::Frame>() -> impl Strategy<Value = Point<F>> {
    prop::array::uniform3(-1000.0f64..1000.0).prop_map(Point::from_array)
}

const EPS: f64 = 1e-9;

proptest! {
    #[test]
    fn inverse_composed_with_pose_is_identity(p in pose::<Carm, Device>(), x in point::<Device>()) {
        let back = p.inverse() * (p * x);
        prop_assert!(back.distance(&x) < EPS * 1e3);
        let id: Pose<Device, Device> = p.inverse() * p;
        let (mm, rad) = id.difference(&Pose::identity());
        prop_assert!(mm < EPS * 1e3 && rad < EPS);
    }

    #[test]
    fn composition_is_associative(
        a in pose::<Tracker, Carm>(), b in pose::<Carm, Device>(), c in pose::<Device, DeviceMarker>(),
        x in point::<DeviceMarker>(),
    ) {
        let left = (a * b) * c;
        let right = a * (b * c);
        let (mm, rad) = left.difference(&right);
        prop_assert!(mm < 1e-9 * 1e3 && rad < 1e-9);
        prop_assert!((left * x).distance(&(a * (b * (c * x)))) < 1e-6);
    }

    #[test]
    fn transforming_points_preserves_distances(p in pose::<Carm, Device>(), x in point::<Device>(), y in point::<Device>()) {
        let d0 = x.distance(&y);
        let d1 = (p * x).distance(&(p * y));
        prop_assert!((d0 - d1).abs() < 1e-9 * (1.0 + d0));
    }

    #[test]
    fn array_form_is_the_raw_form(p in pose::<Carm, Device>()) {
        let a = p.to_array();
        let r = p.to_raw();
        prop_assert_eq!(&a[..3], &r.translation[..]);
        prop_assert_eq!(&a[3..], &r.rotation_wxyz[..]);
        let back = RawPose::<Carm, Device>::new([a[0], a[1], a[2]], [a[3], a[4], a[5], a[6]]).validate().unwrap();
        let (mm, rad) = p.difference(&back);
        prop_assert!(mm < 1e-9 && rad < 1e-9);
    }

    #[test]
    fn raw_round_trip_is_exact_enough(p in pose::<Carm, Device>()) {
        let q = p.to_raw().validate().unwrap();
        let (mm, rad) = p.difference(&q);
        prop_assert!(mm < 1e-9 && rad < 1e-9);
        let bytes = postcard::to_stdvec(&p).unwrap();
        let r: Pose<Carm, Device> = postcard::from_bytes(&bytes).unwrap();
        prop_assert_eq!(r, q);
    }

    #[test]
    fn zones_transform_with_their_points(p in pose::<Carm, Device>(), x in point::<Device>()) {
        let z = ConvexZone::<Device>::axis_box(Point::new(-10.0, -20.0, -30.0), Point::new(10.0, 20.0, 30.0));
        let zt = z.transformed(&p);
        prop_assert!((z.signed_depth(&x) - zt.signed_depth(&(p * x))).abs() < 1e-6);
    }

    #[test]
    fn line_decomposes_points(e in point::<Carm>(), t in point::<Carm>(), x in point::<Carm>()) {
        prop_assume!(e.distance(&t) > 1.0);
        let l = Line::new(e, t, 1.0).unwrap();
        let depth = l.depth_of(&x);
        let lat = l.lateral_distance(&x);
        let foot = l.point_at(depth);
        prop_assert!((foot.distance(&x) - lat).abs() < 1e-6);
    }
}

#[test]
fn invalid_raw_poses_are_rejected() {
    let nan = RawPose::<Carm, Device>::new([f64::NAN, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]);
    assert_eq!(nan.validate(), Err(foramen_geometry::PoseError::NonFinite));
    let long = RawPose::<Carm, Device>::new([0.0; 3], [1.1, 0.0, 0.0, 0.0]);
    assert!(matches!(
        long.validate(),
        Err(foramen_geometry::PoseError::NonUnitQuaternion { .. })
    ));
}

#[test]
fn zone_containment_on_a_tetrahedron() {
    use foramen_geometry::Direction;
    let o = Point::<Carm>::origin();
    let faces = [
        HalfSpace::through(o, Direction::try_new(Vector3::new(-1.0, 0.0, 0.0), 1e-9).unwrap()),
        HalfSpace::through(o, Direction::try_new(Vector3::new(0.0, -1.0, 0.0), 1e-9).unwrap()),
        HalfSpace::through(o, Direction::try_new(Vector3::new(0.0, 0.0, -1.0), 1e-9).unwrap()),
        HalfSpace::through(
            Point::new(10.0, 0.0, 0.0),
            Direction::try_new(Vector3::new(1.0, 1.0, 1.0), 1e-9).unwrap(),
        ),
    ];
    let z = ConvexZone::new(&faces).unwrap();
    assert!(z.contains_with_margin(&Point::new(1.0, 1.0, 1.0), 0.5));
    assert!(!z.contains_with_margin(&Point::new(6.0, 6.0, 1.0), 0.0));
    assert!((z.signed_depth(&Point::new(1.0, 1.0, 1.0)) + 1.0).abs() < 1e-12);
    assert!(ConvexZone::<Carm>::new(&faces[..3]).is_err());
}
