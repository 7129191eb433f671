//! Patch gradient-NCC as xreg's `ImgSimMetric2DPatchGradNCCCPU` computes it (note
//! `shared/notes/xreg.md` §2, checked against `xregImgSimMetric2DPatchCommon.cpp`,
//! `xregImgSimMetric2DPatchNCCCPU.cpp`, `xregImgSimMetric2DPatchGradNCCCPU.cpp`), in
//! `O(pixels)` per moving image.
//!
//! # Definition (xreg defaults, every app)
//! 1. Both images are smoothed with OpenCV's k = 5 Gaussian and differentiated with the 3×3
//!    Sobel ([`crate::preprocess::smoothed_gradients`]; §2 steps 1–2).
//! 2. One square patch of side `D = 2r+1` is centred at **every** pixel `(u, v)` with
//!    `r ≤ u ≤ W−1−r`, `r ≤ v ≤ H−1−r` (stride 1): `(W−2r)(H−2r)` patches (§2 step 3).
//! 3. Per patch and per gradient image, with `μ`, `σ` the mean and **sample** (N−1) standard
//!    deviation over the patch's "stats" pixels (all `N = D²` pixels; only the unmasked ones
//!    if [`PatchGradNccConfig::use_mask_for_patch_stats`]), each `σ` clamped to `≥ 1e-6`:
//!    `ncc = Σ_{unmasked q} ((m_q − μm)/σm) · (f_q − μf)/(σf · N_stats)` and
//!    `cost_p = 1 − ncc`. Unmasked this is `1 − ((N−1)/N)·r_Pearson`, in `[1/N, 2 − 1/N]`
//!    for non-constant patches: identical images give `1/N`, not 0 (§2 step 4). A constant
//!    patch has `ncc = 0`, cost 1.
//! 4. `PatchNCC = Σ_p w_p cost_p / Σ_p w_p` with `w_p = 1` unmasked, and with a mask
//!    `w_p` = fraction of unmasked pixels in the patch (§2 steps 5–6).
//! 5. `cost = ½ (PatchNCC_x + PatchNCC_y)`, same patches and weights for both (§2 step 5).
//!    Lower is better.
//!
//! # Deviations from xreg (deliberate)
//! - **Skipped patches.** xreg normalises the weights to sum 1 and then skips patches whose
//!   normalised weight is `≤ 1e-6`, yet keeps their weight in the denominator: a patch with a
//!   small unmasked fraction counts as a perfect match (cost 0), and which patches are skipped
//!   depends on the image size (a 359×359 image has ≈ 115k patches, so weights are ≈ 9e-6 each
//!   and fractions below ≈ 0.11 are dropped). Here only patches with no unmasked pixel are
//!   skipped; they have weight 0, so they contribute to neither sum.
//! - **Precision.** xreg accumulates in `f32`; here gradients are `f32` images (as OpenCV
//!   produces them) and every statistic is accumulated in `f64`.
//! - **Fully masked.** xreg divides by a zero total weight; [`PatchGradNcc::new`] rejects a
//!   mask that leaves no patch with an unmasked pixel.
//! - Not implemented (all off in xreg's apps): random patch subsets, patch stride ≠ 1,
//!   variance-based weights, `compute_mean_of_patch_sims`.
//!
//! # Fast path
//! [`PatchGradNcc::cost`] needs, per patch, the box sums `Σm`, `Σm²`, `Σ m·f_U` (and `Σ m_U`
//! when a mask is used with all-pixel statistics), where `f_U`, `m_U` are the gradient images
//! with masked pixels zeroed; the fixed-image terms (`μf`, `1/(σf N)`, `Σ_U f − N_U μf`) are
//! precomputed once. The box sums use a summed-area-table-style `O(pixels)` separable
//! sliding-window sum, but built from block prefix and suffix sums (van Herk / Gil–Werman
//! decomposition with blocks of `D` aligned to pixel 0): every window sum is the sum of one
//! suffix and one prefix of its own pixels, with no subtraction of large running totals, so
//! `f64` accuracy does not degrade with image size and an all-zero window sums to exactly 0
//! (a plain SAT difference `A − B − C + D` leaves rounding residue there, which the
//! `σ ≥ 1e-6` clamp would amplify in zero-gradient DRR background). Output rows are split
//! into fixed bands of `D` rows that run in parallel and reduce in band order, so the result
//! does not depend on the thread count. The moving image's gradients come interleaved per
//! pixel (`[gx, gy]`, [`crate::preprocess::smoothed_gradients_interleaved`]), all box-sum
//! lanes hold both directions side by side, each task reuses its scratch rows across bands,
//! and each horizontal window sum is turned into its patch's cost as soon as it is formed.
//! [`PatchGradNcc::reference_cost`] is the direct per-patch loop for checking it.

