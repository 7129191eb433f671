//! Tests of the PnP solvers and the paired-point fit against analytic ground truth: BB-like
//! points in a 60 mm box, 600–900 mm from the source of a CIOS Fusion C-arm (1536², 0.194 mm,
//! SDD 1020 mm), projected exactly, with 0.5 px Gaussian noise, and with gross outliers.
//!
//! The accuracy bounds below were measured on these seeded scenes (run with `--nocapture` to
//! see the measured values) and set with a margin of about 2×.

use foramen_geometry::{Carm, Device, Frame, Point, Pose, Tracker};
use foramen_imaging::CarmGeometry;
use foramen_registration::pnp::{
    Degeneracy, PnpError, PnpResult, RansacSettings, RefineSettings, RigidFitError, epnp, refine_pose,
    reprojection_errors, rigid_fit, solve_pnp, solve_pnp_ransac,
};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, StandardNormal};

// ------------------------------------------------------------------------------------ helpers

fn camera() -> CarmGeometry {
    CarmGeometry::cios_fusion()
}

fn gauss(rng: &mut StdRng) -> f64 {
    StandardNormal.sample(rng)
}

fn random_rotation(rng: &mut StdRng) -> UnitQuaternion<f64> {
    let q = Quaternion::new(gauss(rng), gauss(rng), gauss(rng), gauss(rng));
    UnitQuaternion::new_normalize(q)
}

/// A random pose 600–900 mm from the source (any orientation) and `n` points in a 60 mm box
/// (flat at z = 0 when `planar`), all of which project inside the image.
fn scene(rng: &mut StdRng, n: usize, planar: bool) -> (Pose<Carm, Device>, Vec<Point<Device>>) {
    let g = camera();
    loop {
        let t = Vector3::new(
            rng.random_range(-30.0..30.0),
            rng.random_range(-30.0..30.0),
            rng.random_range(600.0..900.0),
        );
        let pose = Pose::from_parts(t, random_rotation(rng));
        let pts: Vec<Point<Device>> = (0..n)
            .map(|_| {
                let z = if planar { 0.0 } else { rng.random_range(-30.0..30.0) };
                Point::new(rng.random_range(-30.0..30.0), rng.random_range(-30.0..30.0), z)
            })
            .collect();
        let inside = pts.iter().all(|p| {
            g.project(&pose.transform_point(p))
                .is_some_and(|q| q.iter().all(|c| (0.0..=1535.0).contains(c)))
        });
        if inside {
            return (pose, pts);
        }
    }
}

/// Exact projections plus `sigma` px of Gaussian noise per coordinate.
fn project(pose: &Pose<Carm, Device>, pts: &[Point<Device>], sigma: f64, rng: &mut StdRng) -> Vec<[f64; 2]> {
    pts.iter()
        .map(|p| {
            let q = camera().project(&pose.transform_point(p)).expect("in front");
            [q[0] + sigma * gauss(rng), q[1] + sigma * gauss(rng)]
        })
        .collect()
}

/// Replaces the pixels at `which` by uniform random pixels at least 50 px from the truth.
fn corrupt(px: &mut [[f64; 2]], which: &[usize], rng: &mut StdRng) {
    for &i in which {
        loop {
            let q = [rng.random_range(0.0..1535.0), rng.random_range(0.0..1535.0)];
            if (q[0] - px[i][0]).hypot(q[1] - px[i][1]) > 50.0 {
                px[i] = q;
                break;
            }
        }
    }
}

