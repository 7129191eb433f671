//! `foramen plan render`: review pictures of a plan, reformatted CT slices along and across each
//! trajectory with the needle, target, entry and zone drawn.
//!
//! Per target, four views (CT trilinear, window −250..750 HU; vertebra-label outlines in
//! blue; the needle entry→target in green, the target as a red cross, the entry as a green
//! square, the zone's cross-section with the slice plane outlined in yellow, the approximated
//! nerve of a proposal not drawn):
//! * `axial-oblique`: the plane through the needle that contains the needle direction `d` and the
//!   axial in-plane perpendicular `e = ẑ × d` (image right ≈ patient left, down ≈ posterior);
//!   the needle's angle from the sagittal plane shows here;
//! * `sagittal-oblique`: the plane through the needle spanned by `d` and `d × e` (image right ≈
//!   posterior, up ≈ superior), zoomed on the target: the pedicle should be above the target and
//!   the disc anterior-inferior of it;
//! * `down-trajectory`: the plane through the target perpendicular to `d` (the planner's view
//!   down the needle; image right ≈ patient left, up ≈ superior);
//! * `axial`: the CT's axial plane through the target (image right = patient left, down =
//!   posterior), the needle projected onto it;
//! * `sagittal`: the parasagittal plane through the target (image right = posterior, up =
//!   superior), the needle projected onto it: the foramen's outline, pedicles above and below.
//!
//! Every slice is a pixel grid in its plane, centred as listed in [`ViewKind`]; pixel `(c, r)`
//! samples `centre + (c − (w−1)/2)·px·û + (r − (h−1)/2)·px·v̂`.

use std::path::Path;

use foramen_geometry::nalgebra::Vector3;
use foramen_geometry::{Ct, Point, Voxel};
use foramen_imaging::labels::LabelVolume;
use foramen_imaging::volume::Volume;

use crate::plan::Target;

/// An RGB image, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb {
    /// Width (px).
    pub width: usize,
    /// Height (px).
    pub height: usize,
    /// `width × height × 3` bytes.
    pub data: Vec<u8>,
}

impl Rgb {
    fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            data: vec![0; width * height * 3],
        }
    }

    /// The pixel at column `c`, row `r`.
    #[must_use]
    pub fn get(&self, c: usize, r: usize) -> [u8; 3] {
        let i = (r * self.width + c) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    fn put(&mut self, c: i64, r: i64, col: [u8; 3]) {
        if c >= 0 && r >= 0 && (c as usize) < self.width && (r as usize) < self.height {
            let i = (r as usize * self.width + c as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&col);
        }
    }

    /// Writes the image as an 8-bit RGB PNG.
    ///
    /// # Errors
    /// A message naming the file.
    pub fn write_png(&self, path: &Path) -> Result<(), String> {
        let file = std::fs::File::create(path).map_err(|e| format!("{}: {e}", path.display()))?;
        let mut enc = png::Encoder::new(std::io::BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(|e| format!("{}: {e}", path.display()))?;
        w.write_image_data(&self.data)
            .map_err(|e| format!("{}: {e}", path.display()))?;
        w.finish().map_err(|e| format!("{}: {e}", path.display()))
    }
}

/// Colours of the overlay.
pub mod colour {
    /// The needle and the entry.
    pub const NEEDLE: [u8; 3] = [40, 230, 40];
    /// The target.
    pub const TARGET: [u8; 3] = [255, 30, 30];
    /// The zone outline.
    pub const ZONE: [u8; 3] = [255, 230, 0];
    /// Vertebra-label outlines.
    pub const LABEL: [u8; 3] = [60, 120, 255];
}

/// A slice plane and its pixel grid.
#[derive(Clone, Debug, PartialEq)]
pub struct Slice {
    /// Centre (LPS mm).
    pub centre: Vector3<f64>,
    /// Image right (unit).
    pub u: Vector3<f64>,
    /// Image down (unit, ⟂ `u`).
    pub v: Vector3<f64>,
    /// Pixel size (mm).
    pub px_mm: f64,
    /// Width and height (px).
    pub size: [usize; 2],
}

impl Slice {
    /// The CT point of pixel `(c, r)` (fractional allowed).
    #[must_use]
    pub fn point(&self, c: f64, r: f64) -> Vector3<f64> {
        let (w, h) = (self.size[0] as f64, self.size[1] as f64);
        self.centre + self.u * ((c - (w - 1.0) / 2.0) * self.px_mm) + self.v * ((r - (h - 1.0) / 2.0) * self.px_mm)
    }

    /// The pixel of a CT point projected onto the plane, and its distance from the plane (mm).
    #[must_use]
    pub fn pixel(&self, p: &Vector3<f64>) -> ([f64; 2], f64) {
        let d = p - self.centre;
        let (w, h) = (self.size[0] as f64, self.size[1] as f64);
        let n = self.u.cross(&self.v);
        (
            [
                d.dot(&self.u) / self.px_mm + (w - 1.0) / 2.0,
                d.dot(&self.v) / self.px_mm + (h - 1.0) / 2.0,
            ],
            d.dot(&n),
        )
    }
}

/// Which view.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum ViewKind {
    /// Through the needle, containing `d` and `ẑ × d`; centred on the needle's midpoint.
    AxialOblique,
    /// Through the needle, containing `d` and `d × (ẑ × d)`; centred on the target, 50 mm wide.
    SagittalOblique,
    /// Perpendicular to the needle at the target; 50 mm wide.
    DownTrajectory,
    /// The axial plane through the target; 120 mm wide.
    Axial,
    /// The parasagittal plane through the target (the foramen's "keyhole"); 60 mm wide.
    Sagittal,
}

