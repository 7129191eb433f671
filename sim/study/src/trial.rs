//! One trial of the study: sampling, X-ray simulation, the workflows, the errors.

use std::time::Instant;

use foramen_geometry::{Carm, CarmView, Ct, Point, Pose, Vertebra};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::drr::{DrrObject, DrrRequest, DrrSettings, render_batch};
use foramen_imaging::image::Image;
use foramen_registration::pipeline::{PreparedImage, Schedule};
use foramen_registration::se3;
use foramen_registration::workflows::{self, VertebraSettings};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use serde::{Deserialize, Serialize};

use crate::StudyError;
use crate::anatomy::Anatomy;

const DEG: f64 = core::f64::consts::PI / 180.0;

/// The study's settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct StudyConfig {
    /// Resolution of the simulated images relative to the CIOS detector (1 = 1536², 0.5 = a
    /// 2×2-binned 768² image; registration runs at ds 0.125 and 0.25 either way).
    pub detector_scale: f64,
    /// Source to isocentre (mm); the spine's centroid is placed at the isocentre.
    pub source_to_iso_mm: f64,
    /// Vertebra rotations, uniform in ±this per axis (deg; paper 5).
    pub deform_deg: f64,
    /// Initial rotation error, uniform in ±this per axis (deg; paper 10).
    pub init_rot_deg: f64,
    /// Initial translation error, length uniform in [0, this] (mm; paper 10).
    pub init_trans_mm: f64,
    /// Side-view separation, uniform in this range (deg; paper 20–25).
    pub side_view_deg: [f64; 2],
    /// Registration schedule for rigid spine and device registrations.
    pub schedule: Schedule,
    /// Vertebra-by-vertebra settings.
    pub vertebra: VertebraSettings,
    /// The border crop at full resolution (px; xreg 50).
    pub crop_px: usize,
}

impl Default for StudyConfig {
    fn default() -> Self {
        let mut fine = Schedule::standard();
        // Vertebra-by-vertebra starts from the rigid spine: a local search.
        fine.levels.remove(0);
        Self {
            detector_scale: 0.5,
            source_to_iso_mm: 700.0,
            deform_deg: 5.0,
            init_rot_deg: 10.0,
            init_trans_mm: 10.0,
            side_view_deg: [20.0, 25.0],
            schedule: Schedule::standard(),
            vertebra: VertebraSettings {
                schedule: fine,
                sweeps: 1,
            },
            crop_px: 50,
        }
    }
}

/// A rotation uniform in ±`max` per axis (rad), as `Rz·Ry·Rx`.
fn random_rotation(rng: &mut StdRng, max: f64) -> UnitQuaternion<f64> {
    let mut a = [0.0; 3];
    for v in &mut a {
        *v = (rng.random::<f64>() * 2.0 - 1.0) * max;
    }
    se3::axis_angle(&Vector3::z(), a[2]) * se3::axis_angle(&Vector3::y(), a[1]) * se3::axis_angle(&Vector3::x(), a[0])
}

/// A translation of length uniform in [0, max] in a uniformly random direction.
fn random_translation(rng: &mut StdRng, max: f64) -> Vector3<f64> {
    let z: f64 = rng.random::<f64>() * 2.0 - 1.0;
    let phi = rng.random::<f64>() * 2.0 * core::f64::consts::PI;
    let r = libm::sqrt((1.0 - z * z).max(0.0));
    let len = rng.random::<f64>() * max;
    Vector3::new(r * libm::cos(phi), r * libm::sin(phi), z) * len
}

/// `T_{Ck←C0}` for an orbital rotation by `angle` about the axis through `iso` along the
/// reference camera's y axis (the patient's long axis in the AP view).
#[must_use]
pub fn orbital_view(iso: &Point<Carm>, angle: f64) -> Pose<CarmView, Carm> {
    let r = se3::axis_angle(&Vector3::y(), angle);
    let c = iso.coords.coords;
    let c0_from_ck: Pose<Carm, CarmView> = Pose::from_parts(c - r * c, r);
    c0_from_ck.inverse()
}

/// The reference AP view: CT x (left) along image columns, CT −z (inferior) down the rows, rays
/// along CT +y (anterior → posterior, the source under the table of a prone patient).
fn ap_rotation() -> UnitQuaternion<f64> {
    UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(Matrix3::new(
        1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0,
    )))
}

/// What one trial draws.
#[derive(Clone, Debug)]
pub struct Setup {
    /// Trial index.
    pub index: usize,
    /// The trial's seed (logged in the CSV).
    pub seed: u64,
    /// Where the (undeformed) CT is: `T_{C0←CT}`.
    pub spine: Pose<Carm, Ct>,
    /// Each vertebra's true pose `T_{C0←CT,m}` (the deformed spine).
    pub vertebrae: Vec<Pose<Carm, Ct>>,
    /// The initial estimate of the spine.
    pub spine_init: Pose<Carm, Ct>,
    /// The views `T_{Ck←C0}` (view 0 identity).
    pub views: Vec<Pose<CarmView, Carm>>,
}

