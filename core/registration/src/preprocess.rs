//! Fluoroscopy preprocessing as xreg does it: border crop, `−log` transform with a smoothed-max
//! `I0`, the smoothing and 3×3 Sobel in front of the patch gradient-NCC, and the Gaussian +
//! cubic-B-spline downsampling pyramid (`ds = 0.25` is the paper's "4× downsampling",
//! `ds = 0.125` the coarse level).
//!
//! References are to `shared/notes/xreg.md` §2 (steps 1, 2, 8, 9) and were checked against the
//! xreg sources (`xregImgSimMetric2DGradImgCPU.cpp`, `xregImageIntensLogTrans.cpp`,
//! `xregITKResampleUtils.h`) and OpenCV's `getGaussianKernel`.
//!
//! Two kinds of Gaussian appear, because xreg uses two libraries:
//! - [`gaussian_blur`] is OpenCV's `GaussianBlur(img, Size(k, k), 0)` (CPU similarity path):
//!   for odd `k ≤ 7` and `σ = 0` OpenCV takes its fixed binomial table, so `k = 5` is
//!   `[1 4 6 4 1]/16` (σ = 1 px), **not** the σ = 1.1 px sampled Gaussian the note quotes (that
//!   is what xreg's OpenCL path builds, one of its CPU/GPU drifts). Border: OpenCV's default
//!   `BORDER_REFLECT_101` (`…cba|abcd|dcb…`).
//! - [`discrete_gaussian`] is ITK's `DiscreteGaussianImageFilter` (log-transform `I0` and the
//!   pyramid): the discrete-Gaussian kernel `e^{−t} I_n(t)` (`t` = variance in px²), truncated
//!   once it holds `1 − 0.01` of the mass and renormalised, border replicate (ITK's
//!   zero-flux Neumann).

use foramen_imaging::image::Image;
use rayon::prelude::{IndexedParallelIterator, ParallelIterator, ParallelSliceMut};

/// xreg's smoothing kernel width in front of the Sobel (`smooth_img_before_sobel_kernel_radius`,
/// which is really a width), default and in every app.
pub const SMOOTH_KERNEL_WIDTH: usize = 5;

/// xreg's border crop (`ProjPreProcParams::crop_width`), in full-resolution pixels.
pub const DEFAULT_CROP_PX: usize = 50;

/// Pixels at or below this are "not positive" in the log transform (xreg's `eps`).
pub const LOG_EPS: f32 = 1.0e-6;

/// Variance (px²) of the smoothing used to find the log transform's `I0`.
pub const LOG_I0_SMOOTH_VARIANCE: f64 = 2.0;

/// How a convolution reads pixels outside the image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Border {
    /// OpenCV `BORDER_REFLECT_101`: `…cb|abc…`, the edge pixel is not repeated.
    Reflect101,
    /// Edge pixel repeated (ITK zero-flux Neumann, OpenCV `BORDER_REPLICATE`).
    Replicate,
}

fn border_index(i: isize, n: usize, border: Border) -> usize {
    let last = n as isize - 1;
    match border {
        Border::Replicate => i.clamp(0, last) as usize,
        Border::Reflect101 => {
            if n == 1 {
                return 0;
            }
            let mut i = i;
            loop {
                if i < 0 {
                    i = -i;
                } else if i > last {
                    i = 2 * last - i;
                } else {
                    return i as usize;
                }
            }
        }
    }
}

/// OpenCV's `getGaussianKernel(k, sigma)`: for odd `k ≤ 7` and `sigma ≤ 0` the fixed binomial
/// table, otherwise the sampled Gaussian with `sigma` (or `0.3((k−1)/2 − 1) + 0.8` when
/// `sigma ≤ 0`), normalised to sum 1.
///
/// # Panics
/// If `k` is even or zero.
#[must_use]
pub fn opencv_gaussian_kernel(k: usize, sigma: f64) -> Vec<f32> {
    assert!(k % 2 == 1, "Gaussian kernel width must be odd, got {k}");
    const TABLE: [&[f32]; 4] = [
        &[1.0],
        &[0.25, 0.5, 0.25],
        &[0.0625, 0.25, 0.375, 0.25, 0.0625],
        &[0.03125, 0.109375, 0.21875, 0.28125, 0.21875, 0.109375, 0.03125],
    ];
    if k <= 7 && sigma <= 0.0 {
        return TABLE[k / 2].to_vec();
    }
    let s = if sigma > 0.0 {
        sigma
    } else {
        0.3 * ((k as f64 - 1.0) * 0.5 - 1.0) + 0.8
    };
    let raw: Vec<f64> = (0..k)
        .map(|i| {
            let x = i as f64 - (k as f64 - 1.0) * 0.5;
            (-0.5 * x * x / (s * s)).exp()
        })
        .collect();
    let sum: f64 = raw.iter().sum();
    raw.iter().map(|v| (v / sum) as f32).collect()
}