fn err(truth: &Pose<Carm, Device>, got: &Pose<Carm, Device>) -> (f64, f64) {
    truth.difference(got)
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

fn max(v: &[f64]) -> f64 {
    v.iter().copied().fold(0.0, f64::max)
}

fn defaults() -> RefineSettings {
    RefineSettings::default()
}

fn assert_bit_identical<F: Frame>(a: &PnpResult<F>, b: &PnpResult<F>) {
    let bits = |r: &PnpResult<F>| {
        let raw = r.pose.to_raw();
        let mut v: Vec<u64> = raw
            .translation
            .iter()
            .chain(&raw.rotation_wxyz)
            .map(|x| x.to_bits())
            .collect();
        v.extend(r.residuals_px.iter().map(|x| x.to_bits()));
        v.push(r.rms_px.to_bits());
        v
    };
    assert_eq!(bits(a), bits(b));
    assert_eq!(a.inliers, b.inliers);
    assert_eq!(
        (a.ransac_iterations, a.refine_iterations, a.converged, a.seed),
        (b.ransac_iterations, b.refine_iterations, b.converged, b.seed)
    );
}

// ------------------------------------------------------------------------------ noise-free

#[test]
fn noise_free_points_give_the_pose_to_machine_precision() {
    let g = camera();
    for planar in [false, true] {
        let mut rng = StdRng::seed_from_u64(if planar { 11 } else { 10 });
        let (mut raw, mut refined, mut iters) = ((0.0f64, 0.0f64), (0.0f64, 0.0f64), 0);
        for _ in 0..200 {
            let (truth, pts) = scene(&mut rng, 8, planar);
            let px = project(&truth, &pts, 0.0, &mut rng);
            let e = err(&truth, &epnp(&g, &pts, &px).unwrap());
            raw = (raw.0.max(e.0), raw.1.max(e.1));
            let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
            let e = err(&truth, &r.pose);
            refined = (refined.0.max(e.0), refined.1.max(e.1));
            iters = iters.max(r.refine_iterations);
            assert!(r.converged);
            assert!(r.inliers.iter().all(|&b| b) && r.num_inliers == 8);
            assert_eq!((r.ransac_iterations, r.seed), (0, None));
            assert!(max(&r.residuals_px) < 1e-9, "{:?}", r.residuals_px);
        }
        println!("planar={planar}: EPnP alone max {raw:?} (mm, rad); refined max {refined:?}; ≤{iters} LM iterations");
        assert!(raw.0 < 1e-8 && raw.1 < 1e-10, "EPnP {raw:?}");
        assert!(refined.0 <= 1e-9 && refined.1 <= 1e-9, "refined {refined:?}");
    }
}

#[test]
fn minimal_and_nearly_planar_configurations_are_exact_too() {
    let g = camera();
    // (points, half-thickness of the box in mm): four points (EPnP's N = 4 relinearisation, or
    // planar), five, and nearly planar sets in each EPnP regime.
    for (n, half) in [(4, 30.0), (4, 0.0), (5, 30.0), (8, 0.5), (8, 1e-6), (8, 1e-10)] {
        let mut rng = StdRng::seed_from_u64(12);
        let mut worst = (0.0f64, 0.0f64);
        for _ in 0..100 {
            let (truth, mut pts) = scene(&mut rng, n, true);
            for p in &mut pts {
                p.coords.z = if half > 0.0 {
                    rng.random_range(-half..=half)
                } else {
                    0.0
                };
            }
            let px = project(&truth, &pts, 0.0, &mut rng);
            let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
            let e = err(&truth, &r.pose);
            worst = (worst.0.max(e.0), worst.1.max(e.1));
        }
        println!("n={n}, ±{half} mm: refined max {worst:?}");
        assert!(worst.0 <= 1e-9 && worst.1 <= 1e-9, "n={n} ±{half}: {worst:?}");
    }
}

#[test]
fn a_downsampled_detector_gives_the_same_pose() {
    let g = camera().downsampled(0.25);
    let mut rng = StdRng::seed_from_u64(13);
    for _ in 0..20 {
        let (truth, pts) = scene(&mut rng, 8, false);
        let px: Vec<[f64; 2]> = pts
            .iter()
            .map(|p| g.project(&truth.transform_point(p)).unwrap())
            .collect();
        let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
        let e = err(&truth, &r.pose);
        assert!(e.0 <= 1e-9 && e.1 <= 1e-9, "{e:?}");
    }
}

// ----------------------------------------------------------------------------------- noise

#[test]
fn half_pixel_noise_non_planar_stays_within_bounds() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(20);
    let (mut mm, mut rad, mut rms) = (vec![], vec![], vec![]);
    for _ in 0..300 {
        let (truth, pts) = scene(&mut rng, 8, false);
        let px = project(&truth, &pts, 0.5, &mut rng);
        let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
        assert!(r.converged);
        let e = err(&truth, &r.pose);
        mm.push(e.0);
        rad.push(e.1);
        rms.push(r.rms_px);
    }
    let mean_rms = rms.iter().sum::<f64>() / rms.len() as f64;
    println!(
        "8 points, 0.5 px: translation median {:.3} max {:.3} mm; rotation median {:.5} max {:.5} rad; \
         RMS mean {mean_rms:.3} max {:.3} px",
        median(mm.clone()),
        max(&mm),
        median(rad.clone()),
        max(&rad),
        max(&rms)
    );
    assert!(median(mm.clone()) < 1.2 && max(&mm) < 7.0);
    assert!(median(rad.clone()) < 0.005 && max(&rad) < 0.03);
    // Per-point errors are 2-D: 16 residuals, 6 parameters, E[RMS²] = 2 · 0.25 · 10/16 px²,
    // i.e. RMS ≈ 0.56 px.
    assert!(
        (0.45..0.65).contains(&mean_rms) && max(&rms) < 1.2,
        "{mean_rms} {}",
        max(&rms)
    );
}

