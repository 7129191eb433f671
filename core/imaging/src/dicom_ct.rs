//! CT volumes from a folder of DICOM slices (one series), a minimal series writer, and
//! [`read_ct`], which reads a CT from a NIfTI file or a DICOM folder, with dicom-rs
//! (`dicom-object`, no compression codecs).
//!
//! # Reading a series ([`read_dicom_series`])
//!
//! * **Files.** Every regular file of the folder (not its sub-folders) whose bytes 128–131 are
//!   `DICM` (the DICOM file preamble) is read, in name order; other files and `DICOMDIR` are
//!   skipped. A file with the preamble that does not parse is an error.
//! * **Series.** The files are grouped by `SeriesInstanceUID` (0020,000E). A folder holding
//!   several series is refused with the list of them ([`DicomCtError::SeveralSeries`]) unless
//!   [`SeriesOptions::series_uid`] picks one; only the chosen series' files are checked
//!   further, so other series (a localizer, a dose report) may hold anything.
//! * **Transfer syntax.** Implicit VR Little Endian, Explicit VR Little or Big Endian (native
//!   pixel data); an encapsulated (compressed) syntax is refused naming the file and its UID.
//! * **Slices.** `Modality` (0008,0060) must be `CT`; one frame, `SamplesPerPixel` 1,
//!   `BitsAllocated` 8 or 16, signed or unsigned (`PixelRepresentation`), the low `BitsStored`
//!   bits used; `HU = RescaleSlope · stored + RescaleIntercept` (per slice, in `f64`, then
//!   rounded to `f32`, as the NIfTI reader's `scl_slope`/`scl_inter`; slope 1 and intercept 0
//!   when absent).
//! * **Geometry.** DICOM patient coordinates are LPS (mm), the CT frame of Foramen. Each slice
//!   has `ImageOrientationPatient` (row direction `r`, column direction `c`),
//!   `ImagePositionPatient` (the centre of its first pixel) and `PixelSpacing` (row spacing,
//!   column spacing). The slices are sorted along the normal `n = r × c` by `n · position`
//!   (never by `InstanceNumber`, which scanners number either way). Voxel `(i, j, k)` is
//!   column `i`, row `j` of the `k`-th slice in that order, at
//!   `position₀ + i·Δc·r + j·Δr·c + k·Δz·n`: the [`Volume`] has spacing `[Δc, Δr, Δz]` and
//!   `frame_from_voxel` = (rotation `[r c n]`, translation `position₀`), always a proper
//!   rotation. `Δz` is `(s_last − s_first)/(N − 1)` of the sorted normal coordinates `s`.
//! * **Checks.** At least two slices; the same `Rows`, `Columns`, `PixelSpacing` (within
//!   10⁻⁶ mm) and orientation (within 10⁻⁴ per component) as the first slice; `r` and `c` unit
//!   and orthogonal within 10⁻⁴; no two slices at the same position; every gap between
//!   neighbouring slices within `10⁻³ mm + 10⁻²·Δ` of the median gap `Δ` (a missing slice makes
//!   one gap twice the others); every position on the line through the first along `n` within
//!   the same tolerance (a gantry tilt or a sheared stack is refused). Each failure is a
//!   [`DicomCtError`] naming the file and the problem; the reader never panics on bad input.
//!
//! # Writing ([`write_dicom_series`])
//!
//! CT Image Storage (1.2.840.10008.5.1.4.1.1.2), Explicit VR Little Endian, one file per slice
//! `slice_0000.dcm`, … along `k`, 16-bit signed pixels with slope 1 and intercept 0: the values
//! must be integers in −32768..=32767 (HU as stored by scanners), so reading back gives the
//! same values exactly, and the geometry to the 16-character precision of the DS text (about
//! 10⁻¹⁰ relative; exact for short decimals). The UIDs are `2.25.<n>` with `n` a 128-bit hash of
//! the volume, so the same volume gives the same files. Patient and study attributes are
//! present and empty.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use dicom_core::header::HasLength;
use dicom_core::smallvec::SmallVec;
use dicom_core::value::{DicomValueType, PrimitiveValue};
use dicom_core::{DataElement, Tag, VR};
use dicom_object::{DefaultDicomObject, FileMetaTableBuilder, InMemDicomObject, OpenFileOptions};
use foramen_geometry::{Ct, Pose, Voxel};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};

