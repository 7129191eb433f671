//! The simulated calibration with the BBs detected in rendered images
//! ([`BbSource::Images`]) instead of Gaussian noise on the projected centres.
//!
//! Measured: `cargo test --release -p foramen-calibration --test simulate_images -- --include-ignored --nocapture`
//! (seeds 1–8 at full size; the default run checks one reduced run, in seconds).

use foramen_calibration::simulate::{BbSource, SimulationReport, SimulationSettings, run};
use foramen_calibration::synthetic::Background;
use foramen_imaging::CarmGeometry;

fn images(settings: SimulationSettings) -> SimulationReport {
    let report = run(&SimulationSettings {
        bb_source: BbSource::Images {
            background: Background::SoftTissue,
        },
        ..settings
    })
    .unwrap();
    eprintln!("{report}");
    report
}

/// The paper's set-up: 30 stations and 6 needle images on the full 1536 × 1536 detector.
fn full(seed: u64) -> SimulationReport {
    images(SimulationSettings {
        seed,
        ..SimulationSettings::default()
    })
}

/// The reduced run CI affords: 10 stations and 6 needle images on a centred 768 × 1152 window
/// of the same detector (same pixel pitch and SDD, so the BBs look the same), the device shifts
/// reduced to ±10 mm so that it stays inside the window.
fn reduced(seed: u64) -> SimulationReport {
    images(SimulationSettings {
        seed,
        configurations: 10,
        translation_range_mm: 10.0,
        camera: CarmGeometry::centred(768, 1152, 0.194, 1020.0),
        ..SimulationSettings::default()
    })
}

fn check(seed: u64, r: &SimulationReport) {
    let d = r.detector.as_ref().unwrap();
    let refined = r.refined.as_ref().unwrap();
    eprintln!(
        "seed {seed}: eq. 6 {:.3} ± {:.3} mm, via Y {:.3} mm, vs truth {:.3} mm, detector {}/{} RMS {:.3} px, needle tip {:.3} mm",
        refined.tip_error_mm.mean,
        refined.tip_error_mm.std,
        refined.tip_error_via_tracker_mm.mean,
        refined.tip_error_vs_truth_mm.mean,
        d.found,
        d.visible,
        d.centre_error_rms_px,
        r.needle_tip_residual_mm.mean
    );
    assert_eq!(d.wrong, 0, "seed {seed}");
    assert!(d.found as f64 >= 0.95 * d.visible as f64, "seed {seed}");
    assert!(d.centre_error_rms_px <= 0.5, "seed {seed}");
    assert!(refined.tip_error_mm.mean <= 1.9, "seed {seed}");
    assert!(refined.tip_error_via_tracker_mm.mean <= 1.0, "seed {seed}");
    assert!(r.needle_tip_residual_mm.mean <= 0.4, "seed {seed}");
}

#[test]
fn the_image_based_simulated_calibration_meets_the_targets() {
    check(1, &reduced(1));
}

#[test]
#[ignore = "about 2 minutes per seed on two cores; the measurement for docs/calibration.md"]
fn the_image_based_simulated_calibration_over_eight_seeds() {
    for seed in 1..=8 {
        check(seed, &full(seed));
    }
}
