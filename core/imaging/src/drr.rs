//! Digitally reconstructed radiographs (DRRs) by ray marching with trilinear interpolation.
//!
//! # The specification (one, for every caller and every thread count)
//!
//! A DRR is rendered for a [`CarmGeometry`] and a list of [`DrrObject`]s, each a [`Volume`] in
//! its own frame `S` with its pose `carm_from_volume` ([`Pose<Carm, S>`]). Pixel `(u, v)` is
//! the sum over the objects, in list order, of
//!
//! ```text
//! step · Σ_{n = 0}^{N} trilinear(volume, a + (t₀ + n·step) · b),   N = ⌊(t₁ − t₀) / step⌋
//! ```
//!
//! where
//!
//! * the ray leaves the source (the `Carm` origin) along the unit direction `d` through the
//!   pixel centre ([`CarmGeometry::detector_point`]); `t` is the distance along it in mm;
//! * `a + t·b` is that ray in the volume's continuous index space (voxel centres at integers):
//!   `index = diag(1/spacing) · (frame_from_voxel⁻¹ · carm_from_volume⁻¹) · p_carm`, so `a` is the
//!   source and `b` the image of `d`, both in index units;
//! * `[t₀, t₁]` is the part of the ray that lies inside the box `[0, n_x−1] × [0, n_y−1] ×
//!   [0, n_z−1]` (between the outermost voxel centres, as xreg does; the outer half voxel is
//!   not integrated) and on the segment from the source to the detector pixel,
//!   `0 ≤ t ≤ ‖detector_point‖` (also as xreg). The box is clipped by the slab method. A ray
//!   that misses gives 0 for that object;
//! * `step` is [`DrrSettings::step_mm`], an equal physical step in mm along the ray; there are
//!   `N + 1` samples starting exactly at the entry point (xreg's `num_steps + 1`, without its
//!   CPU-only 10⁻³ nudge: indices are clamped to the grid instead), and the sum is always
//!   multiplied by the step (xreg's OpenCL kernel forgets to);
//! * `trilinear` interpolates the eight voxels around the sample. Inside a homogeneous box of
//!   value μ it returns μ exactly, so such a box gives `μ · step · (⌊L / step⌋ + 1)` for a chord
//!   of length `L`, which is within `μ · step` of `μ · L` (the left-endpoint rule with one extra
//!   sample, kept so as to match xreg numerically; see `/work/shared/notes/xreg.md` §1).
//!
//! A volume with fewer than two voxels along some axis has an empty box and renders as zero. A
//! non-finite pose makes its whole DRR NaN, so the failure cannot pass for an empty image.
//!
//! # Numerics
//!
//! Poses, the ray set-up and the clipping are `f64`. Along the ray the sample positions are
//! `start + n · inc` (`start = a + t₀·b`, `inc = step · b`) held in 32.32 fixed point: exact
//! integer steps (no drift; position error about 10⁻⁹ voxel), the cell index is a shift and
//! the fraction a conversion. The two ends of the march are clamped into
//! `[0, n_axis − 1 − 2⁻³²]` (so every sample's cell and its far neighbours lie in the grid;
//! this only absorbs rounding at the faces). The trilinear weights and samples are `f32`, the
//! sum along the ray is `f64`, and the image is `f32`.
//!
//! # Performance and determinism
//!
//! [`render_batch`] renders λ poses × V views (any list of [`DrrRequest`]s) in one rayon pass
//! over the rows of all the images. Every pixel is computed on its own by one thread, in a
//! fixed order (objects in list order, samples in ray order), so the result is bit-identical
//! for any number of threads and equals rendering the requests one by one with [`render`].
//!
//! Exact shortcuts only: for each object the pixel rectangle covering the projection of its
//! box's eight corners is computed once per request (widened by a pixel for rounding), and
//! rays outside it are not traced (they miss the box, so they would add 0). The inner loop
//! has no matrix product and no clamping: fixed-point coordinates advance by a precomputed
//! increment, and the eight voxels are read as four two-element slices. There is no early
//! ray termination (it would change results).

use foramen_geometry::{Carm, CarmView, Frame, Pose, Voxel};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::{IntoParallelIterator, ParallelIterator};

use crate::camera::CarmGeometry;
use crate::image::Image;
use crate::volume::Volume;

/// How DRRs are sampled.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct DrrSettings {
    /// The step along each ray (mm), also the weight of every sample. Must be finite and
    /// positive. Default 1 mm, xreg's value (no xreg app changes it): about 1.4 CT voxels
    /// in-plane and 0.4 slice for the 0.703 × 0.703 × 2.5 mm example; the cost is proportional
    /// to `1 / step_mm`. Use a smaller step (e.g. half the smallest spacing) when
    /// accuracy matters more than time; the error on a homogeneous chord is at most
    /// `μ · step_mm`.
    pub step_mm: f64,
}

