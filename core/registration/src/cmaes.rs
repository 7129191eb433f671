//! CMA-ES: the seeded, deterministic (μ/μ_w, λ) evolution strategy with covariance matrix
//! adaptation that drives the intensity-based 2D/3D registration.
//!
//! # Why this is written here instead of taken from a crate
//!
//! The registration needs five things at once, and no available crate gives all of them:
//!
//! 1. **Batch evaluation.** The objective is called *once per generation* with the whole
//!    population (`&[Vec<f64>]` → `Vec<f64>`), so a caller can render all λ DRRs (× views) in
//!    one ray-caster call, as xreg does. Crates built around `Fn(&[f64]) -> f64` force a
//!    per-point call or an ask/tell dance with their own buffer types.
//! 2. **Bit-identical results for a seed, on every platform.** All randomness comes from one
//!    `StdRng` seeded with [`CmaesSettings::seed`]; normal deviates are drawn by our own
//!    Box–Muller transform through `libm`, not through `rand_distr` (whose `StandardNormal`
//!    routes `exp`/`ln` through `num-traits`, which uses `std` float math in this workspace
//!    through feature unification, and `std` math may differ between platforms). Every
//!    transcendental function here is a `libm` call; matrix products are explicit loops in a
//!    fixed order (no BLAS, no runtime CPU dispatch), and the eigendecomposition is our own
//!    cyclic Jacobi (nalgebra's dynamic `DMatrix`/`SymmetricEigen` need its `alloc` feature,
//!    which this workspace does not enable, and the dimension is only known at run time).
//!    No hash maps, no threads, no FMA contraction (Rust never fuses implicitly), so the same
//!    seed gives the same bits on every IEEE-754 platform.
//! 3. **Per-coordinate initial σ** (radians and millimetres in one vector).
//! 4. **Box bounds** handled like xreg (rejection resampling), with a defined fallback.
//! 5. **The stopping rules and outputs the controller needs**: tolerances in original units,
//!    best-ever *and* final mean, and the final population spread per coordinate.
//!
//! # Algorithm
//!
//! Standard (μ/μ_w, λ)-CMA-ES after N. Hansen, *The CMA Evolution Strategy: A Tutorial*
//! (arXiv:1604.00772, 2016), with positive recombination weights only (as in Hansen's c-cmaes
//! that xreg uses; no active/negative weights, so C stays positive definite by construction).
//!
//! **Per-coordinate σ.** The search runs in normalised coordinates `y_i = (x_i − x0_i)/σ_i`,
//! starting from `m = 0`, global step size `σ = 1` and `C = I`. This is the usual way to give
//! per-coordinate initial standard deviations: CMA-ES is invariant under this diagonal affine
//! change of variables, so it is equivalent to c-cmaes' `σ₀ = √mean(σ_i²)`,
//! `C₀ = diag((σ_i/σ₀)²)` in original units.
//!
//! With `n` the dimension, `λ` the population and `μ = ⌊λ/2⌋`:
//!
//! | quantity | value |
//! |---|---|
//! | default λ | `4 + ⌊3 ln n⌋` |
//! | weights | `w'_i = ln((λ+1)/2) − ln i`, `i = 1..μ`, normalised to `Σ w_i = 1` |
//! | μ_eff | `1 / Σ w_i²` |
//! | c_σ | `(μ_eff + 2) / (n + μ_eff + 5)` |
//! | d_σ | `1 + 2·max(0, √((μ_eff − 1)/(n + 1)) − 1) + c_σ` |
//! | c_c | `(4 + μ_eff/n) / (n + 4 + 2μ_eff/n)` |
//! | c_1 | `2 / ((n + 1.3)² + μ_eff)` |
//! | c_μ | `min(1 − c_1, 2(μ_eff − 2 + 1/μ_eff) / ((n + 2)² + μ_eff))` |
//! | c_m | `1` |
//! | E‖N(0,I)‖ | `√n (1 − 1/(4n) + 1/(21n²))` |
//!
//! Each generation `g` (counted from 0):
//!
//! 1. sample `y_k = m + σ B D z_k`, `z_k ~ N(0, I)` (with `C = B D² Bᵀ`), map to original
//!    units `x_k = x0 + σ_i y_k`, resample out-of-bounds candidates (see below);
//! 2. evaluate the whole batch once; rank (non-finite costs last, ties by index — a stable sort);
//! 3. `y_w = Σ w_i (y_{i:λ} − m)/σ`, `m ← m + σ y_w`;
//! 4. `p_σ ← (1 − c_σ) p_σ + √(c_σ(2 − c_σ)μ_eff) · C^{−1/2} y_w`;
//! 5. `h_σ = 1` iff `‖p_σ‖ / √(1 − (1 − c_σ)^{2(g+1)}) < (1.4 + 2/(n+1)) E‖N(0,I)‖`;
//! 6. `p_c ← (1 − c_c) p_c + h_σ √(c_c(2 − c_c)μ_eff) · y_w`;
//! 7. `C ← (1 + c_1 δ(h_σ) − c_1 − c_μ) C + c_1 p_c p_cᵀ + c_μ Σ w_i y_i y_iᵀ`, with
//!    `δ(h_σ) = (1 − h_σ) c_c (2 − c_c)` and `y_i = (y_{i:λ} − m_old)/σ`;
//! 8. `σ ← σ · exp(min(1, (c_σ/d_σ)(‖p_σ‖/E‖N(0,I)‖ − 1)))` (the cap at 1, as in pycma, stops
//!    a single generation from blowing σ up by more than e);
//! 9. keep C exactly symmetric (the update writes the upper triangle and mirrors it) and
//!    eigendecompose it (cyclic Jacobi) **every generation**: the
//!    registration has n ≤ ~20, where an n×n eigendecomposition is negligible next to λ DRRs,
//!    so the usual lazy update (every `1/(10n(c_1 + c_μ))` generations) buys nothing and would
//!    only add a second code path.
//!
//! **Costs.** NaN and ±∞ costs are treated as the *worst* possible value: they rank after every
//! finite cost (in index order among themselves), never become the best-ever point, and make
//! the TolFun range infinite. If every cost is non-finite the search still proceeds (it is then
//! a random walk driven by the ranking by index), and the result has `f = +∞` and `x = x0`.
//!
//! **Bounds.** Rejection resampling, as xreg (`cmaes_ReSampleSingle`): a candidate with any
//! coordinate outside `[lower, upper]` is redrawn, up to [`MAX_RESAMPLES`] times; if it is
//! still outside then it is projected (clamped) onto the box, and the clamped point is the one
//! evaluated *and* used in the update. So every point handed to the objective lies inside the
//! bounds, and so does the mean (a convex combination of feasible points; the reported mean is
//! additionally clamped against rounding). Infinite bounds mean "unbounded in this coordinate".
//! Resampling suits registration (the optimum is inside the box; bounds only cut off absurd
//! poses); with an optimum on a boundary it still converges, more slowly.
//!
//! **Stopping** (checked after each generation's update, in this order):
//! - [`StopReason::TolFun`]: the range of the best costs of the last `10 + ⌈30n/λ⌉`
//!   generations together with all costs of the current population is `< tol_fun`. Unlike
//!   c-cmaes (which checks this from generation 1 with a partial history) it applies only once
//!   that history is full, so a flat-looking first population cannot stop the search early.
//! - [`StopReason::TolX`]: for every coordinate both `σ·√C_ii·σ_i` and `σ·|p_c,i|·σ_i`
//!   (original units) are `< tol_x` (c-cmaes' TolX). `tol_x` therefore mixes units when the
//!   coordinates do (rad and mm), exactly as xreg's `stopTolX` does.
//! - [`StopReason::ConditionCov`]: the condition number of C exceeds 1e14 (or an eigenvalue is
//!   not positive, or the eigendecomposition fails).
//! - [`StopReason::NoEffectCoord`]: adding `0.2·σ·√C_ii` to some coordinate of the mean does
//!   not change it in floating point (in original units).
//! - [`StopReason::MaxIterations`] / [`StopReason::MaxEvaluations`]: the next generation would
//!   exceed `max_iterations` generations or `max_evaluations` evaluations (the budget is never
//!   exceeded; every call evaluates exactly λ points).

