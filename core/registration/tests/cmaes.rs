//! Tests of the CMA-ES optimiser: convergence on standard functions, per-coordinate σ, bounds,
//! determinism, batch size, non-finite costs, settings validation and the final spread.

use foramen_registration::cmaes::{CmaesError, CmaesResult, CmaesSettings, StopReason, default_population, minimize};

fn batch(f: impl Fn(&[f64]) -> f64) -> impl FnMut(&[Vec<f64>]) -> Vec<f64> {
    move |pop: &[Vec<f64>]| pop.iter().map(|x| f(x)).collect()
}

fn sphere(x: &[f64]) -> f64 {
    x.iter().map(|v| v * v).sum()
}

fn settings(n: usize, sigma: f64) -> CmaesSettings {
    let mut s = CmaesSettings::new(vec![sigma; n]);
    s.max_iterations = 10_000;
    s.tol_fun = 1e-14;
    s.tol_x = 1e-12;
    s
}

#[test]
fn sphere_6d_converges() {
    let s = settings(6, 1.0);
    let r = minimize(&[3.0; 6], &s, batch(sphere)).unwrap();
    assert!(r.f < 1e-8, "f = {} after {:?}", r.f, r.stop);
    assert!(r.x.iter().all(|v| v.abs() < 1e-4), "{:?}", r.x);
    assert!(r.mean.iter().all(|v| v.abs() < 1e-4), "{:?}", r.mean);
    assert_eq!(r.evaluations, r.iterations * default_population(6));
    assert!(matches!(r.stop, StopReason::TolFun | StopReason::TolX));
}

#[test]
fn shifted_ellipsoid_converges() {
    let n = 6;
    let shift: Vec<f64> = (0..n).map(|i| 1.0 + i as f64).collect();
    let sh = shift.clone();
    let f = move |x: &[f64]| -> f64 {
        x.iter()
            .zip(&sh)
            .enumerate()
            .map(|(i, (v, c))| {
                let w = 10f64.powf(4.0 * i as f64 / (n - 1) as f64);
                w * (v - c) * (v - c)
            })
            .sum()
    };
    let s = settings(n, 2.0);
    let r = minimize(&[0.0; 6], &s, batch(f)).unwrap();
    assert!(r.f < 1e-10, "f = {} after {:?}", r.f, r.stop);
    for (x, c) in r.x.iter().zip(&shift) {
        assert!((x - c).abs() < 1e-3, "{:?}", r.x);
    }
}

#[test]
fn rosenbrock_4d_within_budget() {
    let f = |x: &[f64]| -> f64 {
        x.windows(2)
            .map(|w| 100.0 * (w[1] - w[0] * w[0]).powi(2) + (1.0 - w[0]).powi(2))
            .sum()
    };
    let mut s = settings(4, 0.5);
    s.max_evaluations = 20_000;
    s.seed = 3;
    let r = minimize(&[0.0; 4], &s, batch(f)).unwrap();
    assert!(r.f < 1e-6, "f = {} after {:?}", r.f, r.stop);
    assert!(r.evaluations <= 20_000);
    assert!(r.x.iter().all(|v| (v - 1.0).abs() < 1e-2), "{:?}", r.x);
}

/// Pose-like problem: three translations in mm (σ 10) and three rotations in rad (σ 0.17),
/// with the cost in each coordinate's natural scale.
#[test]
fn per_coordinate_sigma_on_scaled_quadratic() {
    let target = [12.0, -7.0, 25.0, 0.1, -0.05, 0.2];
    let scale = [10.0, 10.0, 10.0, 0.17, 0.17, 0.17];
    let f = move |x: &[f64]| -> f64 {
        x.iter()
            .zip(target.iter().zip(&scale))
            .map(|(v, (t, s))| ((v - t) / s).powi(2))
            .sum()
    };
    let mut s = CmaesSettings::new(scale.to_vec());
    s.population = Some(20);
    s.tol_fun = 1e-14;
    s.tol_x = 1e-9;
    s.max_iterations = 2_000;
    let r = minimize(&[0.0; 6], &s, batch(f)).unwrap();
    assert!(r.f < 1e-8, "f = {} after {:?}", r.f, r.stop);
    for i in 0..3 {
        assert!((r.x[i] - target[i]).abs() < 1e-3, "{:?}", r.x);
        assert!((r.x[i + 3] - target[i + 3]).abs() < 2e-5, "{:?}", r.x);
    }
    // The same problem with one isotropic σ takes clearly longer (σ 10 on radians is absurd).
    let mut iso = s.clone();
    iso.sigma = vec![10.0; 6];
    let ri = minimize(&[0.0; 6], &iso, batch(f)).unwrap();
    assert!(
        ri.evaluations > r.evaluations,
        "{} vs {}",
        ri.evaluations,
        r.evaluations
    );
}