impl Default for DrrSettings {
    fn default() -> Self {
        Self { step_mm: 1.0 }
    }
}

/// One object of a DRR: a volume in its own frame `S` (the CT for anatomy, the device model
/// for the injector) placed in the view by `carm_from_volume`. The frames are checked when the
/// object is made; afterwards only the composed `carm_from_voxel` is kept, so objects of
/// different frames can share one list.
#[derive(Copy, Clone, Debug)]
pub struct DrrObject<'a> {
    /// The values, x fastest.
    data: &'a [f32],
    /// Grid size.
    dims: [usize; 3],
    /// Voxel spacing (mm).
    spacing: [f64; 3],
    /// The (spacing-scaled) index frame in the view.
    carm_from_voxel: Pose<Carm, Voxel>,
}

impl<'a> DrrObject<'a> {
    /// `volume` (in its frame `S`) seen from the view with `carm_from_volume`.
    #[must_use]
    pub fn new<S: Frame>(volume: &'a Volume<S>, carm_from_volume: Pose<Carm, S>) -> Self {
        Self {
            data: &volume.data,
            dims: volume.dims,
            spacing: volume.spacing,
            carm_from_voxel: carm_from_volume * volume.frame_from_voxel,
        }
    }

    /// The composed placement of the volume's index frame in the view.
    #[must_use]
    pub fn carm_from_voxel(&self) -> Pose<Carm, Voxel> {
        self.carm_from_voxel
    }

    /// The object moved in the camera frame: `carm_from_volume ← delta · carm_from_volume`
    /// (registration updates poses this way, see `foramen-registration`'s `se3`).
    #[must_use]
    pub fn moved(&self, delta: &Pose<Carm, Carm>) -> Self {
        Self {
            carm_from_voxel: *delta * self.carm_from_voxel,
            ..*self
        }
    }

    /// The object as another C-arm view sees it: `view_from_ref` maps the reference view's
    /// `Carm` frame into view `k`'s source frame, and the result renders with view `k`'s
    /// geometry (the renderer's camera is whichever view it is given).
    #[must_use]
    pub fn in_view(&self, view_from_ref: &Pose<CarmView, Carm>) -> Self {
        let composed: Pose<CarmView, Voxel> = *view_from_ref * self.carm_from_voxel;
        Self {
            carm_from_voxel: Pose::from_isometry(*composed.isometry()),
            ..*self
        }
    }

    /// The eight corners of the volume's box (outermost voxel centres) in the camera frame.
    #[must_use]
    pub fn box_corners(&self) -> [foramen_geometry::Point<Carm>; 8] {
        let ext = self.extent_mm();
        core::array::from_fn(|c| {
            self.carm_from_voxel.transform_point(&foramen_geometry::Point::<Voxel>::new(
                if c & 1 == 0 { 0.0 } else { ext[0] },
                if c & 2 == 0 { 0.0 } else { ext[1] },
                if c & 4 == 0 { 0.0 } else { ext[2] },
            ))
        })
    }

    /// Physical extent between the outermost voxel centres (mm).
    fn extent_mm(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| (self.dims[a].saturating_sub(1)) as f64 * self.spacing[a])
    }
}

/// One DRR to render: a view's geometry and the objects seen in it. The objects' line
/// integrals are summed.
#[derive(Copy, Clone, Debug)]
pub struct DrrRequest<'a> {
    /// The view's intrinsic geometry (it sets the image size).
    pub geometry: &'a CarmGeometry,
    /// The objects with their poses in this view, summed in this order.
    pub objects: &'a [DrrObject<'a>],
}

