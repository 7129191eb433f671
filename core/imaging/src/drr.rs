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
//! Every shortcut is exact: it gives the same bits as the plain march written in the
//! specification (`tests/drr_exact.rs` compares the two, pixel for pixel, on synthetic dense
//! and sparse volumes, with signed zeros, negative values and NaN, and on the example CT and
//! a label-masked vertebra). Rendering a [`Volume`] directly ([`DrrObject::new`]) uses the
//! shortcuts that need no preparation; a [`PreparedVolume`] ([`DrrObject::prepared`]) uses
//! all of them.
//!
//! * **Culling.** For each object the pixel rectangle covering the projection of its box's
//!   eight corners is computed once per request (widened by a pixel for rounding); rays
//!   outside it miss the box, so they are not traced.
//! * **Set-up.** The per-ray clipping avoids library calls (`round_ties_even` and `floor` are
//!   replaced by exact arithmetic equivalents for the values that occur), and the rays of a
//!   row are set up sixteen at a time before they are marched, so that their independent
//!   chains of square roots and divisions overlap.
//! * **Inner loop.** Fixed-point coordinates advance by a precomputed increment; there is no
//!   matrix product and no clamping. A [`PreparedVolume`] stores its slices square, with a
//!   power-of-two side (up to 4096; the padding is never read), so the row and slice strides
//!   are constants: the eight voxels of a cell come from one fixed-size window at constant
//!   offsets (one bounds check per sample instead of four, no multiplication).
//! * **Four rays at once, in tiles.** In dense volumes four neighbouring rays of a row are
//!   marched in lockstep, each with its own sum, their positions, fractions and lerps held
//!   lane by lane in arrays (struct of arrays) so that the compiler does the arithmetic in
//!   vector registers (the same operations on every lane, so the same bits as one ray alone;
//!   no FMA contraction). Sixty-four rays (sixteen such groups) are marched together in
//!   chunks of 32 samples, group after group: a group's chunk reads few cache lines, and the
//!   next group, its neighbours, finds them in L1 (marching each group's whole ray before the
//!   next one read the same lines from L2). Every ray's samples are still summed in its own
//!   order, one after the other; the ends of the rays past their group's common length and
//!   the last one to three rays of a row are marched on their own.
//! * **Empty-space skipping.** A [`PreparedVolume`] in which at most half of the cells are
//!   *live* (a cell is live when one of its eight voxels is not ±0; NaN counts as live), such
//!   as a label-masked vertebra crop (about 14% live), skips work on dead cells. A sample in a
//!   dead cell has trilinear value exactly `+0.0` (every lerp of zeros is `+0.0`), and adding
//!   `+0.0` to the ray's `f64` sum changes nothing (the sum starts at `+0.0` and can never
//!   become `−0.0`), so leaving such samples out is exact. The sample positions and their
//!   count are those of the plain march; only additions of `+0.0` are left out. Three levels:
//!   1. *pixels*: the live cells are grouped in bricks of about 4 mm; a pixel outside the
//!      projections of all live bricks (each widened by a pixel, as the rectangle above) is
//!      not traced;
//!   2. *ray ends*: along the axis a ray moves fastest on, the extent of the live cells in
//!      the cell columns that it crosses bounds its live samples (turned into sample indices
//!      with a margin of one sample for rounding); a ray that crosses more column blocks
//!      than a quarter of its samples (plus 8), as oblique rays through the device model
//!      do, skips this look-up and is marched whole (wider is exact; this look-up had been
//!      21% of a device registration's time under `perf`);
//!   3. *inside*: per cell the Chebyshev distance `D` to the nearest live cell (capped at 16);
//!      from a dead cell the next `⌊(D − 1) · 2³² / max|Δ|⌋` samples (`Δ` the fixed-point
//!      increment) stay within `D − 1` cells on every axis, so they are jumped over.
//!
//! There is no early ray termination (it would change results).
//!
//! Measured with `cargo bench -p foramen-imaging --bench drr` on the 2-core development
//! machine (an AMD EPYC shared with other builds, load 4–6, so each run had about one core;
//! see the bench's documentation for the cases), criterion medians of two runs, first
//! implementation → the previous version (two rays at once), and in brackets the CPU time of
//! all threads together:
//!
//! | case | before | after |
//! | --- | --- | --- |
//! | `ct_full_384` (example CT, AP, 53 M samples) | 0.70–1.08 s (0.67 s) | 0.45–0.76 s (0.44 s) |
//! | `ct_vertebra_384` (label-masked L1) | 18.5–30.5 ms (18.4 ms) | 5.0–7.2 ms (5.0 ms) |
//! | `ct_batch_20x2x3_359` (λ 20 × 2 views × 3 vertebrae) | 2.2–2.5 s (2.2 s) | 0.93–1.08 s (0.69 s) |
//! | `ct_batch_20x2x3_180` | 0.56–0.86 s (0.56 s) | 0.20–0.32 s (0.20 s) |
//!
//! Four rays in lockstep in tiles (this version), measured in one session on the same machine
//! (load average 7–18: other builds on both cores), before → after. CPU time of one thread per
//! render, `cargo run --release -p foramen-imaging --example drr_cpu` (its checksums of the
//! images' bits were the same before and after, for the prepared and the plain volumes):
//!
//! | case | before | after |
//! | --- | --- | --- |
//! | `ct_full_384` (dense: four rays at once) | 438–455 ms | 310–318 ms |
//! | `ct_vertebra_384` (sparse, unchanged path) | 5.0–5.1 ms | 4.95–5.15 ms |
//! | `ct_batch_20x2x3_359` (sparse crops, unchanged path) | 710–714 ms | 718 ms |
//! | `device_oblique_384` (sparse, unchanged path) | 8.7–9.2 ms | 9.4 ms |
//!
//! Criterion medians (wall clock, so they include waiting for a core: the `before` run had the
//! heavier load), `cargo bench -p foramen-imaging --bench drr -- --warm-up-time 1
//! --measurement-time 3 'full_volume_384|ct_full_384$|ct_vertebra_384$'`: `full_volume_384`
//! 955 → 519 ms, `ct_full_384` 922 → 341 ms, `ct_vertebra_384` 14.6 → 4.95 ms.
//!
//! Registration renders sparse crops (unchanged path), so it is not faster:
//! `cargo bench --bench intraop -- phantom` (dense 16³ phantoms, short rays) gave
//! `intraop_phantom/fast` 4.09 s before and 4.09 s after (criterion medians, back to back at
//! load 4–5; 50.3 s and 50.6 s user CPU for the whole bench run), and the CI reduced study
//! (`foramen study --preset ci --trials 2 --workflows single,joint_device,multi_device --check
//! ci`, test profile) wrote the same `trials.csv` and `summary.json` apart from the timing
//! columns (189.5 s user CPU before, 196.6 s after, the latter partly beside a build).
//!
//! The issue's targets (60 ms and 1 ms on two cores) are not reached. What is left is the
//! per-sample trilinear arithmetic (about 5.9 ns per sample of the full CT on one thread:
//! SSE2 only, and no explicit SIMD, whose intrinsics need `unsafe` to call even for the
//! baseline features) and, for sparse crops (what a registration renders), the per-ray set-up
//! and the samples themselves: for `ct_vertebra_384`, 15.2 k rays are traced (83 samples each),
//! the live extents hold 0.50 M samples of which 0.27 M are in live cells; set-up, live spans
//! and the row pass were 1.7 ms of its 4.8 ms, the marches the rest (counted and timed with
//! temporary instrumentation). Marching the live extents densely with the four-ray kernel
//! (exact: the dead samples add `+0.0`) instead of with the distance skips measured
//! 4.7–4.95 ms for the vertebra and 720 ms for the batch, no gain for the batch, so it was
//! left out.