use crate::nifti::{NiftiError, read_nifti};
use crate::volume::Volume;
use crate::xray_dicom::{EXPLICIT_VR_BIG_ENDIAN, ds};

/// CT Image Storage.
pub const CT_IMAGE_STORAGE: &str = uids::CT_IMAGE_STORAGE;

/// Largest deviation of a direction cosine from the first slice's, and of `r`, `c` from unit
/// and orthogonal.
const ORIENTATION_TOLERANCE: f64 = 1e-4;
/// Largest difference of `PixelSpacing` from the first slice's (mm).
const PIXEL_SPACING_TOLERANCE: f64 = 1e-6;
/// Slice gap and stacking tolerance: absolute part (mm).
const GAP_ABS_TOLERANCE: f64 = 1e-3;
/// Slice gap and stacking tolerance: part relative to the median gap.
const GAP_REL_TOLERANCE: f64 = 1e-2;

use dicom_dictionary_std::tags as tag;
/// The tags and UIDs used here, from the standard dictionary.
use dicom_dictionary_std::uids;

/// Why a DICOM CT series could not be read or written. Every variant names the file or folder.
#[derive(Debug, thiserror::Error)]
pub enum DicomCtError {
    /// The folder or a file could not be listed, read or written.
    #[error("{path}: {source}")]
    Io {
        /// The folder or file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The folder holds no DICOM file (none with the `DICM` preamble).
    #[error("{path}: no DICOM files (none has the DICM preamble)")]
    NoFiles {
        /// The folder.
        path: PathBuf,
    },
    /// A file with the DICOM preamble could not be parsed.
    #[error("{path}: not a readable DICOM file: {reason}")]
    Unreadable {
        /// The file.
        path: PathBuf,
        /// What dicom-rs said.
        reason: String,
    },
    /// The transfer syntax is compressed (or unknown): only native pixel data is read.
    #[error("{path}: transfer syntax {syntax} is not uncompressed (only native pixel data is read)")]
    CompressedSyntax {
        /// The file.
        path: PathBuf,
        /// Its transfer syntax UID.
        syntax: String,
    },
    /// A required attribute is missing or cannot be used.
    #[error("{path}: {attribute}: {reason}")]
    BadAttribute {
        /// The file.
        path: PathBuf,
        /// The attribute, with its tag.
        attribute: String,
        /// What is wrong.
        reason: String,
    },
    /// The slice is not a CT image.
    #[error("{path}: Modality is {modality:?}, not CT")]
    NotCt {
        /// The file.
        path: PathBuf,
        /// Its modality.
        modality: String,
    },
    /// The slice has no pixel data.
    #[error("{path}: no PixelData (7FE0,0010)")]
    NoPixelData {
        /// The file.
        path: PathBuf,
    },
    /// The folder holds several series and none was chosen.
    #[error("{path}: {} series in one folder ({}); choose one by its SeriesInstanceUID", series.len(), describe_series(series))]
    SeveralSeries {
        /// The folder.
        path: PathBuf,
        /// Each series' UID and its number of files.
        series: Vec<(String, usize)>,
    },
    /// The chosen series is not in the folder.
    #[error("{path}: no series {uid} (the folder holds {})", describe_series(series))]
    NoSuchSeries {
        /// The folder.
        path: PathBuf,
        /// The UID asked for.
        uid: String,
        /// The series there are.
        series: Vec<(String, usize)>,
    },
    /// A series of one slice has no slice spacing.
    #[error("{path}: the series has {count} slice; a volume needs at least 2")]
    TooFewSlices {
        /// The folder.
        path: PathBuf,
        /// Slices found.
        count: usize,
    },
    /// A slice differs from the first one in size, pixel spacing or orientation.
    #[error("{path}: {what} is {found}, but {first} has {expected}")]
    Mismatch {
        /// The slice that differs.
        path: PathBuf,
        /// Which attribute.
        what: &'static str,
        /// The first slice (name order).
        first: PathBuf,
        /// Its value there.
        expected: String,
        /// The value here.
        found: String,
    },
    /// The row and column directions are not unit and orthogonal.
    #[error("{path}: ImageOrientationPatient {orientation:?} is not two orthogonal unit vectors")]
    BadOrientation {
        /// The file.
        path: PathBuf,
        /// The six direction cosines.
        orientation: [f64; 6],
    },
    /// Two slices lie at the same position along the normal.
    #[error("{path}: at the same position along the slice normal ({position_mm} mm) as {other}")]
    DuplicatePosition {
        /// One slice.
        path: PathBuf,
        /// The other.
        other: PathBuf,
        /// The normal coordinate.
        position_mm: f64,
    },
    /// The gap between two neighbouring slices differs from the others (a missing slice, say).
    #[error(
        "{path}: {gap_mm} mm from the previous slice {previous}, but the slices are {median_mm} mm apart (a missing or extra slice?)"
    )]
    UnevenSpacing {
        /// The slice after the gap.
        path: PathBuf,
        /// The slice before it.
        previous: PathBuf,
        /// The gap (mm).
        gap_mm: f64,
        /// The median gap (mm).
        median_mm: f64,
    },
    /// A slice is off the line through the first slice along the normal (gantry tilt, shear).
    #[error("{path}: ImagePositionPatient is {offset_mm} mm off the stack's axis (a gantry tilt or shear is not read)")]
    NotStacked {
        /// The slice.
        path: PathBuf,
        /// Its in-plane distance from the line (mm).
        offset_mm: f64,
    },
    /// A rescaled value is not finite.
    #[error("{path}: pixel ({column}, {row}) is {value} after the rescale")]
    NonFinite {
        /// The slice.
        path: PathBuf,
        /// Column.
        column: usize,
        /// Row.
        row: usize,
        /// The value.
        value: f64,
    },
    /// The volume cannot be written as a DICOM series.
    #[error("{path}: cannot write this volume as a DICOM series: {reason}")]
    Unwritable {
        /// The folder.
        path: PathBuf,
        /// Why.
        reason: String,
    },
}

