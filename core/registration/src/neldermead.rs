//! Nelder–Mead simplex search: the local refiner run after CMA-ES on a level.
//!
//! Written here rather than taken from a crate for the same reasons as [`crate::cmaes`]: the
//! registration's replayed outputs must be bit-deterministic (no hidden RNG, no thread-count
//! dependent reductions), evaluations must be batched (the DRR renders a batch of poses in one
//! parallel pass), and the cost is an opaque closure over `&[Vec<f64>]`. `argmin`'s
//! Nelder–Mead evaluates one point at a time through its own trait machinery and offers no
//! batch; BOBYQA implementations on crates.io wrap C or Fortran. The method is the standard
//! one (Lagarias et al. 1998, "Convergence properties of the Nelder–Mead simplex method in low
//! dimensions"): reflection 1, expansion 2, contraction ½, shrink ½, with ties broken by index
//! so the order is deterministic. The initial simplex is `x0` plus one step per coordinate
//! (the caller passes the scale, e.g. CMA-ES's final population spread).

use serde::{Deserialize, Serialize};

/// Settings of [`minimize`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NelderMeadSettings {
    /// Cost evaluations allowed (the initial simplex included).
    pub max_evaluations: usize,
    /// Stop when the simplex's cost range is below this.
    pub tol_fun: f64,
    /// Stop when every vertex is within this of the best, per coordinate (in units of each
    /// coordinate's initial step).
    pub tol_x: f64,
}

impl Default for NelderMeadSettings {
    fn default() -> Self {
        Self {
            max_evaluations: 200,
            tol_fun: 1e-6,
            tol_x: 1e-3,
        }
    }
}

/// Why [`minimize`] stopped.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum NelderMeadStop {
    /// The simplex's cost range fell below `tol_fun`.
    TolFun,
    /// The simplex shrank below `tol_x`.
    TolX,
    /// The evaluation budget ran out.
    MaxEvaluations,
}

/// What [`minimize`] found.
#[derive(Clone, Debug, PartialEq)]
pub struct NelderMeadResult {
    /// The best point.
    pub x: Vec<f64>,
    /// Its cost.
    pub f: f64,
    /// Cost evaluations made.
    pub evaluations: usize,
    /// Iterations made.
    pub iterations: usize,
    /// Why it stopped.
    pub stop: NelderMeadStop,
}

/// Errors of [`minimize`].
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NelderMeadError {
    /// The start point has no coordinates, or the steps do not match it.
    #[error("start point has {x} coordinates and {steps} steps; both must be equal and non-zero")]
    Dimension {
        /// Coordinates of the start point.
        x: usize,
        /// Steps given.
        steps: usize,
    },
    /// A start coordinate or a step is not finite, or a step is zero.
    #[error("coordinate {index}: start {x} and step {step} must be finite, the step non-zero")]
    BadStart {
        /// The coordinate.
        index: usize,
        /// Its start value.
        x: f64,
        /// Its step.
        step: f64,
    },
    /// The cost function returned a different number of values than points.
    #[error("the cost function returned {got} values for {want} points")]
    CostCount {
        /// Values returned.
        got: usize,
        /// Points given.
        want: usize,
    },
}