use core::fmt;

use foramen_geometry::{Carm, CarmView, Ct, Frame, Pose, Voxel};
use nalgebra::{Matrix3, Vector3};
use rayon::prelude::{IntoParallelIterator, IntoParallelRefIterator, ParallelIterator};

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

/// The cap of the skip distances (cells); a cell at this value is at least this far from
/// every live cell.
const SKIP_CAP: u8 = 16;

/// The largest side of a square prepared layout (the row strides that are instantiated).
const MAX_SIDE: usize = 4096;

/// A volume laid out for fast DRR rendering, built once (e.g. per vertebra crop) and rendered
/// from any number of poses with [`DrrObject::prepared`]. It renders exactly the same bits as
/// the [`Volume`] it was made from (see the module documentation).
///
/// It holds a copy of the values, with square slices of a power-of-two side when that at most
/// quadruples the volume (else in the volume's own layout), and, when at most half of the
/// cells are live (a cell is live when one of its eight voxels is not ±0), the skipping data:
/// one byte per voxel (the distance to the nearest live cell), the live extent of every cell
/// column along each axis, and a coarse grid of live bricks. Preparing the example CT takes
/// about 0.15 s (no skipping data: it is dense), a vertebra crop about 15 ms.
#[derive(Clone)]
pub struct PreparedVolume<S: Frame = Ct> {
    /// Grid size.
    dims: [usize; 3],
    /// Voxel spacing (mm).
    spacing: [f64; 3],
    /// Rigid placement of the (spacing-scaled) index frame in the volume's frame.
    frame_from_voxel: Pose<S, Voxel>,
    /// Padded values: voxel `(i, j, k)` at `k · nxy + j · nx + i`.
    data: Vec<f32>,
    /// Row stride.
    nx: usize,
    /// Slice stride.
    nxy: usize,
    /// The slices are square with a power-of-two side (`nxy = nx²`).
    square: bool,
    /// Empty-space skipping data; `None` for dense volumes.
    skip: Option<Skip>,
}

/// What empty-space skipping needs.
#[derive(Clone)]
struct Skip {
    /// Per cell (at its voxel-`(i, j, k)` index) the Chebyshev distance to the nearest live
    /// cell, capped at [`SKIP_CAP`].
    dist: Vec<u8>,
    /// Per axis, the live extent of the cell columns along it.
    columns: [Columns; 3],
    /// Which bricks of cells hold a live cell.
    bricks: Bricks,
}

/// A coarse grid of bricks of cells (about 4 mm a side) and which of them hold a live cell;
/// a ray whose pixel is outside the projections of all live bricks has no live sample.
#[derive(Clone)]
struct Bricks {
    /// Cells per brick along each axis.
    size: [usize; 3],
    /// Bricks along each axis.
    n: [usize; 3],
    /// Live bricks, x fastest.
    live: Vec<bool>,
}

/// Block width of [`Columns`] along its first axis.
const COLUMN_BLOCK: usize = 8;

/// [`live_span`] looks up at most one column block per this many samples of the ray (plus 8);
/// a ray that crosses more columns is marched whole (with the distance skips).
const LIVE_SPAN_SAMPLES_PER_LOOKUP: usize = 4;

/// For one axis `a`, over the cell columns along it (indexed by the two other axes `b < c`,
/// `b` in blocks of [`COLUMN_BLOCK`]): the smallest and largest `a` of a live cell in the
/// block's columns (`lo > hi` when there is none).
#[derive(Clone)]
struct Columns {
    /// Blocks along `b`.
    nb: usize,
    /// Cells along `c`.
    nc: usize,
    /// `(lo, hi)` at `c · nb + b / COLUMN_BLOCK`.
    extent: Vec<(u32, u32)>,
}

impl Columns {
    fn new(nb_cells: usize, nc: usize) -> Self {
        let nb = nb_cells.div_ceil(COLUMN_BLOCK);
        Self {
            nb,
            nc,
            extent: vec![(u32::MAX, 0); nb * nc],
        }
    }

    fn add(&mut self, b: usize, c: usize, a: u32) {
        let e = &mut self.extent[c * self.nb + b / COLUMN_BLOCK];
        e.0 = e.0.min(a);
        e.1 = e.1.max(a);
    }

    /// The extent along `a` of the live cells in the columns `b0..=b1` × `c0..=c1` (clamped
    /// to the grid); `None` when there is none.
    fn extent(&self, b: (usize, usize), c: (usize, usize)) -> Option<(u32, u32)> {
        let (mut lo, mut hi) = (u32::MAX, 0);
        let (b0, b1) = (b.0 / COLUMN_BLOCK, (b.1 / COLUMN_BLOCK).min(self.nb - 1));
        for cc in c.0..=c.1.min(self.nc - 1) {
            for e in &self.extent[cc * self.nb + b0..=cc * self.nb + b1] {
                lo = lo.min(e.0);
                hi = hi.max(e.1);
            }
        }
        (lo <= hi).then_some((lo, hi))
    }
}

impl<S: Frame> fmt::Debug for PreparedVolume<S> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("PreparedVolume")
            .field("dims", &self.dims)
            .field("spacing", &self.spacing)
            .field("frame_from_voxel", &self.frame_from_voxel)
            .field("row_stride", &self.nx)
            .field("skipping", &self.skip.is_some())
            .finish_non_exhaustive()
    }
}