#[test]
fn bounds_respected_and_boundary_optimum_found() {
    let lower = vec![-1.0, -1.0, -1.0, -1.0];
    let upper = vec![1.0, 1.0, 2.0, 2.0];
    // Unconstrained optimum (3, -4, 0.5, 0.5): the first two coordinates are at the bounds.
    let target = [3.0, -4.0, 0.5, 0.5];
    let mut s = settings(4, 0.5);
    s.lower = Some(lower.clone());
    s.upper = Some(upper.clone());
    s.tol_fun = 1e-12;
    let (lo, hi) = (lower.clone(), upper.clone());
    let eval = move |pop: &[Vec<f64>]| -> Vec<f64> {
        pop.iter()
            .map(|x| {
                for i in 0..4 {
                    assert!(x[i] >= lo[i] && x[i] <= hi[i], "{x:?} out of bounds");
                }
                x.iter().zip(&target).map(|(v, t)| (v - t) * (v - t)).sum()
            })
            .collect()
    };
    let r = minimize(&[0.0; 4], &s, eval).unwrap();
    let expected = [1.0, -1.0, 0.5, 0.5];
    for (x, e) in r.x.iter().zip(&expected) {
        assert!((x - e).abs() < 1e-4, "{:?} after {:?}", r.x, r.stop);
    }
    for i in 0..4 {
        assert!(r.mean[i] >= lower[i] && r.mean[i] <= upper[i]);
    }
    let f_opt = 4.0 + 9.0;
    assert!(r.f - f_opt < 1e-6, "f = {}", r.f);
}

fn run_seed(seed: u64) -> (CmaesResult, Vec<Vec<f64>>) {
    let mut s = settings(5, 1.0);
    s.seed = seed;
    s.max_iterations = 60;
    let mut first = Vec::new();
    let r = minimize(&[1.0, -2.0, 0.5, 3.0, 0.0], &s, |pop: &[Vec<f64>]| {
        if first.is_empty() {
            first = pop.to_vec();
        }
        pop.iter().map(|x| sphere(x) + 0.3 * x[0] * x[1]).collect()
    })
    .unwrap();
    (r, first)
}

#[test]
fn same_seed_bit_identical_different_seed_differs() {
    let (a, fa) = run_seed(42);
    let (b, fb) = run_seed(42);
    assert_eq!(a.f.to_bits(), b.f.to_bits());
    assert_eq!(a.iterations, b.iterations);
    assert_eq!(a.stop, b.stop);
    let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(&a.x), bits(&b.x));
    assert_eq!(bits(&a.mean), bits(&b.mean));
    assert_eq!(bits(&a.final_population_spread), bits(&b.final_population_spread));
    assert_eq!(bits(&a.final_sigma), bits(&b.final_sigma));
    for (p, q) in fa.iter().zip(&fb) {
        assert_eq!(bits(p), bits(q));
    }

    let (c, fc) = run_seed(43);
    assert_ne!(bits(&fa[0]), bits(&fc[0]), "first samples should differ");
    assert_ne!(bits(&a.x), bits(&c.x));
}

