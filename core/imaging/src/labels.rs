//! Labelmaps (TotalSegmentator convention), HU → attenuation, and per-vertebra objects.
//!
//! * [`LabelVolume`]: `u16` labels on the same grid as a CT (read from NIfTI like the CT, so
//!   the same axis reversal applies, see [`crate::nifti`]), with its [`LabelTable`] of names.
//! * [`LabelTable`]: name ↔ id, parsed from a `structures.csv` as DiffDRR ships it for
//!   TotalSegmentator (`group,original_idx,structure,id`; e.g. `vertebrae,5,vertebrae_L3,29`).
//!   Label 0 is background.
//! * [`HuToMu`]: Hounsfield units to linear attenuation (mm⁻¹) exactly as xreg's
//!   `HUToLinAtt`: `μ = max(0, (HU − hu_lower) · (μ_water − μ_air) / 1000)`.
//! * [`extract_objects`]: one [`ObjectVolume`] per named structure: the attenuation volume
//!   cropped to the label's bounding box plus a margin, masked, with a reference frame at the
//!   label's centroid.
//!
//! # The object (vertebra) frame
//!
//! [`ObjectVolume::centroid_frame`] is `T^CT_V`: it maps coordinates in the object frame `V`
//! into the CT (LPS, mm). Its origin is the centroid of the label: the mean LPS position of
//! the centres of all voxels that carry the label. Its axes are the principal components of
//! those positions (eigenvectors of their covariance):
//!
//! * `x`: the axis of largest variance, `y`: the second, `z = x × y` (so the frame is
//!   right-handed; `z` is the axis of least variance);
//! * `x` and `y` are each signed so that their largest-magnitude LPS component is positive
//!   (on an exact tie, the first of L, P, S); `z`'s sign follows from `x × y`.
//!
//! For a lumbar or lower thoracic vertebra segmented by TotalSegmentator (body, arch and
//! processes) `x` runs antero-posteriorly (body to spinous process), `y` left-right and `z` close
//! to the spine's superior-inferior axis, since a vertebra is longest antero-posteriorly and
//! flattest along the spine. In the DiffDRR example CT (supine) this gives, for T11–L2,
//! `x ≈ +P` (tilted 18–25° towards inferior, following the processes), `y ≈ +L` and
//! `z = x × y ≈ −S` (inferior). The axes come from the shape alone: where two variances are
//! nearly equal the corresponding axes are ill-defined and can swap between similar
//! segmentations (the example's L3, cut by the end of the scan, has `x` and `y` standard
//! deviations within 10% and `x` rotated 27° towards L). [`ObjectVolume::principal_sd_mm`]
//! gives the standard deviations along `x, y, z` to judge that.

use std::collections::BTreeMap;
use std::fs;
use std::path::{Path, PathBuf};

use foramen_geometry::{Ct, Point, Pose, Vertebra, Voxel};
use nalgebra::{Matrix3, Rotation3, SymmetricEigen, UnitQuaternion, Vector3};
use rayon::prelude::{IndexedParallelIterator, IntoParallelRefIterator, ParallelIterator, ParallelSlice};

use crate::nifti::{NiftiError, NiftiInfo, ReadAsError, read_as};
use crate::volume::Volume;

/// The vertebrae labelled in the DiffDRR example CT, superior to inferior
/// (TotalSegmentator names).
pub const EXAMPLE_CT_VERTEBRAE: [&str; 5] = [
    "vertebrae_T11",
    "vertebrae_T12",
    "vertebrae_L1",
    "vertebrae_L2",
    "vertebrae_L3",
];

