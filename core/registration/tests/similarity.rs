//! Patch gradient-NCC and preprocessing: xreg invariants and the `O(pixels)` path against the
//! direct per-patch reference.

use foramen_imaging::image::Image;
use foramen_registration::preprocess::{
    Pyramid, crop_border, discrete_gaussian, downsample, downsampled_len, gaussian_blur, itk_discrete_gaussian_kernel,
    log_transform, log_transform_with_i0, opencv_gaussian_kernel, smoothed_gradients, smoothed_gradients_interleaved,
    sobel_x, sobel_y,
};
use foramen_registration::similarity::{PatchGradNcc, PatchGradNccConfig, SimilarityError, patch_radius_for_ds};
use proptest::prelude::*;
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn random_image(w: usize, h: usize, seed: u64) -> Image {
    let mut rng = StdRng::seed_from_u64(seed);
    let pixels = (0..w * h).map(|_| rng.random_range(-1.0f32..1.0)).collect();
    Image::from_pixels(w, h, pixels).unwrap()
}

fn random_mask(w: usize, h: usize, seed: u64, p_keep: f64) -> Vec<bool> {
    let mut rng = StdRng::seed_from_u64(seed);
    (0..w * h).map(|_| rng.random_bool(p_keep)).collect()
}

fn map(img: &Image, f: impl Fn(f32) -> f32) -> Image {
    Image::from_pixels(img.width, img.height, img.pixels.iter().map(|&v| f(v)).collect()).unwrap()
}

fn cfg(r: usize) -> PatchGradNccConfig {
    PatchGradNccConfig {
        patch_radius: r,
        ..PatchGradNccConfig::default()
    }
}

fn rel_close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol * a.abs().max(b.abs()).max(1e-300)
}

#[test]
fn radius_for_ds_matches_xreg_apps() {
    assert_eq!(patch_radius_for_ds(0.25), 10);
    assert_eq!(patch_radius_for_ds(0.125), 5);
    assert_eq!(PatchGradNccConfig::default().patch_radius, 10);
    assert_eq!(PatchGradNccConfig::default().smooth_kernel_width, 5);
}

#[test]
fn identical_images_give_xreg_minimum() {
    // xreg's ncc = ((N-1)/N)·r, so a perfect match costs 1/N per patch, not 0.
    let img = random_image(40, 33, 1);
    for r in [2usize, 5] {
        let m = PatchGradNcc::new(&img, cfg(r), None).unwrap();
        let n = ((2 * r + 1) * (2 * r + 1)) as f64;
        let c = m.cost(&img);
        assert!((c - 1.0 / n).abs() < 1e-9, "r={r}: {c} vs {}", 1.0 / n);
        assert!((m.reference_cost(&img) - 1.0 / n).abs() < 1e-9);
    }
}

#[test]
fn affine_intensity_change_is_invisible() {
    let img = random_image(37, 29, 2);
    let m = PatchGradNcc::new(&img, cfg(4), None).unwrap();
    let base = m.cost(&img);
    for (a, b) in [(3.0f32, 10.0f32), (0.25, -7.0), (1.0, 100.0)] {
        let c = m.cost(&map(&img, |v| a * v + b));
        assert!((c - base).abs() < 1e-6, "a={a} b={b}: {c} vs {base}");
    }
}

#[test]
fn negative_image_gives_xreg_maximum() {
    let img = random_image(37, 29, 3);
    let r = 4;
    let m = PatchGradNcc::new(&img, cfg(r), None).unwrap();
    let n = ((2 * r + 1) * (2 * r + 1)) as f64;
    let c = m.cost(&map(&img, |v| -v));
    assert!((c - (2.0 - 1.0 / n)).abs() < 1e-9, "{c}");
    // And every other image costs less.
    let other = random_image(37, 29, 4);
    let co = m.cost(&other);
    assert!(co < c && co > m.cost(&img));
}

#[test]
fn constant_moving_image_costs_one() {
    // Zero-variance patches: sigma clamps at 1e-6 and the centred values are exactly 0, so
    // ncc = 0 and every patch costs 1 (the zero-gradient background of a DRR).
    let img = random_image(30, 30, 5);
    let m = PatchGradNcc::new(&img, cfg(3), None).unwrap();
    let flat = Image::from_pixels(30, 30, vec![0.7; 900]).unwrap();
    assert_eq!(m.cost(&flat), 1.0);
    assert!((m.reference_cost(&flat) - 1.0).abs() < 1e-12);
    let zeros = Image::zeros(30, 30);
    assert_eq!(m.cost(&zeros), 1.0);
}

