//! The paper's registrations (§II-C, eq. 1–4) as typed functions over [`crate::pipeline`].
//!
//! | paper | function | moving | images |
//! |---|---|---|---|
//! | single-view device | [`device`] with one image | device | 1 |
//! | joint device, eq. 1 | [`device`] with `J` images of one view | device, `J` appearances through `T_{D0←Dj}` | `J` |
//! | multi-view device, eq. 2 | [`multi_view_device`] (views recovered), [`device_in_views`] (views given) | device, every view and configuration | `K·J` |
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
        return Err(RegistrationError::Setting(format!(
            "{} device configurations for {} images",
            relative.len(),
            images.len()
        )));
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
    let r = device_in_views(
        images,
        &views,
        model,
        pivot,
        per_view[0],
        relative,
        refine,
        seed.wrapping_add(1000),
    )?;
    runs.push(r.run);
    Ok(MultiViewDevice {
        device: r.pose,
        views,
        runs,
    })
}

/// The device registered in every image of every view at once, the views `T_{Ck←C0}` given
/// (eq. 2's optimisation): `images[k][j]` is view `k`, configuration `j` (`relative[j]`);
/// `initial` is `T_{C0←D0}`. [`multi_view_device`] calls it with the views it recovered; with
/// views known from elsewhere (a calibrated C-arm, or a simulation's truth) it is the paper's
/// multi-view device registration on its own.
///
/// # Errors
/// [`RegistrationError`] as [`device`]; [`RegistrationError::Empty`] if the views and images
/// disagree in number.
#[allow(clippy::too_many_arguments)]
pub fn device_in_views(
    images: &[Vec<PreparedImage>],
    views: &[Pose<CarmView, Carm>],
    model: &PreparedVolume<Device>,
    pivot: &Point<Device>,
    initial: Pose<Carm, Device>,
    relative: &[Pose<Device, Device>],
    schedule: &Schedule,
    seed: u64,
) -> Result<Registered<Pose<Carm, Device>>, RegistrationError> {
    if images.is_empty() || views.len() != images.len() {
        return Err(RegistrationError::Empty);
    }
    // Every image, placed in its view.
    let mut all = Vec::new();
    let mut rel = Vec::new();
    for (k, imgs) in images.iter().enumerate() {
        if imgs.len() > relative.len() {
            return Err(RegistrationError::Setting(format!(
                "{} images in view {k} for {} device configurations",
                imgs.len(),
                relative.len()
            )));
        }
        for (j, img) in imgs.iter().enumerate() {
            let mut img = img.clone();
            img.view_from_ref = views[k];
            all.push(img);
            rel.push(relative[j]);
        }
    }
    device(&all, model, pivot, initial, &rel, schedule, seed)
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

/// Settings of [`automatic_rigid_spine`]: where to start and how hard to look from each start.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AutoInitSettings {
    /// Start offsets from the nominal pose, in the reference camera's axes (mm; camera y runs
    /// along the patient's long axis in the AP view, where the C-arm's centring is least sure).
    pub offsets_mm: Vec<[f64; 3]>,
    /// The short search run from every start (normally one coarse level at ds 0.125).
    pub search: Schedule,
}

impl Default for AutoInitSettings {
    fn default() -> Self {
        let deg = core::f64::consts::PI / 180.0;
        let mut search = Schedule::standard();
        search.levels.truncate(1);
        let l = &mut search.levels[0];
        l.population = 12;
        l.max_iterations = 15;
        l.sigma = [4.0 * deg, 4.0 * deg, 4.0 * deg, 6.0, 8.0, 12.0];
        l.margin_mm = 30.0;
        l.step_factor = 4.0;
        Self {
            offsets_mm: [-24.0, 0.0, 24.0].iter().map(|y| [0.0, *y, 0.0]).collect(),
            search,
        }
    }
}

/// What [`automatic_rigid_spine`] found.
#[derive(Clone, Debug)]
pub struct AutoInit {
    /// The rigid spine registered from the best start.
    pub registered: Registered<Pose<Carm, Ct>>,
    /// Which start won (index into [`AutoInitSettings::offsets_mm`]).
    pub start: usize,
    /// Each start's final cost after its search (lower is better).
    pub start_costs: Vec<f64>,
}

/// Rigid spine registration with no manual initialisation: from the nominal pose (the C-arm's
/// set-up: e.g. the CT's spine centre at the isocentre in an AP view) it runs a short coarse
/// search from every start offset, keeps the start whose search ends at the lowest cost (ties:
/// the first), and runs `schedule` from there ([`rigid_spine`]). This replaces the paper's
/// eight manually annotated landmarks.
///
/// # Errors
/// [`RegistrationError::Empty`] with no start offsets; otherwise as [`rigid_spine`].
pub fn automatic_rigid_spine(
    images: &[PreparedImage],
    vertebrae: &[VertebraObject<'_>],
    context: Option<&PreparedVolume<Ct>>,
    nominal: Pose<Carm, Ct>,
    auto: &AutoInitSettings,
    schedule: &Schedule,
    seed: u64,
) -> Result<AutoInit, RegistrationError> {
    if auto.offsets_mm.is_empty() {
        return Err(RegistrationError::Empty);
    }
    let mut best: Option<(usize, f64, Pose<Carm, Ct>)> = None;
    let mut start_costs = Vec::with_capacity(auto.offsets_mm.len());
    for (i, o) in auto.offsets_mm.iter().enumerate() {
        if !o.iter().all(|v| v.is_finite()) {
            return Err(RegistrationError::NonFinite {
                what: format!("start offset {i} {o:?}"),
            });
        }
        let shift = Pose::<Carm, Carm>::from_parts(nalgebra::Vector3::from(*o), nalgebra::UnitQuaternion::identity());
        let r = rigid_spine(
            images,
            vertebrae,
            context,
            shift * nominal,
            &auto.search,
            seed.wrapping_add(31 * i as u64),
        )?;
        let cost = r.run.levels.last().map_or(f64::INFINITY, |l| l.cost);
        let cost = if cost.is_nan() { f64::INFINITY } else { cost };
        start_costs.push(cost);
        if best.as_ref().is_none_or(|b| cost < b.1) {
            best = Some((i, cost, r.pose));
        }
    }
    let (start, _, pose) = best.ok_or(RegistrationError::Empty)?;
    let registered = rigid_spine(images, vertebrae, context, pose, schedule, seed)?;
    Ok(AutoInit {
        registered,
        start,
        start_costs,
    })
}
