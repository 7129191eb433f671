//! Needle calibration: exact triangulation on noise-free images, measured accuracy with noise,
//! and the degenerate inputs.

use foramen_calibration::needle::{NeedleError, NeedleObservation, NeedleSettings, calibrate_needle};
use foramen_geometry::{Carm, Device, Point, Pose};
use foramen_imaging::CarmGeometry;
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;

const TIP: [f64; 3] = [0.3, -0.2, 90.0];
const BASE: [f64; 3] = [0.0, 0.0, 40.0];

fn gauss(rng: &mut StdRng) -> f64 {
    rng.sample::<f64, _>(StandardNormal)
}

/// A device pose looking through the housing (device +y along the beam), rotated by up to
/// ±25° per rotation-vector component, 700 mm from the source.
fn pose(rng: &mut StdRng) -> Pose<Carm, Device> {
    let nominal = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::FRAC_PI_2);
    let r = 25f64.to_radians();
    let w = Vector3::new(
        rng.random_range(-r..r),
        rng.random_range(-r..r),
        rng.random_range(-r..r),
    );
    let rot = UnitQuaternion::from_scaled_axis(w) * nominal;
    let centre = Vector3::new(0.0, 0.0, 50.0);
    Pose::from_parts(Vector3::new(0.0, 0.0, 700.0) - rot * centre, rot)
}

fn images(seed: u64, k: usize, noise_px: f64, camera: &CarmGeometry) -> Vec<NeedleObservation> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..k)
        .map(|_| {
            let p = pose(&mut rng);
            let mut px = |q: [f64; 3]| {
                let c = camera.project(&p.transform_point(&Point::from_array(q))).unwrap();
                [c[0] + gauss(&mut rng) * noise_px, c[1] + gauss(&mut rng) * noise_px]
            };
            let tip_px = px(TIP);
            let base_px = px(BASE);
            NeedleObservation {
                tip_px,
                base_px,
                carm_from_device: p,
            }
        })
        .collect()
}

#[test]
fn noise_free_images_give_the_points_to_1e9() {
    let camera = CarmGeometry::cios_fusion();
    for seed in 0..5 {
        let ims = images(seed, 6, 0.0, &camera);
        let cal = calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap();
        let tip_err = cal.tip.position.distance(&Point::from_array(TIP));
        let base_err = cal.base.position.distance(&Point::from_array(BASE));
        assert!(
            tip_err < 1e-9 && base_err < 1e-9,
            "seed {seed}: {tip_err:.3e} {base_err:.3e}"
        );
        assert!(
            cal.tip.residuals_px.iter().all(|r| *r < 1e-6),
            "{:?}",
            cal.tip.residuals_px
        );
        assert!(cal.tip.converged && cal.base.converged);
        let axis = cal.axis().unwrap();
        assert!((axis.direction.u.into_inner() - Vector3::new(0.3, -0.2, 50.0).normalize()).norm() < 1e-9);
    }
}

#[test]
fn noisy_images_stay_within_the_measured_bounds() {
    // 0.5 px marking noise on tip and base (exact device poses), 6 images, 20 seeds: measured
    // (`cargo test -p foramen-calibration --test needle -- --nocapture`) largest mean residual
    // 0.148 mm at the detector, largest 3D tip error 0.173 mm. Bounds about 1.5× those.
    let camera = CarmGeometry::cios_fusion();
    let (mut worst_mean, mut worst_3d) = (0.0_f64, 0.0_f64);
    for seed in 0..20 {
        let ims = images(100 + seed, 6, 0.5, &camera);
        let cal = calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap();
        worst_mean = worst_mean.max(cal.tip.mean_mm).max(cal.base.mean_mm);
        worst_3d = worst_3d.max(cal.tip.position.distance(&Point::from_array(TIP)));
        // The refinement never does worse than the linear start in reprojection.
        let lin: f64 = ims
            .iter()
            .map(|im| {
                let q = camera
                    .project(&im.carm_from_device.transform_point(&cal.tip.linear))
                    .unwrap();
                (q[0] - im.tip_px[0]).powi(2) + (q[1] - im.tip_px[1]).powi(2)
            })
            .sum();
        let refined: f64 = cal.tip.residuals_px.iter().map(|r| r * r).sum();
        assert!(refined <= lin * (1.0 + 1e-12), "{refined} > {lin}");
    }
    eprintln!("worst mean residual {worst_mean:.3} mm, worst 3D tip error {worst_3d:.3} mm");
    assert!(worst_mean < 0.22, "{worst_mean}");
    assert!(worst_3d < 0.26, "{worst_3d}");
}

#[test]
fn too_few_images_are_rejected() {
    let camera = CarmGeometry::cios_fusion();
    let ims = images(1, 5, 0.0, &camera);
    assert_eq!(
        calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap_err(),
        NeedleError::TooFewImages { got: 5, needed: 6 }
    );
    let settings = NeedleSettings {
        min_images: 4,
        ..NeedleSettings::default()
    };
    assert!(calibrate_needle(&camera, &ims, &settings).is_ok());
}

#[test]
fn parallel_rays_are_rejected() {
    let camera = CarmGeometry::cios_fusion();
    let one = images(2, 1, 0.0, &camera)[0];
    let ims = vec![one; 8];
    match calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap_err() {
        NeedleError::ParallelRays { point, spread_deg, .. } => {
            assert_eq!(point, "tip");
            assert!(spread_deg < 1e-6, "{spread_deg}");
        }
        e => panic!("expected ParallelRays, got {e:?}"),
    }
}

#[test]
fn non_finite_inputs_name_the_image() {
    let camera = CarmGeometry::cios_fusion();
    let mut ims = images(3, 6, 0.0, &camera);
    ims[2].base_px[1] = f64::NAN;
    assert_eq!(
        calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap_err(),
        NeedleError::NonFinite {
            index: 2,
            what: "base pixel"
        }
    );
    let mut ims = images(3, 6, 0.0, &camera);
    ims[4].carm_from_device = Pose::from_parts(Vector3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
    assert_eq!(
        calibrate_needle(&camera, &ims, &NeedleSettings::default()).unwrap_err(),
        NeedleError::NonFinite {
            index: 4,
            what: "device pose"
        }
    );
    let mut bad_camera = camera;
    bad_camera.pixel_mm = 0.0;
    assert_eq!(
        calibrate_needle(&bad_camera, &images(3, 6, 0.0, &camera), &NeedleSettings::default()).unwrap_err(),
        NeedleError::InvalidCamera
    );
}