#[test]
fn fast_matches_reference_fixed_sizes() {
    for (w, h, r, seed) in [(37, 29, 3, 10u64), (37, 29, 10, 11), (23, 23, 11, 12), (64, 41, 5, 13)] {
        let f = random_image(w, h, seed);
        let mv = random_image(w, h, seed + 100);
        let m = PatchGradNcc::new(&f, cfg(r), None).unwrap();
        let (a, b) = (m.cost(&mv), m.reference_cost(&mv));
        assert!(rel_close(a, b, 1e-9), "{w}x{h} r={r}: {a} vs {b}");
    }
}

#[test]
fn fast_matches_reference_with_mask_and_blank_regions() {
    // Mask with a fully masked block (patches with no unmasked pixel), plus a moving image
    // that is exactly zero on a band (zero-variance patches at the image border).
    let (w, h) = (41, 35);
    let f = random_image(w, h, 20);
    let mut mv = random_image(w, h, 21);
    for y in 0..12 {
        for x in 0..w {
            mv.pixels[y * w + x] = 0.0;
        }
    }
    let mut mask = random_mask(w, h, 22, 0.7);
    for y in 20..35 {
        for x in 25..41 {
            mask[y * w + x] = false;
        }
    }
    for stats_masked in [false, true] {
        let c = PatchGradNccConfig {
            patch_radius: 3,
            use_mask_for_patch_stats: stats_masked,
            ..PatchGradNccConfig::default()
        };
        let m = PatchGradNcc::new(&f, c, Some(&mask)).unwrap();
        let (a, b) = (m.cost(&mv), m.reference_cost(&mv));
        assert!(rel_close(a, b, 1e-9), "stats_masked={stats_masked}: {a} vs {b}");
        assert!(m.total_weight() < m.num_patches() as f64);
    }
}

#[test]
fn mask_weighting_is_fraction_unmasked() {
    // With an all-true mask the weights are all 1 and the cost equals the unmasked cost.
    let f = random_image(30, 27, 30);
    let mv = random_image(30, 27, 31);
    let all = vec![true; 30 * 27];
    let a = PatchGradNcc::new(&f, cfg(4), None).unwrap();
    let b = PatchGradNcc::new(&f, cfg(4), Some(&all)).unwrap();
    assert!(rel_close(a.cost(&mv), b.cost(&mv), 1e-12));
    assert!((b.total_weight() - b.num_patches() as f64).abs() < 1e-9);
}

#[test]
fn constructor_rejects_bad_input() {
    let f = random_image(10, 10, 40);
    assert_eq!(
        PatchGradNcc::new(&f, cfg(0), None).unwrap_err(),
        SimilarityError::ZeroRadius
    );
    assert!(matches!(
        PatchGradNcc::new(&f, cfg(5), None).unwrap_err(),
        SimilarityError::ImageTooSmall { .. }
    ));
    assert!(matches!(
        PatchGradNcc::new(&f, cfg(2), Some(&[true; 5])).unwrap_err(),
        SimilarityError::MaskSize { .. }
    ));
    assert_eq!(
        PatchGradNcc::new(&f, cfg(2), Some(&[false; 100])).unwrap_err(),
        SimilarityError::FullyMasked
    );
}

#[test]
fn batched_costs_equal_single_calls_and_any_thread_count() {
    let f = random_image(50, 44, 50);
    let m = PatchGradNcc::new(&f, cfg(5), None).unwrap();
    let movs: Vec<Image> = (0..6).map(|i| random_image(50, 44, 60 + i)).collect();
    let batch = m.costs(&movs);
    let single: Vec<f64> = movs.iter().map(|x| m.cost(x)).collect();
    assert_eq!(batch, single);
    let one_thread = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    let serial = one_thread.install(|| m.costs(&movs));
    assert_eq!(batch, serial);
}

