//! Automatic detection of the injection device's steel BBs in an X-ray image, with sub-pixel
//! centres matched to the model's BBs (issue 5; the paper annotated the BBs by hand).
//!
//! The input is a line-integral image (`−ln(I/N0)`, the [`XrayOutput::NegLog`] output of
//! [`foramen_imaging::xray::expose`], or a DRR): a BB is a bright, round blob of radius
//! `r ≈ R_BB · SDD / (z · pixel)` pixels (`z` the BB's depth: the rough pose's, else
//! [`DetectSettings::nominal_depth_mm`]).
//!
//! 1. **Blobs** ([`find_blobs`]): the image smoothed with a Gaussian of σ = r/√2 (the scale at
//!    which a Laplacian of Gaussian peaks for a disc of radius r), the scale-normalised response
//!    `−σ²∇²` by central differences, its 3 × 3 local maxima above the median plus
//!    [`DetectSettings::min_response_mads`] scaled MADs, greedy non-maximum suppression within
//!    `r`. The Hessian of the smoothed image at the peak gives the *roundness* `|λ₁|/|λ₂|`
//!    (both negative at a blob; the steel tube's walls and the needle are ridges with a ratio
//!    near 0): blobs below [`DetectSettings::min_roundness`] are dropped, the
//!    [`DetectSettings::max_candidates`] strongest kept.
//! 2. **Sub-pixel centre**: on the raw pixels within `2r` of the peak, the projected sphere
//!    `a + b·du + c·dv + A·√(max(0, R² − ρ²))` (a plane for the background) is fitted by
//!    variable projection — the linear `(a, b, c, A)` solved exactly for each `(u₀, v₀, R)`, these
//!    three by Nelder–Mead — with pixels whose residual exceeds 3 robust σ down-weighted in a
//!    second pass (a neighbouring edge, another BB). The centre is the fitted disc's centre;
//!    the perspective offset between a sphere's outline centre and its projected centre
//!    (about `(R_BB/z)² · x` at the detector, under 0.01 px for this device at 700 mm) is
//!    not corrected. A blob whose fitted radius is not within a factor 1.6 of `r` or whose
//!    amplitude is not positive is dropped.
//! 3. **Matching**: with a rough pose, the model's predicted centres are shifted as a whole
//!    by the image shift (one prediction onto one blob, at most
//!    [`DetectSettings::prior_gate_px`]) that brings the most predictions within `r` of a
//!    blob, and matched there; without, a seeded RANSAC over correspondences
//!    ([`DetectSettings::seed`]): 4 blobs (of the strongest `n_bb + 3`) and 4 distinct model
//!    BBs, EPnP ([`pnp::epnp`]), the model projected and counted within
//!    [`DetectSettings::hypothesis_gate_px`] of a blob (mutually nearest). A sample is first
//!    pre-tested without the EPnP: the affine camera through its four correspondences must be
//!    close to a scaled orthographic one (`affine_plausible`; a mislabelled sample gives an
//!    arbitrary one), which skips most wrong samples at a fraction of the cost. The
//!    refinement below (three times: PnP with refinement, [`pnp::solve_pnp`], on the matches,
//!    and matches redone under the new pose within [`DetectSettings::final_gate_px`]) is run
//!    on the first hypothesis with [`DetectSettings::accept_inliers`] inliers, and the search
//!    stops there only if the refined matches still number that many and fit their pose within
//!    [`DetectSettings::verify_rms_px`] (clutter agreeing with a wrong pose by chance does not
//!    survive it); otherwise it goes on, and after
//!    [`DetectSettings::max_hypotheses`] the best unverified hypothesis is refined. Model BBs whose projections lie closer than 2.2 r to
//!    each other are left out (their blobs merge), as are those outside the image.
//!
//! The result ([`Detection`]) holds the [`BbObservation`]s with model indices and per-BB
//! confidence (roundness × fit quality, see [`Candidate::confidence`]), the pose and its
//! reprojection RMS, and for every model BB not observed the reason ([`Missing`]).
//!
//! Deterministic: single-threaded, the RANSAC's `StdRng` seeded, ties broken by index.
//!
//! [`XrayOutput::NegLog`]: foramen_imaging::xray::XrayOutput::NegLog

use foramen_geometry::{Carm, Device, Point, Pose};
use foramen_imaging::{CarmGeometry, Image};
use foramen_registration::pnp::{self, PnpError, RefineSettings};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::bb::BbObservation;

/// Settings of [`detect_bbs`] (pixels of the image unless named otherwise).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct DetectSettings {
    /// BB depth (mm from the source) used for the expected radius when no rough pose is given.
    pub nominal_depth_mm: f64,
    /// Blob threshold: median response plus this many scaled MADs.
    pub min_response_mads: f64,
    /// Smallest Hessian eigenvalue ratio of a blob (1 for a disc, ≈ 0 for a ridge).
    pub min_roundness: f64,
    /// Blobs kept (strongest first).
    pub max_candidates: usize,
    /// With a rough pose: the largest image shift between the predicted and detected BBs.
    pub prior_gate_px: f64,
    /// RANSAC: a projected model BB within this distance of a blob is an inlier.
    pub hypothesis_gate_px: f64,
    /// RANSAC stops at the first hypothesis with this many inliers (or all the blobs, if fewer).
    pub accept_inliers: usize,
    /// RANSAC hypotheses at most.
    pub max_hypotheses: usize,
    /// Matches under the refined pose are kept within this reprojection distance.
    pub final_gate_px: f64,
    /// Seed of the RANSAC's `StdRng`.
    pub seed: u64,
    /// RANSAC: an accepted hypothesis's refined matches must fit their pose within this RMS.
    pub verify_rms_px: f64,
}