/// Why a labelmap, a names table or an object extraction failed.
#[derive(Debug, thiserror::Error)]
pub enum LabelError {
    /// The labelmap's NIfTI file could not be read.
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    /// The names table could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// A line of the names table is malformed (missing columns, bad id, duplicate).
    #[error("{origin}:{line}: {reason}")]
    Csv {
        /// The file, or the `origin` given to [`LabelTable::parse_csv`].
        origin: String,
        /// 1-based line number.
        line: usize,
        /// What is wrong.
        reason: String,
    },
    /// A voxel of the labelmap is not an integer in 0..=65535.
    #[error("{path}: voxel {index:?} (as stored) holds {value}, not a label in 0..=65535")]
    NotALabel {
        /// The file.
        path: PathBuf,
        /// Voxel index in the file's storage order.
        index: [usize; 3],
        /// The value found.
        value: f64,
    },
    /// The labelmap and the CT are not on the same grid.
    #[error("labelmap and CT grids differ: {reason}")]
    GridMismatch {
        /// What differs.
        reason: String,
    },
    /// A requested structure is not in the labelmap's names table.
    #[error("structure {name:?} is not in the names table")]
    UnknownName {
        /// The name asked for.
        name: String,
    },
    /// A requested structure has no voxels in the labelmap.
    #[error("structure {name:?} (label {label}) has no voxels")]
    Absent {
        /// The name asked for.
        name: String,
        /// Its label id.
        label: u16,
    },
    /// The crop margin or the dilation radius is negative or not finite.
    #[error("bad margin or radius {0} mm (must be finite and non-negative)")]
    BadMargin(f64),
}

/// One row of a [`LabelTable`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LabelEntry {
    /// Label value in the labelmap.
    pub id: u16,
    /// Structure name (e.g. `vertebrae_L3`).
    pub name: String,
    /// The group column when the table has one (e.g. `vertebrae`).
    pub group: Option<String>,
}

/// Structure names ↔ label ids.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct LabelTable {
    entries: Vec<LabelEntry>,
}

impl LabelTable {
    /// A table from entries; `None` on a duplicate id or name, or id 0 (background).
    #[must_use]
    pub fn from_entries(entries: Vec<LabelEntry>) -> Option<Self> {
        let mut ids = BTreeMap::new();
        let mut names = BTreeMap::new();
        for e in &entries {
            if e.id == 0 || ids.insert(e.id, ()).is_some() || names.insert(e.name.as_str(), ()).is_some() {
                return None;
            }
        }
        Some(Self { entries })
    }