#[test]
fn half_pixel_noise_planar_finds_the_better_branch_of_the_ambiguity() {
    // A small planar target has two poses that explain noisy pixels about equally well (the
    // planar flip); the solver must return the better one, and is then at least as close to
    // the pixels as the local minimum next to the truth.
    let g = camera();
    let mut rng = StdRng::seed_from_u64(21);
    let (mut mm, mut rad) = (vec![], vec![]);
    for _ in 0..300 {
        let (truth, pts) = scene(&mut rng, 8, true);
        let px = project(&truth, &pts, 0.5, &mut rng);
        let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
        let near_truth = refine_pose(&g, &pts, &px, &truth, &defaults()).unwrap();
        assert!(
            r.rms_px <= near_truth.rms_px + 1e-9,
            "{} > {}",
            r.rms_px,
            near_truth.rms_px
        );
        let e = err(&truth, &r.pose);
        mm.push(e.0);
        rad.push(e.1);
    }
    println!(
        "planar 8 points, 0.5 px: translation median {:.3} max {:.3} mm; rotation median {:.5} max {:.4} rad",
        median(mm.clone()),
        max(&mm),
        median(rad.clone()),
        max(&rad)
    );
    assert!(median(mm) < 1.6);
    assert!(median(rad) < 0.008);
}

// ---------------------------------------------------------------------------------- RANSAC

#[test]
fn ransac_rejects_thirty_percent_gross_outliers() {
    let g = camera();
    for (n, outliers) in [(20usize, vec![0usize, 3, 6, 9, 12, 15]), (10, vec![1, 4, 8])] {
        let mut rng = StdRng::seed_from_u64(30 + n as u64);
        let (mut worst, mut iters) = ((0.0f64, 0.0f64), 0);
        for trial in 0..100u64 {
            let (truth, pts) = scene(&mut rng, n, false);
            let mut px = project(&truth, &pts, 0.5, &mut rng);
            corrupt(&mut px, &outliers, &mut rng);
            let r = solve_pnp_ransac(&g, &pts, &px, &RansacSettings::with_seed(trial)).unwrap();
            let expected: Vec<bool> = (0..n).map(|i| !outliers.contains(&i)).collect();
            assert_eq!(r.inliers, expected, "trial {trial}: residuals {:?}", r.residuals_px);
            assert_eq!(r.num_inliers, n - outliers.len());
            assert_eq!(r.seed, Some(trial));
            assert!(r.ransac_iterations >= 1 && r.ransac_iterations <= 500);
            for &i in &outliers {
                assert!(r.residuals_px[i] > 10.0);
            }
            let e = err(&truth, &r.pose);
            worst = (worst.0.max(e.0), worst.1.max(e.1));
            iters = iters.max(r.ransac_iterations);
        }
        println!(
            "RANSAC {n} points, {} outliers, 0.5 px: max {worst:?} (mm, rad), ≤{iters} iterations",
            outliers.len()
        );
        assert!(worst.0 < 8.0 && worst.1 < 0.03, "{worst:?}");
    }
}

