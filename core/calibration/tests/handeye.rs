//! Hand-eye solvers: exact recovery on noise-free data, measured accuracy on noisy data, and
//! every degenerate input rejected with its own error.

use foramen_calibration::handeye::{self, HandEyeError, HandEyeSettings, MotionPairs, RefineMode};
use foramen_geometry::{DeviceMarker, Flange, Frame, Pose, RobotBase, Tracker};
use nalgebra::{Quaternion, Unit, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

fn gauss(rng: &mut StdRng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

fn random_rotation(rng: &mut StdRng) -> UnitQuaternion<f64> {
    UnitQuaternion::new_normalize(Quaternion::new(gauss(rng), gauss(rng), gauss(rng), gauss(rng)))
}

fn random_pose<A: Frame, B: Frame>(rng: &mut StdRng, dist: f64) -> Pose<A, B> {
    let d = random_rotation(rng) * Vector3::x();
    Pose::from_parts(d * dist, random_rotation(rng))
}

fn rotation_about(axis: Vector3<f64>, deg: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), deg.to_radians())
}

type A = Pose<RobotBase, Flange>;
type B = Pose<Tracker, DeviceMarker>;

struct Truth {
    x: Pose<Flange, DeviceMarker>,
    y: Pose<RobotBase, Tracker>,
}

/// `n` stations with flange rotations up to `max_deg` about random axes, exact `B`.
fn stations(seed: u64, n: usize, max_deg: f64) -> (Truth, Vec<A>, Vec<B>) {
    let mut rng = StdRng::seed_from_u64(seed);
    let truth = Truth {
        x: random_pose(&mut rng, 120.0),
        y: random_pose(&mut rng, 1800.0),
    };
    let mut a = Vec::new();
    for _ in 0..n {
        let axis = Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng));
        let deg = rng.random_range(-max_deg..max_deg);
        let t =
            Vector3::new(gauss(&mut rng), gauss(&mut rng), gauss(&mut rng)) * 200.0 + Vector3::new(600.0, 0.0, 400.0);
        a.push(Pose::from_parts(t, rotation_about(axis, deg)));
    }
    let b = exact_b(&truth, &a);
    (truth, a, b)
}

fn exact_b(truth: &Truth, a: &[A]) -> Vec<B> {
    a.iter().map(|ai| truth.y.inverse() * *ai * truth.x).collect()
}

fn assert_close<P: Frame, Q: Frame>(what: &str, est: &Pose<P, Q>, truth: &Pose<P, Q>, tol_mm: f64, tol_rad: f64) {
    let (t, r) = truth.difference(est);
    assert!(t < tol_mm && r < tol_rad, "{what}: {t:.3e} mm, {r:.3e} rad");
}

#[test]
fn noise_free_data_recover_x_and_y_to_1e9_with_every_solver() {
    for seed in 0..5 {
        for pairs in [MotionPairs::AllPairs, MotionPairs::Consecutive] {
            for mode in [RefineMode::AxXb, RefineMode::AxYb] {
                let (truth, a, b) = stations(seed, 12, 40.0);
                let mut settings = HandEyeSettings {
                    pairs,
                    ..HandEyeSettings::default()
                };
                settings.refine.mode = mode;
                let cal = handeye::calibrate(&a, &b, &settings).unwrap();
                let refined = cal.refined.as_ref().unwrap();
                for (name, e) in [
                    ("Park–Martin", &cal.park_martin),
                    ("Daniilidis", &cal.daniilidis),
                    ("refined", refined),
                ] {
                    let what = format!("seed {seed} {pairs:?} {mode:?} {name}");
                    assert_close(&format!("{what} X"), &e.x, &truth.x, 1e-9, 1e-9);
                    assert_close(&format!("{what} Y"), &e.y, &truth.y, 1e-9, 1e-9);
                    assert!(e.pose_residuals.summary.translation_max_mm < 1e-9, "{what}");
                    assert!(e.motion_residuals.summary.rotation_max_deg < 1e-9, "{what}");
                }
                assert!(cal.refine_converged);
            }
        }
    }
}

/// `p` times a body-frame error of the given 3D RMS translation and RMS rotation angle.
fn perturb<P: Frame, Q: Frame>(p: &Pose<P, Q>, rng: &mut StdRng, t_rms: f64, r_rms_deg: f64) -> Pose<P, Q> {
    let st = t_rms / 3f64.sqrt();
    let sr = r_rms_deg.to_radians() / 3f64.sqrt();
    let w = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * sr;
    let t = Vector3::new(gauss(rng), gauss(rng), gauss(rng)) * st;
    *p * Pose::<Q, Q>::from_parts(t, UnitQuaternion::from_scaled_axis(w))
}