use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

/// How many times an out-of-bounds candidate is redrawn before it is clamped onto the box.
pub const MAX_RESAMPLES: usize = 100;

/// Condition number of C above which the search stops ([`StopReason::ConditionCov`]).
pub const MAX_CONDITION: f64 = 1e14;

/// Settings of one CMA-ES run. All vectors have the problem dimension `n = x0.len()`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CmaesSettings {
    /// Population size λ; `None` gives the default `4 + ⌊3 ln n⌋`. xreg's apps set it
    /// explicitly (e.g. 20 for the refinement/device stage, 100 for coarse stages).
    pub population: Option<usize>,
    /// Initial standard deviation per coordinate, in the coordinate's own units (> 0).
    pub sigma: Vec<f64>,
    /// Lower bounds per coordinate (`-∞` allowed); `None` for unbounded.
    pub lower: Option<Vec<f64>>,
    /// Upper bounds per coordinate (`+∞` allowed); `None` for unbounded.
    pub upper: Option<Vec<f64>>,
    /// Maximum number of generations (objective calls), ≥ 1.
    pub max_iterations: usize,
    /// Maximum number of single-point evaluations (≥ λ); a generation that would exceed it is
    /// not started.
    pub max_evaluations: usize,
    /// TolFun: stop when the range of recent best costs and current costs is below this (≥ 0).
    pub tol_fun: f64,
    /// TolX: stop when every coordinate's search spread, in original units, is below this (≥ 0).
    pub tol_x: f64,
    /// Seed of the random number generator; the same seed gives a bit-identical run.
    pub seed: u64,
}