use foramen_imaging::image::Image;
use rayon::prelude::{IntoParallelIterator, IntoParallelRefIterator, ParallelIterator};

use crate::preprocess::{SMOOTH_KERNEL_WIDTH, smoothed_gradients, smoothed_gradients_interleaved};

/// xreg's lower bound on a patch's standard deviation.
pub const STD_DEV_FLOOR: f64 = 1.0e-6;

/// xreg apps' patch radius for a level: `lround(41 · ds)` (10 at `ds = 0.25`, 5 at `0.125`).
#[must_use]
pub fn patch_radius_for_ds(ds: f64) -> usize {
    (41.0 * ds).round().max(0.0) as usize
}

/// Configuration of [`PatchGradNcc`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PatchGradNccConfig {
    /// Patch radius `r`; patches are `(2r+1)²`. Must be ≥ 1.
    pub patch_radius: usize,
    /// OpenCV Gaussian width before the Sobel (xreg: 5); 0 or 1 disables smoothing.
    pub smooth_kernel_width: usize,
    /// Compute each patch's mean and standard deviation over its unmasked pixels only
    /// (xreg `use_mask_for_patch_stats_`, default `false`: over all patch pixels).
    pub use_mask_for_patch_stats: bool,
}

impl PatchGradNccConfig {
    /// The xreg app configuration for downsampling factor `ds`: radius `lround(41·ds)`,
    /// k = 5 smoothing, all-pixel patch statistics.
    #[must_use]
    pub fn for_ds(ds: f64) -> Self {
        Self {
            patch_radius: patch_radius_for_ds(ds),
            smooth_kernel_width: SMOOTH_KERNEL_WIDTH,
            use_mask_for_patch_stats: false,
        }
    }
}

impl Default for PatchGradNccConfig {
    /// [`PatchGradNccConfig::for_ds`]`(0.25)`, the paper's level (radius 10).
    fn default() -> Self {
        Self::for_ds(0.25)
    }
}

/// Why a [`PatchGradNcc`] could not be built.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SimilarityError {
    /// The patch radius is 0.
    #[error("patch radius must be at least 1")]
    ZeroRadius,
    /// The image is smaller than one patch.
    #[error("image {width}x{height} is smaller than a {diam}x{diam} patch")]
    ImageTooSmall {
        /// Image width.
        width: usize,
        /// Image height.
        height: usize,
        /// Patch side `2r+1`.
        diam: usize,
    },
    /// The smoothing kernel width is even.
    #[error("smoothing kernel width {0} must be odd")]
    EvenKernel(usize),
    /// The fixed image's pixel count does not match its size.
    #[error("fixed image has {got} pixels, expected {expected}")]
    BadImage {
        /// `width · height`.
        expected: usize,
        /// Pixels present.
        got: usize,
    },
    /// The mask's length is not `width · height`.
    #[error("mask has {got} entries, expected {expected}")]
    MaskSize {
        /// `width · height`.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// Every patch is entirely masked out.
    #[error("the mask leaves no patch with an unmasked pixel")]
    FullyMasked,
}