#[test]
fn batch_size_is_lambda_every_call() {
    for (n, pop) in [(6, None), (6, Some(20)), (3, Some(7)), (1, None)] {
        let mut s = settings(n, 1.0);
        s.population = pop;
        s.max_iterations = 50;
        let lambda = pop.unwrap_or(default_population(n));
        let mut calls = 0;
        let r = minimize(&vec![1.0; n], &s, |p: &[Vec<f64>]| {
            assert_eq!(p.len(), lambda);
            assert!(p.iter().all(|x| x.len() == n));
            calls += 1;
            p.iter().map(|x| sphere(x)).collect()
        })
        .unwrap();
        assert_eq!(calls, r.iterations);
        assert_eq!(r.evaluations, calls * lambda);
    }
    assert_eq!(default_population(6), 9);
    assert_eq!(default_population(1), 4);
}

#[test]
fn evaluation_budget_never_exceeded() {
    let mut s = settings(6, 1.0);
    s.population = Some(20);
    s.max_evaluations = 410;
    let mut evals = 0;
    let r = minimize(&[3.0; 6], &s, |p: &[Vec<f64>]| {
        evals += p.len();
        p.iter().map(|x| sphere(x)).collect()
    })
    .unwrap();
    assert_eq!(r.stop, StopReason::MaxEvaluations);
    assert_eq!(evals, 400);
    assert_eq!(r.evaluations, 400);

    let mut s = settings(2, 1.0);
    s.max_iterations = 7;
    let r = minimize(&[3.0; 2], &s, batch(sphere)).unwrap();
    assert_eq!(r.stop, StopReason::MaxIterations);
    assert_eq!(r.iterations, 7);
}

#[test]
fn nan_and_inf_costs_are_worst() {
    // A third of the space returns NaN, some returns +inf or -inf: the optimum is still found
    // and never reported with a non-finite cost.
    let f = |x: &[f64]| -> f64 {
        if x[0] > 2.0 {
            f64::NAN
        } else if x[1] > 2.0 {
            f64::INFINITY
        } else if x[2] > 2.5 {
            f64::NEG_INFINITY
        } else {
            sphere(x)
        }
    };
    let s = settings(4, 1.0);
    let r = minimize(&[1.0; 4], &s, batch(f)).unwrap();
    assert!(r.f.is_finite() && r.f < 1e-8, "f = {}", r.f);

    // All costs NaN: terminates by budget, reports x0 and +inf.
    let mut s = settings(3, 1.0);
    s.max_iterations = 30;
    let r = minimize(&[0.5; 3], &s, batch(|_| f64::NAN)).unwrap();
    assert_eq!(r.stop, StopReason::MaxIterations);
    assert_eq!(r.f, f64::INFINITY);
    assert_eq!(r.x, vec![0.5; 3]);
}