impl ViewKind {
    /// All views, in file order.
    pub const ALL: [ViewKind; 5] = [
        ViewKind::AxialOblique,
        ViewKind::SagittalOblique,
        ViewKind::DownTrajectory,
        ViewKind::Axial,
        ViewKind::Sagittal,
    ];

    /// File-name stem.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            ViewKind::AxialOblique => "axial-oblique",
            ViewKind::SagittalOblique => "sagittal-oblique",
            ViewKind::DownTrajectory => "down-trajectory",
            ViewKind::Axial => "axial",
            ViewKind::Sagittal => "sagittal",
        }
    }
}

/// The in-plane unit vector closest to `pref`, for a plane with unit normal `n`.
fn in_plane(n: &Vector3<f64>, pref: &Vector3<f64>, fallback: &Vector3<f64>) -> Vector3<f64> {
    (pref - n * pref.dot(n))
        .try_normalize(1e-6)
        .or_else(|| (fallback - n * fallback.dot(n)).try_normalize(1e-6))
        .unwrap_or_else(|| n.cross(&Vector3::x()).normalize())
}

/// The slice of `view` for a target (`entry`, `target` LPS mm), `px_mm` per pixel.
#[must_use]
pub fn slice_for(view: ViewKind, entry: [f64; 3], target: [f64; 3], px_mm: f64) -> Slice {
    let (e, t) = (Vector3::from(entry), Vector3::from(target));
    let d = (t - e).try_normalize(1e-9).unwrap_or_else(Vector3::y);
    let z = Vector3::z();
    let perp = z.cross(&d).try_normalize(1e-6).unwrap_or_else(Vector3::x);
    let (normal, right, down, centre, width_mm) = match view {
        ViewKind::AxialOblique => (
            d.cross(&perp).normalize(),
            Vector3::x(),
            Vector3::y(),
            0.5 * (e + t),
            (t - e).norm() + 50.0,
        ),
        ViewKind::SagittalOblique => (perp, Vector3::y(), -z, t, 50.0),
        ViewKind::DownTrajectory => (d, Vector3::x(), -z, t, 50.0),
        ViewKind::Axial => (z, Vector3::x(), Vector3::y(), t, 120.0),
        ViewKind::Sagittal => (Vector3::x(), Vector3::y(), -z, t, 60.0),
    };
    let u = in_plane(&normal, &right, &down);
    let mut v = normal.cross(&u);
    if v.dot(&down) < 0.0 {
        v = -v;
    }
    let n = (width_mm / px_mm).round().max(8.0) as usize;
    Slice {
        centre,
        u,
        v,
        px_mm,
        size: [n, n],
    }
}