#[test]
fn ransac_without_noise_is_exact_despite_outliers() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(32);
    for trial in 0..50u64 {
        let (truth, pts) = scene(&mut rng, 12, false);
        let mut px = project(&truth, &pts, 0.0, &mut rng);
        corrupt(&mut px, &[2, 5, 7, 11], &mut rng);
        let r = solve_pnp_ransac(&g, &pts, &px, &RansacSettings::with_seed(trial)).unwrap();
        let e = err(&truth, &r.pose);
        assert!(e.0 <= 1e-9 && e.1 <= 1e-9, "trial {trial}: {e:?}");
        assert_eq!(r.num_inliers, 8);
    }
}

#[test]
fn ransac_catches_two_swapped_bb_labels() {
    // Eight BBs, two of them mislabelled (their pixels swapped): both are outliers.
    let g = camera();
    let mut rng = StdRng::seed_from_u64(33);
    for trial in 0..50u64 {
        let (truth, pts) = scene(&mut rng, 8, false);
        let mut px = project(&truth, &pts, 0.5, &mut rng);
        if (px[2][0] - px[5][0]).hypot(px[2][1] - px[5][1]) < 50.0 {
            continue;
        }
        px.swap(2, 5);
        let r = solve_pnp_ransac(&g, &pts, &px, &RansacSettings::with_seed(trial)).unwrap();
        let flagged: Vec<usize> = (0..8).filter(|&i| !r.inliers[i]).collect();
        assert_eq!(flagged, vec![2, 5], "trial {trial}");
    }
}

#[test]
fn ransac_with_every_sample_size_and_no_early_stop() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(34);
    let (truth, pts) = scene(&mut rng, 16, false);
    let mut px = project(&truth, &pts, 0.5, &mut rng);
    corrupt(&mut px, &[0, 5, 10, 15], &mut rng);
    for sample_size in 4..=7 {
        let mut s = RansacSettings::with_seed(5);
        s.sample_size = sample_size;
        s.min_inliers = sample_size.max(6);
        s.confidence = 1.0;
        s.max_iterations = 60;
        let r = solve_pnp_ransac(&g, &pts, &px, &s).unwrap();
        assert_eq!(r.ransac_iterations, 60);
        assert_eq!(r.num_inliers, 12, "sample size {sample_size}");
        let e = err(&truth, &r.pose);
        assert!(e.0 < 5.0 && e.1 < 0.02, "{e:?}");
    }
}

// ---------------------------------------------------------------------------- determinism

#[test]
fn the_same_seed_gives_a_bit_identical_result() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(40);
    let (truth, pts) = scene(&mut rng, 20, false);
    let mut px = project(&truth, &pts, 0.5, &mut rng);
    corrupt(&mut px, &[1, 2, 3, 10, 11, 19], &mut rng);
    let s = RansacSettings::with_seed(0xC105_F05E);
    let a = solve_pnp_ransac(&g, &pts, &px, &s).unwrap();
    let b = solve_pnp_ransac(&g, &pts, &px, &s).unwrap();
    assert_bit_identical(&a, &b);
    assert_eq!(a.seed, Some(0xC105_F05E));
    // Another seed draws other samples but finds the same consensus.
    let c = solve_pnp_ransac(&g, &pts, &px, &RansacSettings::with_seed(1)).unwrap();
    assert_eq!(c.seed, Some(1));
    assert_eq!(c.inliers, a.inliers);
    // The deterministic solvers too.
    let d = solve_pnp(&g, &pts[4..], &px[4..], &defaults()).unwrap();
    let e = solve_pnp(&g, &pts[4..], &px[4..], &defaults()).unwrap();
    assert_bit_identical(&d, &e);
}

// ---------------------------------------------------------------------------- the API

#[test]
fn residuals_match_reprojection_errors() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(50);
    let (truth, pts) = scene(&mut rng, 10, false);
    let px = project(&truth, &pts, 0.5, &mut rng);
    let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
    let e = reprojection_errors(&g, &r.pose, &pts, &px);
    for (a, b) in e.iter().zip(&r.residuals_px) {
        assert!((a - b).abs() < 1e-9);
    }
    let rms = (e.iter().map(|x| x * x).sum::<f64>() / e.len() as f64).sqrt();
    assert!((rms - r.rms_px).abs() < 1e-9);
    // Behind the source: infinite error.
    let behind = Pose::<Carm, Device>::from_parts(Vector3::new(0.0, 0.0, -700.0), UnitQuaternion::identity());
    assert!(
        reprojection_errors(&g, &behind, &pts, &px)
            .iter()
            .all(|e| e.is_infinite())
    );
}