impl<S: Frame> PreparedVolume<S> {
    /// Prepares `volume` (copies its values into the padded layout and, for a mostly empty
    /// volume, computes the skip distances).
    #[must_use]
    pub fn new(volume: &Volume<S>) -> Self {
        let [nx, ny, nz] = volume.dims;
        // Square slices of a power-of-two side (rows and slices at constant strides) unless
        // that would more than quadruple a large volume; else the volume's own layout.
        let side = nx.max(ny).max(1).next_power_of_two();
        let square = side <= MAX_SIDE && side * side * nz <= 4 * nx * ny * nz + (1 << 24);
        let (px, py) = if square { (side, side) } else { (nx, ny) };
        let nxy = px * py;
        // Past the last slice, room for the fixed-size window of any cell.
        let len = nxy * nz + if square { nxy + px + 2 } else { 0 };
        let mut data = vec![0.0f32; len];
        if nx > 0 && ny > 0 {
            for (dst, src) in data.chunks_mut(nxy).zip(volume.data.chunks(nx * ny)) {
                for (d, s) in dst.chunks_mut(px).zip(src.chunks(nx)) {
                    d[..nx].copy_from_slice(s);
                }
            }
        }
        let skip = skip_data(&data, volume.dims, volume.spacing, px, py);
        Self {
            dims: volume.dims,
            spacing: volume.spacing,
            frame_from_voxel: volume.frame_from_voxel,
            data,
            nx: px,
            nxy,
            square,
            skip,
        }
    }

    /// Grid size `[nx, ny, nz]`.
    #[must_use]
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// Voxel spacing along i, j, k (mm).
    #[must_use]
    pub fn spacing(&self) -> [f64; 3] {
        self.spacing
    }

    /// Rigid placement of the (spacing-scaled) index frame in the volume's frame.
    #[must_use]
    pub fn frame_from_voxel(&self) -> Pose<S, Voxel> {
        self.frame_from_voxel
    }

    /// Whether rendering skips empty space (at most half of the cells are live).
    #[must_use]
    pub fn skips_empty_space(&self) -> bool {
        self.skip.is_some()
    }
}

/// The skipping data of a padded grid (`None` when more than half of the cells are live or
/// the grid has no cell): per cell the Chebyshev distance (in cells) to the nearest live
/// cell, capped at [`SKIP_CAP`], and the column extents. Cells outside the grid (padding,
/// the last column, row and slice) are dead and never looked up.
fn skip_data(data: &[f32], dims: [usize; 3], spacing: [f64; 3], px: usize, py: usize) -> Option<Skip> {
    let [nx, ny, nz] = dims;
    // (Beyond 2²⁰ cells on an axis the span computation would not be exact in f64.)
    if nx < 2 || ny < 2 || nz < 2 || dims.iter().any(|&n| n > 1 << 20) {
        return None;
    }
    let (cx, cy, cz) = (nx - 1, ny - 1, nz - 1);
    let nxy = px * py;
    let grid = nxy * nz;
    // Live cells: a voxel that is not ±0 (NaN included), OR-ed over the cell's 2 × 2 × 2.
    let mut live: Vec<u8> = data[..grid].iter().map(|&v| u8::from(v != 0.0)).collect();
    for row in live.chunks_mut(px) {
        for i in 0..cx {
            row[i] |= row[i + 1];
        }
        row[cx..].fill(0);
    }
    for slice in live.chunks_mut(nxy) {
        or_next(slice, px, cy);
    }
    or_next(&mut live, nxy, cz);
    let count = live.iter().filter(|&&l| l != 0).count();
    if count * 2 > cx * cy * cz {
        return None;
    }
    // Column extents: along x over (y, z), along y over (x, z), along z over (x, y); bricks.
    let mut columns = [Columns::new(cy, cz), Columns::new(cx, cz), Columns::new(cx, cy)];
    let size: [usize; 3] = core::array::from_fn(|a| ((4.0 / spacing[a]).round() as usize).clamp(1, 16));
    let nb: [usize; 3] = core::array::from_fn(|a| [cx, cy, cz][a].div_ceil(size[a]));
    let mut bricks = Bricks {
        size,
        n: nb,
        live: vec![false; nb[0] * nb[1] * nb[2]],
    };
    for k in 0..cz {
        for j in 0..cy {
            let row = &live[k * nxy + j * px..][..cx];
            for (i, _) in row.iter().enumerate().filter(|(_, l)| **l != 0) {
                columns[0].add(j, k, i as u32);
                columns[1].add(i, k, j as u32);
                columns[2].add(i, j, k as u32);
                let b = ((k / size[2]) * nb[1] + j / size[1]) * nb[0] + i / size[0];
                bricks.live[b] = true;
            }
        }
    }
    // Chebyshev distances by repeated 26-neighbour dilation (separable: one pass per axis).
    let mut dist = vec![SKIP_CAP; data.len()];
    for (d, &l) in dist.iter_mut().zip(&live) {
        if l != 0 {
            *d = 0;
        }
    }
    let mut front = live;
    let mut tmp = vec![0u8; grid];
    for r in 1..SKIP_CAP {
        for (src, out) in front.chunks(px).zip(tmp.chunks_mut(px)) {
            out.copy_from_slice(src);
            for i in 0..cx {
                if i > 0 {
                    out[i] |= src[i - 1];
                }
                if i + 1 < cx {
                    out[i] |= src[i + 1];
                }
            }
        }
        for (src, out) in tmp.chunks(nxy).zip(front.chunks_mut(nxy)) {
            dilate_blocks(src, out, px, cy);
        }
        tmp.copy_from_slice(&front);
        dilate_blocks(&tmp, &mut front, nxy, cz);
        let mut grew = false;
        for (d, &f) in dist.iter_mut().zip(&front) {
            if f != 0 && *d == SKIP_CAP {
                *d = r;
                grew = true;
            }
        }
        if !grew {
            break;
        }
    }
    Some(Skip { dist, columns, bricks })
}

/// Block `b` of `v` (blocks of `len`) OR-ed with block `b + 1`, for `b < n`; block `n` and
/// beyond cleared.
fn or_next(v: &mut [u8], len: usize, n: usize) {
    for b in 0..n {
        let (head, tail) = v.split_at_mut((b + 1) * len);
        for (x, y) in head[b * len..].iter_mut().zip(&tail[..len]) {
            *x |= *y;
        }
    }
    v[n * len..].fill(0);
}