impl CmaesSettings {
    /// Settings with the given per-coordinate σ, the default population, no bounds, at most
    /// 1000 generations, an unlimited evaluation budget, `tol_fun = 1e-12`, `tol_x = 1e-12`
    /// and seed 0.
    #[must_use]
    pub fn new(sigma: Vec<f64>) -> Self {
        Self {
            population: None,
            sigma,
            lower: None,
            upper: None,
            max_iterations: 1000,
            max_evaluations: usize::MAX,
            tol_fun: 1e-12,
            tol_x: 1e-12,
            seed: 0,
        }
    }

    /// The population size λ these settings give for dimension `n`.
    #[must_use]
    pub fn population_for(&self, n: usize) -> usize {
        self.population.unwrap_or_else(|| default_population(n))
    }
}

/// The default population size `4 + ⌊3 ln n⌋` for dimension `n ≥ 1`.
#[must_use]
pub fn default_population(n: usize) -> usize {
    // ln n ≤ 45 for any usize, so the cast is exact after floor.
    4 + libm::floor(3.0 * libm::log(n.max(1) as f64)) as usize
}

/// Why the search stopped.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum StopReason {
    /// The range of recent best costs and of the current population's costs fell below `tol_fun`.
    TolFun,
    /// The search spread fell below `tol_x` in every coordinate.
    TolX,
    /// The covariance matrix became ill-conditioned (condition number above [`MAX_CONDITION`]).
    ConditionCov,
    /// A step of 0.2 standard deviations no longer changes some coordinate of the mean.
    NoEffectCoord,
    /// The generation limit was reached.
    MaxIterations,
    /// The evaluation budget was reached.
    MaxEvaluations,
}

/// Outcome of [`minimize`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CmaesResult {
    /// Best point ever evaluated (`x0` if no cost was finite).
    pub x: Vec<f64>,
    /// Cost at [`CmaesResult::x`] (`+∞` if no cost was finite).
    pub f: f64,
    /// Number of generations run (= number of objective calls).
    pub iterations: usize,
    /// Number of single-point evaluations (= `iterations · λ`).
    pub evaluations: usize,
    /// Why the search stopped.
    pub stop: StopReason,
    /// Sample standard deviation per coordinate of the last evaluated population, in original
    /// units (the controller checks registration quality with it).
    pub final_population_spread: Vec<f64>,
    /// Standard deviation per coordinate of the final search distribution, `σ·√C_ii·σ_i`, in
    /// original units.
    pub final_sigma: Vec<f64>,
    /// Final distribution mean in original units (what xreg reports as its result).
    pub mean: Vec<f64>,
}