/// Renders one DRR: the sum over `objects` of their line integrals (see the module
/// documentation for the exact specification).
///
/// # Panics
/// If `settings.step_mm` is not finite and positive.
#[must_use]
pub fn render(geometry: &CarmGeometry, objects: &[DrrObject<'_>], settings: &DrrSettings) -> Image {
    let mut images = render_batch(&[DrrRequest { geometry, objects }], settings);
    images
        .pop()
        .unwrap_or_else(|| Image::zeros(geometry.width, geometry.height))
}

/// Renders many DRRs (e.g. λ candidate poses × V views, in the caller's order) in one parallel
/// pass; image `i` is exactly `render(requests[i].geometry, requests[i].objects, settings)`.
///
/// # Panics
/// If `settings.step_mm` is not finite and positive.
#[must_use]
pub fn render_batch(requests: &[DrrRequest<'_>], settings: &DrrSettings) -> Vec<Image> {
    let step = settings.step_mm;
    assert!(
        step.is_finite() && step > 0.0,
        "DRR step must be finite and positive, got {step}"
    );

    // Per request: per object set-up (index-space transform and the covered pixel rectangle).
    let setups: Vec<Vec<Object<'_>>> = requests
        .iter()
        .map(|r| r.objects.iter().map(|o| Object::new(o, r.geometry)).collect())
        .collect();
    let mut images: Vec<Image> = requests
        .iter()
        .map(|r| Image::zeros(r.geometry.width, r.geometry.height))
        .collect();

    // One task per image row, over all the images: disjoint outputs, each pixel on its own.
    let mut rows: Vec<(usize, usize, &mut [f32])> = Vec::new();
    for (ri, image) in images.iter_mut().enumerate() {
        if image.width == 0 {
            continue;
        }
        let width = image.width;
        for (v, row) in image.pixels.chunks_mut(width).enumerate() {
            rows.push((ri, v, row));
        }
    }
    rows.into_par_iter().for_each(|(ri, v, row)| {
        render_row(requests[ri].geometry, &setups[ri], v, row, step);
    });
    images
}

/// One object prepared for one view.
struct Object<'a> {
    /// The volume's values.
    data: &'a [f32],
    /// Grid size.
    dims: [usize; 3],
    /// Index coordinates of the source.
    a: Vector3<f64>,
    /// Index-space image of a unit `Carm` direction (index units per mm).
    m: Matrix3<f64>,
    /// Pixels that can see the box: columns `u0..=u1`, rows `v0..=v1` (empty when `u0 > u1`).
    u0: usize,
    u1: usize,
    v0: usize,
    v1: usize,
    /// The pose was not finite: the DRR is NaN.
    poisoned: bool,
}

impl<'a> Object<'a> {
    fn new(volume: &DrrObject<'a>, g: &CarmGeometry) -> Self {
        let voxel_from_carm: Pose<Voxel, Carm> = volume.carm_from_voxel.inverse();
        let inv_s = Matrix3::from_diagonal(&Vector3::from(volume.spacing.map(|s| 1.0 / s)));
        let iso = voxel_from_carm.isometry();
        let m = inv_s * iso.rotation.to_rotation_matrix().into_inner();
        let a = inv_s * iso.translation.vector;
        let poisoned = !volume.carm_from_voxel.is_finite();
        let dims = volume.dims;
        let (w, h) = (g.width, g.height);
        let empty = dims.iter().any(|&n| n < 2) || w == 0 || h == 0;
        let mut rect = (1, 0, 0, 0);
        if poisoned {
            rect = (0, w.saturating_sub(1), 0, h.saturating_sub(1));
        } else if !empty {
            rect = pixel_rect(volume, g);
        }
        Self {
            data: volume.data,
            dims,
            a,
            m,
            u0: rect.0,
            u1: rect.1,
            v0: rect.2,
            v1: rect.3,
            poisoned,
        }
    }
}

/// The pixel rectangle `(u0, u1, v0, v1)` (inclusive) whose ray centres can meet the box of
/// `volume`: the bounding box of its projected corners widened by one pixel, or the whole
/// image when some corner is not in front of the source. `u0 > u1` when empty.
fn pixel_rect(volume: &DrrObject<'_>, g: &CarmGeometry) -> (usize, usize, usize, usize) {
    let whole = (0, g.width - 1, 0, g.height - 1);
    let carm_from_voxel = volume.carm_from_voxel;
    let ext = volume.extent_mm();
    let (mut umin, mut umax, mut vmin, mut vmax) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for c in 0..8 {
        let corner = foramen_geometry::Point::<Voxel>::new(
            if c & 1 == 0 { 0.0 } else { ext[0] },
            if c & 2 == 0 { 0.0 } else { ext[1] },
            if c & 4 == 0 { 0.0 } else { ext[2] },
        );
        let Some([u, v]) = g.project(&carm_from_voxel.transform_point(&corner)) else {
            return whole;
        };
        if !(u.is_finite() && v.is_finite()) {
            return whole;
        }
        umin = umin.min(u);
        umax = umax.max(u);
        vmin = vmin.min(v);
        vmax = vmax.max(v);
    }
    let lo = |x: f64| (x.floor() - 1.0).max(0.0);
    let hi = |x: f64, n: usize| (x.ceil() + 1.0).min(n as f64 - 1.0);
    let (u0, u1) = (lo(umin), hi(umax, g.width));
    let (v0, v1) = (lo(vmin), hi(vmax, g.height));
    if u0 > u1 || v0 > v1 {
        return (1, 0, 0, 0);
    }
    (u0 as usize, u1 as usize, v0 as usize, v1 as usize)
}

/// Fills one image row.
fn render_row(g: &CarmGeometry, objects: &[Object<'_>], v: usize, row: &mut [f32], step: f64) {
    for o in objects {
        if o.poisoned {
            row.fill(f32::NAN);
            return;
        }
    }
    let mut umin = usize::MAX;
    let mut umax = 0;
    for o in objects {
        if o.u0 <= o.u1 && (o.v0..=o.v1).contains(&v) {
            umin = umin.min(o.u0);
            umax = umax.max(o.u1);
        }
    }
    if umin > umax {
        return;
    }
    for (u, px) in row.iter_mut().enumerate().take(umax + 1).skip(umin) {
        let p = g.detector_point(u as f64, v as f64).coords.coords;
        let t_det = p.norm();
        if !(t_det > 0.0 && t_det.is_finite()) {
            continue;
        }
        let d = p / t_det;
        let mut total = 0.0f32;
        for o in objects {
            if (o.u0..=o.u1).contains(&u) && (o.v0..=o.v1).contains(&v) {
                total += (step * line_sum(o, &d, t_det, step)) as f32;
            }
        }
        *px = total;
    }
}

/// Σ of the trilinear samples of one object along the ray `t ↦ t·d` (`0 ≤ t ≤ t_det`), not yet
/// multiplied by the step.
fn line_sum(o: &Object<'_>, d: &Vector3<f64>, t_det: f64, step: f64) -> f64 {
    let b = o.m * d;
    let a = o.a;
    let mut t0 = 0.0f64;
    let mut t1 = t_det;
    for ax in 0..3 {
        let hi = (o.dims[ax] - 1) as f64;
        if b[ax] == 0.0 {
            if !(a[ax] >= 0.0 && a[ax] <= hi) {
                return 0.0;
            }
        } else {
            let inv = 1.0 / b[ax];
            let ta = (0.0 - a[ax]) * inv;
            let tb = (hi - a[ax]) * inv;
            t0 = t0.max(ta.min(tb));
            t1 = t1.min(ta.max(tb));
        }
    }
    if t0.is_nan() || t1.is_nan() || t1 < t0 {
        return 0.0;
    }
    let n = ((t1 - t0) / step).floor() as usize + 1;
    let start = a + b * t0;
    let inc = b * step;
    // 32.32 fixed point: exact integer steps, and every sample provably inside the grid.
    let last = (n - 1) as i64;
    let mut pos = [0i64; 3];
    let mut delta = [0i64; 3];
    for ax in 0..3 {
        let max = (((o.dims[ax] - 1) as i64) << 32) - 1;
        let p0 = fixed(start[ax]).clamp(0, max);
        let d = fixed(inc[ax]);
        let p1 = p0.saturating_add(d.saturating_mul(last));
        let p1c = p1.clamp(0, max);
        pos[ax] = p0;
        delta[ax] = if p1 == p1c || last == 0 { d } else { (p1c - p0) / last };
    }
    march(o.data, o.dims, pos, delta, n)
}

/// `x` in 32.32 fixed point (saturating; the callers clamp).
fn fixed(x: f64) -> i64 {
    (x * 4_294_967_296.0).round_ties_even() as i64
}

/// Σ_{i < n} trilinear(pos + i·delta), positions in 32.32 fixed point, all of them inside
/// `[0, n_axis − 1)` on every axis (so the cell and its far neighbours are in the grid).
fn march(data: &[f32], dims: [usize; 3], pos: [i64; 3], delta: [i64; 3], n: usize) -> f64 {
    const FRAC: f32 = 1.0 / 4_294_967_296.0;
    let nx = dims[0];
    let nxy = dims[0] * dims[1];
    let [mut px, mut py, mut pz] = pos;
    let [dx, dy, dz] = delta;
    let mut sum = 0.0f64;
    for _ in 0..n {
        let i = (px >> 32) as usize;
        let j = (py >> 32) as usize;
        let k = (pz >> 32) as usize;
        let fx = (px as u32) as f32 * FRAC;
        let fy = (py as u32) as f32 * FRAC;
        let fz = (pz as u32) as f32 * FRAC;
        px += dx;
        py += dy;
        pz += dz;
        let base = k * nxy + j * nx + i;
        let p00 = &data[base..base + 2];
        let p10 = &data[base + nx..base + nx + 2];
        let p01 = &data[base + nxy..base + nxy + 2];
        let p11 = &data[base + nxy + nx..base + nxy + nx + 2];
        let c00 = p00[0] + fx * (p00[1] - p00[0]);
        let c10 = p10[0] + fx * (p10[1] - p10[0]);
        let c01 = p01[0] + fx * (p01[1] - p01[0]);
        let c11 = p11[0] + fx * (p11[1] - p11[0]);
        let c0 = c00 + fy * (c10 - c00);
        let c1 = c01 + fy * (c11 - c01);
        sum += f64::from(c0 + fz * (c1 - c0));
    }
    sum
}