fn describe_series(series: &[(String, usize)]) -> String {
    series
        .iter()
        .map(|(uid, n)| format!("{uid}: {n} files"))
        .collect::<Vec<_>>()
        .join("; ")
}

/// Which series of a folder to read.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SeriesOptions {
    /// The `SeriesInstanceUID` to read (`None`: the folder must hold one series).
    pub series_uid: Option<String>,
}

/// One decoded slice.
struct Slice {
    path: PathBuf,
    rows: usize,
    cols: usize,
    pixel_spacing: [f64; 2],
    orientation: [f64; 6],
    position: [f64; 3],
    hu: Vec<f32>,
}

/// Reads the only CT series in `dir` (module docs).
///
/// # Errors
/// A [`DicomCtError`] naming the file or folder and the problem.
pub fn read_dicom_series(dir: impl AsRef<Path>) -> Result<Volume, DicomCtError> {
    read_dicom_series_with(dir, &SeriesOptions::default())
}

/// Reads a CT series from `dir`, the one `options` picks (module docs).
///
/// # Errors
/// A [`DicomCtError`] naming the file or folder and the problem.
pub fn read_dicom_series_with(dir: impl AsRef<Path>, options: &SeriesOptions) -> Result<Volume, DicomCtError> {
    let dir = dir.as_ref();
    let files = dicom_files(dir)?;
    if files.is_empty() {
        return Err(DicomCtError::NoFiles {
            path: dir.to_path_buf(),
        });
    }
    // Group first, so that files of other series (a localizer, a report) need not be CT
    // slices when one series is chosen.
    let mut objects = Vec::with_capacity(files.len());
    for f in files {
        let (obj, series) = open(&f)?;
        objects.push((f, obj, series));
    }
    let mut by_series: BTreeMap<String, usize> = BTreeMap::new();
    for (_, _, s) in &objects {
        *by_series.entry(s.clone()).or_default() += 1;
    }
    let series: Vec<(String, usize)> = by_series.into_iter().collect();
    let chosen = match &options.series_uid {
        Some(uid) => {
            if !series.iter().any(|(u, _)| u == uid) {
                return Err(DicomCtError::NoSuchSeries {
                    path: dir.to_path_buf(),
                    uid: uid.clone(),
                    series,
                });
            }
            uid.clone()
        }
        None if series.len() > 1 => {
            return Err(DicomCtError::SeveralSeries {
                path: dir.to_path_buf(),
                series,
            });
        }
        None => series[0].0.clone(),
    };
    let mut slices = Vec::new();
    for (path, obj, series) in objects {
        if series == chosen {
            slices.push(read_slice(&path, &obj)?);
        }
    }
    assemble(dir, slices)
}