#[test]
fn noisy_data_stay_within_the_measured_bounds() {
    // Tracker-like noise on B (0.25 mm 3D RMS, 0.1° RMS), robot-like on A (0.05 mm, 0.01°),
    // 30 stations, rotations up to ±30°. Measured over the 20 seeds of this test's loop
    // (`cargo test -p foramen-calibration --test handeye -- --nocapture`): largest X error
    // 0.153° / 0.777 mm (Park–Martin), 0.036° / 0.656 mm (Daniilidis), 0.032° / 0.365 mm
    // (refined AX = YB). Bounds: about 1.5× those.
    let mut worst = [(0.0_f64, 0.0_f64); 3];
    for seed in 0..20 {
        let (truth, a, b) = stations(100 + seed, 30, 30.0);
        let mut rng = StdRng::seed_from_u64(seed);
        let a: Vec<A> = a.iter().map(|p| perturb(p, &mut rng, 0.05, 0.01)).collect();
        let b: Vec<B> = b.iter().map(|p| perturb(p, &mut rng, 0.25, 0.1)).collect();
        let cal = handeye::calibrate(&a, &b, &HandEyeSettings::default()).unwrap();
        for (k, e) in [&cal.park_martin, &cal.daniilidis, cal.refined.as_ref().unwrap()]
            .iter()
            .enumerate()
        {
            let (t, r) = truth.x.difference(&e.x);
            worst[k].0 = worst[k].0.max(r.to_degrees());
            worst[k].1 = worst[k].1.max(t);
        }
    }
    eprintln!(
        "worst X errors (deg, mm): Park–Martin {:?}, Daniilidis {:?}, refined {:?}",
        worst[0], worst[1], worst[2]
    );
    let bounds = [(0.23, 1.2), (0.055, 1.0), (0.05, 0.55)];
    for (k, (w, b)) in worst.iter().zip(bounds).enumerate() {
        assert!(w.0 < b.0 && w.1 < b.1, "solver {k}: {w:?} vs bound {b:?}");
    }
}

#[test]
fn too_few_poses_and_mismatched_lengths_are_rejected() {
    let (_, a, b) = stations(1, 5, 40.0);
    let s = HandEyeSettings::default();
    assert_eq!(
        handeye::calibrate(&a[..2], &b[..2], &s).unwrap_err(),
        HandEyeError::TooFewPoses { got: 2, needed: 3 }
    );
    assert_eq!(
        handeye::calibrate(&a, &b[..4], &s).unwrap_err(),
        HandEyeError::LengthMismatch { a_len: 5, b_len: 4 }
    );
}

#[test]
fn a_non_finite_pose_is_named_by_list_and_index() {
    let (_, mut a, mut b) = stations(2, 6, 40.0);
    let s = HandEyeSettings::default();
    let bad_b: B = Pose::from_parts(Vector3::new(0.0, f64::NAN, 0.0), UnitQuaternion::identity());
    let orig = b[4];
    b[4] = bad_b;
    assert_eq!(
        handeye::calibrate(&a, &b, &s).unwrap_err(),
        HandEyeError::NonFinite { list: "B", index: 4 }
    );
    b[4] = orig;
    a[1] = Pose::from_parts(Vector3::new(f64::INFINITY, 0.0, 0.0), UnitQuaternion::identity());
    assert_eq!(
        handeye::calibrate(&a, &b, &s).unwrap_err(),
        HandEyeError::NonFinite { list: "A", index: 1 }
    );
}

#[test]
fn rotations_about_one_axis_are_rejected() {
    let (truth, _, _) = stations(3, 3, 40.0);
    let a: Vec<A> = (0..8)
        .map(|i| {
            Pose::from_parts(
                Vector3::new(10.0 * i as f64, 5.0, -3.0 * i as f64),
                rotation_about(Vector3::new(0.2, 0.3, 1.0), 12.0 * i as f64),
            )
        })
        .collect();
    let b = exact_b(&truth, &a);
    match handeye::calibrate(&a, &b, &HandEyeSettings::default()).unwrap_err() {
        HandEyeError::SingleAxis { spread, min_spread } => {
            assert!(spread < 1e-6 && min_spread == 0.05, "{spread}");
        }
        e => panic!("expected SingleAxis, got {e:?}"),
    }
}

#[test]
fn tiny_rotations_are_rejected() {
    let (_, a, b) = stations(4, 10, 0.4);
    match handeye::calibrate(&a, &b, &HandEyeSettings::default()).unwrap_err() {
        HandEyeError::TinyRotations {
            usable,
            needed,
            largest_deg,
            ..
        } => {
            assert!(usable < needed && largest_deg < 2.0, "{usable} {largest_deg}");
        }
        e => panic!("expected TinyRotations, got {e:?}"),
    }
}

#[test]
fn mis_paired_poses_are_rejected() {
    let (_, a, mut b) = stations(5, 8, 40.0);
    b.swap(2, 5);
    assert!(matches!(
        handeye::calibrate(&a, &b, &HandEyeSettings::default()).unwrap_err(),
        HandEyeError::AngleMismatch { .. }
    ));
}

#[test]
fn invalid_settings_are_rejected() {
    let (_, a, b) = stations(6, 5, 40.0);
    let mut s = HandEyeSettings::default();
    s.refine.rotation_scale_mm = 0.0;
    assert!(matches!(
        handeye::calibrate(&a, &b, &s).unwrap_err(),
        HandEyeError::InvalidSettings(_)
    ));
}

#[test]
fn half_turn_motions_keep_daniilidis_exact() {
    // Motions of (almost) 180°, where the quaternion sign is ambiguous.
    let (truth, _, _) = stations(7, 3, 40.0);
    let a: Vec<A> = [
        (Vector3::x(), 0.0),
        (Vector3::x(), 179.99),
        (Vector3::y(), 180.0),
        (Vector3::new(1.0, 1.0, 0.0), 179.9),
        (Vector3::z(), 70.0),
        (Vector3::new(0.0, 1.0, 1.0), 35.0),
    ]
    .iter()
    .enumerate()
    .map(|(i, (axis, deg))| {
        Pose::from_parts(
            Vector3::new(30.0 * i as f64, -20.0, 7.0 * i as f64),
            rotation_about(*axis, *deg),
        )
    })
    .collect();
    let b = exact_b(&truth, &a);
    let cal = handeye::calibrate(&a, &b, &HandEyeSettings::default()).unwrap();
    assert_close("Daniilidis", &cal.daniilidis.x, &truth.x, 1e-9, 1e-9);
    assert_close("refined", &cal.refined.unwrap().x, &truth.x, 1e-9, 1e-9);
}