impl Default for DetectSettings {
    /// 700 mm; 8 MADs; roundness 0.4; 30 blobs; gates 80 / 4 / 2 px; accept 6 inliers;
    /// 300 000 hypotheses; seed 0; verified within 1 px RMS.
    fn default() -> Self {
        Self {
            nominal_depth_mm: 700.0,
            min_response_mads: 8.0,
            min_roundness: 0.4,
            max_candidates: 30,
            prior_gate_px: 80.0,
            hypothesis_gate_px: 4.0,
            accept_inliers: 6,
            max_hypotheses: 300_000,
            final_gate_px: 2.0,
            seed: 0,
            verify_rms_px: 1.0,
        }
    }
}

/// Why no BBs were detected and matched.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DetectError {
    /// The image's size is not the camera's.
    #[error("image is {image_width} × {image_height} pixels but the camera is {camera_width} × {camera_height}")]
    SizeMismatch {
        /// Image columns.
        image_width: usize,
        /// Image rows.
        image_height: usize,
        /// Camera columns.
        camera_width: usize,
        /// Camera rows.
        camera_height: usize,
    },
    /// A settings or model value is out of range; the text names it.
    #[error("invalid BB detection input: {0}")]
    InvalidInput(&'static str),
    /// Fewer blobs than a pose needs.
    #[error("found {found} BB-like blobs, at least 4 are needed")]
    TooFewBlobs {
        /// Blobs found.
        found: usize,
    },
    /// No correspondence hypothesis reached 4 inliers.
    #[error("no match of {blobs} blobs to the {model} model BBs after {hypotheses} hypotheses")]
    NoMatch {
        /// Blobs found.
        blobs: usize,
        /// Model BBs.
        model: usize,
        /// Hypotheses tried.
        hypotheses: usize,
    },
    /// The PnP on the matched BBs failed.
    #[error("PnP on {matched} matched BBs: {source}")]
    Pnp {
        /// Matches.
        matched: usize,
        /// The PnP error.
        #[source]
        source: PnpError,
    },
}

/// A BB-like blob.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Candidate {
    /// Sub-pixel centre `(u, v)`.
    pub centre_px: [f64; 2],
    /// Scale-normalised LoG response at the peak.
    pub response: f64,
    /// Hessian eigenvalue ratio `|λ₁|/|λ₂|` in `[0, 1]`.
    pub roundness: f64,
    /// Fitted disc radius (pixels).
    pub radius_px: f64,
    /// Fitted sphere amplitude (line-integral units per pixel of chord).
    pub amplitude: f64,
    /// RMS of the fit's residuals over the fitted peak height `A·R`.
    pub relative_rms: f64,
    /// The fit's residual noise level over its RMS, at most 1: the noise level is estimated
    /// from differences of neighbouring residuals (`1.4826 · median|Δe| / √2`, in which a
    /// smooth misfit cancels), so white photon noise gives ≈ 1 at any dose and a misfit (an
    /// edge, a merged blob, a non-spherical feature) less. A residual RMS under 2 % of the
    /// peak height counts as a perfect fit (1), as does a noise level under that floor.
    pub fit_quality: f64,
    /// `roundness × fit_quality`, in `[0, 1]`.
    pub confidence: f64,
}

/// Why a model BB has no observation.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Missing {
    /// Its projection under the pose is outside the image.
    Outside,
    /// Its projection is within 2.2 r of another BB's (the blobs merge).
    Overlapping,
    /// No blob within the gate of its projection.
    NotFound,
}

/// The result of [`detect_bbs`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Detection {
    /// Matched BBs, labelled, in model order.
    pub observations: Vec<BbObservation>,
    /// The pose from all matches (PnP with refinement).
    pub pose: Pose<Carm, Device>,
    /// RMS reprojection error of the matches under `pose` (pixels).
    pub rms_px: f64,
    /// Model BBs without an observation and why, in model order.
    pub missing: Vec<(usize, Missing)>,
    /// All blobs found (strongest first).
    pub candidates: Vec<Candidate>,
    /// The expected BB radius used (pixels).
    pub expected_radius_px: f64,
    /// RANSAC hypotheses tried (0 with a rough pose).
    pub hypotheses: usize,
}

fn gaussian_smooth(img: &[f64], w: usize, h: usize, sigma: f64) -> Vec<f64> {
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f64> = (-r..=r)
        .map(|i| libm::exp(-((i * i) as f64) / (2.0 * sigma * sigma)))
        .collect();
    let s: f64 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        let row = &img[y * w..(y + 1) * w];
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                acc += kv * row[clamp(x as isize + j as isize - r, w)];
            }
            tmp[y * w + x] = acc;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (j, kv) in k.iter().enumerate() {
                acc += kv * tmp[clamp(y as isize + j as isize - r, h) * w + x];
            }
            out[y * w + x] = acc;
        }
    }
    out
}