/// Invalid settings or objective output.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum CmaesError {
    /// The start point has no coordinates.
    #[error("the start point is empty")]
    EmptyStart,
    /// A coordinate of the start point is NaN or infinite.
    #[error("start point coordinate {index} is not finite")]
    NonFiniteStart {
        /// Offending coordinate.
        index: usize,
    },
    /// A settings vector does not have the dimension of the start point.
    #[error("{what} has length {got}, expected {expected}")]
    DimensionMismatch {
        /// Which vector (`"sigma"`, `"lower"`, `"upper"`).
        what: &'static str,
        /// The start point's dimension.
        expected: usize,
        /// The vector's length.
        got: usize,
    },
    /// An initial σ is not a finite positive number.
    #[error("sigma[{index}] = {value} is not finite and > 0")]
    BadSigma {
        /// Offending coordinate.
        index: usize,
        /// Its σ.
        value: f64,
    },
    /// A lower bound is not below its upper bound (or one of them is NaN).
    #[error("bounds of coordinate {index} are not lower < upper: [{lower}, {upper}]")]
    BoundsInverted {
        /// Offending coordinate.
        index: usize,
        /// Its lower bound.
        lower: f64,
        /// Its upper bound.
        upper: f64,
    },
    /// The start point lies outside the bounds.
    #[error("start coordinate {index} = {value} is outside [{lower}, {upper}]")]
    StartOutsideBounds {
        /// Offending coordinate.
        index: usize,
        /// Its start value.
        value: f64,
        /// Its lower bound.
        lower: f64,
        /// Its upper bound.
        upper: f64,
    },
    /// The population size is below 2.
    #[error("population {0} is below 2")]
    PopulationTooSmall(usize),
    /// A tolerance is negative or NaN.
    #[error("tolerance {what} = {value} is not ≥ 0")]
    BadTolerance {
        /// Which tolerance (`"tol_fun"`, `"tol_x"`).
        what: &'static str,
        /// Its value.
        value: f64,
    },
    /// The budget does not allow a single generation (`max_iterations = 0` or
    /// `max_evaluations < λ`).
    #[error(
        "budget allows no generation: max_iterations {max_iterations}, max_evaluations {max_evaluations}, population {population}"
    )]
    NoBudget {
        /// The generation limit.
        max_iterations: usize,
        /// The evaluation limit.
        max_evaluations: usize,
        /// The population size.
        population: usize,
    },
    /// The objective returned a number of costs different from the batch size.
    #[error("objective returned {got} costs for a batch of {expected}")]
    BatchLength {
        /// The batch size λ.
        expected: usize,
        /// The number of costs returned.
        got: usize,
    },
}

/// Box–Muller standard normal deviates through `libm`, caching the second deviate of each pair.
struct Normal01 {
    spare: Option<f64>,
}

impl Normal01 {
    fn sample(&mut self, rng: &mut StdRng) -> f64 {
        if let Some(z) = self.spare.take() {
            return z;
        }
        // u1 in (0, 1] so that ln(u1) is finite.
        let u1 = 1.0 - rng.random::<f64>();
        let u2: f64 = rng.random();
        let r = libm::sqrt(-2.0 * libm::log(u1));
        let theta = 2.0 * core::f64::consts::PI * u2;
        self.spare = Some(r * libm::sin(theta));
        r * libm::cos(theta)
    }
}

/// Validated box bounds in original units (`±∞` where unbounded).
struct Bounds {
    lower: Vec<f64>,
    upper: Vec<f64>,
}

impl Bounds {
    fn contains(&self, x: &[f64]) -> bool {
        x.iter()
            .zip(self.lower.iter().zip(&self.upper))
            .all(|(&v, (&lo, &hi))| v >= lo && v <= hi)
    }

    fn clamp(&self, x: &mut [f64]) {
        for (v, (&lo, &hi)) in x.iter_mut().zip(self.lower.iter().zip(&self.upper)) {
            *v = v.clamp(lo, hi);
        }
    }
}