/// ITK's discrete-Gaussian kernel (`GaussianOperator`) for `variance` px² with maximum error
/// 0.01 and maximum half-width 32: taps `e^{−t} I_n(t)`, added until they hold ≥ 99 % of the
/// mass, then normalised. Returned full (symmetric, odd length).
#[must_use]
pub fn itk_discrete_gaussian_kernel(variance: f64) -> Vec<f32> {
    if variance <= 0.0 {
        return vec![1.0];
    }
    const CAP: f64 = 1.0 - 0.01;
    const MAX_HALF: usize = 32;
    let mut half = vec![bessel_i_scaled(0, variance), bessel_i_scaled(1, variance)];
    let mut sum = half[0] + 2.0 * half[1];
    let mut n = 2;
    while sum < CAP && half.len() <= MAX_HALF {
        let c = bessel_i_scaled(n, variance);
        if c <= 0.0 {
            break;
        }
        half.push(c);
        sum += 2.0 * c;
        n += 1;
    }
    let r = half.len() - 1;
    (0..=2 * r).map(|i| (half[i.abs_diff(r)] / sum) as f32).collect()
}

/// `e^{−t} I_n(t)` by its power series in log space (fine for the `t ≤ ~100` used here).
fn bessel_i_scaled(n: usize, t: f64) -> f64 {
    let half_log = (0.5 * t).ln();
    let mut sum = 0.0;
    for k in 0..400usize {
        let lt = (2 * k + n) as f64 * half_log - libm::lgamma(k as f64 + 1.0) - libm::lgamma((k + n) as f64 + 1.0) - t;
        let term = lt.exp();
        sum += term;
        if k as f64 > 0.5 * t && term < 1e-17 * sum {
            break;
        }
    }
    sum
}

/// Separable correlation with `kx` along rows and `ky` along columns (odd lengths, centred),
/// `f32` accumulation as OpenCV does for float images. Rows are processed in parallel; the
/// result does not depend on the thread count.
///
/// # Panics
/// If a kernel has even length or the image is empty.
#[must_use]
pub fn convolve_separable(img: &Image, kx: &[f32], ky: &[f32], border: Border) -> Image {
    assert!(kx.len() % 2 == 1 && ky.len() % 2 == 1, "kernels must have odd length");
    let (w, h) = (img.width, img.height);
    assert!(w > 0 && h > 0, "empty image");
    let rx = kx.len() / 2;
    let ry = ky.len() / 2;
    // Horizontal pass: pad the row with border pixels, then one vectorisable sweep per tap.
    let mut tmp = vec![0.0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let row = &img.pixels[y * w..(y + 1) * w];
        let mut padded = Vec::with_capacity(w + 2 * rx);
        padded.extend((0..rx).map(|i| row[border_index(i as isize - rx as isize, w, border)]));
        padded.extend_from_slice(row);
        padded.extend((0..rx).map(|i| row[border_index((w + i) as isize, w, border)]));
        for (j, &k) in kx.iter().enumerate() {
            for (o, &p) in out.iter_mut().zip(&padded[j..j + w]) {
                *o += k * p;
            }
        }
    });
    // Vertical pass.
    let mut out = vec![0.0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, orow)| {
        for (j, &k) in ky.iter().enumerate() {
            let yi = border_index(y as isize + j as isize - ry as isize, h, border);
            let src = &tmp[yi * w..(yi + 1) * w];
            for (o, &s) in orow.iter_mut().zip(src) {
                *o += k * s;
            }
        }
    });
    Image {
        width: w,
        height: h,
        pixels: out,
    }
}

