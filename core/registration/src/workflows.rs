//! The paper's registrations (§II-C, eq. 1–4) as typed functions over [`crate::pipeline`].
//!
//! | paper | function | moving | images |
//! |---|---|---|---|
//! | single-view device | [`device`] with one image | device | 1 |
//! | joint device, eq. 1 | [`device`] with `J` images of one view | device, `J` appearances through `T_{D0←Dj}` | `J` |
//! | multi-view device, eq. 2 | [`multi_view_device`] | device, every view and configuration | `K·J` |
//! | rigid spine, eq. 3 | [`rigid_spine`] | all vertebrae as one body | 1 (or `K`) |
//! | vertebra-by-vertebra, eq. 4 | [`vertebra_by_vertebra`] | each vertebra in turn, the others static | `K` |
//!
//! Poses are camera-from-object in the images' reference view. A registration run on the
//! images of one C-arm view alone (the first step of [`multi_view_device`]) works in that
//! view's own source frame; [`view_from_ref`] is the one place where such a per-view result is
//! given its view's frame type.

use foramen_geometry::{Carm, CarmView, Ct, Device, Point, Pose};
use foramen_imaging::drr::{DrrObject, PreparedVolume};
use serde::{Deserialize, Serialize};

use crate::engine::RegistrationError;
use crate::pipeline::{Moving, PreparedImage, RunResult, Schedule, run};

/// A vertebra to register: its prepared crop (in the CT frame) and its centroid, the point its
/// rotations turn about.
#[derive(Copy, Clone, Debug)]
pub struct VertebraObject<'a> {
    /// The crop, prepared for rendering.
    pub volume: &'a PreparedVolume<Ct>,
    /// Its centroid in the CT frame.
    pub centroid: Point<Ct>,
}

/// A registration's typed result with its per-level outcomes.
#[derive(Clone, Debug)]
pub struct Registered<P> {
    /// The estimate.
    pub pose: P,
    /// The run (per-level CMA-ES outcomes and similarities).
    pub run: RunResult,
}

/// Single-view or joint (eq. 1) device registration: the device is seen in image `j` at
/// `T_{Carm←D0} · T_{D0←Dj}` (`relative[j]`, from the tracker through the hand-eye
/// calibration, identity for one image). Returns `T_{Carm←D0}`.
///
/// # Errors
/// [`RegistrationError`] for inconsistent inputs or a failed level.
pub fn device(
    images: &[PreparedImage],
    model: &PreparedVolume<Device>,
    pivot: &Point<Device>,
    initial: Pose<Carm, Device>,
    relative: &[Pose<Device, Device>],
    schedule: &Schedule,
    seed: u64,
) -> Result<Registered<Pose<Carm, Device>>, RegistrationError> {
    if relative.len() != images.len() {
        return Err(RegistrationError::NonFinite {
            what: format!("{} device configurations for {} images", relative.len(), images.len()),
        });
    }
    let moving = Moving {
        appearances: relative
            .iter()
            .enumerate()
            .map(|(j, r)| (j, DrrObject::prepared(model, initial * *r)))
            .collect(),
        pivot: initial.transform_point(pivot),
    };
    let run = run(images, &[moving], &[], schedule, seed)?;
    Ok(Registered {
        pose: run.deltas[0] * initial,
        run,
    })
}

/// The pose of view `k`'s source relative to the reference view from the device's pose in
/// both: `T_{Ck←C0} = T_{Ck←D} · T_{D←C0}`. `carm_k_from_device` is a result of registering
/// view `k`'s images alone, whose camera is view `k`'s source: this function is where that
/// pose takes the [`CarmView`] frame.
#[must_use]
pub fn view_from_ref(
    carm_k_from_device: &Pose<Carm, Device>,
    carm0_from_device: &Pose<Carm, Device>,
) -> Pose<CarmView, Carm> {
    let k: Pose<CarmView, Device> = Pose::from_isometry(*carm_k_from_device.isometry());
    k * carm0_from_device.inverse()
}

/// What [`multi_view_device`] found.
#[derive(Clone, Debug)]
pub struct MultiViewDevice {
    /// `T_{Carm0←D0}` after the multi-view refinement (eq. 2).
    pub device: Pose<Carm, Device>,
    /// `T_{Ck←C0}` per view (identity for view 0), from the per-view joint registrations.
    pub views: Vec<Pose<CarmView, Carm>>,
    /// The per-view joint registrations, then the multi-view one.
    pub runs: Vec<RunResult>,
}

/// Multi-view device registration (eq. 2) recovering the C-arm views: a joint registration
/// (eq. 1) per view over its `J` device configurations gives `T_{Ck←D0}`, hence the views
/// `T_{Ck←C0}`; then one registration over every view and configuration refines `T_{C0←D0}`.
/// `images[k][j]` is view `k`, configuration `j`; `initial[k]` the start pose in view `k`'s
/// own frame (view 0 is the reference).
///
/// # Errors
/// [`RegistrationError`] as [`device`].
#[allow(clippy::too_many_arguments)]
pub fn multi_view_device(
    images: &[Vec<PreparedImage>],
    model: &PreparedVolume<Device>,
    pivot: &Point<Device>,
    initial: &[Pose<Carm, Device>],
    relative: &[Pose<Device, Device>],
    single: &Schedule,
    refine: &Schedule,
    seed: u64,
) -> Result<MultiViewDevice, RegistrationError> {
    if images.is_empty() || initial.len() != images.len() {
        return Err(RegistrationError::Empty);
    }
    let mut per_view = Vec::with_capacity(images.len());
    let mut runs = Vec::new();
    for (k, imgs) in images.iter().enumerate() {
        let r = device(
            imgs,
            model,
            pivot,
            initial[k],
            relative,
            single,
            seed.wrapping_add(100 * k as u64),
        )?;
        per_view.push(r.pose);
        runs.push(r.run);
    }
    let views: Vec<Pose<CarmView, Carm>> = per_view.iter().map(|p| view_from_ref(p, &per_view[0])).collect();
    // Every image, placed in its view.
    let mut all = Vec::new();
    let mut rel = Vec::new();
    for (k, imgs) in images.iter().enumerate() {
        for (j, img) in imgs.iter().enumerate() {
            let mut img = img.clone();
            img.view_from_ref = views[k];
            all.push(img);
            rel.push(relative[j]);
        }
    }
    let r = device(&all, model, pivot, per_view[0], &rel, refine, seed.wrapping_add(1000))?;
    runs.push(r.run);
    Ok(MultiViewDevice {
        device: r.pose,
        views,
        runs,
    })
}