    /// Reads a names table (see [`LabelTable::parse_csv`]).
    ///
    /// # Errors
    /// [`LabelError::Io`] or [`LabelError::Csv`].
    pub fn read_csv(path: impl AsRef<Path>) -> Result<Self, LabelError> {
        let path = path.as_ref();
        let text = fs::read_to_string(path).map_err(|source| LabelError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        Self::parse_csv(&text, &path.display().to_string())
    }

    /// Parses a comma-separated names table with a header row naming the columns: an id
    /// column `id` and a name column `structure` (or `name`) are required, `group` is kept when
    /// present, other columns are ignored. Fields are not quoted; blank lines, a UTF-8 BOM and
    /// CRLF line ends are accepted. `origin` names the source in errors.
    ///
    /// # Errors
    /// [`LabelError::Csv`] on a missing column, a bad or zero id, or a duplicate id or name.
    pub fn parse_csv(text: &str, origin: &str) -> Result<Self, LabelError> {
        let err = |line: usize, reason: String| LabelError::Csv {
            origin: origin.to_owned(),
            line,
            reason,
        };
        let mut lines = text
            .trim_start_matches('\u{feff}')
            .lines()
            .enumerate()
            .map(|(n, l)| (n + 1, l.trim_end_matches('\r')))
            .filter(|(_, l)| !l.trim().is_empty());
        let (hline, header) = lines.next().ok_or_else(|| err(1, "empty table".to_owned()))?;
        let cols: Vec<String> = header.split(',').map(|c| c.trim().to_ascii_lowercase()).collect();
        let find = |names: &[&str]| cols.iter().position(|c| names.contains(&c.as_str()));
        let id_col = find(&["id"]).ok_or_else(|| err(hline, format!("no 'id' column in header {header:?}")))?;
        let name_col = find(&["structure", "name"])
            .ok_or_else(|| err(hline, format!("no 'structure' or 'name' column in header {header:?}")))?;
        let group_col = find(&["group"]);
        let mut entries: Vec<LabelEntry> = Vec::new();
        let mut by_id: BTreeMap<u16, usize> = BTreeMap::new();
        let mut by_name: BTreeMap<String, usize> = BTreeMap::new();
        for (n, line) in lines {
            let fields: Vec<&str> = line.split(',').map(str::trim).collect();
            let field = |c: usize| {
                fields
                    .get(c)
                    .copied()
                    .ok_or_else(|| err(n, format!("{} fields, expected {}", fields.len(), cols.len())))
            };
            let id_text = field(id_col)?;
            let id: u16 = id_text
                .parse()
                .map_err(|_| err(n, format!("id {id_text:?} is not an integer in 1..=65535")))?;
            if id == 0 {
                return Err(err(n, "id 0 is the background".to_owned()));
            }
            let name = field(name_col)?.to_owned();
            if name.is_empty() {
                return Err(err(n, "empty structure name".to_owned()));
            }
            if let Some(first) = by_id.get(&id) {
                return Err(err(n, format!("id {id} already used by {:?}", entries[*first].name)));
            }
            if by_name.contains_key(&name) {
                return Err(err(n, format!("name {name:?} appears twice")));
            }
            let group = group_col.map(field).transpose()?.map(str::to_owned);
            by_id.insert(id, entries.len());
            by_name.insert(name.clone(), entries.len());
            entries.push(LabelEntry { id, name, group });
        }
        Ok(Self { entries })
    }

    /// The id of a structure name.
    #[must_use]
    pub fn id(&self, name: &str) -> Option<u16> {
        self.entries.iter().find(|e| e.name == name).map(|e| e.id)
    }

    /// The name of a label id.
    #[must_use]
    pub fn name(&self, id: u16) -> Option<&str> {
        self.entries.iter().find(|e| e.id == id).map(|e| e.name.as_str())
    }

    /// All rows, in file order.
    #[must_use]
    pub fn entries(&self) -> &[LabelEntry] {
        &self.entries
    }

    /// Number of rows.
    #[must_use]
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// True when the table has no rows.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
}

/// A labelmap: voxel `(i, j, k)` is `data[(k * ny + j) * nx + i]`, geometry as [`Volume`].
#[derive(Clone, Debug, PartialEq)]
pub struct LabelVolume {
    /// Grid size `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k (mm).
    pub spacing: [f64; 3],
    /// Rigid placement of the (spacing-scaled) index frame in the CT frame.
    pub ct_from_voxel: Pose<Ct, Voxel>,
    /// Labels, x fastest; 0 is background.
    pub data: Vec<u16>,
    /// The names of the labels (possibly empty).
    pub table: LabelTable,
}

impl LabelVolume {
    /// A labelmap with an empty names table; `None` if `data` does not hold `nx * ny * nz`
    /// values or a spacing is not positive and finite.
    #[must_use]
    pub fn new(dims: [usize; 3], spacing: [f64; 3], ct_from_voxel: Pose<Ct, Voxel>, data: Vec<u16>) -> Option<Self> {
        let n = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if data.len() != n || !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return None;
        }
        Some(Self {
            dims,
            spacing,
            ct_from_voxel,
            data,
            table: LabelTable::default(),
        })
    }

    /// The same labelmap with a names table.
    #[must_use]
    pub fn with_table(mut self, table: LabelTable) -> Self {
        self.table = table;
        self
    }

    /// Reads a NIfTI labelmap (any integer-valued datatype; values must be integers in
    /// 0..=65535 after scaling). The names table is empty; add one with
    /// [`LabelVolume::with_table`].
    ///
    /// # Errors
    /// [`LabelError::Nifti`] for a file problem, [`LabelError::NotALabel`] for a value that is
    /// not a label.
    pub fn read_nifti(path: impl AsRef<Path>) -> Result<Self, LabelError> {
        Self::read_nifti_with_info(path).map(|(l, _)| l)
    }