fn median(v: &mut [f64]) -> f64 {
    v.sort_by(f64::total_cmp);
    if v.is_empty() { 0.0 } else { v[v.len() / 2] }
}

/// The linear least squares of the sphere model for a given disc (weighted); returns the
/// coefficients `(a, b, c, A)` and the weighted sum of squared residuals.
fn sphere_fit(px: &[(f64, f64, f64)], weights: &[f64], u0: f64, v0: f64, r: f64) -> Option<([f64; 4], f64)> {
    let mut ata = nalgebra::Matrix4::<f64>::zeros();
    let mut atb = nalgebra::Vector4::<f64>::zeros();
    for (&(du, dv, val), &wt) in px.iter().zip(weights) {
        let rho2 = (du - u0) * (du - u0) + (dv - v0) * (dv - v0);
        let s = libm::sqrt((r * r - rho2).max(0.0));
        let row = nalgebra::Vector4::new(1.0, du, dv, s);
        ata += wt * row * row.transpose();
        atb += wt * val * row;
    }
    let x = ata.cholesky()?.solve(&atb);
    let mut ss = 0.0;
    for (&(du, dv, val), &wt) in px.iter().zip(weights) {
        let rho2 = (du - u0) * (du - u0) + (dv - v0) * (dv - v0);
        let s = libm::sqrt((r * r - rho2).max(0.0));
        let e = val - (x[0] + x[1] * du + x[2] * dv + x[3] * s);
        ss += wt * e * e;
    }
    Some(([x[0], x[1], x[2], x[3]], ss))
}

/// Nelder–Mead on three parameters (fixed iteration count, deterministic).
fn nelder_mead3(f: &dyn Fn(&[f64; 3]) -> f64, start: [f64; 3], step: [f64; 3], iterations: usize) -> [f64; 3] {
    let mut simplex: Vec<([f64; 3], f64)> = (0..4)
        .map(|i| {
            let mut p = start;
            if i > 0 {
                p[i - 1] += step[i - 1];
            }
            (p, f(&p))
        })
        .collect();
    for _ in 0..iterations {
        simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
        let mut c = [0.0; 3];
        for (p, _) in &simplex[..3] {
            for k in 0..3 {
                c[k] += p[k] / 3.0;
            }
        }
        let along = |t: f64| {
            let w = simplex[3].0;
            let mut q = [0.0; 3];
            for k in 0..3 {
                q[k] = c[k] + t * (w[k] - c[k]);
            }
            q
        };
        let xr = along(-1.0);
        let fr = f(&xr);
        if fr < simplex[0].1 {
            let xe = along(-2.0);
            let fe = f(&xe);
            simplex[3] = if fe < fr { (xe, fe) } else { (xr, fr) };
        } else if fr < simplex[2].1 {
            simplex[3] = (xr, fr);
        } else {
            let xc = if fr < simplex[3].1 { along(-0.5) } else { along(0.5) };
            let fc = f(&xc);
            if fc < fr.min(simplex[3].1) {
                simplex[3] = (xc, fc);
            } else {
                let best = simplex[0].0;
                for s in simplex.iter_mut().skip(1) {
                    for k in 0..3 {
                        s.0[k] = best[k] + 0.5 * (s.0[k] - best[k]);
                    }
                    s.1 = f(&s.0);
                }
            }
        }
    }
    simplex.sort_by(|a, b| a.1.total_cmp(&b.1));
    simplex[0].0
}

