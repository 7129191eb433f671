//! Patch gradient-NCC at xreg's level-2 size: 359×359, radius `lround(41·0.25) = 10`.

use criterion::{Criterion, criterion_group, criterion_main};
use foramen_imaging::image::Image;
use foramen_registration::similarity::{PatchGradNcc, PatchGradNccConfig};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::hint::black_box;

fn random_image(w: usize, h: usize, seed: u64) -> Image {
    let mut rng = StdRng::seed_from_u64(seed);
    let pixels = (0..w * h).map(|_| rng.random_range(0.0f32..4.0)).collect();
    Image::from_pixels(w, h, pixels).expect("size")
}

fn bench(c: &mut Criterion) {
    let fixed = random_image(359, 359, 1);
    let moving = random_image(359, 359, 2);
    let metric = PatchGradNcc::new(&fixed, PatchGradNccConfig::for_ds(0.25), None).expect("metric");
    c.bench_function("patch_grad_ncc_359_r10", |b| {
        b.iter(|| black_box(metric.cost(black_box(&moving))));
    });
    c.bench_function("grads", |b| {
        b.iter(|| {
            black_box(foramen_registration::preprocess::smoothed_gradients(
                black_box(&moving),
                5,
            ))
        });
    });
    let pool = rayon::ThreadPoolBuilder::new().num_threads(1).build().unwrap();
    c.bench_function("cost_1thread", |b| {
        b.iter(|| pool.install(|| black_box(metric.cost(black_box(&moving)))));
    });
    let mask: Vec<bool> = (0..359 * 359).map(|i| (i % 359) > 40).collect();
    let masked = PatchGradNcc::new(&fixed, PatchGradNccConfig::for_ds(0.25), Some(&mask)).expect("metric");
    c.bench_function("patch_grad_ncc_359_r10_masked", |b| {
        b.iter(|| black_box(masked.cost(black_box(&moving))));
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