#[test]
fn refinement_from_a_perturbed_pose_converges() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(51);
    for _ in 0..50 {
        let (truth, pts) = scene(&mut rng, 8, false);
        let px = project(&truth, &pts, 0.0, &mut rng);
        let nudge = Pose::<Carm, Carm>::from_parts(
            Vector3::new(5.0, -5.0, 40.0),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.05, -0.05, 0.1)),
        );
        let r = refine_pose(&g, &pts, &px, &(nudge * truth), &defaults()).unwrap();
        let e = err(&truth, &r.pose);
        assert!(r.converged && e.0 <= 1e-9 && e.1 <= 1e-9, "{e:?}");
    }
}

#[test]
fn every_error_variant() {
    let g = camera();
    let mut rng = StdRng::seed_from_u64(60);
    let (truth, pts) = scene(&mut rng, 8, false);
    let px = project(&truth, &pts, 0.0, &mut rng);
    let s = defaults();

    assert_eq!(
        solve_pnp(&g, &pts[..3], &px[..3], &s),
        Err(PnpError::TooFewPoints { got: 3, needed: 4 })
    );
    assert_eq!(
        epnp(&g, &pts[..3], &px[..3]),
        Err(PnpError::TooFewPoints { got: 3, needed: 4 })
    );
    assert_eq!(
        solve_pnp(&g, &pts, &px[..7], &s),
        Err(PnpError::LengthMismatch { points: 8, pixels: 7 })
    );

    let mut bad = pts.clone();
    bad[2].coords.y = f64::NAN;
    assert_eq!(solve_pnp(&g, &bad, &px, &s), Err(PnpError::NonFinite { index: 2 }));
    let mut bad_px = px.clone();
    bad_px[5][0] = f64::INFINITY;
    assert_eq!(epnp(&g, &pts, &bad_px), Err(PnpError::NonFinite { index: 5 }));

    let line: Vec<Point<Device>> = (0..6)
        .map(|i| Point::new(i as f64 * 10.0, i as f64 * 5.0, -(i as f64)))
        .collect();
    let line_px = project(&truth, &line, 0.0, &mut rng);
    assert_eq!(
        solve_pnp(&g, &line, &line_px, &s),
        Err(PnpError::Degenerate(Degeneracy::Collinear))
    );
    let same = vec![Point::<Device>::new(3.0, 4.0, 5.0); 5];
    let same_px = project(&truth, &same, 0.0, &mut rng);
    assert_eq!(
        solve_pnp(&g, &same, &same_px, &s),
        Err(PnpError::Degenerate(Degeneracy::Coincident))
    );

    // Behind the source: a start pose that puts the points there…
    let behind = Pose::<Carm, Device>::from_parts(Vector3::new(0.0, 0.0, -700.0), UnitQuaternion::identity());
    assert_eq!(
        refine_pose(&g, &pts, &px, &behind, &s),
        Err(PnpError::BehindSource { index: 0 })
    );
    // …or pixels that only a point behind the source explains (its "virtual" image through
    // the pinhole, which no real image contains).
    let pose = Pose::<Carm, Device>::from_parts(Vector3::new(0.0, 0.0, 700.0), UnitQuaternion::identity());
    let mut deep = pts.clone();
    deep[6] = Point::new(10.0, -20.0, -800.0);
    let f = g.sdd_mm / g.pixel_mm;
    let virtual_px: Vec<[f64; 2]> = deep
        .iter()
        .map(|p| {
            let c = pose.transform_point(p).coords;
            [g.cu + f * c.x / c.z, g.cv + f * c.y / c.z]
        })
        .collect();
    assert_eq!(epnp(&g, &deep, &virtual_px), Err(PnpError::BehindSource { index: 6 }));
    assert_eq!(
        solve_pnp(&g, &deep, &virtual_px, &s),
        Err(PnpError::BehindSource { index: 6 })
    );

    // Pixels all in one spot admit no pose.
    let spot = vec![[700.0, 700.0]; 8];
    assert_eq!(epnp(&g, &pts, &spot), Err(PnpError::Degenerate(Degeneracy::Pixels)));

    // RANSAC: random pixels have no consensus; too few points for the settings.
    let random_px: Vec<[f64; 2]> = (0..12)
        .map(|_| [rng.random_range(0.0..1535.0), rng.random_range(0.0..1535.0)])
        .collect();
    let (_, many) = scene(&mut rng, 12, false);
    let mut rs = RansacSettings::with_seed(3);
    rs.inlier_threshold_px = 2.0;
    rs.min_inliers = 8;
    rs.max_iterations = 200;
    match solve_pnp_ransac(&g, &many, &random_px, &rs) {
        Err(PnpError::NoConsensus {
            needed: 8,
            iterations: 200,
            best_inliers,
        }) => assert!(best_inliers < 8),
        other => panic!("{other:?}"),
    }
    assert_eq!(
        solve_pnp_ransac(&g, &pts[..5], &px[..5], &RansacSettings::with_seed(0)),
        Err(PnpError::TooFewPoints { got: 5, needed: 6 })
    );

    // Camera and settings.
    let mut cam = g;
    cam.pixel_mm = 0.0;
    assert_eq!(solve_pnp(&cam, &pts, &px, &s), Err(PnpError::InvalidCamera));
    cam = g;
    cam.sdd_mm = f64::NAN;
    assert_eq!(epnp(&cam, &pts, &px), Err(PnpError::InvalidCamera));
    let invalid = |r: Result<PnpResult<Device>, PnpError>| matches!(r, Err(PnpError::InvalidSettings(_)));
    let bad_refine = [
        RefineSettings {
            max_iterations: 0,
            ..defaults()
        },
        RefineSettings {
            step_tolerance: f64::NAN,
            ..defaults()
        },
        RefineSettings {
            step_tolerance: -1.0,
            ..defaults()
        },
    ];
    for r in &bad_refine {
        assert!(invalid(solve_pnp(&g, &pts, &px, r)));
        assert!(invalid(refine_pose(&g, &pts, &px, &truth, r)));
    }
    let base = RansacSettings::with_seed(0);
    let bad_ransac = [
        RansacSettings {
            sample_size: 3,
            ..base.clone()
        },
        RansacSettings {
            inlier_threshold_px: 0.0,
            ..base.clone()
        },
        RansacSettings {
            inlier_threshold_px: f64::INFINITY,
            ..base.clone()
        },
        RansacSettings {
            max_iterations: 0,
            ..base.clone()
        },
        RansacSettings {
            confidence: 0.0,
            ..base.clone()
        },
        RansacSettings {
            confidence: 1.5,
            ..base.clone()
        },
        RansacSettings {
            min_inliers: 4,
            ..base.clone()
        },
        RansacSettings {
            refine: bad_refine[0].clone(),
            ..base.clone()
        },
    ];
    for r in &bad_ransac {
        assert!(invalid(solve_pnp_ransac(&g, &pts, &px, r)), "{r:?}");
    }
    let nan_pose = Pose::<Carm, Device>::from_parts(Vector3::new(f64::NAN, 0.0, 0.0), UnitQuaternion::identity());
    assert!(invalid(refine_pose(&g, &pts, &px, &nan_pose, &s)));
    // Messages name the point.
    assert!(PnpError::NonFinite { index: 2 }.to_string().contains('2'));
}