/// OpenCV `GaussianBlur(img, Size(k, k), 0)` with `BORDER_REFLECT_101`, as xreg's CPU
/// similarity smooths fixed and moving images before the Sobel (note §2 step 1). `k ≤ 1`
/// returns a copy (xreg skips smoothing when the width is 0).
///
/// # Panics
/// If `k > 1` is even, or the image is empty.
#[must_use]
pub fn gaussian_blur(img: &Image, k: usize) -> Image {
    if k <= 1 {
        return img.clone();
    }
    let kern = opencv_gaussian_kernel(k, 0.0);
    convolve_separable(img, &kern, &kern, Border::Reflect101)
}

/// ITK `DiscreteGaussianImageFilter` with `variance` px² (image spacing ignored), replicate
/// border. Used for the log transform's `I0` and the pyramid's pre-smoothing.
///
/// # Panics
/// If the image is empty.
#[must_use]
pub fn discrete_gaussian(img: &Image, variance: f64) -> Image {
    let kern = itk_discrete_gaussian_kernel(variance);
    convolve_separable(img, &kern, &kern, Border::Replicate)
}

/// OpenCV `Sobel(src, dst, -1, 1, 0)`: `[−1 0 1]` along x, `[1 2 1]` along y, unnormalised,
/// `BORDER_REFLECT_101` (so the first and last columns are 0). A ramp `a·u` gives `8a`.
///
/// # Panics
/// If the image is empty.
#[must_use]
pub fn sobel_x(img: &Image) -> Image {
    convolve_separable(img, &[-1.0, 0.0, 1.0], &[1.0, 2.0, 1.0], Border::Reflect101)
}

/// OpenCV `Sobel(src, dst, -1, 0, 1)`: `[1 2 1]` along x, `[−1 0 1]` along y (down the rows).
///
/// # Panics
/// If the image is empty.
#[must_use]
pub fn sobel_y(img: &Image) -> Image {
    convolve_separable(img, &[1.0, 2.0, 1.0], &[-1.0, 0.0, 1.0], Border::Reflect101)
}

/// The gradient pair the patch gradient-NCC compares: [`gaussian_blur`] with width `k`, then
/// [`sobel_x`] and [`sobel_y`] (note §2 steps 1–2).
///
/// # Panics
/// If `k > 1` is even, or the image is empty.
#[must_use]
pub fn smoothed_gradients(img: &Image, k: usize) -> (Image, Image) {
    let (w, h) = (img.width, img.height);
    assert!(w > 0 && h > 0, "empty image");
    let kern = if k > 1 {
        opencv_gaussian_kernel(k, 0.0)
    } else {
        Vec::new()
    };
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    gx.par_chunks_mut(GRADIENT_BAND_ROWS * w)
        .zip(gy.par_chunks_mut(GRADIENT_BAND_ROWS * w))
        .enumerate()
        .for_each(|(band, (gxb, gyb))| {
            gradient_band(img, &kern, band * GRADIENT_BAND_ROWS, gxb.len() / w, |i, d, s| {
                let (gxr, gyr) = (&mut gxb[i * w..(i + 1) * w], &mut gyb[i * w..(i + 1) * w]);
                sobel_vertical_taps(d, s, gxr.iter_mut().zip(gyr.iter_mut()), |(ox, oy), gxv, gyv| {
                    *ox = gxv;
                    *oy = gyv;
                });
            });
        });
    (
        Image {
            width: w,
            height: h,
            pixels: gx,
        },
        Image {
            width: w,
            height: h,
            pixels: gy,
        },
    )
}

/// [`smoothed_gradients`] with the two gradients interleaved per pixel, `[gx, gy]` (the
/// layout the patch gradient-NCC reads); bit-identical values.
///
/// # Panics
/// If `k > 1` is even, or the image is empty.
#[must_use]
pub fn smoothed_gradients_interleaved(img: &Image, k: usize) -> Vec<[f32; 2]> {
    let (w, h) = (img.width, img.height);
    assert!(w > 0 && h > 0, "empty image");
    let kern = if k > 1 {
        opencv_gaussian_kernel(k, 0.0)
    } else {
        Vec::new()
    };
    let mut g = vec![[0.0f32; 2]; w * h];
    g.par_chunks_mut(GRADIENT_BAND_ROWS * w)
        .enumerate()
        .for_each(|(band, gb)| {
            gradient_band(img, &kern, band * GRADIENT_BAND_ROWS, gb.len() / w, |i, d, s| {
                sobel_vertical_taps(d, s, gb[i * w..(i + 1) * w].iter_mut(), |o, gxv, gyv| *o = [gxv, gyv]);
            });
        });
    g
}