    /// Like [`LabelVolume::read_nifti`], also returning what the header said.
    ///
    /// # Errors
    /// As [`LabelVolume::read_nifti`].
    pub fn read_nifti_with_info(path: impl AsRef<Path>) -> Result<(Self, NiftiInfo), LabelError> {
        let path = path.as_ref();
        // `as` saturates (and maps NaN to 0), so the round trip is exact only for labels.
        let to_label = |v: f64| {
            let l = v as u16;
            (f64::from(l) == v).then_some(l)
        };
        let loaded = read_as(path, to_label).map_err(|e| match e {
            ReadAsError::Nifti(e) => LabelError::Nifti(e),
            ReadAsError::Value { index, value } => LabelError::NotALabel {
                path: path.to_path_buf(),
                index,
                value,
            },
        })?;
        let labels = Self {
            dims: loaded.dims,
            spacing: loaded.spacing,
            ct_from_voxel: loaded.ct_from_voxel,
            data: loaded.data,
            table: LabelTable::default(),
        };
        Ok((labels, loaded.info))
    }

    /// Label at integer voxel `(i, j, k)`; `None` outside.
    #[must_use]
    pub fn get(&self, i: usize, j: usize, k: usize) -> Option<u16> {
        let [nx, ny, nz] = self.dims;
        (i < nx && j < ny && k < nz).then(|| self.data[(k * ny + j) * nx + i])
    }

    /// Voxel count of every label present (background 0 included), in id order.
    #[must_use]
    pub fn counts(&self) -> BTreeMap<u16, usize> {
        let mut hist = vec![0usize; usize::from(u16::MAX) + 1];
        for &l in &self.data {
            hist[usize::from(l)] += 1;
        }
        hist.iter()
            .enumerate()
            .filter(|(_, c)| **c > 0)
            .map(|(l, c)| (l as u16, *c))
            .collect()
    }

    /// Checks that `volume` lies on the same grid: equal dims, spacing within 1e-6 mm, pose
    /// within 1e-4 mm and 1e-6 rad.
    ///
    /// # Errors
    /// [`LabelError::GridMismatch`] saying what differs.
    pub fn check_same_grid(&self, volume: &Volume) -> Result<(), LabelError> {
        let mismatch = |reason: String| Err(LabelError::GridMismatch { reason });
        if self.dims != volume.dims {
            return mismatch(format!("dims {:?} vs {:?}", self.dims, volume.dims));
        }
        if (0..3).any(|a| (self.spacing[a] - volume.spacing[a]).abs() > 1e-6) {
            return mismatch(format!("spacing {:?} vs {:?}", self.spacing, volume.spacing));
        }
        let (dt, dr) = self.ct_from_voxel.difference(&volume.frame_from_voxel);
        if dt > 1e-4 || dr > 1e-6 || !dt.is_finite() || !dr.is_finite() {
            return mismatch(format!("placement differs by {dt:.3e} mm / {dr:.3e} rad"));
        }
        Ok(())
    }
}

/// Hounsfield units → linear attenuation (mm⁻¹), as xreg's `HUToLinAtt`:
/// `μ = max(0, (HU − hu_lower) · (μ_water − μ_air) / 1000)`.
///
/// The map is a shift as well as a clip: at `hu_lower` μ is 0, and water (0 HU) gets
/// `(0 − hu_lower)/1000 · (μ_water − μ_air)`, which is `μ_water − μ_air` for the default
/// `hu_lower = −1000`. A NaN input gives 0.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct HuToMu {
    /// Attenuation of water (mm⁻¹); xreg's 0.02683 (NIST μ of water near 40 keV).
    pub mu_water_per_mm: f64,
    /// Attenuation of air (mm⁻¹); xreg's 0.02485e-4.
    pub mu_air_per_mm: f64,
    /// HU at and below which μ is 0; xreg uses −1000 for registration (−130 in its
    /// simulator, which removes soft tissue).
    pub hu_lower: f64,
}

impl Default for HuToMu {
    /// xreg's registration setting: μ_water 0.02683 mm⁻¹, μ_air 0.02485e-4 mm⁻¹, −1000 HU.
    fn default() -> Self {
        Self {
            mu_water_per_mm: 0.02683,
            mu_air_per_mm: 0.02485e-4,
            hu_lower: -1000.0,
        }
    }
}