/// The regular files of `dir` with the DICOM preamble, in name order (`DICOMDIR` skipped).
fn dicom_files(dir: &Path) -> Result<Vec<PathBuf>, DicomCtError> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| DicomCtError::Io { path, source }
    };
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(io(dir))? {
        let entry = entry.map_err(io(dir))?;
        let path = entry.path();
        if !entry.file_type().map_err(io(&path))?.is_file() {
            continue;
        }
        if path
            .file_name()
            .is_some_and(|n| n.to_string_lossy().eq_ignore_ascii_case("DICOMDIR"))
        {
            continue;
        }
        let mut head = [0u8; 132];
        let mut f = std::fs::File::open(&path).map_err(io(&path))?;
        let mut got = 0;
        while got < head.len() {
            match f.read(&mut head[got..]) {
                Ok(0) => break,
                Ok(n) => got += n,
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
                Err(e) => return Err(io(&path)(e)),
            }
        }
        if got == head.len() && &head[128..] == b"DICM" {
            out.push(path);
        }
    }
    out.sort();
    Ok(out)
}

/// Opens a file and reads its `SeriesInstanceUID`.
fn open(path: &Path) -> Result<(DefaultDicomObject, String), DicomCtError> {
    let obj: DefaultDicomObject = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| DicomCtError::Unreadable {
            path: path.to_path_buf(),
            reason: e.to_string(),
        })?;
    let series = obj
        .element_opt(tag::SERIES_INSTANCE_UID)
        .ok()
        .flatten()
        .and_then(|e| e.to_str().ok().map(|s| s.trim_end_matches('\0').trim().to_owned()))
        .filter(|s| !s.is_empty())
        .ok_or_else(|| DicomCtError::BadAttribute {
            path: path.to_path_buf(),
            attribute: format!("SeriesInstanceUID {}", tag::SERIES_INSTANCE_UID),
            reason: "missing".into(),
        })?;
    Ok((obj, series))
}