/// Trilinear CT value at `p` (HU); outside the scan −1000.
#[must_use]
pub fn sample_ct(ct: &Volume, p: &Vector3<f64>) -> f64 {
    let v = ct.frame_from_voxel.inverse() * Point::<Ct>::new(p.x, p.y, p.z);
    let c = [0, 1, 2].map(|a| v.coords[a] / ct.spacing[a]);
    if (0..3).any(|a| c[a] < 0.0 || c[a] > (ct.dims[a] - 1) as f64) {
        return -1000.0;
    }
    let i0 = [0, 1, 2].map(|a| (c[a].floor() as usize).min(ct.dims[a].saturating_sub(2)));
    let f = [0, 1, 2].map(|a| c[a] - i0[a] as f64);
    let mut acc = 0.0;
    for dz in 0..2 {
        for dy in 0..2 {
            for dx in 0..2 {
                let w = (if dx == 1 { f[0] } else { 1.0 - f[0] })
                    * (if dy == 1 { f[1] } else { 1.0 - f[1] })
                    * (if dz == 1 { f[2] } else { 1.0 - f[2] });
                if w > 0.0 {
                    let idx = [i0[0] + dx, i0[1] + dy, i0[2] + dz];
                    let idx = [0, 1, 2].map(|a| idx[a].min(ct.dims[a] - 1));
                    acc += w * f64::from(ct.get(idx[0], idx[1], idx[2]).unwrap_or(-1000.0));
                }
            }
        }
    }
    acc
}

fn label_at(labels: &LabelVolume, p: &Vector3<f64>) -> u16 {
    let v = labels.ct_from_voxel.inverse() * Point::<Ct>::new(p.x, p.y, p.z);
    let v: Point<Voxel> = v;
    let idx = [0, 1, 2].map(|a| (v.coords[a] / labels.spacing[a]).round());
    if (0..3).any(|a| idx[a] < 0.0 || idx[a] >= labels.dims[a] as f64) {
        return 0;
    }
    labels
        .get(idx[0] as usize, idx[1] as usize, idx[2] as usize)
        .unwrap_or(0)
}