impl HuToMu {
    /// μ (mm⁻¹) of one HU value.
    #[must_use]
    pub fn mu(&self, hu: f64) -> f64 {
        let v = (hu - self.hu_lower) * (self.mu_water_per_mm - self.mu_air_per_mm) / 1000.0;
        v.max(0.0)
    }

    /// The attenuation volume of a CT in HU (same grid).
    #[must_use]
    pub fn apply(&self, ct_hu: &Volume) -> Volume {
        let data = ct_hu.data.par_iter().map(|&hu| self.mu(f64::from(hu)) as f32).collect();
        Volume {
            dims: ct_hu.dims,
            spacing: ct_hu.spacing,
            frame_from_voxel: ct_hu.frame_from_voxel,
            data,
        }
    }
}

/// Which voxels of an object's crop keep their attenuation (the others are set to 0).
#[derive(Copy, Clone, Debug, PartialEq, Default)]
pub enum ObjectMask {
    /// Only the voxels that carry the label (the default): the object alone, as the
    /// per-vertebra DRRs of multi-object registration need.
    #[default]
    Label,
    /// The voxels within `radius_mm` (Euclidean, using the true spacing) of a label voxel:
    /// the object with a shell of its surroundings. The crop margin bounds the shell.
    Dilated {
        /// Dilation radius (mm).
        radius_mm: f64,
    },
    /// Every voxel of the crop (no masking).
    Box,
}

/// How [`extract_objects_with`] crops and masks.
#[derive(Copy, Clone, Debug, PartialEq, Default)]
pub struct ExtractOptions {
    /// Crop = label bounding box grown by this much on each side (rounded up to whole voxels
    /// per axis, clamped to the grid), mm.
    pub margin_mm: f64,
    /// Masking inside the crop.
    pub mask: ObjectMask,
}

/// One structure (a vertebra) cut out of the CT.
#[derive(Clone, Debug, PartialEq)]
pub struct ObjectVolume {
    /// Structure name (from the names table).
    pub name: String,
    /// Label id.
    pub label: u16,
    /// The attenuation crop, with its own placement in the CT frame; same spacing and
    /// orientation as the source volume.
    pub volume: Volume,
    /// Voxel index in the full grid of the crop's voxel `(0, 0, 0)`.
    pub crop_origin: [usize; 3],
    /// `T^CT_V`: the object frame at the label's centroid with principal axes (module docs).
    pub centroid_frame: Pose<Ct, Vertebra>,
    /// Standard deviation of the label's voxel positions along the frame's x, y, z (mm),
    /// decreasing.
    pub principal_sd_mm: [f64; 3],
    /// Number of voxels that carry the label.
    pub voxel_count: usize,
}

/// Cuts the named structures out of an attenuation volume: crop to the label's bounding box
/// plus `margin_mm`, attenuation kept only on the label's voxels ([`ObjectMask::Label`]), and
/// the centroid frame. Objects come in the order of `names`.
///
/// # Errors
/// [`LabelError::GridMismatch`] when the grids differ, [`LabelError::UnknownName`] for a name
/// not in `labels.table`, [`LabelError::Absent`] for a label with no voxels,
/// [`LabelError::BadMargin`] for a negative margin.
pub fn extract_objects(
    ct_mu: &Volume,
    labels: &LabelVolume,
    names: &[&str],
    margin_mm: f64,
) -> Result<Vec<ObjectVolume>, LabelError> {
    extract_objects_with(
        ct_mu,
        labels,
        names,
        &ExtractOptions {
            margin_mm,
            mask: ObjectMask::Label,
        },
    )
}