/// Rows per parallel task of [`smoothed_gradients`].
const GRADIENT_BAND_ROWS: usize = 32;

/// The Sobel's vertical taps for one output row from the rows above, at and below of
/// `D = B[x+1] − B[x−1]` and `S = B[x−1] + 2B[x] + B[x+1]`.
#[inline(always)]
fn sobel_vertical_taps<T>(
    d: [&[f32]; 3],
    s: [&[f32]; 3],
    out: impl Iterator<Item = T>,
    mut put: impl FnMut(T, f32, f32),
) {
    let (dd, ss) = (d[0].iter().zip(d[1]).zip(d[2]), s[0].iter().zip(s[1]).zip(s[2]));
    for (o, (((&d0, &d1), &d2), ((&s0, &s1), &s2))) in out.zip(dd.zip(ss)) {
        // `0.0 * s1` as the separate pass computes it (not always 0: inf, NaN).
        put(o, ((0.0 + d0) + 2.0 * d1) + d2, ((0.0 + -s0) + 0.0 * s1) + s2);
    }
}

/// The fused blur + Sobel partials of [`smoothed_gradients`] for the `nb` rows from `ya`:
/// calls `emit(i, [D rows up, at, down], [S rows …])` for each row `ya + i`. Fused, in fixed
/// bands of rows (each band recomputes the few halo rows it needs, so the result does not
/// depend on the thread count): blur rows → (blur columns, then the Sobel's horizontal taps)
/// per row → the Sobel's vertical taps. Same operations in the same order as the separate
/// passes, so the result is bit-identical to `sobel_x(&gaussian_blur(img, k))` and
/// `sobel_y(…)`.
fn gradient_band(
    img: &Image,
    kern: &[f32],
    ya: usize,
    nb: usize,
    mut emit: impl FnMut(usize, [&[f32]; 3], [&[f32]; 3]),
) {
    let (w, h) = (img.width, img.height);
    let refl = |i: isize, n: usize| border_index(i, n, Border::Reflect101);
    let span = |it: &mut dyn Iterator<Item = usize>| it.fold((usize::MAX, 0), |(a, b), v| (a.min(v), b.max(v)));
    // Rows whose Sobel partials (D, S) the band reads, then the horizontally blurred rows
    // those need.
    let (dlo, dhi) = span(&mut (ya..ya + nb).flat_map(|y| [refl(y as isize - 1, h), y, refl(y as isize + 1, h)]));
    let rk = kern.len() / 2;
    let blurred_rows = if kern.is_empty() {
        None
    } else {
        let (tlo, thi) = span(
            &mut (dlo..=dhi).flat_map(|yy| (0..kern.len()).map(move |j| refl((yy + j) as isize - rk as isize, h))),
        );
        let mut t = vec![0.0f32; (thi - tlo + 1) * w];
        let mut padded = Vec::with_capacity(w + 2 * rk);
        for (i, out) in t.chunks_exact_mut(w).enumerate() {
            let row = &img.pixels[(tlo + i) * w..(tlo + i + 1) * w];
            padded.clear();
            padded.extend((0..rk).map(|i| row[refl(i as isize - rk as isize, w)]));
            padded.extend_from_slice(row);
            padded.extend((0..rk).map(|i| row[refl((w + i) as isize, w)]));
            let taps: Vec<&[f32]> = (0..kern.len()).map(|j| &padded[j..j + w]).collect();
            accumulate_taps(out, kern, &taps);
        }
        Some((t, tlo))
    };
    let nd = dhi - dlo + 1;
    let mut d_rows = vec![0.0f32; nd * w];
    let mut s_rows = vec![0.0f32; nd * w];
    let mut b = vec![0.0f32; w + 2];
    for (i, (drow, srow)) in d_rows.chunks_exact_mut(w).zip(s_rows.chunks_exact_mut(w)).enumerate() {
        let yy = dlo + i;
        {
            let bi = &mut b[1..=w];
            match &blurred_rows {
                Some((t, tlo)) => {
                    let taps: Vec<&[f32]> = (0..kern.len())
                        .map(|j| {
                            let yi = refl((yy + j) as isize - rk as isize, h) - tlo;
                            &t[yi * w..(yi + 1) * w]
                        })
                        .collect();
                    accumulate_taps(bi, kern, &taps);
                }
                None => bi.copy_from_slice(&img.pixels[yy * w..(yy + 1) * w]),
            }
        }
        b[0] = b[1 + refl(-1, w)];
        b[w + 1] = b[1 + refl(w as isize, w)];
        // D = B[x+1] − B[x−1], S = B[x−1] + 2B[x] + B[x+1] (REFLECT_101).
        for (((dv, sv), (&l, &c)), &r) in drow
            .iter_mut()
            .zip(srow.iter_mut())
            .zip(b[..w].iter().zip(&b[1..=w]))
            .zip(&b[2..])
        {
            *dv = ((0.0 + -l) + 0.0 * c) + r;
            *sv = ((0.0 + l) + 2.0 * c) + r;
        }
    }
    for i in 0..nb {
        let y = ya + i;
        let rows = [refl(y as isize - 1, h) - dlo, y - dlo, refl(y as isize + 1, h) - dlo];
        let d = rows.map(|r| &d_rows[r * w..(r + 1) * w]);
        let s = rows.map(|r| &s_rows[r * w..(r + 1) * w]);
        emit(i, d, s);
    }
}