fn validate(x0: &[f64], s: &CmaesSettings) -> Result<(usize, Option<Bounds>), CmaesError> {
    let n = x0.len();
    if n == 0 {
        return Err(CmaesError::EmptyStart);
    }
    if let Some(index) = x0.iter().position(|v| !v.is_finite()) {
        return Err(CmaesError::NonFiniteStart { index });
    }
    if s.sigma.len() != n {
        return Err(CmaesError::DimensionMismatch {
            what: "sigma",
            expected: n,
            got: s.sigma.len(),
        });
    }
    if let Some(index) = s.sigma.iter().position(|&v| !(v.is_finite() && v > 0.0)) {
        return Err(CmaesError::BadSigma {
            index,
            value: s.sigma[index],
        });
    }
    for (what, b) in [("lower", &s.lower), ("upper", &s.upper)] {
        if let Some(b) = b
            && b.len() != n
        {
            return Err(CmaesError::DimensionMismatch {
                what,
                expected: n,
                got: b.len(),
            });
        }
    }
    let bounds = if s.lower.is_none() && s.upper.is_none() {
        None
    } else {
        let lower = s.lower.clone().unwrap_or_else(|| vec![f64::NEG_INFINITY; n]);
        let upper = s.upper.clone().unwrap_or_else(|| vec![f64::INFINITY; n]);
        for i in 0..n {
            let (lo, hi) = (lower[i], upper[i]);
            if lo.is_nan() || hi.is_nan() || lo >= hi {
                return Err(CmaesError::BoundsInverted {
                    index: i,
                    lower: lo,
                    upper: hi,
                });
            }
            if !(x0[i] >= lo && x0[i] <= hi) {
                return Err(CmaesError::StartOutsideBounds {
                    index: i,
                    value: x0[i],
                    lower: lo,
                    upper: hi,
                });
            }
        }
        Some(Bounds { lower, upper })
    };
    let lambda = s.population_for(n);
    if lambda < 2 {
        return Err(CmaesError::PopulationTooSmall(lambda));
    }
    for (what, value) in [("tol_fun", s.tol_fun), ("tol_x", s.tol_x)] {
        if value.is_nan() || value < 0.0 {
            return Err(CmaesError::BadTolerance { what, value });
        }
    }
    if s.max_iterations == 0 || s.max_evaluations < lambda {
        return Err(CmaesError::NoBudget {
            max_iterations: s.max_iterations,
            max_evaluations: s.max_evaluations,
            population: lambda,
        });
    }
    Ok((lambda, bounds))
}

/// Square n×n matrix, row-major.
#[derive(Clone)]
struct Mat {
    n: usize,
    a: Vec<f64>,
}

impl Mat {
    fn identity(n: usize) -> Self {
        let mut a = vec![0.0; n * n];
        for i in 0..n {
            a[i * n + i] = 1.0;
        }
        Self { n, a }
    }

    fn get(&self, i: usize, j: usize) -> f64 {
        self.a[i * self.n + j]
    }

    fn set(&mut self, i: usize, j: usize, v: f64) {
        self.a[i * self.n + j] = v;
    }
}