#[test]
fn bad_settings_are_errors() {
    let ok = || settings(3, 1.0);
    let x0 = [0.0; 3];
    let run = |x: &[f64], s: &CmaesSettings| minimize(x, s, batch(sphere)).unwrap_err();

    assert_eq!(run(&[], &ok()), CmaesError::EmptyStart);
    assert_eq!(
        run(&[0.0, f64::NAN, 0.0], &ok()),
        CmaesError::NonFiniteStart { index: 1 }
    );
    let mut s = ok();
    s.sigma = vec![1.0; 2];
    assert!(matches!(
        run(&x0, &s),
        CmaesError::DimensionMismatch {
            what: "sigma",
            expected: 3,
            got: 2
        }
    ));
    let mut s = ok();
    s.sigma[2] = 0.0;
    assert!(matches!(run(&x0, &s), CmaesError::BadSigma { index: 2, .. }));
    let mut s = ok();
    s.sigma[0] = -1.0;
    assert!(matches!(run(&x0, &s), CmaesError::BadSigma { index: 0, .. }));
    let mut s = ok();
    s.lower = Some(vec![-1.0; 4]);
    assert!(matches!(
        run(&x0, &s),
        CmaesError::DimensionMismatch { what: "lower", .. }
    ));
    let mut s = ok();
    s.lower = Some(vec![-1.0, 1.0, -1.0]);
    s.upper = Some(vec![1.0, -1.0, 1.0]);
    assert!(matches!(run(&x0, &s), CmaesError::BoundsInverted { index: 1, .. }));
    let mut s = ok();
    s.upper = Some(vec![1.0, 1.0, f64::NAN]);
    assert!(matches!(run(&x0, &s), CmaesError::BoundsInverted { index: 2, .. }));
    let mut s = ok();
    s.lower = Some(vec![-1.0, -1.0, 0.5]);
    assert!(matches!(run(&x0, &s), CmaesError::StartOutsideBounds { index: 2, .. }));
    let mut s = ok();
    s.population = Some(1);
    assert_eq!(run(&x0, &s), CmaesError::PopulationTooSmall(1));
    let mut s = ok();
    s.tol_x = f64::NAN;
    assert!(matches!(run(&x0, &s), CmaesError::BadTolerance { what: "tol_x", .. }));
    let mut s = ok();
    s.tol_fun = -1.0;
    assert!(matches!(run(&x0, &s), CmaesError::BadTolerance { what: "tol_fun", .. }));
    let mut s = ok();
    s.max_iterations = 0;
    assert!(matches!(run(&x0, &s), CmaesError::NoBudget { .. }));
    let mut s = ok();
    s.max_evaluations = 3;
    assert!(matches!(run(&x0, &s), CmaesError::NoBudget { .. }));

    // The objective returning the wrong number of costs.
    let e = minimize(&x0, &ok(), |p: &[Vec<f64>]| vec![0.0; p.len() - 1]).unwrap_err();
    assert_eq!(
        e,
        CmaesError::BatchLength {
            expected: default_population(3),
            got: default_population(3) - 1
        }
    );
}

#[test]
fn final_population_spread_shrinks_as_it_converges() {
    let sigma = vec![10.0, 10.0, 10.0, 0.17, 0.17, 0.17];
    let spread_after = |iters: usize| {
        let mut s = CmaesSettings::new(sigma.clone());
        s.population = Some(20);
        s.max_iterations = iters;
        s.tol_fun = 0.0;
        s.tol_x = 0.0;
        let f = |x: &[f64]| -> f64 {
            x.iter()
                .zip(&[10.0, 10.0, 10.0, 0.17, 0.17, 0.17])
                .map(|(v, s)| (v / s).powi(2))
                .sum()
        };
        minimize(&[5.0, 5.0, 5.0, 0.1, 0.1, 0.1], &s, batch(f)).unwrap()
    };
    let r1 = spread_after(1);
    let r20 = spread_after(20);
    let r80 = spread_after(80);
    for (i, &sig) in sigma.iter().enumerate() {
        // First generation: the spread is of the order of the initial σ.
        assert!(r1.final_population_spread[i] > 0.3 * sig && r1.final_population_spread[i] < 3.0 * sig);
        assert!(r20.final_population_spread[i] < r1.final_population_spread[i]);
        assert!(r80.final_population_spread[i] < 1e-3 * r20.final_population_spread[i]);
        assert!(r80.final_sigma[i] < 1e-3 * r20.final_sigma[i]);
        // Spread stays in original units: mm coordinates spread ~ 10/0.17 times the rad ones.
        let ratio = r80.final_population_spread[i % 3] / r80.final_population_spread[3 + i % 3];
        assert!(ratio > 5.0 && ratio < 500.0, "ratio {ratio}");
    }
}

#[test]
fn tol_x_in_original_units_stops() {
    let mut s = CmaesSettings::new(vec![2.5, 2.5, 25.0, 0.044, 0.044, 0.044]);
    s.population = Some(20);
    s.tol_fun = 0.0;
    s.tol_x = 0.01;
    let f = |x: &[f64]| -> f64 {
        x[..3].iter().map(|v| v * v).sum::<f64>() + 1e3 * x[3..].iter().map(|v| v * v).sum::<f64>()
    };
    let r = minimize(&[1.0, 1.0, 5.0, 0.01, 0.01, 0.01], &s, batch(f)).unwrap();
    assert_eq!(r.stop, StopReason::TolX);
    assert!(r.final_sigma.iter().all(|&v| v < 0.01));
}