/// Minimises `f` (a batch cost: one value per point; NaN counts as +∞) from `x0` with an
/// initial simplex of one `steps[i]` per coordinate.
///
/// # Errors
/// [`NelderMeadError`] for inconsistent inputs or a misbehaving cost function.
pub fn minimize(
    x0: &[f64],
    steps: &[f64],
    settings: &NelderMeadSettings,
    mut f: impl FnMut(&[Vec<f64>]) -> Vec<f64>,
) -> Result<NelderMeadResult, NelderMeadError> {
    let n = x0.len();
    if n == 0 || steps.len() != n {
        return Err(NelderMeadError::Dimension {
            x: n,
            steps: steps.len(),
        });
    }
    for (i, (&x, &s)) in x0.iter().zip(steps).enumerate() {
        if !(x.is_finite() && s.is_finite() && s != 0.0) {
            return Err(NelderMeadError::BadStart { index: i, x, step: s });
        }
    }
    let mut evaluations = 0usize;
    let mut eval = |pts: &[Vec<f64>], evaluations: &mut usize| -> Result<Vec<f64>, NelderMeadError> {
        let v = f(pts);
        if v.len() != pts.len() {
            return Err(NelderMeadError::CostCount {
                got: v.len(),
                want: pts.len(),
            });
        }
        *evaluations += pts.len();
        Ok(v.into_iter()
            .map(|c| if c.is_nan() { f64::INFINITY } else { c })
            .collect())
    };
    let mut simplex: Vec<Vec<f64>> = Vec::with_capacity(n + 1);
    simplex.push(x0.to_vec());
    for i in 0..n {
        let mut p = x0.to_vec();
        p[i] += steps[i];
        simplex.push(p);
    }
    let mut costs = eval(&simplex, &mut evaluations)?;
    let mut iterations = 0usize;
    let stop = loop {
        // Order: ascending cost, ties by insertion order (a stable sort).
        let mut order: Vec<usize> = (0..=n).collect();
        order.sort_by(|&a, &b| costs[a].total_cmp(&costs[b]));
        simplex = order.iter().map(|&i| simplex[i].clone()).collect();
        costs = order.iter().map(|&i| costs[i]).collect();
        let range = costs[n] - costs[0];
        if range.is_finite() && range <= settings.tol_fun {
            break NelderMeadStop::TolFun;
        }
        let spread = (0..n).all(|i| {
            simplex
                .iter()
                .all(|p| (p[i] - simplex[0][i]).abs() <= settings.tol_x * steps[i].abs())
        });
        if spread {
            break NelderMeadStop::TolX;
        }
        if evaluations >= settings.max_evaluations {
            break NelderMeadStop::MaxEvaluations;
        }
        iterations += 1;
        let mut centroid = vec![0.0; n];
        for p in &simplex[..n] {
            for (c, v) in centroid.iter_mut().zip(p) {
                *c += v;
            }
        }
        for c in &mut centroid {
            *c /= n as f64;
        }
        let worst = simplex[n].clone();
        let along = |t: f64| -> Vec<f64> { centroid.iter().zip(&worst).map(|(c, w)| c + t * (c - w)).collect() };
        let xr = along(1.0);
        let fr = eval(std::slice::from_ref(&xr), &mut evaluations)?[0];
        if fr < costs[0] {
            let xe = along(2.0);
            let fe = eval(std::slice::from_ref(&xe), &mut evaluations)?[0];
            if fe < fr {
                simplex[n] = xe;
                costs[n] = fe;
            } else {
                simplex[n] = xr;
                costs[n] = fr;
            }
            continue;
        }
        if fr < costs[n - 1] {
            simplex[n] = xr;
            costs[n] = fr;
            continue;
        }
        // Contraction: outside if the reflection beat the worst, inside otherwise.
        let (xc, fc_limit) = if fr < costs[n] {
            (along(0.5), fr)
        } else {
            (along(-0.5), costs[n])
        };
        let fc = eval(std::slice::from_ref(&xc), &mut evaluations)?[0];
        if fc < fc_limit {
            simplex[n] = xc;
            costs[n] = fc;
            continue;
        }
        // Shrink towards the best, the new vertices evaluated as one batch.
        let best = simplex[0].clone();
        for p in &mut simplex[1..] {
            for (v, b) in p.iter_mut().zip(&best) {
                *v = b + 0.5 * (*v - b);
            }
        }
        let new = eval(&simplex[1..], &mut evaluations)?;
        costs[1..].copy_from_slice(&new);
    };
    Ok(NelderMeadResult {
        x: simplex[0].clone(),
        f: costs[0],
        evaluations,
        iterations,
        stop,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn batch(g: impl Fn(&[f64]) -> f64) -> impl FnMut(&[Vec<f64>]) -> Vec<f64> {
        move |xs| xs.iter().map(|x| g(x)).collect()
    }

    #[test]
    fn finds_the_minimum_of_a_shifted_anisotropic_quadratic() {
        let c = [1.0, -2.0, 0.5, 3.0, 0.0, -1.0];
        let w = [1.0, 10.0, 0.1, 5.0, 2.0, 1.0];
        let s = NelderMeadSettings {
            max_evaluations: 5000,
            tol_fun: 1e-14,
            tol_x: 1e-9,
        };
        let r = minimize(
            &[0.0; 6],
            &[0.5; 6],
            &s,
            batch(|x| x.iter().zip(&c).zip(&w).map(|((x, c), w)| w * (x - c) * (x - c)).sum()),
        )
        .unwrap();
        for (x, c) in r.x.iter().zip(&c) {
            assert!((x - c).abs() < 1e-4, "{:?}", r.x);
        }
        assert!(r.f < 1e-8);
    }

    #[test]
    fn solves_rosenbrock_in_two_dimensions() {
        let s = NelderMeadSettings {
            max_evaluations: 2000,
            tol_fun: 1e-16,
            tol_x: 1e-10,
        };
        let r = minimize(
            &[-1.2, 1.0],
            &[0.1, 0.1],
            &s,
            batch(|x| 100.0 * (x[1] - x[0] * x[0]).powi(2) + (1.0 - x[0]).powi(2)),
        )
        .unwrap();
        assert!((r.x[0] - 1.0).abs() < 1e-4 && (r.x[1] - 1.0).abs() < 1e-4, "{:?}", r);
    }

    #[test]
    fn never_ends_worse_than_its_start_and_respects_the_budget() {
        let s = NelderMeadSettings {
            max_evaluations: 30,
            ..NelderMeadSettings::default()
        };
        let g = |x: &[f64]| (x[0] * 3.0).sin() + x[1] * x[1] + (x[2] - 0.3).abs();
        let f0 = g(&[0.2, 0.1, 0.0]);
        let r = minimize(&[0.2, 0.1, 0.0], &[0.05; 3], &s, batch(g)).unwrap();
        assert!(r.f <= f0);
        // The last iteration may overrun the budget by at most a shrink (n evaluations).
        assert!(r.evaluations <= 30 + 3, "{}", r.evaluations);
        assert_eq!(r.stop, NelderMeadStop::MaxEvaluations);
    }

    #[test]
    fn is_deterministic_and_treats_nan_as_infinite() {
        let g = |x: &[f64]| {
            if x[0] > 1.0 {
                f64::NAN
            } else {
                (x[0] - 1.5).powi(2) + x[1] * x[1]
            }
        };
        let a = minimize(&[0.0, 0.5], &[0.3, 0.3], &NelderMeadSettings::default(), batch(g)).unwrap();
        let b = minimize(&[0.0, 0.5], &[0.3, 0.3], &NelderMeadSettings::default(), batch(g)).unwrap();
        assert_eq!(a, b);
        assert!(a.x[0] <= 1.0 && a.f.is_finite());
    }

    #[test]
    fn rejects_bad_inputs() {
        let s = NelderMeadSettings::default();
        let g = batch(|x: &[f64]| x[0]);
        assert!(matches!(
            minimize(&[], &[], &s, g),
            Err(NelderMeadError::Dimension { x: 0, steps: 0 })
        ));
        assert!(matches!(
            minimize(&[0.0], &[0.0], &s, batch(|x: &[f64]| x[0])),
            Err(NelderMeadError::BadStart { index: 0, .. })
        ));
        assert!(matches!(
            minimize(&[f64::NAN], &[1.0], &s, batch(|x: &[f64]| x[0])),
            Err(NelderMeadError::BadStart { index: 0, .. })
        ));
        assert!(matches!(
            minimize(&[0.0], &[1.0], &s, |_| vec![]),
            Err(NelderMeadError::CostCount { got: 0, want: 2 })
        ));
    }
}