/// Eigendecomposition `C = B diag(d²) Bᵀ` of the symmetric matrix `c` by the cyclic Jacobi
/// method; `None` when an eigenvalue is not positive (or not finite), or the condition number
/// exceeds [`MAX_CONDITION`].
///
/// Jacobi is used (rather than a library QR) because it is short, plain scalar code with a fixed
/// operation order, and is accurate in the *relative* sense for positive definite matrices, which
/// matters for the small eigenvalues of an ill-conditioned C. A pair `(p, q)` is rotated while
/// `|a_pq| > 1e-15·√|a_pp·a_qq|`; sweeps end when none is, or after 64 sweeps.
fn decompose(c: &Mat) -> Option<(Mat, Vec<f64>)> {
    let n = c.n;
    if c.a.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let mut a = c.clone();
    let mut v = Mat::identity(n);
    for _sweep in 0..64 {
        let mut rotated = false;
        for p in 0..n {
            for q in (p + 1)..n {
                let apq = a.get(p, q);
                let app = a.get(p, p);
                let aqq = a.get(q, q);
                if apq == 0.0 || libm::fabs(apq) <= 1e-15 * libm::sqrt(libm::fabs(app * aqq)) {
                    continue;
                }
                rotated = true;
                let theta = (aqq - app) / (2.0 * apq);
                let t = if libm::fabs(theta) > 1e150 {
                    0.5 / theta
                } else {
                    let sgn = if theta >= 0.0 { 1.0 } else { -1.0 };
                    sgn / (libm::fabs(theta) + libm::sqrt(theta * theta + 1.0))
                };
                let cs = 1.0 / libm::sqrt(t * t + 1.0);
                let sn = t * cs;
                // A ← Jᵀ A J with J the rotation in the (p, q) plane.
                for k in 0..n {
                    let (akp, akq) = (a.get(k, p), a.get(k, q));
                    a.set(k, p, cs * akp - sn * akq);
                    a.set(k, q, sn * akp + cs * akq);
                }
                for k in 0..n {
                    let (apk, aqk) = (a.get(p, k), a.get(q, k));
                    a.set(p, k, cs * apk - sn * aqk);
                    a.set(q, k, sn * apk + cs * aqk);
                }
                a.set(p, q, 0.0);
                a.set(q, p, 0.0);
                // V ← V J.
                for k in 0..n {
                    let (vkp, vkq) = (v.get(k, p), v.get(k, q));
                    v.set(k, p, cs * vkp - sn * vkq);
                    v.set(k, q, sn * vkp + cs * vkq);
                }
            }
        }
        if !rotated {
            break;
        }
    }
    let mut min = f64::INFINITY;
    let mut max = 0.0_f64;
    let mut d = Vec::with_capacity(n);
    for i in 0..n {
        let e = a.get(i, i);
        if !(e > 0.0 && e.is_finite()) {
            return None;
        }
        min = min.min(e);
        max = max.max(e);
        d.push(libm::sqrt(e));
    }
    if max > MAX_CONDITION * min {
        return None;
    }
    Some((v, d))
}

