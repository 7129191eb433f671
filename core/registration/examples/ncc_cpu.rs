//! CPU time per patch gradient-NCC call at 359×359, radius 10, on one thread: the calling
//! thread's user + system time from `/proc/thread-self/stat` (Linux; 10 ms ticks, so many
//! calls are timed together). A companion to `benches/similarity.rs` for a shared, loaded
//! machine, where criterion's wall-clock times include time spent waiting for a core.
//!
//! `cargo run --release -p foramen-registration --example ncc_cpu`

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

/// This thread's CPU seconds (user + system), if `/proc` provides them.
fn thread_cpu_s() -> Option<f64> {
    let s = std::fs::read_to_string("/proc/thread-self/stat").ok()?;
    let f: Vec<&str> = s.rsplit(')').next()?.split_whitespace().collect();
    Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
}

fn main() {
    let fixed = random_image(359, 359, 1);
    let moving = random_image(359, 359, 2);
    let metric = PatchGradNcc::new(&fixed, PatchGradNccConfig::for_ds(0.25), None).expect("metric");
    let mask: Vec<bool> = (0..359 * 359).map(|i| (i % 359) > 40).collect();
    let masked = PatchGradNcc::new(&fixed, PatchGradNccConfig::for_ds(0.25), Some(&mask)).expect("metric");
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .use_current_thread()
        .build()
        .expect("pool");
    pool.install(|| {
        println!("cost {:.17} masked {:.17}", metric.cost(&moving), masked.cost(&moving));
        let n = 400;
        let time = |f: &dyn Fn()| -> String {
            let t0 = thread_cpu_s();
            for _ in 0..n {
                f();
            }
            match (t0, thread_cpu_s()) {
                (Some(a), Some(b)) => format!("{:.3} ms cpu/call", (b - a) / f64::from(n) * 1e3),
                _ => "unavailable (no /proc/thread-self/stat)".to_owned(),
            }
        };
        println!(
            "unmasked: {}",
            time(&|| {
                black_box(metric.cost(black_box(&moving)));
            })
        );
        println!(
            "masked: {}",
            time(&|| {
                black_box(masked.cost(black_box(&moving)));
            })
        );
        let grads = || {
            drop(black_box(foramen_registration::preprocess::smoothed_gradients(
                black_box(&moving),
                5,
            )))
        };
        println!("grads: {}", time(&grads));
    });
}