/// Draws trial `index` of a study seeded with `study_seed`.
#[must_use]
pub fn sample(anatomy: &Anatomy, config: &StudyConfig, study_seed: u64, index: usize) -> Setup {
    let seed = study_seed.wrapping_mul(0x9E37_79B9_7F4A_7C15).wrapping_add(index as u64);
    let mut rng = StdRng::seed_from_u64(seed);
    let n = anatomy.vertebrae.len() as f64;
    let mut c = Vector3::zeros();
    for v in &anatomy.vertebrae {
        c += v.centroid_frame.translation();
    }
    c /= n;
    let iso = Point::<Carm>::new(0.0, 0.0, config.source_to_iso_mm);
    // Patient placement: a few degrees and millimetres off the nominal AP set-up.
    let place_r = random_rotation(&mut rng, 3.0 * DEG) * ap_rotation();
    let place_t = iso.coords.coords + random_translation(&mut rng, 5.0) - place_r * c;
    let spine: Pose<Carm, Ct> = Pose::from_parts(place_t, place_r);
    let vertebrae = anatomy
        .vertebrae
        .iter()
        .map(|v| {
            let r = random_rotation(&mut rng, config.deform_deg * DEG);
            let cm = v.centroid_frame.translation();
            let d: Pose<Ct, Ct> = Pose::from_parts(cm - r * cm, r);
            spine * d
        })
        .collect();
    let init_r = random_rotation(&mut rng, config.init_rot_deg * DEG);
    let init_t = random_translation(&mut rng, config.init_trans_mm);
    let pivot = spine.transform_point(&Point::from(nalgebra::Point3::from(c)));
    let d = se3::delta_about(&pivot, &se3::log(&init_r, &Vector3::zeros()));
    let spine_init = Pose::<Carm, Carm>::from_parts(init_t, UnitQuaternion::identity()) * d * spine;
    let [lo, hi] = config.side_view_deg;
    let a1 = (lo + rng.random::<f64>() * (hi - lo)) * DEG;
    let a2 = (lo + rng.random::<f64>() * (hi - lo)) * DEG;
    let views = vec![Pose::identity_between(), orbital_view(&iso, a1), orbital_view(&iso, -a2)];
    Setup {
        index,
        seed,
        spine,
        vertebrae,
        spine_init,
        views,
    }
}

/// The simulated detector.
#[must_use]
pub fn detector(config: &StudyConfig) -> CarmGeometry {
    let full = CarmGeometry::cios_fusion();
    let w = (full.width as f64 * config.detector_scale).round() as usize;
    CarmGeometry::centred(w, w, full.pixel_mm * full.width as f64 / w as f64, full.sdd_mm)
}

/// The spine X-ray of each view (line integrals, noise-free): the soft-tissue background at the
/// undeformed pose plus every vertebra at its true pose.
#[must_use]
pub fn spine_images(anatomy: &Anatomy, setup: &Setup, config: &StudyConfig) -> Vec<Image> {
    let g = detector(config);
    let objects: Vec<Vec<DrrObject<'_>>> = setup
        .views
        .iter()
        .map(|view| {
            let mut o = vec![DrrObject::new(&anatomy.background, setup.spine).in_view(view)];
            for (v, p) in anatomy.vertebrae.iter().zip(&setup.vertebrae) {
                o.push(DrrObject::new(&v.volume, *p).in_view(view));
            }
            o
        })
        .collect();
    let requests: Vec<DrrRequest<'_>> = objects
        .iter()
        .map(|o| DrrRequest {
            geometry: &g,
            objects: o,
        })
        .collect();
    render_batch(&requests, &DrrSettings::default())
}

/// One workflow's errors in one trial.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Row {
    /// Workflow name.
    pub workflow: String,
    /// Trial index.
    pub trial: usize,
    /// Trial seed.
    pub seed: u64,
    /// Mean translation error over the workflow's objects (mm).
    pub trans_mm: f64,
    /// Mean rotation error (deg).
    pub rot_deg: f64,
    /// Worst object's translation error (mm).
    pub max_trans_mm: f64,
    /// Worst object's rotation error (deg).
    pub max_rot_deg: f64,
    /// Initial translation error (mm), mean over objects.
    pub init_trans_mm: f64,
    /// Initial rotation error (deg).
    pub init_rot_deg: f64,
    /// Wall time of the registration (s).
    pub seconds: f64,
    /// Final similarity of the last level, mean over shots.
    pub similarity: f64,
}