/// Minimises a cost with CMA-ES from `x0`, calling `eval` once per generation with the whole
/// population (exactly λ points, all inside the bounds) and expecting λ costs back in the same
/// order. See the [module documentation](self) for the algorithm, the bounds handling, the
/// treatment of non-finite costs and the stopping rules.
///
/// # Errors
/// [`CmaesError`] for invalid settings (checked before the first call), or
/// [`CmaesError::BatchLength`] if `eval` returns the wrong number of costs.
#[allow(clippy::too_many_lines)]
pub fn minimize(
    x0: &[f64],
    settings: &CmaesSettings,
    mut eval: impl FnMut(&[Vec<f64>]) -> Vec<f64>,
) -> Result<CmaesResult, CmaesError> {
    let (lambda, bounds) = validate(x0, settings)?;
    let n = x0.len();
    let nf = n as f64;
    let scale = &settings.sigma;

    // Strategy parameters (Hansen 2016, Table 1, positive weights only).
    let mu = lambda / 2;
    let mut weights: Vec<f64> = (1..=mu)
        .map(|i| libm::log((lambda as f64 + 1.0) / 2.0) - libm::log(i as f64))
        .collect();
    let wsum: f64 = weights.iter().sum();
    for w in &mut weights {
        *w /= wsum;
    }
    let mu_eff = 1.0 / weights.iter().map(|w| w * w).sum::<f64>();
    let c_sigma = (mu_eff + 2.0) / (nf + mu_eff + 5.0);
    let d_sigma = 1.0 + 2.0 * (libm::sqrt((mu_eff - 1.0) / (nf + 1.0)) - 1.0).max(0.0) + c_sigma;
    let c_c = (4.0 + mu_eff / nf) / (nf + 4.0 + 2.0 * mu_eff / nf);
    let c_1 = 2.0 / ((nf + 1.3) * (nf + 1.3) + mu_eff);
    let c_mu = (1.0 - c_1).min(2.0 * (mu_eff - 2.0 + 1.0 / mu_eff) / ((nf + 2.0) * (nf + 2.0) + mu_eff));
    let chi_n = libm::sqrt(nf) * (1.0 - 1.0 / (4.0 * nf) + 1.0 / (21.0 * nf * nf));
    let ps_factor = libm::sqrt(c_sigma * (2.0 - c_sigma) * mu_eff);
    let pc_factor = libm::sqrt(c_c * (2.0 - c_c) * mu_eff);
    let hist_len = 10 + (30 * n).div_ceil(lambda);

    // State, in normalised coordinates y = (x − x0)/σ_i.
    let mut mean = vec![0.0; n];
    let mut sigma = 1.0_f64;
    let mut c = Mat::identity(n);
    let mut b = Mat::identity(n);
    let mut d = vec![1.0; n];
    let mut p_sigma = vec![0.0; n];
    let mut p_c = vec![0.0; n];
    let mut rng = StdRng::seed_from_u64(settings.seed);
    let mut normal = Normal01 { spare: None };

    let to_x = |y: &[f64]| -> Vec<f64> {
        y.iter()
            .zip(x0.iter().zip(scale))
            .map(|(&yi, (&x0i, &si))| x0i + si * yi)
            .collect()
    };

    let mut best_x = x0.to_vec();
    let mut best_f = f64::INFINITY;
    let mut history: Vec<f64> = Vec::with_capacity(hist_len + 1);
    let mut pop_y: Vec<Vec<f64>> = vec![vec![0.0; n]; lambda];
    let mut pop_x: Vec<Vec<f64>> = vec![vec![0.0; n]; lambda];
    let mut z = vec![0.0; n];
    let mut iterations = 0_usize;
    let mut evaluations = 0_usize;

    let stop = loop {
        if iterations >= settings.max_iterations {
            break StopReason::MaxIterations;
        }
        if evaluations.saturating_add(lambda) > settings.max_evaluations {
            break StopReason::MaxEvaluations;
        }

        // 1. Sample (with rejection resampling against the bounds).
        for k in 0..lambda {
            let mut tries = 0;
            loop {
                for zi in &mut z {
                    *zi = normal.sample(&mut rng);
                }
                for i in 0..n {
                    let mut s = 0.0;
                    for j in 0..n {
                        s += b.get(i, j) * d[j] * z[j];
                    }
                    pop_y[k][i] = mean[i] + sigma * s;
                }
                pop_x[k] = to_x(&pop_y[k]);
                match &bounds {
                    None => break,
                    Some(bd) if bd.contains(&pop_x[k]) => break,
                    Some(bd) => {
                        tries += 1;
                        if tries > MAX_RESAMPLES {
                            bd.clamp(&mut pop_x[k]);
                            for i in 0..n {
                                pop_y[k][i] = (pop_x[k][i] - x0[i]) / scale[i];
                            }
                            break;
                        }
                    }
                }
            }
        }

        // 2. Evaluate as one batch and rank.
        let costs = eval(&pop_x);
        if costs.len() != lambda {
            return Err(CmaesError::BatchLength {
                expected: lambda,
                got: costs.len(),
            });
        }
        iterations += 1;
        evaluations += lambda;
        let fitness: Vec<f64> = costs
            .iter()
            .map(|&f| if f.is_finite() { f } else { f64::INFINITY })
            .collect();
        let mut order: Vec<usize> = (0..lambda).collect();
        order.sort_by(|&a, &b| fitness[a].total_cmp(&fitness[b]));
        let best_k = order[0];
        if fitness[best_k] < best_f {
            best_f = fitness[best_k];
            best_x.clone_from(&pop_x[best_k]);
        }
        history.push(fitness[best_k]);
        if history.len() > hist_len {
            history.remove(0);
        }

        // 3. Recombination.
        let old_mean = mean.clone();
        let mut y_w = vec![0.0; n];
        for (w, &k) in weights.iter().zip(&order) {
            for i in 0..n {
                y_w[i] += w * (pop_y[k][i] - old_mean[i]) / sigma;
            }
        }
        for i in 0..n {
            mean[i] = old_mean[i] + sigma * y_w[i];
        }

        // 4. Step-size path: C^{-1/2} y_w = B D^{-1} Bᵀ y_w.
        let bt_y: Vec<f64> = (0..n)
            .map(|j| {
                let s: f64 = y_w.iter().enumerate().map(|(i, &v)| b.get(i, j) * v).sum();
                s / d[j]
            })
            .collect();
        for (i, ps) in p_sigma.iter_mut().enumerate() {
            let s: f64 = bt_y.iter().enumerate().map(|(j, &v)| b.get(i, j) * v).sum();
            *ps = (1.0 - c_sigma) * *ps + ps_factor * s;
        }
        let ps_norm = libm::sqrt(p_sigma.iter().map(|v| v * v).sum::<f64>());

        // 5–6. Stall indicator and covariance path.
        let gen_pow = libm::pow(1.0 - c_sigma, 2.0 * iterations as f64);
        let h_sigma = ps_norm / libm::sqrt(1.0 - gen_pow) < (1.4 + 2.0 / (nf + 1.0)) * chi_n;
        let hs = if h_sigma { 1.0 } else { 0.0 };
        for i in 0..n {
            p_c[i] = (1.0 - c_c) * p_c[i] + hs * pc_factor * y_w[i];
        }

        // 7. Covariance update (rank one + rank μ), upper triangle then mirrored.
        let delta_h = (1.0 - hs) * c_c * (2.0 - c_c);
        let keep = 1.0 + c_1 * delta_h - c_1 - c_mu;
        let steps: Vec<Vec<f64>> = order[..mu]
            .iter()
            .map(|&k| (0..n).map(|i| (pop_y[k][i] - old_mean[i]) / sigma).collect())
            .collect();
        for i in 0..n {
            for j in i..n {
                let mut rank_mu = 0.0;
                for (w, y) in weights.iter().zip(&steps) {
                    rank_mu += w * y[i] * y[j];
                }
                let v = keep * c.get(i, j) + c_1 * p_c[i] * p_c[j] + c_mu * rank_mu;
                c.set(i, j, v);
                c.set(j, i, v);
            }
        }

        // 8. Step-size update (exponent capped at 1).
        sigma *= libm::exp(((c_sigma / d_sigma) * (ps_norm / chi_n - 1.0)).min(1.0));

        // 9. Eigendecomposition.
        match decompose(&c) {
            Some((nb, nd)) => {
                b = nb;
                d = nd;
            }
            None => break StopReason::ConditionCov,
        }

        // Stopping criteria.
        if history.len() >= hist_len {
            let mut lo = f64::INFINITY;
            let mut hi = f64::NEG_INFINITY;
            for &f in history.iter().chain(&fitness) {
                lo = lo.min(f);
                hi = hi.max(f);
            }
            if hi - lo < settings.tol_fun {
                break StopReason::TolFun;
            }
        }
        if (0..n).all(|i| {
            sigma * libm::sqrt(c.get(i, i)) * scale[i] < settings.tol_x
                && sigma * libm::fabs(p_c[i]) * scale[i] < settings.tol_x
        }) {
            break StopReason::TolX;
        }
        let mean_x = to_x(&mean);
        if (0..n).any(|i| mean_x[i] + 0.2 * sigma * libm::sqrt(c.get(i, i)) * scale[i] == mean_x[i]) {
            break StopReason::NoEffectCoord;
        }
    };

    // Outputs in original units.
    let mut mean_x = to_x(&mean);
    if let Some(bd) = &bounds {
        bd.clamp(&mut mean_x);
    }
    let final_sigma = (0..n).map(|i| sigma * libm::sqrt(c.get(i, i)) * scale[i]).collect();
    let final_population_spread = if iterations == 0 {
        vec![0.0; n]
    } else {
        let lf = lambda as f64;
        (0..n)
            .map(|i| {
                let m = pop_x.iter().map(|x| x[i]).sum::<f64>() / lf;
                let var = pop_x.iter().map(|x| (x[i] - m) * (x[i] - m)).sum::<f64>() / (lf - 1.0);
                libm::sqrt(var)
            })
            .collect()
    };
    Ok(CmaesResult {
        x: best_x,
        f: best_f,
        iterations,
        evaluations,
        stop,
        final_population_spread,
        final_sigma,
        mean: mean_x,
    })
}