/// Fits the projected sphere around a peak (module docs, step 2): `(centre, radius, amplitude,
/// relative rms, fit quality)`.
fn refine_centre(img: &Image, peak: [f64; 2], r: f64) -> Option<Fit> {
    let half = (2.0 * r).ceil() as isize;
    let (pu, pv) = (peak[0].round() as isize, peak[1].round() as isize);
    let mut px = Vec::new();
    for dv in -half..=half {
        for du in -half..=half {
            let (u, v) = (pu + du, pv + dv);
            if u < 0 || v < 0 || u >= img.width as isize || v >= img.height as isize {
                continue;
            }
            if ((du * du + dv * dv) as f64) > (2.0 * r) * (2.0 * r) {
                continue;
            }
            let val = f64::from(img.pixels[v as usize * img.width + u as usize]);
            if val.is_finite() {
                px.push((du as f64, dv as f64, val));
            }
        }
    }
    if px.len() < 20 {
        return None;
    }
    let start = [peak[0] - pu as f64, peak[1] - pv as f64, r];
    let mut weights = vec![1.0; px.len()];
    let mut best = start;
    for pass in 0..2 {
        let cost = |p: &[f64; 3]| {
            if !(p[2] > 0.3 * r && p[2] < 2.0 * r) {
                return f64::INFINITY;
            }
            sphere_fit(&px, &weights, p[0], p[1], p[2]).map_or(f64::INFINITY, |(_, ss)| ss)
        };
        best = nelder_mead3(&cost, best, [0.5, 0.5, 0.1 * r], 120);
        if pass == 0 {
            let (x, _) = sphere_fit(&px, &weights, best[0], best[1], best[2])?;
            let mut res: Vec<f64> = px
                .iter()
                .map(|&(du, dv, val)| {
                    let rho2 = (du - best[0]).powi(2) + (dv - best[1]).powi(2);
                    let s = libm::sqrt((best[2] * best[2] - rho2).max(0.0));
                    (val - (x[0] + x[1] * du + x[2] * dv + x[3] * s)).abs()
                })
                .collect();
            let mut sorted = res.clone();
            let sigma = (1.4826 * median(&mut sorted)).max(1e-9);
            for (w, e) in weights.iter_mut().zip(res.iter_mut()) {
                let t = *e / (3.0 * sigma);
                *w = if t < 1.0 { (1.0 - t * t).powi(2) } else { 0.0 };
            }
        }
    }
    let (x, ss) = sphere_fit(&px, &weights, best[0], best[1], best[2])?;
    let wsum: f64 = weights.iter().sum();
    let height = x[3] * best[2];
    let rms = libm::sqrt(ss / wsum.max(1.0));
    let rel = rms / height.abs().max(1e-12);
    // The residuals' noise level from neighbour differences (white noise: σ√2 per difference;
    // a smooth misfit cancels in them), over the pixels the second pass kept.
    let side = (2 * half + 1) as usize;
    let mut grid = vec![f64::NAN; side * side];
    for (&(du, dv, val), &wt) in px.iter().zip(&weights) {
        if wt > 0.0 {
            let rho2 = (du - best[0]).powi(2) + (dv - best[1]).powi(2);
            let sph = libm::sqrt((best[2] * best[2] - rho2).max(0.0));
            let cell = (dv as isize + half) as usize * side + (du as isize + half) as usize;
            grid[cell] = val - (x[0] + x[1] * du + x[2] * dv + x[3] * sph);
        }
    }
    let mut diffs = Vec::with_capacity(2 * grid.len());
    for r in 0..side {
        for c in 0..side {
            let e = grid[r * side + c];
            if c + 1 < side && (e - grid[r * side + c + 1]).is_finite() {
                diffs.push((e - grid[r * side + c + 1]).abs());
            }
            if r + 1 < side && (e - grid[(r + 1) * side + c]).is_finite() {
                diffs.push((e - grid[(r + 1) * side + c]).abs());
            }
        }
    }
    let noise = 1.4826 * median(&mut diffs) / core::f64::consts::SQRT_2;
    // A residual below 2 % of the peak height is a good fit whatever its structure (noise-free
    // images, DRRs).
    let floor = 0.02 * height.abs();
    let fit_quality = if rms > floor {
        (noise.max(floor) / rms).min(1.0)
    } else {
        1.0
    };
    Some(Fit {
        centre: [pu as f64 + best[0], pv as f64 + best[1]],
        radius: best[2],
        amplitude: x[3],
        relative_rms: rel,
        fit_quality,
    })
}

/// The sphere fit of one blob.
struct Fit {
    centre: [f64; 2],
    radius: f64,
    amplitude: f64,
    relative_rms: f64,
    fit_quality: f64,
}