/// Grey value of a HU in the bone window.
fn window(hu: f64) -> u8 {
    (((hu + 250.0) / 1000.0).clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Renders one view of `target`. `vertebra_ids` are the label ids outlined (none without
/// labels).
#[must_use]
pub fn render_view(
    ct: &Volume,
    labels: Option<(&LabelVolume, &[u16])>,
    target: &Target,
    view: ViewKind,
    px_mm: f64,
) -> (Slice, Rgb) {
    let sl = slice_for(view, target.entry, target.target, px_mm);
    let [w, h] = sl.size;
    let mut img = Rgb::new(w, h);
    let mut lab = vec![0u16; w * h];
    let mut inside = vec![false; w * h];
    for r in 0..h {
        for c in 0..w {
            let p = sl.point(c as f64, r as f64);
            let g = window(sample_ct(ct, &p));
            img.put(c as i64, r as i64, [g, g, g]);
            if let Some((l, ids)) = labels {
                let id = label_at(l, &p);
                if ids.contains(&id) {
                    lab[r * w + c] = id;
                }
            }
            inside[r * w + c] = target.zone.signed_depth(&[p.x, p.y, p.z]) <= 0.0;
        }
    }
    // Outlines: a pixel whose 4-neighbour differs.
    let edge = |r: usize, c: usize, f: &dyn Fn(usize) -> bool| {
        let i = r * w + c;
        f(i) && [(0i64, 1i64), (0, -1), (1, 0), (-1, 0)].iter().any(|(dr, dc)| {
            let (rr, cc) = (r as i64 + dr, c as i64 + dc);
            rr < 0 || cc < 0 || rr >= h as i64 || cc >= w as i64 || !f(rr as usize * w + cc as usize)
        })
    };
    for r in 0..h {
        for c in 0..w {
            let i = r * w + c;
            if lab[i] != 0 && edge(r, c, &|j| lab[j] == lab[i]) {
                img.put(c as i64, r as i64, colour::LABEL);
            }
        }
    }
    for r in 0..h {
        for c in 0..w {
            if edge(r, c, &|j| inside[j]) {
                img.put(c as i64, r as i64, colour::ZONE);
            }
        }
    }
    // Needle: the projection of entry→target.
    let (e, t) = (Vector3::from(target.entry), Vector3::from(target.target));
    let (pe, _) = sl.pixel(&e);
    let (pt, _) = sl.pixel(&t);
    let steps = ((pe[0] - pt[0]).abs().max((pe[1] - pt[1]).abs()).ceil() as usize).max(1);
    for k in 0..=steps {
        let a = k as f64 / steps as f64;
        let (x, y) = (pe[0] + (pt[0] - pe[0]) * a, pe[1] + (pt[1] - pe[1]) * a);
        img.put(x.round() as i64, y.round() as i64, colour::NEEDLE);
    }
    let (ex, ey) = (pe[0].round() as i64, pe[1].round() as i64);
    for dy in -3..=3 {
        for dx in -3..=3 {
            if dx == -3 || dx == 3 || dy == -3 || dy == 3 {
                img.put(ex + dx, ey + dy, colour::NEEDLE);
            }
        }
    }
    let (tx, ty) = (pt[0].round() as i64, pt[1].round() as i64);
    for k in -5..=5 {
        img.put(tx + k, ty, colour::TARGET);
        img.put(tx, ty + k, colour::TARGET);
    }
    (sl, img)
}

/// Renders every view of every target into `dir` (`<nn>-<label>-<view>.png`, label spaces and
/// slashes as `_`) and writes `index.md` listing them; returns the file names.
///
/// # Errors
/// A message naming the file that could not be written.
pub fn render_plan(
    ct: &Volume,
    labels: Option<(&LabelVolume, &[u16])>,
    plan: &crate::PlanFile,
    dir: &Path,
    px_mm: f64,
) -> Result<Vec<String>, String> {
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let mut names = Vec::new();
    let mut index = String::from(
        "# Plan review pictures\n\nColours: needle and entry green, target red cross, zone cross-section yellow, \
         vertebra labels blue. Views: see `foramen_planning::render`.\n\n| target | view | file | px (mm) |\n|---|---|---|---|\n",
    );
    for (i, t) in plan.targets.iter().enumerate() {
        let stem: String = t
            .label
            .chars()
            .map(|c| if c.is_ascii_alphanumeric() { c } else { '_' })
            .collect();
        for view in ViewKind::ALL {
            let px = if matches!(
                view,
                ViewKind::SagittalOblique | ViewKind::DownTrajectory | ViewKind::Sagittal
            ) {
                px_mm * 0.5
            } else {
                px_mm
            };
            let (_, img) = render_view(ct, labels, t, view, px);
            let name = format!("{i:02}-{stem}-{}.png", view.name());
            img.write_png(&dir.join(&name))?;
            index.push_str(&format!("| {} | {} | {name} | {px} |\n", t.label, view.name()));
            names.push(name);
        }
    }
    let idx = dir.join("index.md");
    std::fs::write(&idx, index).map_err(|e| format!("{}: {e}", idx.display()))?;
    Ok(names)
}