// ------------------------------------------------------------------- paired-point 3D/3D fit

fn random_cloud(rng: &mut StdRng, n: usize) -> Vec<Point<Device>> {
    (0..n)
        .map(|_| {
            Point::new(
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
                rng.random_range(-50.0..50.0),
            )
        })
        .collect()
}

fn random_tracker_pose(rng: &mut StdRng) -> Pose<Tracker, Device> {
    let t = Vector3::new(
        rng.random_range(-500.0..500.0),
        rng.random_range(-500.0..500.0),
        rng.random_range(-2000.0..-500.0),
    );
    Pose::from_parts(t, random_rotation(rng))
}

#[test]
fn rigid_fit_recovers_an_exact_rigid_transform() {
    let mut rng = StdRng::seed_from_u64(70);
    for n in [3, 4, 10] {
        let mut worst = (0.0f64, 0.0f64);
        for _ in 0..50 {
            let truth = random_tracker_pose(&mut rng);
            let src = random_cloud(&mut rng, n);
            let dst: Vec<Point<Tracker>> = src.iter().map(|p| truth.transform_point(p)).collect();
            let fit = rigid_fit(&src, &dst).unwrap();
            let (mm, rad) = truth.difference(&fit.pose);
            worst = (worst.0.max(mm), worst.1.max(rad));
            assert!(mm < 1e-10 && rad < 1e-12, "{mm} {rad}");
            assert!(fit.rms_mm < 1e-10 && max(&fit.residuals_mm) < 1e-10);
            assert!(!fit.reflection_corrected);
        }
        println!("rigid fit, {n} points: max {worst:?} (mm, rad)");
    }
}