/// Finds BB-like blobs of expected radius `radius_px` (module docs, steps 1–2), strongest first.
///
/// # Errors
/// [`DetectError::InvalidInput`] for a radius or settings out of range.
pub fn find_blobs(img: &Image, radius_px: f64, settings: &DetectSettings) -> Result<Vec<Candidate>, DetectError> {
    if !(1.0..=200.0).contains(&radius_px) {
        return Err(DetectError::InvalidInput(
            "expected BB radius must be in [1, 200] pixels",
        ));
    }
    if !(settings.min_response_mads.is_finite() && settings.min_roundness.is_finite()) {
        return Err(DetectError::InvalidInput(
            "min_response_mads and min_roundness must be finite",
        ));
    }
    let (w, h) = (img.width, img.height);
    if w < 3 || h < 3 {
        return Ok(Vec::new());
    }
    let raw: Vec<f64> = img
        .pixels
        .iter()
        .map(|&p| if p.is_finite() { f64::from(p) } else { 0.0 })
        .collect();
    let sigma = radius_px / core::f64::consts::SQRT_2;
    let g = gaussian_smooth(&raw, w, h, sigma);
    let s2 = sigma * sigma;
    let mut resp = vec![0.0; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let i = y * w + x;
            resp[i] = -s2 * (g[i - 1] + g[i + 1] + g[i - w] + g[i + w] - 4.0 * g[i]);
        }
    }
    let mut sample: Vec<f64> = resp.iter().step_by(7).copied().collect();
    let med = median(&mut sample);
    let mut dev: Vec<f64> = sample.iter().map(|v| (v - med).abs()).collect();
    let mad = 1.4826 * median(&mut dev);
    let threshold = med + settings.min_response_mads * mad.max(1e-12);
    let margin = 1usize;
    let mut peaks: Vec<(f64, usize, usize)> = Vec::new();
    for y in margin..h - margin {
        for x in margin..w - margin {
            let v = resp[y * w + x];
            if v <= threshold {
                continue;
            }
            let mut is_max = true;
            'n: for dy in -1isize..=1 {
                for dx in -1isize..=1 {
                    if (dx, dy) == (0, 0) {
                        continue;
                    }
                    let j = (y as isize + dy) as usize * w + (x as isize + dx) as usize;
                    // Ties: the first in raster order wins.
                    if resp[j] > v || (resp[j] == v && j < y * w + x) {
                        is_max = false;
                        break 'n;
                    }
                }
            }
            if is_max {
                peaks.push((v, x, y));
            }
        }
    }
    peaks.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.2.cmp(&b.2)).then(a.1.cmp(&b.1)));
    let mut out: Vec<Candidate> = Vec::new();
    let mut accepted: Vec<[f64; 2]> = Vec::new();
    for (v, x, y) in peaks {
        if out.len() >= settings.max_candidates {
            break;
        }
        let (xf, yf) = (x as f64, y as f64);
        if accepted
            .iter()
            .any(|a| (a[0] - xf).powi(2) + (a[1] - yf).powi(2) < radius_px * radius_px)
        {
            continue;
        }
        accepted.push([xf, yf]);
        let i = y * w + x;
        let lxx = g[i - 1] + g[i + 1] - 2.0 * g[i];
        let lyy = g[i - w] + g[i + w] - 2.0 * g[i];
        let lxy = 0.25 * (g[i + w + 1] + g[i - w - 1] - g[i + w - 1] - g[i - w + 1]);
        let tr = lxx + lyy;
        let disc = libm::sqrt(((lxx - lyy) * 0.5).powi(2) + lxy * lxy);
        let (l1, l2) = (0.5 * tr + disc, 0.5 * tr - disc); // l1 ≥ l2
        let roundness = if l1 < 0.0 && l2 < 0.0 { l1 / l2 } else { 0.0 };
        if roundness < settings.min_roundness {
            continue;
        }
        // Sub-pixel peak of the response (paraboloid per axis) as the fit's start.
        let sub = |a: f64, b: f64, c: f64| {
            let d = a - 2.0 * b + c;
            if d < 0.0 {
                (0.5 * (a - c) / d).clamp(-0.5, 0.5)
            } else {
                0.0
            }
        };
        let start = [
            xf + sub(resp[i - 1], resp[i], resp[i + 1]),
            yf + sub(resp[i - w], resp[i], resp[i + w]),
        ];
        let Some(Fit {
            centre,
            radius: rad,
            amplitude: amp,
            relative_rms: rel,
            fit_quality,
        }) = refine_centre(img, start, radius_px)
        else {
            continue;
        };
        if !(amp > 0.0 && rad > radius_px / 1.6 && rad < radius_px * 1.6) {
            continue;
        }
        if (centre[0] - start[0]).abs() > radius_px || (centre[1] - start[1]).abs() > radius_px {
            continue;
        }
        let confidence = (roundness * fit_quality).clamp(0.0, 1.0);
        out.push(Candidate {
            centre_px: centre,
            response: v,
            roundness,
            radius_px: rad,
            amplitude: amp,
            relative_rms: rel,
            fit_quality,
            confidence,
        });
    }
    Ok(out)
}

fn dist2(a: &[f64; 2], b: &[f64; 2]) -> f64 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
}

/// Mutually nearest matches of predictions to blobs within `gate`: `assign[k] = Some(blob)`.
fn match_predictions(pred: &[Option<[f64; 2]>], blobs: &[Candidate], gate: f64) -> Vec<Option<usize>> {
    let g2 = gate * gate;
    let nearest_blob = |p: &[f64; 2]| {
        blobs
            .iter()
            .enumerate()
            .map(|(j, b)| (dist2(p, &b.centre_px), j))
            .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
    };
    pred.iter()
        .enumerate()
        .map(|(k, p)| {
            let p = p.as_ref()?;
            let (d, j) = nearest_blob(p)?;
            if d > g2 {
                return None;
            }
            // Mutual: no other prediction is nearer to blob j.
            let c = &blobs[j].centre_px;
            let better = pred.iter().enumerate().any(|(m, q)| {
                m != k
                    && q.as_ref()
                        .is_some_and(|q| dist2(q, c) < d || (dist2(q, c) == d && m < k))
            });
            if better { None } else { Some(j) }
        })
        .collect()
}

/// Matches under a rough pose: the image shift (one prediction onto one blob, within
/// `gate`) that matches the most predictions within `radius_px` of a blob, then those matches.
fn match_with_prior(pred: &[Option<[f64; 2]>], blobs: &[Candidate], gate: f64, radius_px: f64) -> Vec<Option<usize>> {
    let mut best: (usize, f64, Vec<Option<usize>>) = (0, f64::INFINITY, vec![None; pred.len()]);
    for p in pred.iter().flatten() {
        for b in blobs {
            let shift = [b.centre_px[0] - p[0], b.centre_px[1] - p[1]];
            let size = shift[0].hypot(shift[1]);
            if size > gate {
                continue;
            }
            let moved: Vec<Option<[f64; 2]>> = pred
                .iter()
                .map(|q| q.map(|q| [q[0] + shift[0], q[1] + shift[1]]))
                .collect();
            let assign = match_predictions(&moved, blobs, radius_px);
            let c = assign.iter().filter(|a| a.is_some()).count();
            // More matches win; among equals the smaller shift.
            if c > best.0 || (c == best.0 && size < best.1) {
                best = (c, size, assign);
            }
        }
    }
    best.2
}