/// Decodes one slice of the chosen series.
fn read_slice(path: &Path, obj: &DefaultDicomObject) -> Result<Slice, DicomCtError> {
    let ts = obj.meta().transfer_syntax().trim_end_matches('\0').trim().to_owned();
    if ![
        uids::IMPLICIT_VR_LITTLE_ENDIAN,
        uids::EXPLICIT_VR_LITTLE_ENDIAN,
        EXPLICIT_VR_BIG_ENDIAN,
    ]
    .contains(&ts.as_str())
    {
        return Err(DicomCtError::CompressedSyntax {
            path: path.to_path_buf(),
            syntax: ts,
        });
    }
    let bad = |attribute: &str, t: Tag, reason: String| DicomCtError::BadAttribute {
        path: path.to_path_buf(),
        attribute: format!("{attribute} {t}"),
        reason,
    };
    let text = |t: Tag| -> Option<String> {
        obj.element_opt(t)
            .ok()
            .flatten()
            .and_then(|e| e.to_str().ok().map(|s| s.trim_end_matches('\0').trim().to_owned()))
    };
    let uint = |t: Tag, name: &str| -> Result<u32, DicomCtError> {
        let e = obj
            .element_opt(t)
            .ok()
            .flatten()
            .ok_or_else(|| bad(name, t, "missing".into()))?;
        e.to_int::<u32>()
            .map_err(|err| bad(name, t, format!("not an integer: {err}")))
    };
    let floats = |t: Tag, name: &str, n: usize| -> Result<Vec<f64>, DicomCtError> {
        let e = obj
            .element_opt(t)
            .ok()
            .flatten()
            .filter(|e| !e.is_empty())
            .ok_or_else(|| bad(name, t, "missing".into()))?;
        let v = e
            .to_multi_float64()
            .map_err(|err| bad(name, t, format!("not numbers: {err}")))?;
        if v.len() != n || !v.iter().all(|x| x.is_finite()) {
            return Err(bad(name, t, format!("{v:?} is not {n} finite numbers")));
        }
        Ok(v)
    };
    let opt_float = |t: Tag, name: &str| -> Result<Option<f64>, DicomCtError> {
        match obj.element_opt(t).ok().flatten().filter(|e| !e.is_empty()) {
            None => Ok(None),
            Some(_) => Ok(Some(floats(t, name, 1)?[0])),
        }
    };

    let modality = text(tag::MODALITY).unwrap_or_default();
    if modality != "CT" {
        return Err(DicomCtError::NotCt {
            path: path.to_path_buf(),
            modality,
        });
    }
    let rows = uint(tag::ROWS, "Rows")? as usize;
    let cols = uint(tag::COLUMNS, "Columns")? as usize;
    if rows == 0 || cols == 0 {
        return Err(bad("Rows/Columns", tag::ROWS, format!("{cols}x{rows} has no pixels")));
    }
    let samples = uint(tag::SAMPLES_PER_PIXEL, "SamplesPerPixel")?;
    if samples != 1 {
        return Err(bad(
            "SamplesPerPixel",
            tag::SAMPLES_PER_PIXEL,
            format!("{samples}; only grayscale (1) is read"),
        ));
    }
    if let Some(frames) = text(tag::NUMBER_OF_FRAMES)
        && !frames.is_empty()
        && frames != "1"
    {
        return Err(bad(
            "NumberOfFrames",
            tag::NUMBER_OF_FRAMES,
            format!("{frames}; only single-frame slices are read"),
        ));
    }
    let allocated = uint(tag::BITS_ALLOCATED, "BitsAllocated")?;
    if allocated != 8 && allocated != 16 {
        return Err(bad(
            "BitsAllocated",
            tag::BITS_ALLOCATED,
            format!("{allocated}; only 8 or 16 is read"),
        ));
    }
    let stored = obj
        .element_opt(tag::BITS_STORED)
        .ok()
        .flatten()
        .and_then(|e| e.to_int::<u32>().ok())
        .unwrap_or(allocated);
    if stored == 0 || stored > allocated {
        return Err(bad(
            "BitsStored",
            tag::BITS_STORED,
            format!("{stored} with BitsAllocated {allocated}"),
        ));
    }
    let signed = uint(tag::PIXEL_REPRESENTATION, "PixelRepresentation")? == 1;
    let ps = floats(tag::PIXEL_SPACING, "PixelSpacing", 2)?;
    if !ps.iter().all(|v| *v > 0.0) {
        return Err(bad(
            "PixelSpacing",
            tag::PIXEL_SPACING,
            format!("{ps:?} must be positive"),
        ));
    }
    let iop = floats(tag::IMAGE_ORIENTATION_PATIENT, "ImageOrientationPatient", 6)?;
    let ipp = floats(tag::IMAGE_POSITION_PATIENT, "ImagePositionPatient", 3)?;
    let slope = opt_float(tag::RESCALE_SLOPE, "RescaleSlope")?.unwrap_or(1.0);
    let intercept = opt_float(tag::RESCALE_INTERCEPT, "RescaleIntercept")?.unwrap_or(0.0);
    if slope == 0.0 {
        return Err(bad("RescaleSlope", tag::RESCALE_SLOPE, "0".into()));
    }

    let pixel = obj
        .element_opt(tag::PIXEL_DATA)
        .ok()
        .flatten()
        .ok_or_else(|| DicomCtError::NoPixelData {
            path: path.to_path_buf(),
        })?;
    let prim = pixel
        .value()
        .primitive()
        .ok_or_else(|| bad("PixelData", tag::PIXEL_DATA, "encapsulated (compressed)".into()))?;
    let bytes: Vec<u8> = match prim {
        PrimitiveValue::U8(v) => v.to_vec(),
        PrimitiveValue::U16(v) => v.iter().flat_map(|w| w.to_le_bytes()).collect(),
        PrimitiveValue::I16(v) => v.iter().flat_map(|w| w.to_le_bytes()).collect(),
        PrimitiveValue::Empty => {
            return Err(DicomCtError::NoPixelData {
                path: path.to_path_buf(),
            });
        }
        other => {
            return Err(bad(
                "PixelData",
                tag::PIXEL_DATA,
                format!("holds {:?} values, not bytes or words", other.value_type()),
            ));
        }
    };
    let bpp = (allocated / 8) as usize;
    let n = rows * cols;
    let needed = n * bpp;
    if bytes.len() != needed && bytes.len() != needed + (needed % 2) {
        return Err(bad(
            "PixelData",
            tag::PIXEL_DATA,
            format!(
                "{} bytes, but {cols}x{rows} at {allocated} bits needs {needed}",
                bytes.len()
            ),
        ));
    }
    let mut hu = Vec::with_capacity(n);
    for i in 0..n {
        let v = crate::xray_dicom::stored_pixel(&bytes, i, bpp, stored, signed);
        let value = slope * v + intercept;
        let f = value as f32;
        if !f.is_finite() {
            return Err(DicomCtError::NonFinite {
                path: path.to_path_buf(),
                column: i % cols,
                row: i / cols,
                value,
            });
        }
        hu.push(f);
    }
    Ok(Slice {
        path: path.to_path_buf(),
        rows,
        cols,
        pixel_spacing: [ps[0], ps[1]],
        orientation: core::array::from_fn(|a| iop[a]),
        position: [ipp[0], ipp[1], ipp[2]],
        hu,
    })
}