/// Which box sums the fast path needs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Mode {
    /// No mask, or mask with masked-only stats: sums of `s, s², s·f_U` with `s = m` or `m_U`.
    Three,
    /// Mask with all-pixel stats: `m, m², m·f_U, m_U`.
    Four,
}

/// Per-patch fixed-image terms, lanes `(x, y)` (the two gradient directions side by side, so
/// the per-patch arithmetic runs on both at once).
#[derive(Clone, Copy, Debug, Default)]
struct FixedPatch {
    /// Mean over stats pixels.
    mu: [f64; 2],
    /// `1 / (σf · N_stats)` (0 for a patch without stats pixels).
    inv: [f64; 2],
}

/// The patch gradient-NCC against one fixed image (see the module docs).
#[derive(Clone, Debug)]
pub struct PatchGradNcc {
    config: PatchGradNccConfig,
    width: usize,
    height: usize,
    mode: Mode,
    /// Row-major mask as 0/1 (`None`: everything used).
    mask: Option<Vec<f32>>,
    /// Fixed gradients (x, y), unmasked.
    fixed_grad: [Vec<f32>; 2],
    /// Fixed gradients `(x, y)` per pixel with masked pixels zeroed (`f_U`).
    fixed_u: Vec<[f32; 2]>,
    /// Per-patch fixed-image terms.
    patches: Vec<FixedPatch>,
    /// Per patch: `Σ_U f − N_U μf`, lanes `(x, y)` (only in [`Mode::Four`], else empty).
    cf: Vec<[f64; 2]>,
    /// Per patch: number of unmasked pixels.
    n_unmasked: Vec<u32>,
    /// Per patch weight (`None` without a mask: all 1).
    weights: Option<Vec<f64>>,
    total_weight: f64,
}