/// One axis of a radius-1 dilation over blocks of `len` (rows or slices): block `b < n` of
/// `out` is block `b` of `src` OR-ed with its neighbours `b ± 1` that are `< n`; blocks from `n`
/// on are copied.
fn dilate_blocks(src: &[u8], out: &mut [u8], len: usize, n: usize) {
    out.copy_from_slice(src);
    for b in 0..n {
        let o = &mut out[b * len..(b + 1) * len];
        if b > 0 {
            for (x, y) in o.iter_mut().zip(&src[(b - 1) * len..b * len]) {
                *x |= *y;
            }
        }
        if b + 1 < n {
            for (x, y) in o.iter_mut().zip(&src[(b + 1) * len..(b + 2) * len]) {
                *x |= *y;
            }
        }
    }
}

/// The values an object is rendered from: a plain [`Volume`]'s or a [`PreparedVolume`]'s.
#[derive(Copy, Clone)]
struct Grid<'a> {
    /// Values, voxel `(i, j, k)` at `k · nxy + j · nx + i`.
    data: &'a [f32],
    /// Row stride.
    nx: usize,
    /// Slice stride.
    nxy: usize,
    /// The layout is a prepared square one (`nxy = nx²`, a power of two, with a padded tail).
    padded: bool,
    /// Skipping data, for sparse prepared volumes.
    skip: Option<&'a Skip>,
}

/// One object of a DRR: a volume in its own frame `S` (the CT for anatomy, the device model
/// for the injector) placed in the view by `carm_from_volume`. The frames are checked when the
/// object is made; afterwards only the composed `carm_from_voxel` is kept, so objects of
/// different frames can share one list.
#[derive(Copy, Clone)]
pub struct DrrObject<'a> {
    /// The values.
    grid: Grid<'a>,
    /// Grid size.
    dims: [usize; 3],
    /// Voxel spacing (mm).
    spacing: [f64; 3],
    /// The (spacing-scaled) index frame in the view.
    carm_from_voxel: Pose<Carm, Voxel>,
}

impl fmt::Debug for DrrObject<'_> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("DrrObject")
            .field("dims", &self.dims)
            .field("spacing", &self.spacing)
            .field("carm_from_voxel", &self.carm_from_voxel)
            .field("prepared", &self.grid.padded)
            .field("skipping", &self.grid.skip.is_some())
            .finish_non_exhaustive()
    }
}

impl<'a> DrrObject<'a> {
    /// `volume` (in its frame `S`) seen from the view with `carm_from_volume`. This renders
    /// from the volume as it is (no preparation, no empty-space skipping); for repeated
    /// rendering use [`DrrObject::prepared`], which gives the same bits faster.
    #[must_use]
    pub fn new<S: Frame>(volume: &'a Volume<S>, carm_from_volume: Pose<Carm, S>) -> Self {
        Self {
            grid: Grid {
                data: &volume.data,
                nx: volume.dims[0],
                nxy: volume.dims[0] * volume.dims[1],
                padded: false,
                skip: None,
            },
            dims: volume.dims,
            spacing: volume.spacing,
            carm_from_voxel: carm_from_volume * volume.frame_from_voxel,
        }
    }

