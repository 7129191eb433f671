//! BB detection on simulated images: the device DRR over the soft-tissue-like background,
//! Poisson noise at N0 = 2000, the CIOS Fusion at full resolution, seeded random poses of the
//! device (±25° about the nominal view, ±30 mm, 700 mm from the source).
//!
//! Measured: `cargo test --release -p foramen-calibration --test detect -- --nocapture`.

use foramen_calibration::detect::{DetectSettings, Missing, detect_bbs};
use foramen_calibration::synthetic::{Background, ImageSimulator};
use foramen_geometry::{Carm, Device, Point, Pose};
use foramen_imaging::CarmGeometry;
use nalgebra::{UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};

fn random_pose(rng: &mut StdRng, centre: &Point<Device>) -> Pose<Carm, Device> {
    let nominal = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::FRAC_PI_2);
    let rr = 25f64.to_radians();
    let w = Vector3::new(
        rng.random_range(-rr..=rr),
        rng.random_range(-rr..=rr),
        rng.random_range(-rr..=rr),
    );
    let shift = Vector3::new(
        rng.random_range(-30.0..=30.0),
        rng.random_range(-30.0..=30.0),
        rng.random_range(-30.0..=30.0),
    );
    let rot = UnitQuaternion::from_scaled_axis(w) * nominal;
    let t = Vector3::new(0.0, 0.0, 700.0) + shift - rot * centre.coords.coords;
    Pose::from_parts(t, rot)
}

struct Measured {
    visible: usize,
    found: usize,
    wrong_label: usize,
    errors: Vec<f64>,
}

fn measure(prior: bool, poses: usize, seed: u64) -> Measured {
    let camera = CarmGeometry::cios_fusion();
    let sim = ImageSimulator::new(Background::SoftTissue).unwrap();
    let bbs = sim.model.bb_centres.clone();
    let r_mm = sim.model.bb_radius_mm;
    let centre = sim.model.bb_centroid();
    let mut rng = StdRng::seed_from_u64(seed);
    let mut m = Measured {
        visible: 0,
        found: 0,
        wrong_label: 0,
        errors: Vec::new(),
    };
    for i in 0..poses {
        let truth = random_pose(&mut rng, &centre);
        let image = sim.image(&camera, &truth, seed * 1000 + i as u64).unwrap();
        let proj: Vec<[f64; 2]> = bbs
            .iter()
            .map(|b| camera.project(&truth.transform_point(b)).unwrap())
            .collect();
        let r_px: Vec<f64> = bbs
            .iter()
            .map(|b| r_mm * camera.sdd_mm / (truth.transform_point(b).coords.z * camera.pixel_mm))
            .collect();
        // Visible: inside the image by one radius and not merged with another BB's blob.
        let visible: Vec<bool> = (0..bbs.len())
            .map(|k| {
                let p = proj[k];
                let inside = p[0] > r_px[k]
                    && p[1] > r_px[k]
                    && p[0] < camera.width as f64 - 1.0 - r_px[k]
                    && p[1] < camera.height as f64 - 1.0 - r_px[k];
                let apart =
                    (0..bbs.len()).all(|j| j == k || (proj[j][0] - p[0]).hypot(proj[j][1] - p[1]) >= 2.2 * r_px[k]);
                inside && apart
            })
            .collect();
        let rough = prior.then(|| {
            // A rough pose: 5 mm and 3° off.
            let d = UnitQuaternion::from_scaled_axis(Vector3::new(0.03, -0.04, 0.02));
            Pose::<Carm, Device>::from_parts(truth.translation() + Vector3::new(3.0, -4.0, 2.0), d * truth.rotation())
        });
        let settings = DetectSettings {
            seed: i as u64,
            ..DetectSettings::default()
        };
        let det = detect_bbs(&image, &camera, &bbs, r_mm, rough.as_ref(), &settings).unwrap();
        let n_vis = visible.iter().filter(|v| **v).count();
        m.visible += n_vis;
        let mut errs = Vec::new();
        for o in &det.observations {
            let k = o.bb_index.unwrap();
            let e = (o.centre_px[0] - proj[k][0]).hypot(o.centre_px[1] - proj[k][1]);
            if e > 3.0 {
                m.wrong_label += 1;
                continue;
            }
            if visible[k] {
                m.found += 1;
                m.errors.push(e);
                errs.push(e);
            }
        }
        let missing: Vec<(usize, Missing)> = det.missing.clone();
        println!(
            "pose {i}: visible {n_vis}, found {}, blobs {}, hypotheses {}, rms {:.3} px, max err {:.3} px, missing {missing:?}",
            errs.len(),
            det.candidates.len(),
            det.hypotheses,
            det.rms_px,
            errs.iter().copied().fold(0.0, f64::max)
        );
    }
    m
}

fn report(name: &str, m: &Measured) -> (f64, f64, f64) {
    let rate = m.found as f64 / m.visible as f64;
    let mean = m.errors.iter().sum::<f64>() / m.errors.len() as f64;
    let rms = (m.errors.iter().map(|e| e * e).sum::<f64>() / m.errors.len() as f64).sqrt();
    let max = m.errors.iter().copied().fold(0.0, f64::max);
    println!(
        "{name}: found {}/{} visible BBs ({:.1} %), wrong labels {}, centre error mean {mean:.3} px, RMS {rms:.3} px, max {max:.3} px",
        m.found,
        m.visible,
        100.0 * rate,
        m.wrong_label
    );
    (rate, rms, max)
}

#[test]
fn detection_finds_the_visible_bbs_with_sub_half_pixel_centres() {
    let m = measure(false, 8, 11);
    let (rate, rms, max) = report("no prior", &m);
    assert_eq!(m.wrong_label, 0);
    assert!(rate >= 0.95, "detection rate {rate}");
    assert!(rms <= 0.5 && max <= 1.0, "centre error RMS {rms} max {max}");
}

#[test]
fn a_rough_pose_gives_the_same_matches() {
    let m = measure(true, 4, 12);
    let (rate, rms, _) = report("rough prior", &m);
    assert_eq!(m.wrong_label, 0);
    assert!(rate >= 0.95, "detection rate {rate}");
    assert!(rms <= 0.5, "centre error RMS {rms}");
}