impl PatchGradNcc {
    /// Precomputes the fixed image's gradients and per-patch statistics. `mask` is row-major,
    /// `width · height` entries, `true` = use the pixel (xreg: nonzero).
    ///
    /// # Errors
    /// See [`SimilarityError`].
    pub fn new(fixed: &Image, config: PatchGradNccConfig, mask: Option<&[bool]>) -> Result<Self, SimilarityError> {
        let (w, h) = (fixed.width, fixed.height);
        if fixed.pixels.len() != w * h {
            return Err(SimilarityError::BadImage {
                expected: w * h,
                got: fixed.pixels.len(),
            });
        }
        let r = config.patch_radius;
        if r == 0 {
            return Err(SimilarityError::ZeroRadius);
        }
        let d = 2 * r + 1;
        if d > w || d > h {
            return Err(SimilarityError::ImageTooSmall {
                width: w,
                height: h,
                diam: d,
            });
        }
        let k = config.smooth_kernel_width;
        if k > 1 && k.is_multiple_of(2) {
            return Err(SimilarityError::EvenKernel(k));
        }
        if let Some(m) = mask
            && m.len() != w * h
        {
            return Err(SimilarityError::MaskSize {
                expected: w * h,
                got: m.len(),
            });
        }
        let mask_f: Option<Vec<f32>> = mask.map(|m| m.iter().map(|&b| if b { 1.0 } else { 0.0 }).collect());
        let (gx, gy) = smoothed_gradients(fixed, k);
        let (wp, hp) = (w - 2 * r, h - 2 * r);
        let n_patches = wp * hp;
        let n_full = (d * d) as f64;

        // Unmasked counts and weights per patch (direct; fixed side is computed once).
        let n_unmasked: Vec<u32> = match &mask_f {
            None => vec![(d * d) as u32; n_patches],
            Some(m) => (0..n_patches)
                .into_par_iter()
                .map(|p| {
                    let (x0, y0) = (p % wp, p / wp);
                    let mut c = 0u32;
                    for y in y0..y0 + d {
                        c += m[y * w + x0..y * w + x0 + d]
                            .iter()
                            .map(|&v| u32::from(v != 0.0))
                            .sum::<u32>();
                    }
                    c
                })
                .collect(),
        };
        let weights = mask_f
            .as_ref()
            .map(|_| n_unmasked.iter().map(|&n| f64::from(n) / n_full).collect::<Vec<f64>>());
        let total_weight = match &weights {
            None => n_patches as f64,
            Some(ws) => ws.iter().sum(),
        };
        if total_weight <= 0.0 {
            return Err(SimilarityError::FullyMasked);
        }
        let mode = if mask_f.is_some() && !config.use_mask_for_patch_stats {
            Mode::Four
        } else {
            Mode::Three
        };
        let stats_masked = mask_f.is_some() && config.use_mask_for_patch_stats;
        let per_dir = |g: &Vec<f32>| -> Vec<(f64, f64, f64)> {
            (0..n_patches)
                .into_par_iter()
                .map(|p| {
                    let (x0, y0) = (p % wp, p / wp);
                    let mk = |x: usize, y: usize| mask_f.as_ref().is_none_or(|m| m[y * w + x] != 0.0);
                    let st = patch_stats(g, w, x0, y0, d, |x, y| !stats_masked || mk(x, y));
                    let inv = if st.n > 0 { 1.0 / (st.sigma * st.n as f64) } else { 0.0 };
                    let cf = if mode == Mode::Four {
                        let mut su = 0.0;
                        let mut nu = 0usize;
                        for y in y0..y0 + d {
                            for x in x0..x0 + d {
                                if mk(x, y) {
                                    su += f64::from(g[y * w + x]);
                                    nu += 1;
                                }
                            }
                        }
                        su - nu as f64 * st.mean
                    } else {
                        0.0
                    };
                    (st.mean, inv, cf)
                })
                .collect()
        };
        let (px, py) = (per_dir(&gx.pixels), per_dir(&gy.pixels));
        let patches = px
            .iter()
            .zip(&py)
            .map(|(a, b)| FixedPatch {
                mu: [a.0, b.0],
                inv: [a.1, b.1],
            })
            .collect();
        let cf = if mode == Mode::Four {
            px.iter().zip(&py).map(|(a, b)| [a.2, b.2]).collect()
        } else {
            Vec::new()
        };
        let fixed_u = (0..w * h)
            .map(|i| {
                let mk = mask_f.as_ref().map_or(1.0, |m| m[i]);
                [gx.pixels[i] * mk, gy.pixels[i] * mk]
            })
            .collect();
        Ok(Self {
            config,
            width: w,
            height: h,
            mode,
            mask: mask_f,
            fixed_grad: [gx.pixels, gy.pixels],
            fixed_u,
            patches,
            cf,
            n_unmasked,
            weights,
            total_weight,
        })
    }

    /// The configuration.
    #[must_use]
    pub fn config(&self) -> &PatchGradNccConfig {
        &self.config
    }

    /// Image width the metric expects.
    #[must_use]
    pub fn width(&self) -> usize {
        self.width
    }

    /// Image height the metric expects.
    #[must_use]
    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of patches, `(W−2r)(H−2r)`, including fully masked ones.
    #[must_use]
    pub fn num_patches(&self) -> usize {
        let r = self.config.patch_radius;
        (self.width - 2 * r) * (self.height - 2 * r)
    }

    /// The sum of patch weights (the number of patches without a mask).
    #[must_use]
    pub fn total_weight(&self) -> f64 {
        self.total_weight
    }

    fn check_size(&self, moving: &Image) {
        assert!(
            moving.width == self.width
                && moving.height == self.height
                && moving.pixels.len() == self.width * self.height,
            "moving image {}x{} ({} px) does not match fixed {}x{}",
            moving.width,
            moving.height,
            moving.pixels.len(),
            self.width,
            self.height
        );
    }