/// [`extract_objects`] with a choice of masking.
///
/// # Errors
/// As [`extract_objects`]; [`LabelError::BadMargin`] also for a bad dilation radius.
pub fn extract_objects_with(
    ct_mu: &Volume,
    labels: &LabelVolume,
    names: &[&str],
    options: &ExtractOptions,
) -> Result<Vec<ObjectVolume>, LabelError> {
    labels.check_same_grid(ct_mu)?;
    let margin = options.margin_mm;
    if !margin.is_finite() || margin < 0.0 {
        return Err(LabelError::BadMargin(margin));
    }
    if let ObjectMask::Dilated { radius_mm } = options.mask
        && (!radius_mm.is_finite() || radius_mm < 0.0)
    {
        return Err(LabelError::BadMargin(radius_mm));
    }
    let ids = names
        .iter()
        .map(|&name| {
            labels
                .table
                .id(name)
                .ok_or_else(|| LabelError::UnknownName { name: name.to_owned() })
        })
        .collect::<Result<Vec<u16>, _>>()?;
    let boxes = bounding_boxes(labels, &ids);
    names
        .iter()
        .zip(&ids)
        .map(|(&name, &label)| {
            let bbox = boxes.get(&label).ok_or_else(|| LabelError::Absent {
                name: name.to_owned(),
                label,
            })?;
            Ok(extract_one(ct_mu, labels, name, label, bbox, options))
        })
        .collect()
}

/// Inclusive voxel bounding box.
#[derive(Copy, Clone, Debug)]
struct BBox {
    lo: [usize; 3],
    hi: [usize; 3],
}

impl BBox {
    fn merge(&mut self, other: &BBox) {
        for (a, (lo, hi)) in self.lo.iter_mut().zip(self.hi.iter_mut()).enumerate() {
            *lo = (*lo).min(other.lo[a]);
            *hi = (*hi).max(other.hi[a]);
        }
    }
}

/// The bounding boxes of the wanted labels, in one pass over the grid.
fn bounding_boxes(labels: &LabelVolume, ids: &[u16]) -> BTreeMap<u16, BBox> {
    let mut wanted = vec![false; usize::from(u16::MAX) + 1];
    for &id in ids {
        wanted[usize::from(id)] = true;
    }
    let [nx, ny, _] = labels.dims;
    let per_slice: Vec<BTreeMap<u16, BBox>> = labels
        .data
        .par_chunks(nx * ny)
        .enumerate()
        .map(|(k, slice)| {
            let mut m: BTreeMap<u16, BBox> = BTreeMap::new();
            for (idx, &l) in slice.iter().enumerate() {
                if l == 0 || !wanted[usize::from(l)] {
                    continue;
                }
                let p = [idx % nx, idx / nx, k];
                let b = BBox { lo: p, hi: p };
                m.entry(l).and_modify(|a| a.merge(&b)).or_insert(b);
            }
            m
        })
        .collect();
    let mut all: BTreeMap<u16, BBox> = BTreeMap::new();
    for m in per_slice {
        for (l, b) in m {
            all.entry(l).and_modify(|a| a.merge(&b)).or_insert(b);
        }
    }
    all
}