#[test]
fn rigid_fit_with_noise_has_the_noise_as_residual() {
    let mut rng = StdRng::seed_from_u64(71);
    let truth = random_tracker_pose(&mut rng);
    let src = random_cloud(&mut rng, 200);
    let dst: Vec<Point<Tracker>> = src
        .iter()
        .map(|p| {
            let q = truth.transform_point(p);
            Point::new(
                q.coords.x + 0.1 * gauss(&mut rng),
                q.coords.y + 0.1 * gauss(&mut rng),
                q.coords.z + 0.1 * gauss(&mut rng),
            )
        })
        .collect();
    let fit = rigid_fit(&src, &dst).unwrap();
    // RMS of 3-D N(0, 0.1²) errors: 0.1·√3 ≈ 0.173 mm (less the 6 fitted dof).
    assert!((0.15..0.19).contains(&fit.rms_mm), "{}", fit.rms_mm);
    let (mm, rad) = truth.difference(&fit.pose);
    assert!(mm < 0.05 && rad < 0.002, "{mm} {rad}");
}

#[test]
fn rigid_fit_never_returns_a_reflection() {
    let mut rng = StdRng::seed_from_u64(72);
    let truth = random_tracker_pose(&mut rng);
    let mirror = |p: &Point<Device>| Point::<Device>::new(-p.coords.x, p.coords.y, p.coords.z);

    // A mirrored 3-D cloud: the best orthogonal map is a reflection; the fit returns the best
    // proper rotation instead, says so, and leaves a large residual.
    let src = random_cloud(&mut rng, 12);
    let dst: Vec<Point<Tracker>> = src.iter().map(|p| truth.transform_point(&mirror(p))).collect();
    let fit = rigid_fit(&src, &dst).unwrap();
    assert!(fit.reflection_corrected);
    let r = fit.pose.rotation().to_rotation_matrix().into_inner();
    assert!((r.determinant() - 1.0).abs() < 1e-12);
    assert!(fit.rms_mm > 5.0, "{}", fit.rms_mm);
    // It is a least-squares optimum among rotations: small perturbations only do worse.
    let cost = |pose: &Pose<Tracker, Device>| -> f64 {
        src.iter()
            .zip(&dst)
            .map(|(s, d)| (pose.transform_point(s).coords - d.coords).norm_squared())
            .sum()
    };
    let best = cost(&fit.pose);
    for axis in [Vector3::x(), Vector3::y(), Vector3::z()] {
        for sign in [-1.0, 1.0] {
            let turn = Pose::<Tracker, Tracker>::from_parts(
                Vector3::zeros(),
                UnitQuaternion::from_scaled_axis(axis * (sign * 1e-3)),
            );
            let shift = Pose::<Tracker, Tracker>::from_parts(axis * (sign * 1e-2), UnitQuaternion::identity());
            assert!(cost(&(turn * fit.pose)) > best && cost(&(shift * fit.pose)) > best);
        }
    }

    // A mirrored *planar* set is congruent to the original by a proper rotation (a half turn
    // in 3-D), so the guarded fit is exact and nothing is flagged.
    let flat: Vec<Point<Device>> = random_cloud(&mut rng, 6)
        .into_iter()
        .map(|p| Point::new(p.coords.x, p.coords.y, 0.0))
        .collect();
    let dst: Vec<Point<Tracker>> = flat.iter().map(|p| truth.transform_point(&mirror(p))).collect();
    let fit = rigid_fit(&flat, &dst).unwrap();
    assert!(fit.rms_mm < 1e-10 && !fit.reflection_corrected, "{}", fit.rms_mm);
}