    /// The xreg patch gradient-NCC cost of `moving` (lower is better; see the module docs),
    /// in `O(pixels)`.
    ///
    /// # Panics
    /// If `moving` is not the fixed image's size.
    #[must_use]
    pub fn cost(&self, moving: &Image) -> f64 {
        self.check_size(moving);
        let grads = smoothed_gradients_interleaved(moving, self.config.smooth_kernel_width);
        let g = grads.as_slice();
        let d = 2 * self.config.patch_radius + 1;
        let hp = self.height - 2 * self.config.patch_radius;
        let bands = hp.div_ceil(d);
        let sums: Vec<[f64; 2]> = match (self.mode, self.weights.is_some()) {
            (Mode::Three, false) => self.bands::<6, false>(bands, g),
            (Mode::Three, true) => self.bands::<6, true>(bands, g),
            (Mode::Four, _) => self.bands::<8, true>(bands, g),
        };
        let mut acc = [0.0f64; 2];
        for s in &sums {
            acc[0] += s[0];
            acc[1] += s[1];
        }
        0.5 * (acc[0] / self.total_weight + acc[1] / self.total_weight)
    }

    /// [`PatchGradNcc::cost`] of each image, in parallel over images; each result equals the
    /// single-image call.
    ///
    /// # Panics
    /// If an image is not the fixed image's size.
    #[must_use]
    pub fn costs(&self, movings: &[Image]) -> Vec<f64> {
        movings.par_iter().map(|m| self.cost(m)).collect()
    }

    /// Every band's weighted cost sums, in band order. Scratch rows are reused across the
    /// bands one task runs; every entry is written before it is read, so reuse cannot change
    /// a result.
    fn bands<const NQ: usize, const WEIGHTED: bool>(&self, bands: usize, g: &[[f32; 2]]) -> Vec<[f64; 2]> {
        let w = self.width;
        let d = 2 * self.config.patch_radius + 1;
        (0..bands)
            .into_par_iter()
            .map_init(
                || BandScratch::<NQ>::new(w, d),
                |scratch, b| self.band::<NQ, WEIGHTED>(b, g, scratch),
            )
            .collect()
    }

    /// Quantity lanes of pixel `i`: `[s_x, s_y, s_x², s_y², m_x f_Ux, m_y f_Uy]` with `s = m`
    /// (`s = m_U` with masked-only stats), and for `NQ = 8` also `[m_Ux, m_Uy]`.
    #[inline(always)]
    fn quantities<const NQ: usize, const WEIGHTED: bool>(&self, g: &[[f32; 2]], i: usize) -> [f64; NQ] {
        let m = g[i].map(f64::from);
        let fu = self.fixed_u[i];
        let mut o = [0.0f64; NQ];
        let s = match (&self.mask, NQ) {
            (Some(mask), 6) if WEIGHTED => {
                let mk = f64::from(mask[i]);
                [m[0] * mk, m[1] * mk]
            }
            _ => m,
        };
        o[0] = s[0];
        o[1] = s[1];
        o[2] = s[0] * s[0];
        o[3] = s[1] * s[1];
        o[4] = m[0] * f64::from(fu[0]);
        o[5] = m[1] * f64::from(fu[1]);
        if NQ == 8
            && WEIGHTED
            && let Some(mask) = &self.mask
        {
            let mk = f64::from(mask[i]);
            o[6] = m[0] * mk;
            o[7] = m[1] * mk;
        }
        o
    }