/// `out[x] = (((0 + k₀ t₀[x]) + k₁ t₁[x]) + …)`, the order of tap-by-tap accumulation into a
/// zeroed row, in one sweep (the common widths 3 and 5 unrolled).
fn accumulate_taps(out: &mut [f32], kern: &[f32], taps: &[&[f32]]) {
    match (kern, taps) {
        (&[k0, k1, k2, k3, k4], &[t0, t1, t2, t3, t4]) => {
            for (((((o, &a), &b), &c), &d), &e) in out.iter_mut().zip(t0).zip(t1).zip(t2).zip(t3).zip(t4) {
                *o = ((((0.0 + k0 * a) + k1 * b) + k2 * c) + k3 * d) + k4 * e;
            }
        }
        (&[k0, k1, k2], &[t0, t1, t2]) => {
            for (((o, &a), &b), &c) in out.iter_mut().zip(t0).zip(t1).zip(t2) {
                *o = ((0.0 + k0 * a) + k1 * b) + k2 * c;
            }
        }
        _ => {
            out.fill(0.0);
            for (&kj, t) in kern.iter().zip(taps) {
                for (o, &v) in out.iter_mut().zip(*t) {
                    *o += kj * v;
                }
            }
        }
    }
}

/// Removes `px` pixels from every border (xreg `crop_width`, 50 at full resolution; note §2
/// step 8). The caller shifts the camera's principal point by `−px` in both axes.
///
/// # Panics
/// If `2·px` is not smaller than both dimensions.
#[must_use]
pub fn crop_border(img: &Image, px: usize) -> Image {
    assert!(
        2 * px < img.width && 2 * px < img.height,
        "cannot crop {px} px from each border of {}x{}",
        img.width,
        img.height
    );
    let w = img.width - 2 * px;
    let h = img.height - 2 * px;
    let mut pixels = Vec::with_capacity(w * h);
    for y in px..px + h {
        pixels.extend_from_slice(&img.pixels[y * img.width + px..y * img.width + px + w]);
    }
    Image {
        width: w,
        height: h,
        pixels,
    }
}

/// xreg's `ImageIntensLogTransFilter` with `UseMaxIntensityAsI0` (note §2 step 8): `I0` is the
/// maximum of the image smoothed by [`discrete_gaussian`] with variance 2 px², then
/// `L = −ln(I/I0)`; pixels `≤ 1e-6` get `−ln(min_pos/I0)`, `min_pos` being the smallest pixel
/// `> 1e-6`.
///
/// Returns `None` (where xreg would produce `+∞` everywhere) if no pixel is above `1e-6`.
#[must_use]
pub fn log_transform(img: &Image) -> Option<Image> {
    if img.pixels.is_empty() {
        return None;
    }
    let smooth = discrete_gaussian(img, LOG_I0_SMOOTH_VARIANCE);
    let i0 = smooth.pixels.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    log_transform_with_i0(img, i0)
}