fn inside(camera: &CarmGeometry, p: &[f64; 2], margin: f64) -> bool {
    p[0] >= margin
        && p[1] >= margin
        && p[0] <= camera.width as f64 - 1.0 - margin
        && p[1] <= camera.height as f64 - 1.0 - margin
}

/// Detects the BBs in `image` and matches them to `model_bbs` (see the module docs).
///
/// `prior` is an optional rough pose of the device (e.g. from the tracker chain) that predicts
/// where the BBs are; without it the correspondences are searched.
///
/// # Errors
/// [`DetectError`]: size mismatch, invalid settings or model, too few blobs, no match, or the
/// PnP's error.
pub fn detect_bbs(
    image: &Image,
    camera: &CarmGeometry,
    model_bbs: &[Point<Device>],
    bb_radius_mm: f64,
    prior: Option<&Pose<Carm, Device>>,
    settings: &DetectSettings,
) -> Result<Detection, DetectError> {
    if image.width != camera.width || image.height != camera.height {
        return Err(DetectError::SizeMismatch {
            image_width: image.width,
            image_height: image.height,
            camera_width: camera.width,
            camera_height: camera.height,
        });
    }
    if model_bbs.len() < 4 || !model_bbs.iter().all(|p| p.coords.coords.iter().all(|v| v.is_finite())) {
        return Err(DetectError::InvalidInput(
            "the model needs at least 4 finite BB centres",
        ));
    }
    if !(bb_radius_mm.is_finite() && bb_radius_mm > 0.0) {
        return Err(DetectError::InvalidInput("bb_radius_mm must be finite and > 0"));
    }
    let s = settings;
    if !(s.nominal_depth_mm.is_finite() && s.nominal_depth_mm > 0.0) {
        return Err(DetectError::InvalidInput("nominal_depth_mm must be finite and > 0"));
    }
    for v in [s.prior_gate_px, s.hypothesis_gate_px, s.final_gate_px, s.verify_rms_px] {
        if !(v.is_finite() && v > 0.0) {
            return Err(DetectError::InvalidInput("gates must be finite and > 0"));
        }
    }
    let depth = match prior {
        Some(p) => {
            let z: f64 = model_bbs.iter().map(|b| p.transform_point(b).coords.z).sum::<f64>() / model_bbs.len() as f64;
            if !(z.is_finite() && z > 0.0) {
                return Err(DetectError::InvalidInput(
                    "the rough pose puts the BBs behind the source",
                ));
            }
            z
        }
        None => s.nominal_depth_mm,
    };
    let radius_px = bb_radius_mm * camera.sdd_mm / (depth * camera.pixel_mm);
    let blobs = find_blobs(image, radius_px, s)?;
    if blobs.len() < 4 {
        return Err(DetectError::TooFewBlobs { found: blobs.len() });
    }
    let project_all = |pose: &Pose<Carm, Device>| -> Vec<Option<[f64; 2]>> {
        model_bbs
            .iter()
            .map(|b| camera.project(&pose.transform_point(b)))
            .collect()
    };
    let ((assign, pose), hypotheses) = match prior {
        Some(p) => {
            let assign = match_with_prior(&project_all(p), &blobs, s.prior_gate_px, radius_px);
            (
                refine_matches(camera, model_bbs, &blobs, assign, s.final_gate_px, &project_all)?,
                0,
            )
        }
        None => ransac(camera, model_bbs, &blobs, s, &project_all)?,
    };
    // Leave out merged and outside BBs.
    let pred = project_all(&pose);
    let mut missing = Vec::new();
    let mut observations = Vec::new();
    let mut ss = 0.0;
    for k in 0..model_bbs.len() {
        let reason = match &pred[k] {
            None => Some(Missing::Outside),
            Some(p) if !inside(camera, p, radius_px) => Some(Missing::Outside),
            Some(p) => {
                let merged = pred
                    .iter()
                    .enumerate()
                    .any(|(m, q)| m != k && q.as_ref().is_some_and(|q| dist2(p, q) < (2.2 * radius_px).powi(2)));
                if merged {
                    Some(Missing::Overlapping)
                } else if assign[k].is_none() {
                    Some(Missing::NotFound)
                } else {
                    None
                }
            }
        };
        match (reason, assign[k]) {
            (Some(r), _) => missing.push((k, r)),
            (None, Some(j)) => {
                let c = blobs[j].centre_px;
                if let Some(p) = &pred[k] {
                    ss += dist2(p, &c);
                }
                observations.push(BbObservation {
                    centre_px: c,
                    bb_index: Some(k),
                    confidence: blobs[j].confidence,
                });
            }
            (None, None) => missing.push((k, Missing::NotFound)),
        }
    }
    let rms_px = libm::sqrt(ss / observations.len().max(1) as f64);
    Ok(Detection {
        observations,
        pose,
        rms_px,
        missing,
        candidates: blobs,
        expected_radius_px: radius_px,
        hypotheses,
    })
}