    /// Weighted cost sums `[Σ w c_x, Σ w c_y]` over output rows `b·D .. min((b+1)·D, H−2r)`.
    fn band<const NQ: usize, const WEIGHTED: bool>(
        &self,
        b: usize,
        g: &[[f32; 2]],
        scratch: &mut BandScratch<NQ>,
    ) -> [f64; 2] {
        let (w, h) = (self.width, self.height);
        let r = self.config.patch_radius;
        let d = 2 * r + 1;
        let hp = h - 2 * r;
        let y0 = b * d;
        let yo_end = (y0 + d).min(hp);
        let blk_end = (y0 + d).min(h);
        let nrows = blk_end - y0;
        let BandScratch {
            suffix,
            prefix,
            vrow,
            hs,
        } = scratch;

        // Vertical suffix sums within the block [y0, blk_end), bottom row first.
        let last = (nrows - 1) * w;
        for (x, o) in suffix[last..last + w].iter_mut().enumerate() {
            *o = self.quantities::<NQ, WEIGHTED>(g, (blk_end - 1) * w + x);
        }
        for i in (0..nrows - 1).rev() {
            let (lo, hi) = suffix.split_at_mut((i + 1) * w);
            let row = (y0 + i) * w;
            for (x, (o, below)) in lo[i * w..].iter_mut().zip(&hi[..w]).enumerate() {
                let q = self.quantities::<NQ, WEIGHTED>(g, row + x);
                for l in 0..NQ {
                    o[l] = q[l] + below[l];
                }
            }
        }

        let mut acc = [0.0f64; 2];
        for yo in y0..yo_end {
            let i = yo - y0;
            let srow = &suffix[i * w..(i + 1) * w];
            if i == 0 {
                prefix.fill([0.0; NQ]);
                vrow.copy_from_slice(srow);
            } else {
                // The next block's prefix grows by row yo + D − 1.
                let row = (yo + d - 1) * w;
                for (x, ((v, s), p)) in vrow.iter_mut().zip(srow).zip(prefix.iter_mut()).enumerate() {
                    let q = self.quantities::<NQ, WEIGHTED>(g, row + x);
                    for l in 0..NQ {
                        p[l] += q[l];
                        v[l] = s[l] + p[l];
                    }
                }
            }
            let s = self.row_costs::<NQ, WEIGHTED>(yo, vrow, hs);
            acc[0] += s[0];
            acc[1] += s[1];
        }
        acc
    }

    /// Weighted costs of output row `yo` from the row `v` of vertical window sums: the
    /// horizontal window sums of width `D` ([`window_sums`]), each turned into its patch's
    /// cost as soon as it is formed.
    fn row_costs<const NQ: usize, const WEIGHTED: bool>(
        &self,
        yo: usize,
        v: &[[f64; NQ]],
        hs: &mut [[f64; NQ]],
    ) -> [f64; 2] {
        let r = self.config.patch_radius;
        let d = 2 * r + 1;
        let wp = self.width - 2 * r;
        let n_full = (d * d) as f64;
        let base = yo * wp;
        let stats_masked = WEIGHTED && self.mask.is_some() && self.config.use_mask_for_patch_stats;
        let full_inv_n = 1.0 / n_full;
        let full_inv_n1 = 1.0 / (n_full - 1.0);
        let patches = &self.patches[base..base + wp];
        let mut acc = [0.0f64; 2];
        window_sums(v, d, wp, hs, |xo, bx| {
            let p = base + xo;
            let (wgt, inv_n, inv_n1) = if WEIGHTED {
                let nu = self.n_unmasked[p];
                if nu == 0 {
                    return;
                }
                let wgt = self.weights.as_ref().map_or(1.0, |ws| ws[p]);
                if stats_masked {
                    let n = f64::from(nu);
                    (wgt, 1.0 / n, if n > 1.0 { 1.0 / (n - 1.0) } else { 0.0 })
                } else {
                    (wgt, full_inv_n, full_inv_n1)
                }
            } else {
                (1.0, full_inv_n, full_inv_n1)
            };
            let fp = &patches[xo];
            let mut num = [0.0f64; 2];
            let mut var = [0.0f64; 2];
            for dir in 0..2 {
                let (sm, sm2, smf) = (bx[dir], bx[2 + dir], bx[4 + dir]);
                let mean = sm * inv_n;
                var[dir] = ((sm2 - sm * mean) * inv_n1).max(0.0);
                num[dir] = if NQ == 8 {
                    smf - fp.mu[dir] * bx[6 + dir] - mean * self.cf[p][dir]
                } else {
                    smf - fp.mu[dir] * sm
                };
            }
            for dir in 0..2 {
                let sigma = var[dir].sqrt().max(STD_DEV_FLOOR);
                acc[dir] += wgt * (1.0 - num[dir] * fp.inv[dir] / sigma);
            }
        });
        acc
    }