/// The pivot of a set of vertebrae: the mean of their centroids, in the camera.
fn centroid_in_camera(vertebrae: &[VertebraObject<'_>], poses: &[Pose<Carm, Ct>]) -> Point<Carm> {
    let mut s = nalgebra::Vector3::zeros();
    for (v, p) in vertebrae.iter().zip(poses) {
        s += p.transform_point(&v.centroid).coords.coords;
    }
    Point::from(nalgebra::Point3::from(s / vertebrae.len().max(1) as f64))
}

/// Rigid spine registration (eq. 3): every vertebra moves with one pose `T_{Carm←CT}`. With
/// `context` (the rest of the CT: soft tissue and ribs, the vertebrae removed) it moves with
/// them: in a chest or abdomen CT the ribs and organ outlines carry most of the image's
/// gradients, and registering the patient as one rigid body first is far more robust than the
/// vertebrae alone (which the vertebra-by-vertebra step then refines).
///
/// # Errors
/// [`RegistrationError`] for inconsistent inputs or a failed level.
pub fn rigid_spine(
    images: &[PreparedImage],
    vertebrae: &[VertebraObject<'_>],
    context: Option<&PreparedVolume<Ct>>,
    initial: Pose<Carm, Ct>,
    schedule: &Schedule,
    seed: u64,
) -> Result<Registered<Pose<Carm, Ct>>, RegistrationError> {
    if vertebrae.is_empty() {
        return Err(RegistrationError::Empty);
    }
    let poses = vec![initial; vertebrae.len()];
    let moving = Moving {
        appearances: (0..images.len())
            .flat_map(|i| {
                vertebrae
                    .iter()
                    .map(move |v| (i, DrrObject::prepared(v.volume, initial)))
                    .chain(context.map(|c| (i, DrrObject::prepared(c, initial))))
            })
            .collect(),
        pivot: centroid_in_camera(vertebrae, &poses),
    };
    let run = run(images, &[moving], &[], schedule, seed)?;
    Ok(Registered {
        pose: run.deltas[0] * initial,
        run,
    })
}

/// Settings of [`vertebra_by_vertebra`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VertebraSettings {
    /// The schedule of each vertebra's registration.
    pub schedule: Schedule,
    /// Passes over all vertebrae (the later passes see better-placed neighbours).
    pub sweeps: usize,
}

/// Vertebra-by-vertebra registration (eq. 4): each vertebra `m` in turn is registered with its
/// own pose `T_{Carm←CT, m}` in every image while the others are rendered at their current
/// estimates as background, with `context` (the rest of the CT at the rigid estimate) if given;
/// `sweeps` passes. `initial` is one pose per vertebra (e.g. the rigid spine result for all).
///
/// # Errors
/// [`RegistrationError`] for inconsistent inputs or a failed level.
pub fn vertebra_by_vertebra(
    images: &[PreparedImage],
    vertebrae: &[VertebraObject<'_>],
    context: Option<(&PreparedVolume<Ct>, Pose<Carm, Ct>)>,
    initial: &[Pose<Carm, Ct>],
    settings: &VertebraSettings,
    seed: u64,
) -> Result<Registered<Vec<Pose<Carm, Ct>>>, RegistrationError> {
    if vertebrae.is_empty() || initial.len() != vertebrae.len() {
        return Err(RegistrationError::Empty);
    }
    let mut poses = initial.to_vec();
    let mut levels = Vec::new();
    for sweep in 0..settings.sweeps.max(1) {
        for m in 0..vertebrae.len() {
            let moving = Moving {
                appearances: (0..images.len())
                    .map(|i| (i, DrrObject::prepared(vertebrae[m].volume, poses[m])))
                    .collect(),
                pivot: poses[m].transform_point(&vertebrae[m].centroid),
            };
            let others: Vec<DrrObject<'_>> = vertebrae
                .iter()
                .zip(&poses)
                .enumerate()
                .filter(|(i, _)| *i != m)
                .map(|(_, (v, p))| DrrObject::prepared(v.volume, *p))
                .chain(context.map(|(c, p)| DrrObject::prepared(c, p)))
                .collect();
            let statics = vec![others; images.len()];
            let s = seed.wrapping_add((sweep * vertebrae.len() + m) as u64 * 10);
            let r = run(images, &[moving], &statics, &settings.schedule, s)?;
            poses[m] = r.deltas[0] * poses[m];
            levels.extend(r.levels.iter().cloned());
        }
    }
    let deltas = poses.iter().zip(initial).map(|(p, i)| *p * i.inverse()).collect();
    Ok(Registered {
        pose: poses,
        run: RunResult { deltas, levels },
    })
}