/// Smallest normalised volume `|det M| / (|m₁||m₂||m₃|)` of the sample's three model
/// difference vectors for which [`affine_plausible`] judges it; flatter samples pass unjudged.
const AFFINE_MIN_VOLUME: f64 = 0.1;
/// Largest ratio of the affine camera's two row norms (1 for a scaled orthographic camera).
const AFFINE_MAX_ROW_RATIO: f64 = 1.5;
/// Largest |cos| of the angle between the affine camera's rows (0 for a scaled orthographic camera).
const AFFINE_MAX_ROW_COS: f64 = 0.35;

/// The RANSAC's cheap pre-test of a 4-correspondence sample, before EPnP: the affine camera
/// `p_i − p_0 = A (X_i − X_0)` through the sample (exact for four points) must be close to a
/// scaled orthographic one — rows of near-equal norm, near-orthogonal — as the device's
/// projection is (40 mm across at ≈ 700 mm: perspective departs from it by a few per cent).
/// A random mislabelled sample gives an arbitrary `A` and is rejected without the EPnP.
/// Samples whose model points are nearly coplanar (normalised volume below
/// [`AFFINE_MIN_VOLUME`], where `A` is ill-conditioned) are passed on to the EPnP unjudged.
fn affine_plausible(points: &[Point<Device>], pixels: &[[f64; 2]]) -> bool {
    let d = |i: usize| points[i].coords.coords - points[0].coords.coords;
    let m = nalgebra::Matrix3::from_rows(&[d(1).transpose(), d(2).transpose(), d(3).transpose()]);
    let norms = d(1).norm() * d(2).norm() * d(3).norm();
    if !(m.determinant().abs() >= AFFINE_MIN_VOLUME * norms) {
        return true;
    }
    let Some(inv) = m.try_inverse() else {
        return true;
    };
    let du = nalgebra::Vector3::new(
        pixels[1][0] - pixels[0][0],
        pixels[2][0] - pixels[0][0],
        pixels[3][0] - pixels[0][0],
    );
    let dv = nalgebra::Vector3::new(
        pixels[1][1] - pixels[0][1],
        pixels[2][1] - pixels[0][1],
        pixels[3][1] - pixels[0][1],
    );
    let (a1, a2) = (inv * du, inv * dv);
    let (n1, n2) = (a1.norm(), a2.norm());
    if !(n1 > 0.0 && n2 > 0.0) {
        return false;
    }
    let ratio = n1.max(n2) / n1.min(n2);
    ratio <= AFFINE_MAX_ROW_RATIO && (a1.dot(&a2) / (n1 * n2)).abs() <= AFFINE_MAX_ROW_COS
}

type Projector<'a> = dyn Fn(&Pose<Carm, Device>) -> Vec<Option<[f64; 2]>> + 'a;

/// Matches (model BB → blob) and the pose from them.
type Matches = (Vec<Option<usize>>, Pose<Carm, Device>);

fn count(assign: &[Option<usize>]) -> usize {
    assign.iter().filter(|a| a.is_some()).count()
}

/// Three times: PnP with refinement on the matches, then the matches redone under the new pose
/// within `gate` (kept while at least 4 match and they change). Returns the matches and the
/// pose from them.
fn refine_matches(
    camera: &CarmGeometry,
    model_bbs: &[Point<Device>],
    blobs: &[Candidate],
    mut assign: Vec<Option<usize>>,
    gate: f64,
    project_all: &Projector<'_>,
) -> Result<Matches, DetectError> {
    let mut pose = Pose::identity_between();
    for _ in 0..3 {
        let used: Vec<usize> = (0..model_bbs.len()).filter(|&k| assign[k].is_some()).collect();
        let points: Vec<Point<Device>> = used.iter().map(|&k| model_bbs[k]).collect();
        let pixels: Vec<[f64; 2]> = used
            .iter()
            .filter_map(|&k| assign[k].map(|j| blobs[j].centre_px))
            .collect();
        let r = pnp::solve_pnp(camera, &points, &pixels, &RefineSettings::default()).map_err(|source| {
            DetectError::Pnp {
                matched: used.len(),
                source,
            }
        })?;
        pose = r.pose;
        let next = match_predictions(&project_all(&pose), blobs, gate);
        if count(&next) < 4 || next == assign {
            break;
        }
        assign = next;
    }
    Ok((assign, pose))
}

/// RMS distance (pixels) of the matched blobs from their BBs' projections under `pose`.
fn match_rms(
    pose: &Pose<Carm, Device>,
    assign: &[Option<usize>],
    blobs: &[Candidate],
    project_all: &Projector<'_>,
) -> f64 {
    let pred = project_all(pose);
    let (mut ss, mut n) = (0.0, 0usize);
    for (k, a) in assign.iter().enumerate() {
        if let (Some(j), Some(p)) = (a, &pred[k]) {
            ss += dist2(p, &blobs[*j].centre_px);
            n += 1;
        }
    }
    if n == 0 {
        f64::INFINITY
    } else {
        libm::sqrt(ss / n as f64)
    }
}