    /// The same cost by xreg's direct per-patch loops (`O(pixels · D²)`), for testing
    /// [`PatchGradNcc::cost`]. Uses two-pass statistics and does not reuse the fast path's
    /// precomputed fixed-image terms.
    ///
    /// # Panics
    /// If `moving` is not the fixed image's size.
    #[must_use]
    pub fn reference_cost(&self, moving: &Image) -> f64 {
        self.check_size(moving);
        let (gx, gy) = smoothed_gradients(moving, self.config.smooth_kernel_width);
        let mov = [&gx.pixels, &gy.pixels];
        let (w, h) = (self.width, self.height);
        let r = self.config.patch_radius;
        let d = 2 * r + 1;
        let (wp, hp) = (w - 2 * r, h - 2 * r);
        let n_full = d * d;
        let unmasked = |x: usize, y: usize| self.mask.as_ref().is_none_or(|m| m[y * w + x] != 0.0);
        let stats_masked = self.mask.is_some() && self.config.use_mask_for_patch_stats;
        let mut sims = [0.0f64; 2];
        let mut tot_w = 0.0f64;
        for yo in 0..hp {
            for xo in 0..wp {
                // Weight: fraction of unmasked pixels (1 without a mask).
                let n_u = (yo..yo + d)
                    .flat_map(|y| (xo..xo + d).map(move |x| (x, y)))
                    .filter(|&(x, y)| unmasked(x, y))
                    .count();
                let wgt = if self.mask.is_some() {
                    n_u as f64 / n_full as f64
                } else {
                    1.0
                };
                tot_w += wgt;
                if n_u == 0 {
                    continue;
                }
                let in_stats = |x: usize, y: usize| !stats_masked || unmasked(x, y);
                for (dir, sim) in sims.iter_mut().enumerate() {
                    let f = &self.fixed_grad[dir];
                    let m = mov[dir];
                    let fs = patch_stats(f, w, xo, yo, d, in_stats);
                    let ms = patch_stats(m, w, xo, yo, d, in_stats);
                    let mut ncc = 0.0;
                    for y in yo..yo + d {
                        for x in xo..xo + d {
                            if unmasked(x, y) {
                                let fhat = (f64::from(f[y * w + x]) - fs.mean) / (fs.sigma * fs.n as f64);
                                ncc += (f64::from(m[y * w + x]) - ms.mean) / ms.sigma * fhat;
                            }
                        }
                    }
                    *sim += wgt * (1.0 - ncc);
                }
            }
        }
        0.5 * (sims[0] / tot_w + sims[1] / tot_w)
    }
}

struct PatchStats {
    n: usize,
    mean: f64,
    sigma: f64,
}

/// Two-pass mean and clamped sample std of the `D×D` patch at `(x0, y0)` over pixels passing
/// `include`, as xreg's `ComputePatchMeanStdDev`.
fn patch_stats(
    img: &[f32],
    w: usize,
    x0: usize,
    y0: usize,
    d: usize,
    include: impl Fn(usize, usize) -> bool,
) -> PatchStats {
    let mut n = 0usize;
    let mut sum = 0.0f64;
    for y in y0..y0 + d {
        for x in x0..x0 + d {
            if include(x, y) {
                sum += f64::from(img[y * w + x]);
                n += 1;
            }
        }
    }
    let mut var = 0.0;
    if n > 1 {
        sum /= n as f64;
        for y in y0..y0 + d {
            for x in x0..x0 + d {
                if include(x, y) {
                    let t = f64::from(img[y * w + x]) - sum;
                    var += t * t;
                }
            }
        }
        var /= n as f64 - 1.0;
    }
    PatchStats {
        n,
        mean: sum,
        sigma: var.sqrt().max(STD_DEV_FLOOR),
    }
}