fn extract_one(
    ct: &Volume,
    labels: &LabelVolume,
    name: &str,
    label: u16,
    bbox: &BBox,
    options: &ExtractOptions,
) -> ObjectVolume {
    let [nx, ny, _] = ct.dims;
    let idx = |i: usize, j: usize, k: usize| (k * ny + j) * nx + i;

    // Crop box: the label's box grown by the margin, in whole voxels per axis.
    let grow: [usize; 3] = core::array::from_fn(|a| (options.margin_mm / ct.spacing[a]).ceil() as usize);
    let lo: [usize; 3] = core::array::from_fn(|a| bbox.lo[a].saturating_sub(grow[a]));
    let hi: [usize; 3] = core::array::from_fn(|a| (bbox.hi[a] + grow[a]).min(ct.dims[a] - 1));
    let cd: [usize; 3] = core::array::from_fn(|a| hi[a] - lo[a] + 1);

    let in_label: Vec<bool> = (0..cd[2])
        .flat_map(|k| (0..cd[1]).flat_map(move |j| (0..cd[0]).map(move |i| (i, j, k))))
        .map(|(i, j, k)| labels.data[idx(lo[0] + i, lo[1] + j, lo[2] + k)] == label)
        .collect();
    let keep: Vec<bool> = match options.mask {
        ObjectMask::Label => in_label.clone(),
        ObjectMask::Box => vec![true; in_label.len()],
        ObjectMask::Dilated { radius_mm } => {
            let r2 = radius_mm * radius_mm;
            squared_edt(&in_label, cd, ct.spacing)
                .iter()
                .map(|d| *d <= r2)
                .collect()
        }
    };
    let mut data = Vec::with_capacity(in_label.len());
    let mut c = 0;
    for k in 0..cd[2] {
        for j in 0..cd[1] {
            for i in 0..cd[0] {
                data.push(if keep[c] {
                    ct.data[idx(lo[0] + i, lo[1] + j, lo[2] + k)]
                } else {
                    0.0
                });
                c += 1;
            }
        }
    }
    let s = Vector3::from(ct.spacing);
    let offset = Vector3::new(lo[0] as f64, lo[1] as f64, lo[2] as f64).component_mul(&s);
    let rot = ct.frame_from_voxel.rotation();
    let crop_pose: Pose<Ct, Voxel> = Pose::from_parts(ct.frame_from_voxel.translation() + rot * offset, rot);
    let volume = Volume {
        dims: cd,
        spacing: ct.spacing,
        frame_from_voxel: crop_pose,
        data,
    };

    // Centroid and covariance in the (scaled) index frame, then into LPS.
    let mut n = 0usize;
    let mut sum = Vector3::zeros();
    let mut c = 0;
    for k in 0..cd[2] {
        for j in 0..cd[1] {
            for i in 0..cd[0] {
                if in_label[c] {
                    n += 1;
                    sum += Vector3::new(i as f64, j as f64, k as f64);
                }
                c += 1;
            }
        }
    }
    let mean = sum / n as f64;
    let mut cov = Matrix3::zeros();
    let mut c = 0;
    for k in 0..cd[2] {
        for j in 0..cd[1] {
            for i in 0..cd[0] {
                if in_label[c] {
                    let d = (Vector3::new(i as f64, j as f64, k as f64) - mean).component_mul(&s);
                    cov += d * d.transpose();
                }
                c += 1;
            }
        }
    }
    cov /= n as f64;
    let centroid: Point<Ct> = crop_pose.transform_point(&Point::from(nalgebra::Point3::from(mean.component_mul(&s))));
    let r = rot.to_rotation_matrix().into_inner();
    let cov_lps = r * cov * r.transpose();
    let (axes, sd) = principal_axes(&cov_lps);
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(axes));
    ObjectVolume {
        name: name.to_owned(),
        label,
        volume,
        crop_origin: lo,
        centroid_frame: Pose::from_parts(centroid.coords.coords, q),
        principal_sd_mm: sd,
        voxel_count: n,
    }
}

/// Principal axes (columns, right-handed, signed as in the module docs) and standard
/// deviations (decreasing) of a covariance.
fn principal_axes(cov: &Matrix3<f64>) -> (Matrix3<f64>, [f64; 3]) {
    let sym = (cov + cov.transpose()) * 0.5;
    let eig = SymmetricEigen::new(sym);
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let signed = |v: Vector3<f64>| -> Vector3<f64> {
        let mut best = 0;
        for a in 1..3 {
            if v[a].abs() > v[best].abs() {
                best = a;
            }
        }
        if v[best] < 0.0 { -v } else { v }
    };
    let x = signed(eig.eigenvectors.column(order[0]).normalize());
    let y0 = signed(eig.eigenvectors.column(order[1]).into_owned());
    // Re-orthogonalise y against x (eigenvectors are orthogonal to rounding).
    let y = (y0 - x * x.dot(&y0)).normalize();
    let z = x.cross(&y);
    let sd = order.map(|o| eig.eigenvalues[o].max(0.0).sqrt());
    (Matrix3::from_columns(&[x, y, z]), sd)
}