fn ransac(
    camera: &CarmGeometry,
    model_bbs: &[Point<Device>],
    blobs: &[Candidate],
    s: &DetectSettings,
    project_all: &Projector<'_>,
) -> Result<(Matches, usize), DetectError> {
    let n = model_bbs.len();
    let pool = blobs.len().min(n + 3);
    let accept = s.accept_inliers.min(blobs.len()).max(4);
    let mut rng = StdRng::seed_from_u64(s.seed);
    let mut best: (usize, Vec<Option<usize>>) = (0, vec![None; n]);
    let mut tried = 0;
    let pick4 = |rng: &mut StdRng, m: usize| {
        let mut out = [0usize; 4];
        let mut k = 0;
        while k < 4 {
            let c = rng.random_range(0..m);
            if !out[..k].contains(&c) {
                out[k] = c;
                k += 1;
            }
        }
        out
    };
    while tried < s.max_hypotheses {
        tried += 1;
        let bi = pick4(&mut rng, pool);
        let mi = pick4(&mut rng, n);
        let points: Vec<Point<Device>> = mi.iter().map(|&k| model_bbs[k]).collect();
        let pixels: Vec<[f64; 2]> = bi.iter().map(|&j| blobs[j].centre_px).collect();
        if !affine_plausible(&points, &pixels) {
            continue;
        }
        let Ok(pose) = pnp::epnp(camera, &points, &pixels) else {
            continue;
        };
        let z = pose.translation().z;
        if !(z > 0.2 * camera.sdd_mm && z < camera.sdd_mm) {
            continue;
        }
        let assign = match_predictions(&project_all(&pose), blobs, s.hypothesis_gate_px);
        let c = count(&assign);
        if c >= accept {
            // Verified after refinement: a chance agreement of clutter with a wrong pose does
            // not keep its inliers under the refined pose within the final gate.
            match refine_matches(camera, model_bbs, blobs, assign, s.final_gate_px, project_all) {
                Ok((refined, pose))
                    if count(&refined) >= accept
                        && match_rms(&pose, &refined, blobs, project_all) <= s.verify_rms_px =>
                {
                    return Ok(((refined, pose), tried));
                }
                _ => continue,
            }
        }
        if c > best.0 {
            best = (c, assign);
        }
    }
    if best.0 < 4 {
        return Err(DetectError::NoMatch {
            blobs: blobs.len(),
            model: n,
            hypotheses: tried,
        });
    }
    let refined = refine_matches(camera, model_bbs, blobs, best.1, s.final_gate_px, project_all)?;
    Ok((refined, tried))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two projected spheres at sub-pixel centres and a long ridge (a tube wall) on a tilted
    /// background, noise-free.
    fn painted() -> Image {
        let (w, h) = (160, 120);
        let mut img = Image::zeros(w, h);
        let spheres = [([40.3, 50.7], 8.0), ([110.6, 70.2], 8.0)];
        for v in 0..h {
            for u in 0..w {
                let (x, y) = (u as f64, v as f64);
                let mut val = 0.5 + 0.002 * x - 0.001 * y;
                for (c, r) in spheres {
                    let rho2 = (x - c[0]).powi(2) + (y - c[1]).powi(2);
                    val += 0.3 * (r * r - rho2).max(0.0).sqrt();
                }
                // A ridge along v at u = 80, 6 px wide.
                val += 2.0 * (1.0 - ((x - 80.0) / 3.0).powi(2)).max(0.0);
                *img.at_mut(u, v) = val as f32;
            }
        }
        img
    }

    #[test]
    fn blobs_get_sub_pixel_centres_and_ridges_are_rejected() {
        let img = painted();
        let blobs = find_blobs(&img, 8.0, &DetectSettings::default()).unwrap();
        assert_eq!(blobs.len(), 2, "{blobs:?}");
        let mut centres: Vec<[f64; 2]> = blobs.iter().map(|b| b.centre_px).collect();
        centres.sort_by(|a, b| a[0].total_cmp(&b[0]));
        for (c, t) in centres.iter().zip([[40.3, 50.7], [110.6, 70.2]]) {
            assert!((c[0] - t[0]).hypot(c[1] - t[1]) < 0.05, "{c:?} vs {t:?}");
        }
        for b in &blobs {
            assert!((b.radius_px - 8.0).abs() < 0.2 && b.confidence > 0.8, "{b:?}");
        }
    }

    #[test]
    fn bad_input_is_named() {
        let camera = CarmGeometry::centred(160, 120, 0.2, 1000.0);
        let bbs: Vec<Point<Device>> = foramen_imaging::device::DEFAULT_BB_CENTRES
            .iter()
            .map(|c| Point::from_array(*c))
            .collect();
        let s = DetectSettings::default();
        let small = Image::zeros(10, 10);
        assert!(matches!(
            detect_bbs(&small, &camera, &bbs, 1.25, None, &s),
            Err(DetectError::SizeMismatch { image_width: 10, .. })
        ));
        let img = painted();
        assert!(matches!(
            detect_bbs(&img, &camera, &bbs[..3], 1.25, None, &s),
            Err(DetectError::InvalidInput(_))
        ));
        assert!(matches!(
            detect_bbs(&img, &camera, &bbs, -1.0, None, &s),
            Err(DetectError::InvalidInput(_))
        ));
        // Two blobs only: too few for a pose.
        let camera8 = CarmGeometry::centred(160, 120, 1.25 * 1000.0 / (700.0 * 8.0), 1000.0);
        assert_eq!(
            detect_bbs(&img, &camera8, &bbs, 1.25, None, &s).unwrap_err(),
            DetectError::TooFewBlobs { found: 2 }
        );
    }
}