    /// A [`PreparedVolume`] (in its frame `S`) seen from the view with `carm_from_volume`.
    #[must_use]
    pub fn prepared<S: Frame>(volume: &'a PreparedVolume<S>, carm_from_volume: Pose<Carm, S>) -> Self {
        Self {
            grid: Grid {
                data: &volume.data,
                nx: volume.nx,
                nxy: volume.nxy,
                padded: volume.square,
                skip: volume.skip.as_ref(),
            },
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
            self.carm_from_voxel
                .transform_point(&foramen_geometry::Point::<Voxel>::new(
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
    let mut images = Vec::new();
    render_batch_into(requests, settings, &mut images);
    images
}

/// [`render_batch`] into `images`, reusing its buffers (for a caller that renders batches of
/// the same sizes repeatedly, such as one registration's generations): on return it holds one
/// image per request, each zeroed and rendered exactly as [`render_batch`] renders it.
///
/// # Panics
/// If `settings.step_mm` is not finite and positive.
pub fn render_batch_into(requests: &[DrrRequest<'_>], settings: &DrrSettings, images: &mut Vec<Image>) {
    let step = settings.step_mm;
    assert!(
        step.is_finite() && step > 0.0,
        "DRR step must be finite and positive, got {step}"
    );

    // Per request: per object set-up (index-space transform and the covered pixel rectangle).
    let setups: Vec<Vec<Object<'_>>> = requests
        .par_iter()
        .map(|r| r.objects.iter().map(|o| Object::new(o, r.geometry)).collect())
        .collect();
    images.truncate(requests.len());
    for (image, r) in images.iter_mut().zip(requests) {
        image.width = r.geometry.width;
        image.height = r.geometry.height;
        image.pixels.clear();
        image.pixels.resize(r.geometry.width * r.geometry.height, 0.0);
    }
    for r in &requests[images.len()..] {
        images.push(Image::zeros(r.geometry.width, r.geometry.height));
    }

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
}

/// One object prepared for one view.
struct Object<'a> {
    /// The volume's values.
    grid: Grid<'a>,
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
    /// For a sparse grid, per row of the rectangle the pixel spans that can see a live brick.
    spans: Option<RowSpans>,
    /// `(u0, u1)`.
    whole: (usize, usize),
}

/// Per pixel row `v0 + r`, the spans `spans[starts[r]..starts[r + 1]]` (inclusive columns).
struct RowSpans {
    v0: usize,
    starts: Vec<usize>,
    spans: Vec<(usize, usize)>,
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
        let spans = match volume.grid.skip {
            Some(skip) if !poisoned && rect.0 <= rect.1 => row_spans(volume, &skip.bricks, g, rect),
            _ => None,
        };
        Self {
            grid: volume.grid,
            dims,
            a,
            m,
            u0: rect.0,
            u1: rect.1,
            v0: rect.2,
            v1: rect.3,
            poisoned,
            spans,
            whole: (rect.0, rect.1),
        }
    }

    /// The pixel spans of row `v` to trace (inclusive columns), for a row it covers.
    fn spans(&self, v: usize) -> &[(usize, usize)] {
        match &self.spans {
            Some(s) => &s.spans[s.starts[v - s.v0]..s.starts[v - s.v0 + 1]],
            None => core::slice::from_ref(&self.whole),
        }
    }

    /// Whether pixel row `v` has pixels that can see the box.
    fn covers_row(&self, v: usize) -> bool {
        self.u0 <= self.u1 && (self.v0..=self.v1).contains(&v)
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

/// Per row of `rect`, the pixel spans whose rays can meet a live brick of `volume`: the
/// union of the bounding boxes of the live bricks' projected corners, each widened by one
/// pixel (as [`pixel_rect`]). `None` (trace the whole rectangle) when some brick corner is not
/// in front of the source.
fn row_spans(
    volume: &DrrObject<'_>,
    bricks: &Bricks,
    g: &CarmGeometry,
    rect: (usize, usize, usize, usize),
) -> Option<RowSpans> {
    let (u0, u1, v0, v1) = rect;
    let (w, h) = (u1 - u0 + 1, v1 - v0 + 1);
    let cells: [usize; 3] = core::array::from_fn(|a| volume.dims[a] - 1);
    let nl: [usize; 3] = core::array::from_fn(|a| bricks.n[a] + 1);
    // The projected brick lattice (corner `(i, j, k)` at cell `min(i · size, cells)`).
    let mut lattice = Vec::with_capacity(nl[0] * nl[1] * nl[2]);
    for k in 0..nl[2] {
        for j in 0..nl[1] {
            for i in 0..nl[0] {
                let c = [i, j, k];
                let mm: [f64; 3] =
                    core::array::from_fn(|a| (c[a] * bricks.size[a]).min(cells[a]) as f64 * volume.spacing[a]);
                let p = volume
                    .carm_from_voxel
                    .transform_point(&foramen_geometry::Point::<Voxel>::new(mm[0], mm[1], mm[2]));
                let [u, v] = g.project(&p)?;
                if !(u.is_finite() && v.is_finite()) {
                    return None;
                }
                lattice.push([u, v]);
            }
        }
    }
    // Coverage counts per row as differences along the row.
    let mut diff = vec![0i32; (w + 1) * h];
    let [nx, ny, nz] = bricks.n;
    for bk in 0..nz {
        for bj in 0..ny {
            for bi in 0..nx {
                if !bricks.live[(bk * ny + bj) * nx + bi] {
                    continue;
                }
                let (mut umin, mut umax, mut vmin, mut vmax) =
                    (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
                for c in 0..8 {
                    let (i, j, k) = (bi + (c & 1), bj + ((c >> 1) & 1), bk + (c >> 2));
                    let [u, v] = lattice[(k * nl[1] + j) * nl[0] + i];
                    umin = umin.min(u);
                    umax = umax.max(u);
                    vmin = vmin.min(v);
                    vmax = vmax.max(v);
                }
                // Widened by a pixel and clipped to the rectangle (in its own coordinates).
                let lo = |x: f64, o: usize| (x.floor() - 1.0 - o as f64).max(0.0);
                let hi = |x: f64, o: usize, n: usize| (x.ceil() + 1.0 - o as f64).min(n as f64 - 1.0);
                let (a0, a1) = (lo(umin, u0), hi(umax, u0, w));
                let (b0, b1) = (lo(vmin, v0), hi(vmax, v0, h));
                if a0 > a1 || b0 > b1 {
                    continue;
                }
                let (a0, a1) = (a0 as usize, a1 as usize);
                for r in b0 as usize..=b1 as usize {
                    diff[r * (w + 1) + a0] += 1;
                    diff[r * (w + 1) + a1 + 1] -= 1;
                }
            }
        }
    }
    let mut starts = Vec::with_capacity(h + 1);
    let mut spans = Vec::new();
    for r in 0..h {
        starts.push(spans.len());
        let mut count = 0;
        let mut open = None;
        for (c, d) in diff[r * (w + 1)..(r + 1) * (w + 1)].iter().enumerate() {
            let was = count > 0;
            count += d;
            match (was, count > 0) {
                (false, true) => open = Some(c),
                (true, false) => {
                    if let Some(o) = open.take() {
                        spans.push((u0 + o, u0 + c - 1));
                    }
                }
                _ => {}
            }
        }
    }
    starts.push(spans.len());
    Some(RowSpans { v0, starts, spans })
}

/// A pixel's ray: unit direction in `Carm` and the distance to the detector (mm).
#[derive(Copy, Clone)]
struct PixelRay {
    d: Vector3<f64>,
    t_det: f64,
}

/// Fills one image row: per object (in list order) the line integrals of the pixels that can
/// see it are added to the row.
fn render_row(g: &CarmGeometry, objects: &[Object<'_>], v: usize, row: &mut [f32], step: f64) {
    if objects.iter().any(|o| o.poisoned) {
        row.fill(f32::NAN);
        return;
    }
    for o in objects.iter().filter(|o| o.covers_row(v)) {
        for &(u0, u1) in o.spans(v) {
            march_object_row(g, o, v, u0, &mut row[u0..=u1], step);
        }
    }
}

/// The ray of pixel `(u, v)`; `None` when it has none.
#[inline(always)]
fn pixel_ray(g: &CarmGeometry, u: usize, v: usize) -> Option<PixelRay> {
    let p = g.detector_point(u as f64, v as f64).coords.coords;
    let t_det = p.norm();
    (t_det > 0.0 && t_det.is_finite()).then(|| PixelRay { d: p / t_det, t_det })
}

/// [`march_row`] with the row layout of the object's grid: one fixed-size window for a
/// prepared square grid (its side, a power of two up to [`MAX_SIDE`], as a constant), else the
/// plain layout.
fn march_object_row(geometry: &CarmGeometry, o: &Object<'_>, v: usize, u0: usize, out: &mut [f32], step: f64) {
    let g = &o.grid;
    let rays = |u: usize| pixel_ray(geometry, u0 + u, v);
    macro_rules! square {
        ($($s:literal),*) => {
            match (g.padded, g.nx) {
                $( (true, $s) => march_row(Square::<$s, { $s * $s + $s + 2 }>, o, rays, out, step), )*
                _ => march_row(Plain { nx: g.nx, nxy: g.nxy }, o, rays, out, step),
            }
        };
    }
    square!(1, 2, 4, 8, 16, 32, 64, 128, 256, 512, 1024, 2048, 4096)
}

/// How the eight voxels of a cell are read.
trait Rows: Copy {
    /// Row stride.
    fn nx(self) -> usize;
    /// Slice stride.
    fn nxy(self) -> usize;
    /// The x-pairs `(v[i], v[i+1])` of rows `(j, k)`, `(j+1, k)`, `(j, k+1)`, `(j+1, k+1)` of
    /// the cell whose voxel `(i, j, k)` is at `base`.
    fn pairs(self, data: &[f32], base: usize) -> [[f32; 2]; 4];
}

/// A plain volume's layout: four two-element slices.
#[derive(Copy, Clone)]
struct Plain {
    nx: usize,
    nxy: usize,
}

impl Rows for Plain {
    #[inline(always)]
    fn nx(self) -> usize {
        self.nx
    }
    #[inline(always)]
    fn nxy(self) -> usize {
        self.nxy
    }
    #[inline(always)]
    fn pairs(self, data: &[f32], base: usize) -> [[f32; 2]; 4] {
        let (nx, nxy) = (self.nx, self.nxy);
        let p = |at: usize| {
            let s = &data[at..at + 2];
            [s[0], s[1]]
        };
        [p(base), p(base + nx), p(base + nxy), p(base + nxy + nx)]
    }
}

/// A prepared square layout of side `S` (row stride `S`, slice stride `S²`, constants): one
/// window of `W = S² + S + 2` values, read at constant offsets.
#[derive(Copy, Clone)]
struct Square<const S: usize, const W: usize>;

impl<const S: usize, const W: usize> Rows for Square<S, W> {
    #[inline(always)]
    fn nx(self) -> usize {
        S
    }
    #[inline(always)]
    fn nxy(self) -> usize {
        S * S
    }
    #[inline(always)]
    fn pairs(self, data: &[f32], base: usize) -> [[f32; 2]; 4] {
        let w: &[f32; W] = data[base..base + W]
            .try_into()
            .unwrap_or_else(|_| unreachable!("a window has W values"));
        let (r, s) = (S, S * S);
        [
            [w[0], w[1]],
            [w[r], w[r + 1]],
            [w[s], w[s + 1]],
            [w[s + r], w[s + r + 1]],
        ]
    }
}

/// One ray through one object: the first sample and the increment in 32.32 fixed point
/// (index units), and the number of samples.
#[derive(Copy, Clone)]
struct Ray {
    pos: [i64; 3],
    delta: [i64; 3],
    n: usize,
}

impl Ray {
    /// A ray of no samples (a placeholder).
    const EMPTY: Self = Self {
        pos: [0; 3],
        delta: [0; 3],
        n: 0,
    };
}

/// Adds the object's line integrals (`step ·` the march) to `out` (pixels whose rays are
/// `rays(0..out.len())`): in pairs of rays for dense grids, one ray at a time with empty-space
/// skipping for sparse ones.
#[inline(always)]
fn march_row<R: Rows>(rows: R, o: &Object<'_>, rays: impl Fn(usize) -> Option<PixelRay>, out: &mut [f32], step: f64) {
    /// Pixels set up together: their set-ups are independent dependency chains (square
    /// root, divisions), which the processor overlaps when they are not interleaved with
    /// marches.
    const CHUNK: usize = 16;
    let data = o.grid.data;
    let add = |px: &mut f32, sum: f64| *px += (step * sum) as f32;
    // A power of two in the normal range (its reciprocal is exact).
    let step_pow2 = step.is_normal() && (1.0 / step).is_normal() && step.to_bits() & ((1 << 52) - 1) == 0;
    let mut setups = [None; CHUNK];
    // Dense grids: rays waiting to be marched four at a time (their pixels and rays).
    let mut pending: [(usize, Ray); TILE] = [(0, Ray::EMPTY); TILE];
    let mut waiting = 0;
    let mut c0 = 0;
    while c0 < out.len() {
        let len = CHUNK.min(out.len() - c0);
        for (k, pair) in setups[..len].chunks_mut(2).enumerate() {
            // Two at a time: the two chains are independent.
            let u = c0 + 2 * k;
            let (ra, rb) = (rays(u), if pair.len() > 1 { rays(u + 1) } else { None });
            let (sa, sb) = (
                ra.and_then(|r| clip(o, &r, step, step_pow2)),
                rb.and_then(|r| clip(o, &r, step, step_pow2)),
            );
            pair[0] = sa;
            if let Some(p) = pair.get_mut(1) {
                *p = sb;
            }
        }
        for (k, setup) in setups.iter().enumerate().take(len) {
            let (u, Some(ray)) = (c0 + k, *setup) else {
                continue;
            };
            if let Some(skip) = o.grid.skip {
                if let Some(span) = live_span(&skip.columns, &ray) {
                    add(&mut out[u], march_sparse(rows, data, &skip.dist, &ray, span));
                }
                continue;
            }
            pending[waiting] = (u, ray);
            waiting += 1;
            if waiting == TILE {
                waiting = 0;
                march_tile(rows, data, &pending, |u, s| add(&mut out[u], s));
            }
        }
        c0 += len;
    }
    // The last rays of the row: groups of four, then one to three.
    let full = waiting / 4 * 4;
    march_tile(rows, data, &pending[..full], |u, s| add(&mut out[u], s));
    let rest = &pending[full..waiting];
    if let [(ua, a), (ub, b), ..] = rest {
        let (sa, sb) = march_pair(rows, data, a, b);
        add(&mut out[*ua], sa);
        add(&mut out[*ub], sb);
    }
    if rest.len() % 2 == 1 {
        let (u, ray) = rest[rest.len() - 1];
        add(&mut out[u], march_one(rows, data, ray.pos, ray.delta, ray.n, 0.0));
    }
}

/// The ray `t ↦ t·d` (`0 ≤ t ≤ t_det`) clipped to the object's box and set up for the march;
/// `None` when it misses (its integral is 0).
#[inline(always)]
fn clip(o: &Object<'_>, r: &PixelRay, step: f64, step_pow2: bool) -> Option<Ray> {
    let b = o.m * r.d;
    let a = o.a;
    let mut t0 = 0.0f64;
    let mut t1 = r.t_det;
    for ax in 0..3 {
        let hi = (o.dims[ax] - 1) as f64;
        if b[ax] == 0.0 {
            if !(a[ax] >= 0.0 && a[ax] <= hi) {
                return None;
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
        return None;
    }
    // `⌊(t1 − t0) / step⌋ + 1`: the quotient is not negative, so the (saturating) conversion
    // truncates exactly as `floor` would. For a power-of-two step (the default 1 mm) the
    // division is a multiplication by the exact reciprocal (the same correctly rounded value).
    let len = t1 - t0;
    let q = if step_pow2 { len * (1.0 / step) } else { len / step };
    let n = q as usize + 1;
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
    Some(Ray { pos, delta, n })
}

/// `x` in 32.32 fixed point (saturating; the callers clamp): `x · 2³²` rounded to the nearest
/// integer, ties to even.
#[inline(always)]
fn fixed(x: f64) -> i64 {
    /// `1.5 · 2⁵²`: adding and subtracting it rounds any `|y| < 2⁵¹` to an integer, ties to
    /// even, exactly as `round_ties_even` (which is a library call without SSE4.1).
    const ROUND: f64 = 6_755_399_441_055_744.0;
    let y = x * 4_294_967_296.0;
    if y.abs() < 2_251_799_813_685_248.0 {
        ((y + ROUND) - ROUND) as i64
    } else {
        y.round_ties_even() as i64
    }
}

/// `2⁻³²`, a fixed-point fraction's weight.
const FRAC: f32 = 1.0 / 4_294_967_296.0;

/// The trilinear sample at fixed-point position `p` (inside the grid).
#[inline(always)]
fn sample<R: Rows>(rows: R, data: &[f32], p: [i64; 3]) -> f32 {
    let base = cell(rows, p);
    let fx = (p[0] as u32) as f32 * FRAC;
    let fy = (p[1] as u32) as f32 * FRAC;
    let fz = (p[2] as u32) as f32 * FRAC;
    let [p00, p10, p01, p11] = rows.pairs(data, base);
    let c00 = p00[0] + fx * (p00[1] - p00[0]);
    let c10 = p10[0] + fx * (p10[1] - p10[0]);
    let c01 = p01[0] + fx * (p01[1] - p01[0]);
    let c11 = p11[0] + fx * (p11[1] - p11[0]);
    let c0 = c00 + fy * (c10 - c00);
    let c1 = c01 + fy * (c11 - c01);
    c0 + fz * (c1 - c0)
}

/// The index of the cell (its voxel `(i, j, k)`) holding fixed-point position `p`.
#[inline(always)]
fn cell<R: Rows>(rows: R, p: [i64; 3]) -> usize {
    let i = (p[0] >> 32) as u32 as usize;
    let j = (p[1] >> 32) as u32 as usize;
    let k = (p[2] >> 32) as u32 as usize;
    k * rows.nxy() + j * rows.nx() + i
}

/// `sum + Σ_{i < n} trilinear(pos + i·delta)`, positions in 32.32 fixed point, all of them
/// inside `[0, n_axis − 1)` on every axis (so the cell and its far neighbours are in the grid).
#[inline(always)]
fn march_one<R: Rows>(rows: R, data: &[f32], pos: [i64; 3], delta: [i64; 3], n: usize, sum: f64) -> f64 {
    let mut p = pos;
    let mut sum = sum;
    for _ in 0..n {
        sum += f64::from(sample(rows, data, p));
        p = [p[0] + delta[0], p[1] + delta[1], p[2] + delta[2]];
    }
    sum
}

/// The marches of two rays, in lockstep over their common length (two independent sums),
/// then each on its own: exactly `(march_one(a), march_one(b))`.
#[inline(always)]
fn march_pair<R: Rows>(rows: R, data: &[f32], a: &Ray, b: &Ray) -> (f64, f64) {
    let m = a.n.min(b.n);
    let (mut pa, mut pb) = (a.pos, b.pos);
    let (da, db) = (a.delta, b.delta);
    let (mut sa, mut sb) = (0.0f64, 0.0f64);
    for _ in 0..m {
        sa += f64::from(sample(rows, data, pa));
        sb += f64::from(sample(rows, data, pb));
        pa = [pa[0] + da[0], pa[1] + da[1], pa[2] + da[2]];
        pb = [pb[0] + db[0], pb[1] + db[1], pb[2] + db[2]];
    }
    (
        march_one(rows, data, pa, da, a.n - m, sa),
        march_one(rows, data, pb, db, b.n - m, sb),
    )
}

/// Rays marched together in a tile (sixteen groups of four), in chunks of
/// [`TILE_SAMPLES`] samples: each group's chunk reads few enough cache lines that the next
/// group, whose rays are the neighbours of its own, finds them in L1.
const TILE: usize = 64;

/// Samples per group and chunk of a tile.
const TILE_SAMPLES: usize = 32;

/// Four rays in lockstep: positions, increments and sums lane by lane (struct of arrays, so
/// that the compiler can do the arithmetic in vector registers: the same operations on every
/// lane, so the same bits).
#[derive(Copy, Clone)]
struct Quad {
    /// `p[axis][lane]`, 32.32 fixed point.
    p: [[i64; 4]; 3],
    /// `d[axis][lane]`.
    d: [[i64; 4]; 3],
    /// The lanes' sums.
    sum: [f64; 4],
}

impl Quad {
    fn new(rays: [&Ray; 4]) -> Self {
        Self {
            p: core::array::from_fn(|ax| core::array::from_fn(|l| rays[l].pos[ax])),
            d: core::array::from_fn(|ax| core::array::from_fn(|l| rays[l].delta[ax])),
            sum: [0.0; 4],
        }
    }

    /// The next `k` samples of every lane (each lane's `march_one` of them).
    #[inline(always)]
    fn run<R: Rows>(&mut self, rows: R, data: &[f32], k: usize) {
        let (mut p, d, mut sum) = (self.p, self.d, self.sum);
        for _ in 0..k {
            let base: [usize; 4] = core::array::from_fn(|l| cell(rows, [p[0][l], p[1][l], p[2][l]]));
            let f: [[f32; 4]; 3] = core::array::from_fn(|ax| core::array::from_fn(|l| (p[ax][l] as u32) as f32 * FRAC));
            // `w[l][r]`: lane `l`'s x-pair of row `r` (00, 10, 01, 11).
            let w: [[[f32; 2]; 4]; 4] = core::array::from_fn(|l| rows.pairs(data, base[l]));
            let c: [[f32; 4]; 4] =
                core::array::from_fn(|r| core::array::from_fn(|l| w[l][r][0] + f[0][l] * (w[l][r][1] - w[l][r][0])));
            let c0: [f32; 4] = core::array::from_fn(|l| c[0][l] + f[1][l] * (c[1][l] - c[0][l]));
            let c1: [f32; 4] = core::array::from_fn(|l| c[2][l] + f[1][l] * (c[3][l] - c[2][l]));
            for l in 0..4 {
                sum[l] += f64::from(c0[l] + f[2][l] * (c1[l] - c0[l]));
            }
            for ax in 0..3 {
                for l in 0..4 {
                    p[ax][l] += d[ax][l];
                }
            }
        }
        (self.p, self.sum) = (p, sum);
    }
}

/// The marches of `rays` (a multiple of four, at most [`TILE`]): in groups of four
/// neighbours, each group in lockstep over its rays' common length, the groups taken in turn
/// chunk by chunk ([`TILE_SAMPLES`] samples), then each ray's remaining samples on its own.
/// Every ray's samples are summed in its own order, so `done(i, sum)` receives exactly
/// `march_one` of ray `i`.
#[inline(always)]
fn march_tile<R: Rows>(rows: R, data: &[f32], rays: &[(usize, Ray)], mut done: impl FnMut(usize, f64)) {
    let mut quads = [Quad {
        p: [[0; 4]; 3],
        d: [[0; 4]; 3],
        sum: [0.0; 4],
    }; TILE / 4];
    let mut common = [0usize; TILE / 4];
    let groups = rays.len() / 4;
    for (g, group) in rays.chunks_exact(4).enumerate() {
        quads[g] = Quad::new(core::array::from_fn(|l| &group[l].1));
        common[g] = group.iter().map(|(_, r)| r.n).min().unwrap_or(0);
    }
    let longest = common[..groups].iter().copied().max().unwrap_or(0);
    let mut s = 0;
    while s < longest {
        for (q, &m) in quads[..groups].iter_mut().zip(&common) {
            if m > s {
                q.run(rows, data, TILE_SAMPLES.min(m - s));
            }
        }
        s += TILE_SAMPLES;
    }
    for (g, group) in rays.chunks_exact(4).enumerate() {
        let q = &quads[g];
        for (l, (i, r)) in group.iter().enumerate() {
            let p = [q.p[0][l], q.p[1][l], q.p[2][l]];
            done(*i, march_one(rows, data, p, r.delta, r.n - common[g], q.sum[l]));
        }
    }
}

/// The samples `s0..=s1` of `ray` outside which no sample is in a live cell (`None`: no
/// sample is): along the axis the ray moves fastest on, the extent of the live cells in the
/// columns that the ray crosses, turned into sample indices (widened by one sample for the
/// rounding of that conversion).
fn live_span(columns: &[Columns; 3], ray: &Ray) -> Option<(usize, usize)> {
    let last = ray.n - 1;
    let (p0, d) = (ray.pos, ray.delta);
    let a = (0..3).max_by_key(|&ax| d[ax].unsigned_abs()).unwrap_or(0);
    if d[a] == 0 {
        // The ray does not move: one cell.
        return Some((0, last));
    }
    let p1: [i64; 3] = core::array::from_fn(|ax| p0[ax] + last as i64 * d[ax]);
    let cells = |ax: usize| {
        let (x, y) = ((p0[ax] >> 32) as usize, (p1[ax] >> 32) as usize);
        (x.min(y), x.max(y))
    };
    let (b, c) = match a {
        0 => (1, 2),
        1 => (0, 2),
        _ => (0, 1),
    };
    let (cb, cc) = (cells(b), cells(c));
    // Looking up many columns can cost more than marching the dead cells with the distance
    // skips: then the whole ray is the span (wider is always exact, its extra samples are
    // dead or skipped).
    let lookups = (cc.1 - cc.0 + 1) * (cb.1 / COLUMN_BLOCK - cb.0 / COLUMN_BLOCK + 1);
    if lookups > ray.n / LIVE_SPAN_SAMPLES_PER_LOOKUP + 8 {
        return Some((0, last));
    }
    let (lo, hi) = columns[a].extent(cb, cc)?;
    // Samples with cell `a` in `lo..=hi`: positions in `[lo · 2³², (hi + 1) · 2³²)`.
    // Exact integers in f64 (cells < 2²⁰, see `skip_data`); the quotients are within a hair
    // of the exact ones, and the conversions below truncate after widening by one sample.
    let (from, to) = ((i64::from(lo) << 32) as f64, (i64::from(hi + 1) << 32) as f64);
    let (start, inv) = (p0[a] as f64, 1.0 / d[a] as f64);
    let (s_from, s_to) = ((from - start) * inv, (to - start) * inv);
    let (s_min, s_max) = (s_from.min(s_to), s_from.max(s_to));
    if s_max < -1.0 || s_min > last as f64 + 1.0 {
        return None;
    }
    let first = (s_min - 1.0) as usize;
    let end = ((s_max + 1.0) as usize).min(last);
    (first <= end).then_some((first, end))
}

/// The samples `span` of [`march_one`] from zero, leaving out those whose cells are provably
/// dead (each of them would add exactly `+0.0`; see the module documentation).
#[inline(always)]
fn march_sparse<R: Rows>(rows: R, data: &[f32], skip: &[u8], ray: &Ray, span: (usize, usize)) -> f64 {
    let delta = ray.delta;
    // ⌊2⁶⁴ / max|Δ|⌋ (at most the exact value): `(D − 1) · per >> 32` is then at most
    // ⌊(D − 1) · 2³² / max|Δ|⌋, the number of further samples that stay within D − 1 cells.
    // Computed at the first jump (a division), 0 until then.
    let mut per = 0u64;
    let n = span.1 + 1;
    let mut i = span.0;
    let s = i as i64;
    let mut p = [
        ray.pos[0] + s * delta[0],
        ray.pos[1] + s * delta[1],
        ray.pos[2] + s * delta[2],
    ];
    let mut sum = 0.0f64;
    while i < n {
        let dist = skip[cell(rows, p)];
        if dist == 0 {
            sum += f64::from(sample(rows, data, p));
        } else if dist > 2 {
            // This sample and the next ⌊(D − 1) · 2³² / max|Δ|⌋ are in dead cells.
            if per == 0 {
                let dmax = delta.iter().map(|d| d.unsigned_abs()).max().unwrap_or(0);
                per = u64::MAX.checked_div(dmax).unwrap_or(u64::MAX).max(1);
            }
            let more = ((u128::from(dist - 1) * u128::from(per)) >> 32) as u64;
            let jump = usize::try_from(more).unwrap_or(usize::MAX).min(n - i - 1);
            let j = jump as i64;
            p = [p[0] + j * delta[0], p[1] + j * delta[1], p[2] + j * delta[2]];
            i += jump;
        }
        // A dead sample close to live cells: the next one (no multiplication on the
        // dependency chain).
        p = [p[0] + delta[0], p[1] + delta[1], p[2] + delta[2]];
        i += 1;
    }
    sum
}