#[test]
fn large_image_keeps_precision() {
    // Large offset on a big image: plain SAT differences would lose digits here.
    let (w, h) = (200, 180);
    let f = random_image(w, h, 70);
    let mv = map(&random_image(w, h, 71), |v| v + 1000.0);
    let m = PatchGradNcc::new(&f, cfg(6), None).unwrap();
    let (a, b) = (m.cost(&mv), m.reference_cost(&mv));
    assert!(rel_close(a, b, 1e-9), "{a} vs {b}");
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]

    #[test]
    fn fast_matches_reference_random(
        seed in any::<u64>(),
        r in 3usize..=10,
        masked in any::<bool>(),
        stats_masked in any::<bool>(),
        keep in 0.3f64..1.0,
    ) {
        let (w, h) = (37, 29);
        prop_assume!(2 * r < h);
        let f = random_image(w, h, seed);
        let mv = random_image(w, h, seed ^ 0x9e37_79b9);
        let mask = random_mask(w, h, seed.wrapping_add(1), keep);
        let c = PatchGradNcc::new(
            &f,
            PatchGradNccConfig { patch_radius: r, use_mask_for_patch_stats: stats_masked, ..PatchGradNccConfig::default() },
            masked.then_some(mask.as_slice()),
        ).unwrap();
        let (a, b) = (c.cost(&mv), c.reference_cost(&mv));
        prop_assert!(rel_close(a, b, 1e-9), "{} vs {}", a, b);
        prop_assert!((0.0..=2.0).contains(&a));
    }
}

// ---------------------------------------------------------------- preprocessing

#[test]
fn sobel_of_ramp_is_eight_times_slope() {
    let (w, h) = (12, 9);
    let (a, b) = (0.5f32, -2.0f32);
    let img = Image::from_pixels(
        w,
        h,
        (0..w * h)
            .map(|i| a * (i % w) as f32 + b * (i / w) as f32 + 3.0)
            .collect(),
    )
    .unwrap();
    let gx = sobel_x(&img);
    let gy = sobel_y(&img);
    for v in 1..h - 1 {
        for u in 1..w - 1 {
            assert!((gx.get(u, v).unwrap() - 8.0 * a).abs() < 1e-4);
            assert!((gy.get(u, v).unwrap() - 8.0 * b).abs() < 1e-4);
        }
    }
    // REFLECT_101 border: the first/last column mirrors, so the x-gradient there is 0.
    assert!(gx.get(0, 4).unwrap().abs() < 1e-5);
    // Smoothing does not change a linear ramp's interior gradient (symmetric kernel).
    let (sx, _) = smoothed_gradients(&img, 5);
    assert!((sx.get(5, 4).unwrap() - 8.0 * a).abs() < 1e-4);
}

#[test]
fn fused_gradients_equal_separate_passes() {
    // Heights above 32 cross the fused pass's row bands.
    for (w, h, seed) in [
        (37usize, 29usize, 1u64),
        (3, 2, 2),
        (1, 5, 3),
        (64, 1, 4),
        (19, 33, 5),
        (23, 97, 6),
    ] {
        let img = random_image(w, h, seed);
        for k in [0usize, 3, 5] {
            let (gx, gy) = smoothed_gradients(&img, k);
            let b = gaussian_blur(&img, k);
            assert_eq!(gx, sobel_x(&b), "{w}x{h} k={k}");
            assert_eq!(gy, sobel_y(&b), "{w}x{h} k={k}");
            let gi = smoothed_gradients_interleaved(&img, k);
            let split: (Vec<f32>, Vec<f32>) = gi.iter().map(|g| (g[0], g[1])).unzip();
            assert_eq!((split.0, split.1), (gx.pixels, gy.pixels), "{w}x{h} k={k}");
        }
    }
}