/// Errors of estimated vertebra poses: per vertebra `δ = G⁻¹·E` of its centroid frame.
fn vertebra_errors(anatomy: &Anatomy, truth: &[Pose<Carm, Ct>], est: &[Pose<Carm, Ct>]) -> Vec<(f64, f64)> {
    anatomy
        .vertebrae
        .iter()
        .zip(truth.iter().zip(est))
        .map(|(v, (g, e))| {
            let gf: Pose<Carm, Vertebra> = *g * v.centroid_frame;
            let ef: Pose<Carm, Vertebra> = *e * v.centroid_frame;
            let (r, t) = se3::magnitude(&(gf.inverse() * ef));
            (t, r / DEG)
        })
        .collect()
}

fn summarise(workflow: &str, setup: &Setup, errs: &[(f64, f64)], init: &[(f64, f64)], seconds: f64, sim: f64) -> Row {
    let n = errs.len().max(1) as f64;
    Row {
        workflow: workflow.to_string(),
        trial: setup.index,
        seed: setup.seed,
        trans_mm: errs.iter().map(|e| e.0).sum::<f64>() / n,
        rot_deg: errs.iter().map(|e| e.1).sum::<f64>() / n,
        max_trans_mm: errs.iter().map(|e| e.0).fold(0.0, f64::max),
        max_rot_deg: errs.iter().map(|e| e.1).fold(0.0, f64::max),
        init_trans_mm: init.iter().map(|e| e.0).sum::<f64>() / init.len().max(1) as f64,
        init_rot_deg: init.iter().map(|e| e.1).sum::<f64>() / init.len().max(1) as f64,
        seconds,
        similarity: sim,
    }
}

fn last_similarity(r: &foramen_registration::pipeline::RunResult) -> f64 {
    r.levels.last().map_or(f64::NAN, |o| {
        o.shot_similarity.iter().sum::<f64>() / o.shot_similarity.len().max(1) as f64
    })
}

/// Runs the spine workflows of one trial: single-view rigid and vertebra-by-vertebra, and (with
/// `views` — the C-arm views as the device registration estimated them, or the truth)
/// multi-view rigid and vertebra-by-vertebra.
///
/// # Errors
/// [`StudyError::Registration`].
pub fn spine_workflows(
    anatomy: &Anatomy,
    setup: &Setup,
    config: &StudyConfig,
    views: &[Pose<CarmView, Carm>],
) -> Result<Vec<Row>, StudyError> {
    let t = Instant::now();
    let images = spine_images(anatomy, setup, config);
    eprintln!("images {:.2}", t.elapsed().as_secs_f64());
    let g = detector(config);
    let factors = config.schedule.factors();
    let prep = |i: usize, view: Pose<CarmView, Carm>| {
        PreparedImage::new(&images[i], &g, config.crop_px, &factors, config.detector_scale, view)
    };
    let err = |workflow: &'static str| move |source| StudyError::Registration {
        trial: setup.index,
        workflow,
        source,
    };
    let single = vec![prep(0, Pose::identity_between()).map_err(err("prepare"))?];
    let multi: Vec<PreparedImage> = views
        .iter()
        .enumerate()
        .map(|(i, v)| prep(i, *v))
        .collect::<Result<_, _>>()
        .map_err(err("prepare"))?;
    let verts: Vec<&_> = anatomy.vertebrae.iter().collect();
    let init = vec![setup.spine_init; verts.len()];
    let init_err = vertebra_errors(anatomy, &setup.vertebrae, &init);
    let mut rows = Vec::new();
    for (name_rigid, name_vbv, imgs) in [
        ("single_view_rigid_spine", "single_view_vertebra", &single),
        ("multi_view_rigid_spine", "multi_view_vertebra", &multi),
    ] {
        let t0 = Instant::now();
        let rigid = workflows::rigid_spine(imgs, &verts, setup.spine_init, &config.schedule, setup.seed)
            .map_err(err(name_rigid))?;
        let t_rigid = t0.elapsed().as_secs_f64();
        for l in &rigid.run.levels {
            eprintln!("{name_rigid} level: {} it {} ev {:?} sim {:?}", l.iterations, l.evaluations, l.stop, l.shot_similarity);
        }
        eprintln!("{name_rigid} {t_rigid:.2}");
        let est = vec![rigid.pose; verts.len()];
        rows.push(summarise(
            name_rigid,
            setup,
            &vertebra_errors(anatomy, &setup.vertebrae, &est),
            &init_err,
            t_rigid,
            last_similarity(&rigid.run),
        ));
        let t1 = Instant::now();
        let vbv = workflows::vertebra_by_vertebra(imgs, &verts, &est, &config.vertebra, setup.seed.wrapping_add(7))
            .map_err(err(name_vbv))?;
        let t_vbv = t_rigid + t1.elapsed().as_secs_f64();
        rows.push(summarise(
            name_vbv,
            setup,
            &vertebra_errors(anatomy, &setup.vertebrae, &vbv.pose),
            &init_err,
            t_vbv,
            last_similarity(&vbv.run),
        ));
    }
    Ok(rows)
}