/// Checks and stacks one series' slices (module docs).
fn assemble(dir: &Path, mut slices: Vec<Slice>) -> Result<Volume, DicomCtError> {
    if slices.len() < 2 {
        return Err(DicomCtError::TooFewSlices {
            path: dir.to_path_buf(),
            count: slices.len(),
        });
    }
    let first = &slices[0];
    let (rows, cols, ps, iop) = (first.rows, first.cols, first.pixel_spacing, first.orientation);
    let first_path = first.path.clone();
    let r = Vector3::new(iop[0], iop[1], iop[2]);
    let c = Vector3::new(iop[3], iop[4], iop[5]);
    if (r.norm() - 1.0).abs() > ORIENTATION_TOLERANCE
        || (c.norm() - 1.0).abs() > ORIENTATION_TOLERANCE
        || r.dot(&c).abs() > ORIENTATION_TOLERANCE
    {
        return Err(DicomCtError::BadOrientation {
            path: first_path,
            orientation: iop,
        });
    }
    for s in &slices[1..] {
        let mismatch = |what, expected: String, found: String| DicomCtError::Mismatch {
            path: s.path.clone(),
            what,
            first: first_path.clone(),
            expected,
            found,
        };
        if (s.rows, s.cols) != (rows, cols) {
            return Err(mismatch(
                "the size (Columns x Rows)",
                format!("{cols}x{rows}"),
                format!("{}x{}", s.cols, s.rows),
            ));
        }
        if (0..2).any(|a| (s.pixel_spacing[a] - ps[a]).abs() > PIXEL_SPACING_TOLERANCE) {
            return Err(mismatch(
                "PixelSpacing",
                format!("{ps:?}"),
                format!("{:?}", s.pixel_spacing),
            ));
        }
        if (0..6).any(|a| (s.orientation[a] - iop[a]).abs() > ORIENTATION_TOLERANCE) {
            return Err(mismatch(
                "ImageOrientationPatient",
                format!("{iop:?}"),
                format!("{:?}", s.orientation),
            ));
        }
    }
    // Orthonormal frame [r c n] (Gram-Schmidt; exact for axis-aligned cosines).
    let x = r.normalize();
    let y = (c - x * x.dot(&c)).normalize();
    let z = x.cross(&y);
    let pos = |s: &Slice| Vector3::new(s.position[0], s.position[1], s.position[2]);
    let along = |s: &Slice| z.dot(&pos(s));
    slices.sort_by(|a, b| along(a).total_cmp(&along(b)));
    let s: Vec<f64> = slices.iter().map(along).collect();
    for k in 1..slices.len() {
        if s[k] == s[k - 1] {
            return Err(DicomCtError::DuplicatePosition {
                path: slices[k].path.clone(),
                other: slices[k - 1].path.clone(),
                position_mm: s[k],
            });
        }
    }
    let mut gaps: Vec<f64> = s.windows(2).map(|w| w[1] - w[0]).collect();
    let mut sorted = gaps.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    let tol = GAP_ABS_TOLERANCE + GAP_REL_TOLERANCE * median;
    for (k, g) in gaps.iter_mut().enumerate() {
        if (*g - median).abs() > tol {
            return Err(DicomCtError::UnevenSpacing {
                path: slices[k + 1].path.clone(),
                previous: slices[k].path.clone(),
                gap_mm: *g,
                median_mm: median,
            });
        }
    }
    let p0 = pos(&slices[0]);
    for sl in &slices[1..] {
        let d = pos(sl) - p0;
        let offset = (d - z * z.dot(&d)).norm();
        if offset > tol {
            return Err(DicomCtError::NotStacked {
                path: sl.path.clone(),
                offset_mm: offset,
            });
        }
    }
    let nz = slices.len();
    let dz = (s[nz - 1] - s[0]) / (nz - 1) as f64;
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    let frame_from_voxel: Pose<Ct, Voxel> = Pose::from_parts(p0, q);
    let mut data = Vec::with_capacity(rows * cols * nz);
    for sl in slices {
        data.extend_from_slice(&sl.hu);
    }
    Volume::new([cols, rows, nz], [ps[1], ps[0], dz], frame_from_voxel, data).ok_or_else(|| {
        DicomCtError::BadAttribute {
            path: dir.to_path_buf(),
            attribute: "slice spacing".into(),
            reason: format!("{dz} mm is not finite and positive"),
        }
    })
}