/// The log transform with a given `I0` (xreg with `UseMaxIntensityAsI0(false)`, as its Poisson
/// noise simulation uses): `L = −ln(I/I0)`, pixels `≤ 1e-6` set to `−ln(min_pos/I0)`. Computed
/// in `f64`, stored as `f32`.
///
/// Returns `None` if `I0` is not positive and finite, or no pixel is above `1e-6`.
#[must_use]
pub fn log_transform_with_i0(img: &Image, i0: f32) -> Option<Image> {
    if !(i0.is_finite() && i0 > 0.0) {
        return None;
    }
    let min_pos = img
        .pixels
        .iter()
        .copied()
        .filter(|&v| v > LOG_EPS)
        .fold(f32::INFINITY, f32::min);
    if !min_pos.is_finite() {
        return None;
    }
    let i0 = f64::from(i0);
    let floor_val = -(f64::from(min_pos) / i0).ln();
    let pixels = img
        .pixels
        .iter()
        .map(|&v| {
            if v > LOG_EPS {
                (-(f64::from(v) / i0).ln()) as f32
            } else {
                floor_val as f32
            }
        })
        .collect();
    Some(Image {
        width: img.width,
        height: img.height,
        pixels,
    })
}

/// xreg's level size: `round(n · ds)` (ITK `(unsigned long)(n·ds + 0.5)`).
#[must_use]
pub fn downsampled_len(n: usize, ds: f64) -> usize {
    (n as f64 * ds + 0.5) as usize
}

/// xreg's `DownsampleImage` (note §2 step 9): for `ds < 1`, [`discrete_gaussian`] with
/// `σ = 0.5/ds` px, then a cubic B-spline resample to `round(size·ds)` with ITK's grid: the
/// origin is kept and the spacing divided by `ds`, so output pixel `i` samples input index
/// `i/ds` (not pixel-centre aligned; the camera intrinsics are scaled by `ds` to match).
/// For integer `1/ds` the interpolating spline passes through the samples, so this is
/// smoothing followed by decimation.
///
/// # Panics
/// If `ds` is not positive and finite, or the image or the result is empty.
#[must_use]
pub fn downsample(img: &Image, ds: f64) -> Image {
    assert!(
        ds.is_finite() && ds > 0.0,
        "downsample factor must be positive, got {ds}"
    );
    let smoothed = if ds < 1.0 {
        let sigma = 0.5 / ds;
        discrete_gaussian(img, sigma * sigma)
    } else {
        img.clone()
    };
    let ow = downsampled_len(img.width, ds);
    let oh = downsampled_len(img.height, ds);
    assert!(ow > 0 && oh > 0, "downsampled image would be empty");
    bspline_resample(&smoothed, ow, oh, 1.0 / ds)
}

/// Cubic B-spline coefficients of one line in place (Unser's recursive prefilter, mirror
/// boundary, as ITK's `BSplineDecompositionImageFilter`).
fn bspline_prefilter_line(c: &mut [f64]) {
    let n = c.len();
    if n < 2 {
        return;
    }
    let z = 3.0f64.sqrt() - 2.0;
    let lambda = (1.0 - z) * (1.0 - 1.0 / z);
    for v in c.iter_mut() {
        *v *= lambda;
    }
    // Causal initialisation (mirror boundary).
    let horizon = ((1e-10f64).ln() / z.abs().ln()).ceil() as usize;
    let c0 = if horizon < n {
        let mut zn = z;
        let mut sum = c[0];
        for &v in &c[1..horizon] {
            sum += zn * v;
            zn *= z;
        }
        sum
    } else {
        let mut zn = z;
        let iz = 1.0 / z;
        let mut z2n = z.powi(n as i32 - 1);
        let mut sum = c[0] + z2n * c[n - 1];
        z2n = z2n * z2n * iz;
        for &v in &c[1..n - 1] {
            sum += (zn + z2n) * v;
            zn *= z;
            z2n *= iz;
        }
        sum / (1.0 - zn * zn)
    };
    c[0] = c0;
    for k in 1..n {
        c[k] += z * c[k - 1];
    }
    // Anti-causal initialisation.
    c[n - 1] = (z / (z * z - 1.0)) * (z * c[n - 2] + c[n - 1]);
    for k in (0..n - 1).rev() {
        c[k] = z * (c[k + 1] - c[k]);
    }
}

fn mirror_index(i: isize, n: usize) -> usize {
    if n == 1 {
        return 0;
    }
    let period = 2 * (n as isize - 1);
    let mut i = i.rem_euclid(period);
    if i >= n as isize {
        i = period - i;
    }
    i as usize
}