#[test]
fn rigid_fit_error_variants() {
    let mut rng = StdRng::seed_from_u64(73);
    let src = random_cloud(&mut rng, 5);
    let dst: Vec<Point<Tracker>> = src.iter().map(|p| Point::from(p.coords)).collect();
    assert_eq!(
        rigid_fit(&src[..2], &dst[..2]),
        Err(RigidFitError::TooFewPoints { got: 2, needed: 3 })
    );
    assert_eq!(
        rigid_fit(&src, &dst[..4]),
        Err(RigidFitError::LengthMismatch {
            source_len: 5,
            target_len: 4
        })
    );
    let mut bad = dst.clone();
    bad[3].coords.z = f64::NEG_INFINITY;
    assert_eq!(rigid_fit(&src, &bad), Err(RigidFitError::NonFinite { index: 3 }));
    let line: Vec<Point<Device>> = (0..5).map(|i| Point::new(i as f64, 2.0 * i as f64, 0.5)).collect();
    assert_eq!(
        rigid_fit(&line, &dst),
        Err(RigidFitError::Degenerate(Degeneracy::Collinear))
    );
    let same = vec![Point::<Device>::new(1.0, 1.0, 1.0); 5];
    assert_eq!(
        rigid_fit(&same, &dst),
        Err(RigidFitError::Degenerate(Degeneracy::Coincident))
    );
}

// ------------------------------------------------------------------------------- properties

fn pose_strategy() -> impl Strategy<Value = Pose<Carm, Device>> {
    (
        prop::array::uniform3(-3.0..3.0f64),
        prop::array::uniform2(-40.0..40.0f64),
        600.0..900.0f64,
    )
        .prop_map(|(w, xy, z)| {
            Pose::from_parts(
                Vector3::new(xy[0], xy[1], z),
                UnitQuaternion::from_scaled_axis(Vector3::from(w)),
            )
        })
}

fn cloud_strategy(n: std::ops::Range<usize>) -> impl Strategy<Value = Vec<Point<Device>>> {
    prop::collection::vec(prop::array::uniform3(-30.0..30.0f64), n)
        .prop_map(|v| v.into_iter().map(Point::from_array).collect())
}

/// Smallest standard deviation of the points along any direction (mm).
fn thickness(pts: &[Point<Device>]) -> f64 {
    let n = pts.len() as f64;
    let c = pts.iter().fold(Vector3::zeros(), |a, p| a + p.coords.coords) / n;
    let mut cov = nalgebra::Matrix3::zeros();
    for p in pts {
        let d = p.coords.coords - c;
        cov += d * d.transpose() / n;
    }
    cov.symmetric_eigenvalues().min().max(0.0).sqrt()
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(48))]

    #[test]
    fn noise_free_pnp_recovers_any_pose(truth in pose_strategy(), pts in cloud_strategy(5..13)) {
        prop_assume!(thickness(&pts) > 3.0);
        let g = camera();
        let px: Vec<[f64; 2]> = pts.iter().map(|p| g.project(&truth.transform_point(p)).unwrap()).collect();
        let r = solve_pnp(&g, &pts, &px, &defaults()).unwrap();
        let (mm, rad) = truth.difference(&r.pose);
        prop_assert!(mm <= 1e-9 && rad <= 1e-9, "{} mm {} rad", mm, rad);
    }

    #[test]
    fn rigid_fit_recovers_any_rigid_transform(truth in pose_strategy(), pts in cloud_strategy(3..10)) {
        prop_assume!(pts.len() >= 4 || {
            let (a, b, c) = (pts[0].coords, pts[1].coords, pts[2].coords);
            (b - a).cross(&(c - a)).norm() > 10.0
        });
        prop_assume!(rigid_fit(&pts, &pts).is_ok());
        let dst: Vec<Point<Carm>> = pts.iter().map(|p| truth.transform_point(p)).collect();
        let fit = rigid_fit(&pts, &dst).unwrap();
        let (mm, rad) = truth.difference(&fit.pose);
        prop_assert!(mm < 1e-9 && rad < 1e-10 && fit.rms_mm < 1e-9, "{} {} {}", mm, rad, fit.rms_mm);
    }
}