/// Writes `volume` (HU, integers in −32768..=32767) as a CT series into `dir` (created if
/// needed), one file per slice (module docs).
///
/// # Errors
/// [`DicomCtError::Unwritable`] for a value that is not such an integer, a size above 65535
/// per side or a non-finite pose; [`DicomCtError::Io`] when a file cannot be written.
pub fn write_dicom_series(dir: impl AsRef<Path>, volume: &Volume) -> Result<(), DicomCtError> {
    let dir = dir.as_ref();
    let unwritable = |reason: String| DicomCtError::Unwritable {
        path: dir.to_path_buf(),
        reason,
    };
    let [nx, ny, nz] = volume.dims;
    let (Ok(cols), Ok(rows)) = (u16::try_from(nx), u16::try_from(ny)) else {
        return Err(unwritable("larger than 65535 pixels per side".into()));
    };
    if nx == 0 || ny == 0 || nz == 0 {
        return Err(unwritable(format!("size {:?} has no voxels", volume.dims)));
    }
    if !volume.frame_from_voxel.is_finite() || !volume.spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(unwritable("the pose or the spacing is not finite and positive".into()));
    }
    let mut words = Vec::with_capacity(volume.data.len());
    for (i, &v) in volume.data.iter().enumerate() {
        if v.fract() != 0.0 || !(-32768.0..=32767.0).contains(&v) {
            return Err(unwritable(format!(
                "voxel ({}, {}, {}) is {v}, not an integer in -32768..=32767",
                i % nx,
                (i / nx) % ny,
                i / (nx * ny)
            )));
        }
        words.push(v as i16);
    }
    std::fs::create_dir_all(dir).map_err(|source| DicomCtError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let uid = uid_for(volume);
    let rot = volume.frame_from_voxel.rotation().to_rotation_matrix().into_inner();
    let origin = volume.frame_from_voxel.translation();
    let (r, c, n) = (rot.column(0), rot.column(1), rot.column(2));
    let iop: Vec<String> = [r[0], r[1], r[2], c[0], c[1], c[2]].iter().map(|v| ds(*v)).collect();
    let [dx, dy, dz] = volume.spacing;
    let s = |t: Tag, vr: VR, v: &str| DataElement::new(t, vr, PrimitiveValue::from(v));
    let strs = |t: Tag, v: Vec<String>| DataElement::new(t, VR::DS, PrimitiveValue::Strs(SmallVec::from_vec(v)));
    let empty = |t: Tag, vr: VR| DataElement::new(t, vr, PrimitiveValue::Empty);
    let u16v = |t: Tag, v: u16| DataElement::new(t, VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    for k in 0..nz {
        let p = origin + n * (k as f64 * dz);
        let slice_words: Vec<u16> = words[k * nx * ny..(k + 1) * nx * ny]
            .iter()
            .map(|w| u16::from_le_bytes(w.to_le_bytes()))
            .collect();
        let elements = vec![
            s(tag::SOP_CLASS_UID, VR::UI, CT_IMAGE_STORAGE),
            s(tag::SOP_INSTANCE_UID, VR::UI, &format!("{uid}.3.{}", k + 1)),
            empty(tag::STUDY_DATE, VR::DA),
            empty(tag::STUDY_TIME, VR::TM),
            empty(tag::ACCESSION_NUMBER, VR::SH),
            s(tag::MODALITY, VR::CS, "CT"),
            empty(tag::REFERRING_PHYSICIAN_NAME, VR::PN),
            empty(tag::PATIENT_NAME, VR::PN),
            empty(tag::PATIENT_ID, VR::LO),
            empty(tag::PATIENT_BIRTH_DATE, VR::DA),
            empty(tag::PATIENT_SEX, VR::CS),
            s(tag::SLICE_THICKNESS, VR::DS, &ds(dz)),
            s(tag::STUDY_INSTANCE_UID, VR::UI, &format!("{uid}.1")),
            s(tag::SERIES_INSTANCE_UID, VR::UI, &format!("{uid}.2")),
            empty(tag::STUDY_ID, VR::SH),
            s(tag::SERIES_NUMBER, VR::IS, "1"),
            s(tag::INSTANCE_NUMBER, VR::IS, &(k + 1).to_string()),
            strs(tag::IMAGE_POSITION_PATIENT, vec![ds(p.x), ds(p.y), ds(p.z)]),
            strs(tag::IMAGE_ORIENTATION_PATIENT, iop.clone()),
            s(tag::FRAME_OF_REFERENCE_UID, VR::UI, &format!("{uid}.4")),
            u16v(tag::SAMPLES_PER_PIXEL, 1),
            s(tag::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
            u16v(tag::ROWS, rows),
            u16v(tag::COLUMNS, cols),
            strs(tag::PIXEL_SPACING, vec![ds(dy), ds(dx)]),
            u16v(tag::BITS_ALLOCATED, 16),
            u16v(tag::BITS_STORED, 16),
            u16v(tag::HIGH_BIT, 15),
            u16v(tag::PIXEL_REPRESENTATION, 1),
            s(tag::RESCALE_INTERCEPT, VR::DS, "0"),
            s(tag::RESCALE_SLOPE, VR::DS, "1"),
            s(tag::RESCALE_TYPE, VR::LO, "HU"),
            DataElement::new(
                tag::PIXEL_DATA,
                VR::OW,
                PrimitiveValue::U16(SmallVec::from_vec(slice_words)),
            ),
        ];
        let path = dir.join(format!("slice_{k:04}.dcm"));
        let file = InMemDicomObject::from_element_iter(elements)
            .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
            .map_err(|e| unwritable(format!("cannot build the file meta group: {e}")))?;
        file.write_to_file(&path).map_err(|e| DicomCtError::Unwritable {
            path: path.clone(),
            reason: format!("cannot write: {e}"),
        })?;
    }
    Ok(())
}

/// `2.25.<n>`: `n` a 128-bit FNV-1a hash of the volume's header and values.
fn uid_for(volume: &Volume) -> String {
    let mut h: u128 = 0x6c62_272e_07bb_0142_62b8_2175_6295_c58d;
    let prime: u128 = 0x0000_0000_0100_0000_0000_0000_0000_013B;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= u128::from(*b);
            h = h.wrapping_mul(prime);
        }
    };
    for d in volume.dims {
        eat(&(d as u64).to_le_bytes());
    }
    for v in volume.spacing.iter().chain(volume.frame_from_voxel.to_array().iter()) {
        eat(&v.to_le_bytes());
    }
    for v in &volume.data {
        eat(&v.to_le_bytes());
    }
    format!("2.25.{}", (h >> 1) | (1u128 << 126))
}