/// Cubic B-spline weights and first index for continuous position `x`.
fn bspline_weights(x: f64) -> (isize, [f64; 4]) {
    let f = x.floor();
    let t = x - f;
    let t2 = t * t;
    let t3 = t2 * t;
    let w = [
        (1.0 - t).powi(3) / 6.0,
        (4.0 - 6.0 * t2 + 3.0 * t3) / 6.0,
        (1.0 + 3.0 * t + 3.0 * t2 - 3.0 * t3) / 6.0,
        t3 / 6.0,
    ];
    (f as isize - 1, w)
}

/// Resamples `img` with cubic B-spline interpolation at input indices `i·step` (`i` in
/// `0..ow`, `0..oh`), mirror boundary.
fn bspline_resample(img: &Image, ow: usize, oh: usize, step: f64) -> Image {
    let (w, h) = (img.width, img.height);
    // Coefficients: prefilter rows, then columns.
    let mut coef: Vec<f64> = img.pixels.iter().map(|&v| f64::from(v)).collect();
    coef.par_chunks_mut(w).for_each(bspline_prefilter_line);
    let mut col = vec![0.0f64; h];
    for x in 0..w {
        for y in 0..h {
            col[y] = coef[y * w + x];
        }
        bspline_prefilter_line(&mut col);
        for y in 0..h {
            coef[y * w + x] = col[y];
        }
    }
    let xs: Vec<(isize, [f64; 4])> = (0..ow).map(|i| bspline_weights(i as f64 * step)).collect();
    let ys: Vec<(isize, [f64; 4])> = (0..oh).map(|i| bspline_weights(i as f64 * step)).collect();
    // Along x for every input row.
    let mut tmp = vec![0.0f64; h * ow];
    tmp.par_chunks_mut(ow).enumerate().for_each(|(y, out)| {
        let row = &coef[y * w..(y + 1) * w];
        for (o, &(x0, wx)) in out.iter_mut().zip(&xs) {
            *o = (0..4).map(|j| wx[j] * row[mirror_index(x0 + j as isize, w)]).sum();
        }
    });
    // Along y.
    let mut pixels = vec![0.0f32; ow * oh];
    pixels.par_chunks_mut(ow).enumerate().for_each(|(yo, out)| {
        let (y0, wy) = ys[yo];
        for (xo, o) in out.iter_mut().enumerate() {
            let v: f64 = (0..4)
                .map(|j| wy[j] * tmp[mirror_index(y0 + j as isize, h) * ow + xo])
                .sum();
            *o = v as f32;
        }
    });
    Image {
        width: ow,
        height: oh,
        pixels,
    }
}

/// One pyramid level.
#[derive(Clone, Debug, PartialEq)]
pub struct PyramidLevel {
    /// Downsampling factor relative to the pyramid's input (`0.25` = the paper's 4×).
    pub ds: f64,
    /// The level image.
    pub image: Image,
}

/// xreg's multi-level pyramid: every level is [`downsample`]d from the same (preprocessed,
/// full-resolution) input, as `MultiLevelMultiObjRegi` does per level.
#[derive(Clone, Debug, PartialEq)]
pub struct Pyramid {
    /// Levels in the order requested (coarse first, as xreg runs them).
    pub levels: Vec<PyramidLevel>,
}

impl Pyramid {
    /// Gao's spine/device levels: coarse `ds = 0.125`, then `ds = 0.25`.
    pub const XREG_LEVELS: [f64; 2] = [0.125, 0.25];

    /// Builds one level per factor in `factors`.
    ///
    /// # Panics
    /// As [`downsample`].
    #[must_use]
    pub fn new(img: &Image, factors: &[f64]) -> Self {
        Self {
            levels: factors
                .iter()
                .map(|&ds| PyramidLevel {
                    ds,
                    image: downsample(img, ds),
                })
                .collect(),
        }
    }

    /// The level with factor `ds` (exact match), if any.
    #[must_use]
    pub fn level(&self, ds: f64) -> Option<&Image> {
        self.levels.iter().find(|l| l.ds == ds).map(|l| &l.image)
    }
}

/// xreg's fixed-image preprocessing (`ProjPreProc`, note §2 step 8): [`crop_border`] by `crop_px`
/// then [`log_transform`]. `None` as [`log_transform`].
///
/// # Panics
/// As [`crop_border`].
#[must_use]
pub fn preprocess_projection(img: &Image, crop_px: usize) -> Option<Image> {
    log_transform(&crop_border(img, crop_px))
}