#[test]
fn gaussian_kernels() {
    // OpenCV k=5, sigma=0 uses the fixed binomial table.
    assert_eq!(opencv_gaussian_kernel(5, 0.0), vec![0.0625, 0.25, 0.375, 0.25, 0.0625]);
    let k9 = opencv_gaussian_kernel(9, 0.0);
    assert!((k9.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    let itk = itk_discrete_gaussian_kernel(4.0);
    assert!((itk.iter().sum::<f32>() - 1.0).abs() < 1e-5);
    assert!(itk.len() % 2 == 1 && itk.len() > 5);
    // Variance of the discrete Gaussian is ≈ t (slightly less after truncation).
    let r = (itk.len() / 2) as f32;
    let var: f32 = itk.iter().enumerate().map(|(i, &c)| c * (i as f32 - r).powi(2)).sum();
    assert!((var - 4.0).abs() < 0.4, "{var}");
}

#[test]
fn gaussians_preserve_constant() {
    let img = Image::from_pixels(17, 11, vec![3.25; 17 * 11]).unwrap();
    for out in [
        gaussian_blur(&img, 5),
        discrete_gaussian(&img, 2.0),
        discrete_gaussian(&img, 16.0),
    ] {
        assert!(out.pixels.iter().all(|&v| (v - 3.25).abs() < 1e-5));
    }
}

#[test]
fn crop_removes_borders() {
    let img = random_image(20, 14, 80);
    let c = crop_border(&img, 3);
    assert_eq!((c.width, c.height), (14, 8));
    assert_eq!(c.get(0, 0), img.get(3, 3));
    assert_eq!(c.get(13, 7), img.get(16, 10));
}

#[test]
fn downsample_sizes_and_constant() {
    assert_eq!(downsampled_len(1536, 0.25), 384);
    assert_eq!(downsampled_len(1436, 0.25), 359);
    assert_eq!(downsampled_len(1436, 0.125), 180);
    let img = Image::from_pixels(96, 80, vec![2.5; 96 * 80]).unwrap();
    let d = downsample(&img, 0.25);
    assert_eq!((d.width, d.height), (24, 20));
    assert!(d.pixels.iter().all(|&v| (v - 2.5).abs() < 1e-5));
    let d8 = downsample(&img, 0.125);
    assert_eq!((d8.width, d8.height), (12, 10));
    assert!(d8.pixels.iter().all(|&v| (v - 2.5).abs() < 1e-5));
    // Non-integer 1/ds goes through the spline interpolation; constants still survive.
    let d3 = downsample(&img, 0.3);
    assert_eq!((d3.width, d3.height), (29, 24));
    assert!(d3.pixels.iter().all(|&v| (v - 2.5).abs() < 1e-5));
}

#[test]
fn downsample_full_size_cios() {
    let img = Image::from_pixels(1536, 1536, vec![1.0; 1536 * 1536]).unwrap();
    let d = downsample(&img, 0.25);
    assert_eq!((d.width, d.height), (384, 384));
    let p = Pyramid::new(&crop_border(&img, 50), &Pyramid::XREG_LEVELS);
    assert_eq!(p.level(0.25).map(|i| (i.width, i.height)), Some((359, 359)));
    assert_eq!(p.level(0.125).map(|i| (i.width, i.height)), Some((180, 180)));
}

#[test]
fn downsample_integer_factor_is_smoothed_decimation() {
    // Interpolating cubic B-spline at integer positions returns the (smoothed) samples.
    let img = random_image(64, 48, 90);
    let d = downsample(&img, 0.25);
    let s = discrete_gaussian(&img, 4.0); // sigma = 0.5/0.25 = 2
    for v in 0..d.height {
        for u in 0..d.width {
            let want = s.get(4 * u, 4 * v).unwrap();
            assert!((d.get(u, v).unwrap() - want).abs() < 1e-4, "({u},{v})");
        }
    }
}

#[test]
fn downsample_linear_ramp_interpolates() {
    // A linear ramp is reproduced by the cubic spline between samples (ds = 0.3).
    let (w, h) = (50, 40);
    let img = Image::from_pixels(w, h, (0..w * h).map(|i| (i % w) as f32 * 0.1).collect()).unwrap();
    let d = downsample(&img, 0.3);
    let step = 1.0 / 0.3;
    // Away from the borders (smoothing and mirror boundary bend the ends).
    for u in 3..d.width - 4 {
        let want = (u as f64 * step * 0.1) as f32;
        assert!((d.get(u, 10).unwrap() - want).abs() < 1e-3, "{u}");
    }
}

#[test]
fn log_transform_recovers_line_integral() {
    let (w, h) = (40, 30);
    let i0 = 2000.0f32;
    // x = 0 on a region larger than the smoothing kernel, so the smoothed max is I0.
    let x: Vec<f32> = (0..w * h)
        .map(|i| {
            let (u, v) = (i % w, i / w);
            if u < 12 && v < 12 {
                0.0
            } else {
                0.01 * ((u * 7 + v * 3) % 50) as f32
            }
        })
        .collect();
    let img = Image::from_pixels(w, h, x.iter().map(|&t| i0 * (-t).exp()).collect()).unwrap();
    let l = log_transform(&img).unwrap();
    for (a, b) in l.pixels.iter().zip(&x) {
        assert!((a - b).abs() < 1e-4, "{a} vs {b}");
    }
    let l2 = log_transform_with_i0(&img, i0).unwrap();
    for (a, b) in l2.pixels.iter().zip(&x) {
        assert!((a - b).abs() < 1e-4);
    }
}

#[test]
fn log_transform_clamps_non_positive() {
    let img = Image::from_pixels(3, 1, vec![0.0, 0.5, 1.0]).unwrap();
    let l = log_transform_with_i0(&img, 1.0).unwrap();
    let floor = -(0.5f32).ln();
    assert!((l.pixels[0] - floor).abs() < 1e-6);
    assert!((l.pixels[1] - floor).abs() < 1e-6);
    assert!(l.pixels[2].abs() < 1e-6);
    assert!(log_transform(&Image::zeros(4, 4)).is_none());
}
