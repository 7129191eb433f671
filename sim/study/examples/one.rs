//! Runs a few trials and prints their rows (development aid).
use foramen_imaging::device::{DeviceDesign, RasterSettings};
use foramen_study::anatomy::{Anatomy, default_ct_dir};
use foramen_study::trial::{StudyConfig, run_trial};

fn main() {
    let n: usize = std::env::args().nth(1).and_then(|a| a.parse().ok()).unwrap_or(1);
    let t = std::time::Instant::now();
    let anatomy = Anatomy::load(&default_ct_dir(), &[]).expect("anatomy");
    let model = DeviceDesign::default().build(&RasterSettings::default()).expect("device");
    eprintln!("anatomy loaded in {:.1} s", t.elapsed().as_secs_f64());
    let config = StudyConfig::default();
    for i in 0..n {
        let t = std::time::Instant::now();
        let rows = run_trial(&anatomy, &model, &config, 1, i).expect("trial");
        for r in rows {
            println!(
                "{:28} trial {i}: {:.2} mm {:.2} deg (max {:.2} mm {:.2} deg; init {:.1} mm {:.1} deg) {:.1} s sim {:.4}",
                r.workflow, r.trans_mm, r.rot_deg, r.max_trans_mm, r.max_rot_deg, r.init_trans_mm, r.init_rot_deg, r.seconds, r.similarity
            );
        }
        eprintln!("trial {i} in {:.1} s", t.elapsed().as_secs_f64());
    }
}