/// Why [`read_ct`] could not read a CT.
#[derive(Debug, thiserror::Error)]
pub enum CtError {
    /// The path is a file and not a readable NIfTI.
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    /// The path is a folder and not a readable DICOM CT series.
    #[error(transparent)]
    Dicom(#[from] DicomCtError),
    /// The path does not exist or cannot be examined.
    #[error("{path}: {source}")]
    Io {
        /// The path.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
}

/// Reads a CT in HU: a NIfTI file (`.nii`, `.nii.gz`, [`read_nifti`]) or a folder holding one
/// DICOM CT series ([`read_dicom_series`]).
///
/// # Errors
/// [`CtError`] naming the path and the problem.
pub fn read_ct(path: impl AsRef<Path>) -> Result<Volume, CtError> {
    read_ct_with(path, &SeriesOptions::default())
}

/// [`read_ct`], with the series to read when `path` is a DICOM folder.
///
/// # Errors
/// [`CtError`] naming the path and the problem.
pub fn read_ct_with(path: impl AsRef<Path>, options: &SeriesOptions) -> Result<Volume, CtError> {
    let path = path.as_ref();
    let meta = std::fs::metadata(path).map_err(|source| CtError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    if meta.is_dir() {
        Ok(read_dicom_series_with(path, options)?)
    } else {
        Ok(read_nifti(path)?)
    }
}