/// Squared Euclidean distance (mm²) from each voxel to the nearest `true` voxel, with the
/// given spacing (separable exact transform of Felzenszwalb & Huttenlocher); infinity when
/// there is none.
fn squared_edt(mask: &[bool], dims: [usize; 3], spacing: [f64; 3]) -> Vec<f64> {
    let [nx, ny, nz] = dims;
    let mut d: Vec<f64> = mask.iter().map(|&m| if m { 0.0 } else { f64::INFINITY }).collect();
    let mut line = Vec::new();
    let mut out = Vec::new();
    let strides = [1, nx, nx * ny];
    for axis in 0..3 {
        let n = dims[axis];
        line.resize(n, 0.0);
        out.resize(n, 0.0);
        let starts: Vec<usize> = match axis {
            0 => (0..nz).flat_map(|k| (0..ny).map(move |j| (k * ny + j) * nx)).collect(),
            1 => (0..nz).flat_map(|k| (0..nx).map(move |i| k * ny * nx + i)).collect(),
            _ => (0..ny).flat_map(|j| (0..nx).map(move |i| j * nx + i)).collect(),
        };
        for s in starts {
            for (p, l) in line.iter_mut().enumerate() {
                *l = d[s + p * strides[axis]];
            }
            edt_1d(&line, spacing[axis], &mut out);
            for (p, o) in out.iter().enumerate() {
                d[s + p * strides[axis]] = *o;
            }
        }
    }
    d
}

/// One pass of the lower envelope of parabolas: `out[p] = min_q ((p − q)·s)² + f[q]`.
fn edt_1d(f: &[f64], s: f64, out: &mut [f64]) {
    let mut v: Vec<usize> = Vec::with_capacity(f.len());
    let mut z: Vec<f64> = Vec::with_capacity(f.len());
    for (q, &fq) in f.iter().enumerate() {
        if !fq.is_finite() {
            continue;
        }
        let xq = q as f64 * s;
        while let (Some(&p), Some(&zl)) = (v.last(), z.last()) {
            let xp = p as f64 * s;
            let cross = ((fq + xq * xq) - (f[p] + xp * xp)) / (2.0 * (xq - xp));
            if cross <= zl {
                v.pop();
                z.pop();
            } else {
                v.push(q);
                z.push(cross);
                break;
            }
        }
        if v.is_empty() {
            v.push(q);
            z.push(f64::NEG_INFINITY);
        }
    }
    if v.is_empty() {
        out.fill(f64::INFINITY);
        return;
    }
    let mut k = 0;
    for (p, o) in out.iter_mut().enumerate() {
        let xp = p as f64 * s;
        while k + 1 < v.len() && z[k + 1] < xp {
            k += 1;
        }
        let dx = xp - v[k] as f64 * s;
        *o = dx * dx + f[v[k]];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edt_matches_brute_force() {
        let dims = [7, 5, 4];
        let spacing = [0.7, 1.3, 2.5];
        let n = dims[0] * dims[1] * dims[2];
        let mask: Vec<bool> = (0..n).map(|i| i % 17 == 3 || i == 50).collect();
        let d = squared_edt(&mask, dims, spacing);
        let pos = |i: usize| {
            let (x, y, z) = (i % dims[0], (i / dims[0]) % dims[1], i / (dims[0] * dims[1]));
            [x as f64 * spacing[0], y as f64 * spacing[1], z as f64 * spacing[2]]
        };
        for (a, da) in d.iter().enumerate() {
            let pa = pos(a);
            let best = (0..n)
                .filter(|&b| mask[b])
                .map(|b| {
                    let pb = pos(b);
                    (0..3).map(|c| (pa[c] - pb[c]).powi(2)).sum::<f64>()
                })
                .fold(f64::INFINITY, f64::min);
            assert!((da - best).abs() < 1e-9, "voxel {a}: {da} vs {best}");
        }
    }

    #[test]
    fn edt_of_an_empty_mask_is_infinite() {
        let d = squared_edt(&[false; 8], [2, 2, 2], [1.0; 3]);
        assert!(d.iter().all(|v| v.is_infinite()));
    }
}