/// Scratch rows of one band task.
struct BandScratch<const NQ: usize> {
    /// Vertical suffix sums of the band's block, `D` rows of `W`.
    suffix: Vec<[f64; NQ]>,
    /// Vertical prefix sums of the next block.
    prefix: Vec<[f64; NQ]>,
    /// Vertical window sums of the current output row.
    vrow: Vec<[f64; NQ]>,
    /// Horizontal block suffix sums.
    hs: Vec<[f64; NQ]>,
}

impl<const NQ: usize> BandScratch<NQ> {
    fn new(w: usize, d: usize) -> Self {
        let zero = [0.0f64; NQ];
        Self {
            suffix: vec![zero; d * w],
            prefix: vec![zero; w],
            vrow: vec![zero; w],
            hs: vec![zero; w],
        }
    }
}

/// Calls `f(x, Σ v[x..x+d])` for `x = 0..n_out` in order (`n_out ≤ v.len() − d + 1`). Each
/// window sum is a suffix sum of its block (blocks of `d` aligned at 0, stored in `suffix`)
/// plus a prefix sum of the next block (accumulated on the fly), so it adds only its own
/// elements.
#[inline(always)]
fn window_sums<const NQ: usize>(
    v: &[[f64; NQ]],
    d: usize,
    n_out: usize,
    suffix: &mut [[f64; NQ]],
    mut f: impl FnMut(usize, &[f64; NQ]),
) {
    let w = v.len();
    debug_assert!(n_out + d <= w + 1);
    let nblk = n_out.div_ceil(d);
    // Suffix sums within the blocks that hold a window start, right to left; two full blocks
    // at a time (independent dependency chains).
    let mut k = 0;
    while k + 1 < nblk && (k + 2) * d <= w {
        let (a, b) = (k * d, (k + 1) * d);
        let (mut acc_a, mut acc_b) = (v[a + d - 1], v[b + d - 1]);
        suffix[a + d - 1] = acc_a;
        suffix[b + d - 1] = acc_b;
        for j in (0..d - 1).rev() {
            for q in 0..NQ {
                acc_a[q] += v[a + j][q];
                acc_b[q] += v[b + j][q];
            }
            suffix[a + j] = acc_a;
            suffix[b + j] = acc_b;
        }
        k += 2;
    }
    for k in k..nblk {
        let start = k * d;
        let end = (start + d).min(w);
        let mut acc = v[end - 1];
        suffix[end - 1] = acc;
        for x in (start..end - 1).rev() {
            for q in 0..NQ {
                acc[q] += v[x][q];
            }
            suffix[x] = acc;
        }
    }
    for k in 0..nblk {
        let start = k * d;
        let end = (start + d).min(n_out);
        f(start, &suffix[start]);
        if end == start + 1 {
            continue;
        }
        // Window x = start + j (j ≥ 1) is suffix[x] + Σ v[start + d .. start + d + j].
        let next = &v[start + d..start + d + (end - start - 1)];
        let mut pre = next[0];
        for (j, (s, nv)) in suffix[start + 1..end].iter().zip(next).enumerate() {
            if j > 0 {
                for q in 0..NQ {
                    pre[q] += nv[q];
                }
            }
            let mut o = [0.0f64; NQ];
            for q in 0..NQ {
                o[q] = s[q] + pre[q];
            }
            f(start + 1 + j, &o);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::window_sums;

    #[test]
    fn window_sums_match_naive() {
        for w in 1..30usize {
            for d in 1..=w {
                let v: Vec<[f64; 1]> = (0..w).map(|i| [(i * 7 % 5) as f64 - 1.5]).collect();
                let mut s = vec![[0.0]; w];
                let mut o = vec![[f64::NAN]; w - d + 1];
                window_sums(&v, d, o.len(), &mut s, |x, b| o[x] = *b);
                for x in 0..=w - d {
                    let naive: f64 = v[x..x + d].iter().map(|a| a[0]).sum();
                    assert!((o[x][0] - naive).abs() < 1e-12, "w={w} d={d} x={x}");
                }
            }
        }
    }
}
