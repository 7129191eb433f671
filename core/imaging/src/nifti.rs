//! NIfTI-1 CT volumes: a reader for `.nii` / `.nii.gz` and a float32 writer.
//!
//! # What is read
//!
//! Single-file NIfTI-1 (`n+1` magic), plain or gzip-compressed (detected from the content, not
//! the name), little- or big-endian (detected from `sizeof_hdr`), datatypes uint8, int8, int16,
//! uint16, int32, float32 and float64. `scl_slope`/`scl_inter` are applied when the slope is
//! non-zero (`value = slope · stored + inter`, in `f64`, then rounded to `f32`). Images are 3D,
//! or have more dimensions all of size 1 (a 4D file with one time point); 1D and 2D images are
//! read as 3D with the missing sizes 1. Spatial units in metres or micrometres are converted
//! to mm; unknown units are taken as mm.
//!
//! # Geometry
//!
//! The header gives `x_RAS = A · (i, j, k, 1)ᵀ` (NIfTI world coordinates are RAS), from the
//! first of:
//!
//! 1. the sform rows (`srow_x/y/z`) when `sform_code > 0`;
//! 2. the qform (quaternion `b, c, d`, `qoffset`, `pixdim`, `qfac = pixdim[0]`, NIfTI-1
//!    "method 2") when `qform_code > 0`;
//! 3. `pixdim` alone (`x = pixdim[1]·i`, … , "method 1", origin at voxel 0).
//!
//! The CT frame of Foramen is LPS, so `x_LPS = diag(−1, −1, 1) · x_RAS`. The 3×3 part of the
//! LPS affine is split into per-axis spacing (column norms) and a direction matrix `D`. `D`
//! must be orthonormal (within 1e-4): an affine with shear (a gantry tilt, say) is rejected with
//! [`NiftiError::NotRigid`].
//!
//! A [`Volume`] holds a *proper* rotation, so when `det D = −1` (a reflected grid: a negative
//! `qfac`, or the common sform with `diag(−sx, sy, sz)` such as the DiffDRR example CT) one
//! voxel axis `c` of the data is reversed: stored index `n_c − 1 − i_c` becomes `i_c`, the
//! direction column `c` is negated and the origin moves to the old last voxel along `c`. The
//! axis chosen is the one whose direction column has the most negative diagonal entry (the one
//! that makes the result closest to the identity; ties go to the lowest axis), so an
//! axis-aligned reflected CT becomes an axis-aligned, unrotated volume. The map from a
//! voxel's *value* to its LPS position is unchanged: every value sits exactly where the header
//! puts it. [`NiftiInfo::flipped_axis`] says which axis was reversed and
//! [`NiftiInfo::ras_from_index`] keeps the header's affine for the stored (unflipped) indices.
//!
//! Everything that can be wrong with a file is a [`NiftiError`] naming the file; the reader
//! never panics on bad input.

use std::fmt;
use std::fs;
use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use flate2::Compression;
use flate2::read::MultiGzDecoder;
use flate2::write::GzEncoder;
use foramen_geometry::{Ct, Pose, Voxel};
use nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use rayon::prelude::{IndexedParallelIterator, ParallelIterator, ParallelSlice, ParallelSliceMut};

use crate::volume::Volume;

/// Size of the NIfTI-1 header in bytes.
const HEADER_LEN: usize = 348;
/// Offset of the voxel data in the files this module writes (header plus the 4-byte extension
/// flag).
const WRITE_VOX_OFFSET: usize = 352;
/// Largest deviation of `DᵀD` from the identity accepted for the direction matrix.
const ORTHONORMAL_TOLERANCE: f64 = 1e-4;

/// Why a NIfTI file could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum NiftiError {
    /// The file could not be opened, read, created or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The content starts like gzip but does not decompress (corrupt or cut short).
    #[error("{path}: the gzip stream is corrupt or truncated: {source}")]
    Gzip {
        /// The file.
        path: PathBuf,
        /// The decompressor's error.
        #[source]
        source: std::io::Error,
    },
    /// The (decompressed) content ends before the header or the voxel data does.
    #[error("{path}: truncated: {what} needs {needed} bytes but the file has {found}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// What was being read ("header", "voxel data").
        what: &'static str,
        /// Bytes needed.
        needed: usize,
        /// Bytes present.
        found: usize,
    },
    /// `sizeof_hdr` is 348 in neither byte order (not NIfTI-1; 540 would be NIfTI-2).
    #[error("{path}: not a NIfTI-1 file (sizeof_hdr is {le} little-endian / {be} big-endian, expected 348)")]
    NotNifti1 {
        /// The file.
        path: PathBuf,
        /// `sizeof_hdr` read little-endian.
        le: i32,
        /// `sizeof_hdr` read big-endian.
        be: i32,
    },
    /// The magic string is not `n+1\0` (single-file NIfTI-1).
    #[error("{path}: bad magic {found:?} (expected \"n+1\"; a separate .hdr/.img pair \"ni1\" is not supported)")]
    BadMagic {
        /// The file.
        path: PathBuf,
        /// The four magic bytes, lossily as text.
        found: String,
    },
    /// The datatype code is not one of uint8, int8, int16, uint16, int32, float32, float64.
    #[error(
        "{path}: unsupported datatype code {code} (supported: uint8, int8, int16, uint16, int32, float32, float64)"
    )]
    UnsupportedDatatype {
        /// The file.
        path: PathBuf,
        /// The header's `datatype`.
        code: i16,
    },
    /// `bitpix` disagrees with the datatype.
    #[error("{path}: bitpix {bitpix} does not match datatype {datatype:?}")]
    BadBitpix {
        /// The file.
        path: PathBuf,
        /// The header's `bitpix`.
        bitpix: i16,
        /// The datatype.
        datatype: NiftiDatatype,
    },
    /// The `dim` array is invalid, or the image is not 3D (a 4D file must have one time point).
    #[error("{path}: bad dims {dims:?}: {reason}")]
    BadDims {
        /// The file.
        path: PathBuf,
        /// The header's `dim` array.
        dims: [i16; 8],
        /// What is wrong.
        reason: &'static str,
    },
    /// `vox_offset` is negative, not finite, not an integer, or inside the header.
    #[error("{path}: bad vox_offset {offset}")]
    BadVoxOffset {
        /// The file.
        path: PathBuf,
        /// The header's `vox_offset`.
        offset: f32,
    },
    /// `scl_slope` or `scl_inter` is not finite.
    #[error("{path}: non-finite intensity scaling (scl_slope {slope}, scl_inter {inter})")]
    BadScaling {
        /// The file.
        path: PathBuf,
        /// `scl_slope`.
        slope: f32,
        /// `scl_inter`.
        inter: f32,
    },
    /// The sform, qform or pixdim holds a NaN or an infinity.
    #[error("{path}: the {source_name} affine has a non-finite entry")]
    NonFiniteAffine {
        /// The file.
        path: PathBuf,
        /// Which geometry was used.
        source_name: GeometrySource,
    },
    /// The qform quaternion `(b, c, d)` has a norm above one.
    #[error("{path}: qform quaternion (b, c, d) = {bcd:?} has norm above 1")]
    BadQuaternion {
        /// The file.
        path: PathBuf,
        /// `quatern_b/c/d`.
        bcd: [f32; 3],
    },
    /// A voxel spacing (an affine column norm or a pixdim) is zero, negative or not finite.
    #[error("{path}: bad voxel spacing {spacing:?} from the {source_name}")]
    BadSpacing {
        /// The file.
        path: PathBuf,
        /// The spacing that was found (mm).
        spacing: [f64; 3],
        /// Which geometry was used.
        source_name: GeometrySource,
    },
    /// The affine's direction matrix is not orthonormal (shear, e.g. a tilted gantry).
    #[error(
        "{path}: the {source_name} affine has shear or non-orthogonal axes (|DᵀD − I| = {deviation:.3e}); resample the volume first"
    )]
    NotRigid {
        /// The file.
        path: PathBuf,
        /// Which geometry was used.
        source_name: GeometrySource,
        /// Largest entry of `|DᵀD − I|`.
        deviation: f64,
    },
    /// The file name ends in neither `.nii` nor `.nii.gz` (writer).
    #[error("{path}: cannot tell the format from the name (expected .nii or .nii.gz)")]
    UnsupportedExtension {
        /// The file.
        path: PathBuf,
    },
    /// The volume cannot be written as NIfTI-1 (a size above 32767, or bad geometry).
    #[error("{path}: cannot write this volume: {reason}")]
    Unwritable {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: &'static str,
    },
}

/// Voxel datatypes the reader accepts (NIfTI-1 `datatype` codes).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum NiftiDatatype {
    /// `DT_UINT8` (2).
    U8,
    /// `DT_INT16` (4).
    I16,
    /// `DT_INT32` (8).
    I32,
    /// `DT_FLOAT32` (16).
    F32,
    /// `DT_FLOAT64` (64).
    F64,
    /// `DT_INT8` (256).
    I8,
    /// `DT_UINT16` (512).
    U16,
}

impl NiftiDatatype {
    /// The datatype of a NIfTI-1 code; `None` for the unsupported ones.
    #[must_use]
    pub fn from_code(code: i16) -> Option<Self> {
        Some(match code {
            2 => Self::U8,
            4 => Self::I16,
            8 => Self::I32,
            16 => Self::F32,
            64 => Self::F64,
            256 => Self::I8,
            512 => Self::U16,
            _ => return None,
        })
    }

    /// The NIfTI-1 code.
    #[must_use]
    pub fn code(self) -> i16 {
        match self {
            Self::U8 => 2,
            Self::I16 => 4,
            Self::I32 => 8,
            Self::F32 => 16,
            Self::F64 => 64,
            Self::I8 => 256,
            Self::U16 => 512,
        }
    }

    /// Bytes per voxel.
    #[must_use]
    pub fn size(self) -> usize {
        match self {
            Self::U8 | Self::I8 => 1,
            Self::I16 | Self::U16 => 2,
            Self::I32 | Self::F32 => 4,
            Self::F64 => 8,
        }
    }
}

/// Which part of the header the geometry came from.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum GeometrySource {
    /// `srow_x/y/z` (`sform_code > 0`).
    Sform,
    /// The quaternion form (`qform_code > 0`, `sform_code == 0`).
    Qform,
    /// `pixdim` only (both codes 0).
    Pixdim,
}

impl fmt::Display for GeometrySource {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Sform => "sform",
            Self::Qform => "qform",
            Self::Pixdim => "pixdim",
        })
    }
}

/// What the header said, beyond the [`Volume`] it produced.
#[derive(Clone, Debug, PartialEq)]
pub struct NiftiInfo {
    /// Voxel datatype on disk.
    pub datatype: NiftiDatatype,
    /// True when the file is big-endian.
    pub big_endian: bool,
    /// True when the content was gzip-compressed.
    pub gzipped: bool,
    /// Where the geometry came from.
    pub geometry: GeometrySource,
    /// The header's affine in mm (after unit conversion), rows x, y, z of
    /// `x_RAS = A · (i, j, k, 1)ᵀ`, for the indices *as stored in the file*.
    pub ras_from_index: [[f64; 4]; 3],
    /// The voxel axis that was reversed to make the pose a proper rotation, if any (see the
    /// module docs).
    pub flipped_axis: Option<usize>,
    /// `scl_slope` and `scl_inter` as applied (`None` when the slope is zero: no scaling).
    pub scaling: Option<(f64, f64)>,
    /// The header's `descrip` text.
    pub description: String,
}

/// A read volume with its header information.
#[derive(Clone, Debug, PartialEq)]
pub struct Nifti {
    /// The volume: values in `f32`, pose in LPS.
    pub volume: Volume,
    /// What the header said.
    pub info: NiftiInfo,
}

/// Reads a NIfTI-1 file (`.nii` or `.nii.gz`) as a [`Volume`] in the CT (LPS) frame.
///
/// # Errors
/// See [`NiftiError`].
pub fn read_nifti(path: impl AsRef<Path>) -> Result<Volume, NiftiError> {
    read_nifti_with_info(path).map(|n| n.volume)
}

/// Reads a NIfTI-1 file and also returns what its header said.
///
/// # Errors
/// See [`NiftiError`].
pub fn read_nifti_with_info(path: impl AsRef<Path>) -> Result<Nifti, NiftiError> {
    let path = path.as_ref();
    let loaded = read_as(path, |v| Some(v as f32)).map_err(|e| match e {
        ReadAsError::Nifti(e) => e,
        // The f32 conversion never refuses a value.
        ReadAsError::Value { .. } => unreachable_value(path),
    })?;
    let volume = Volume {
        dims: loaded.dims,
        spacing: loaded.spacing,
        frame_from_voxel: loaded.ct_from_voxel,
        data: loaded.data,
    };
    Ok(Nifti {
        volume,
        info: loaded.info,
    })
}

/// The `f32` conversion never refuses a value; should it, this is the error.
fn unreachable_value(path: &Path) -> NiftiError {
    NiftiError::Unwritable {
        path: path.to_path_buf(),
        reason: "internal: value conversion refused",
    }
}

/// A volume decoded to any voxel type (crate-internal: the label reader uses `u16`).
pub(crate) struct Loaded<T> {
    pub dims: [usize; 3],
    pub spacing: [f64; 3],
    pub ct_from_voxel: Pose<Ct, Voxel>,
    pub data: Vec<T>,
    pub info: NiftiInfo,
}

/// Why [`read_as`] failed: a file problem, or a value the conversion refused.
pub(crate) enum ReadAsError {
    Nifti(NiftiError),
    /// The first refused value (in file order) and its stored voxel index.
    Value {
        index: [usize; 3],
        value: f64,
    },
}

impl From<NiftiError> for ReadAsError {
    fn from(e: NiftiError) -> Self {
        Self::Nifti(e)
    }
}

/// Reads a file, converting each scaled value with `convert` (`None` refuses it).
pub(crate) fn read_as<T, F>(path: &Path, convert: F) -> Result<Loaded<T>, ReadAsError>
where
    T: Copy + Send + Sync + Default,
    F: Fn(f64) -> Option<T> + Sync,
{
    let raw = fs::read(path).map_err(|source| NiftiError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let gzipped = raw.len() >= 2 && raw[0] == 0x1f && raw[1] == 0x8b;
    let bytes = if gzipped { gunzip(path, &raw)? } else { raw };
    let hdr = Header::parse(path, &bytes)?;
    let n = hdr.dims[0] * hdr.dims[1] * hdr.dims[2];
    let size = hdr.datatype.size();
    let needed = n
        .checked_mul(size)
        .and_then(|b| b.checked_add(hdr.vox_offset))
        .ok_or_else(|| NiftiError::BadDims {
            path: path.to_path_buf(),
            dims: hdr.dim_raw,
            reason: "the image is too large",
        })?;
    if bytes.len() < needed {
        return Err(NiftiError::Truncated {
            path: path.to_path_buf(),
            what: "voxel data",
            needed,
            found: bytes.len(),
        }
        .into());
    }
    let body = &bytes[hdr.vox_offset..needed];
    let data = decode(body, hdr.datatype, hdr.big_endian, hdr.scaling, &convert).map_err(|(flat, value)| {
        let [nx, ny, _] = hdr.dims;
        ReadAsError::Value {
            index: [flat % nx, (flat / nx) % ny, flat / (nx * ny)],
            value,
        }
    })?;
    let geom = lps_geometry(path, &hdr)?;
    let data = match geom.flipped_axis {
        Some(axis) => flip_axis(&data, hdr.dims, axis),
        None => data,
    };
    Ok(Loaded {
        dims: hdr.dims,
        spacing: geom.spacing,
        ct_from_voxel: geom.pose,
        data,
        info: NiftiInfo {
            datatype: hdr.datatype,
            big_endian: hdr.big_endian,
            gzipped,
            geometry: hdr.geometry,
            ras_from_index: hdr.ras,
            flipped_axis: geom.flipped_axis,
            scaling: hdr.scaling,
            description: hdr.description,
        },
    })
}

fn gunzip(path: &Path, raw: &[u8]) -> Result<Vec<u8>, NiftiError> {
    // The gzip trailer holds the uncompressed size modulo 2^32: a capacity hint only.
    let hint = raw
        .len()
        .checked_sub(4)
        .map_or(0, |o| {
            u32::from_le_bytes([raw[o], raw[o + 1], raw[o + 2], raw[o + 3]]) as usize
        })
        .min(raw.len().saturating_mul(64));
    let mut out = Vec::with_capacity(hint);
    MultiGzDecoder::new(raw)
        .read_to_end(&mut out)
        .map_err(|source| NiftiError::Gzip {
            path: path.to_path_buf(),
            source,
        })?;
    Ok(out)
}

/// The parsed fields of a header that the reader uses.
struct Header {
    big_endian: bool,
    dim_raw: [i16; 8],
    dims: [usize; 3],
    datatype: NiftiDatatype,
    vox_offset: usize,
    scaling: Option<(f64, f64)>,
    geometry: GeometrySource,
    ras: [[f64; 4]; 3],
    description: String,
}

/// Reads fields of a fixed byte order.
struct Fields<'a> {
    b: &'a [u8],
    be: bool,
}

impl Fields<'_> {
    fn bytes<const N: usize>(&self, at: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[at..at + N]);
        if self.be {
            a.reverse();
        }
        a
    }
    fn i16(&self, at: usize) -> i16 {
        i16::from_le_bytes(self.bytes(at))
    }
    fn f32(&self, at: usize) -> f32 {
        f32::from_le_bytes(self.bytes(at))
    }
}

impl Header {
    fn parse(path: &Path, b: &[u8]) -> Result<Self, NiftiError> {
        let p = || path.to_path_buf();
        if b.len() < HEADER_LEN {
            return Err(NiftiError::Truncated {
                path: p(),
                what: "header",
                needed: HEADER_LEN,
                found: b.len(),
            });
        }
        let le = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
        let be = i32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        let big_endian = match (le, be) {
            (348, _) => false,
            (_, 348) => true,
            _ => return Err(NiftiError::NotNifti1 { path: p(), le, be }),
        };
        if &b[344..348] != b"n+1\0" {
            return Err(NiftiError::BadMagic {
                path: p(),
                found: String::from_utf8_lossy(&b[344..348]).into_owned(),
            });
        }
        let f = Fields { b, be: big_endian };

        let dim_raw: [i16; 8] = core::array::from_fn(|a| f.i16(40 + 2 * a));
        let dims = parse_dims(path, dim_raw)?;

        let code = f.i16(70);
        let datatype = NiftiDatatype::from_code(code).ok_or(NiftiError::UnsupportedDatatype { path: p(), code })?;
        let bitpix = f.i16(72);
        if i64::from(bitpix) != 8 * datatype.size() as i64 {
            return Err(NiftiError::BadBitpix {
                path: p(),
                bitpix,
                datatype,
            });
        }

        let off = f.f32(108);
        let vox_offset = if off == 0.0 {
            // Some writers leave it zero; the data of a single file starts after the header
            // and the 4-byte extension flag.
            WRITE_VOX_OFFSET
        } else if off.is_finite() && off >= HEADER_LEN as f32 && off.fract() == 0.0 && off < 1e9 {
            off as usize
        } else {
            return Err(NiftiError::BadVoxOffset { path: p(), offset: off });
        };

        let (slope, inter) = (f.f32(112), f.f32(116));
        if !slope.is_finite() || !inter.is_finite() {
            return Err(NiftiError::BadScaling {
                path: p(),
                slope,
                inter,
            });
        }
        let scaling = (slope != 0.0).then(|| (f64::from(slope), f64::from(inter)));

        let pixdim: [f64; 8] = core::array::from_fn(|a| f64::from(f.f32(76 + 4 * a)));
        let unit_mm = match b[123] & 0x07 {
            1 => 1000.0, // metres
            3 => 1e-3,   // micrometres
            _ => 1.0,    // mm, or unknown
        };
        let qform_code = f.i16(252);
        let sform_code = f.i16(254);
        let (geometry, mut ras) = if sform_code > 0 {
            let row = |at: usize| -> [f64; 4] { core::array::from_fn(|c| f64::from(f.f32(at + 4 * c))) };
            (GeometrySource::Sform, [row(280), row(296), row(312)])
        } else if qform_code > 0 {
            let bcd = [f.f32(256), f.f32(260), f.f32(264)];
            let offset = [f.f32(268), f.f32(272), f.f32(276)].map(f64::from);
            (GeometrySource::Qform, qform_affine(path, bcd, offset, &pixdim)?)
        } else {
            let s = [pixdim[1], pixdim[2], pixdim[3]];
            check_pixdim(path, s, GeometrySource::Pixdim)?;
            (
                GeometrySource::Pixdim,
                [[s[0], 0.0, 0.0, 0.0], [0.0, s[1], 0.0, 0.0], [0.0, 0.0, s[2], 0.0]],
            )
        };
        if !ras.iter().flatten().all(|v| v.is_finite()) {
            return Err(NiftiError::NonFiniteAffine {
                path: p(),
                source_name: geometry,
            });
        }
        for row in &mut ras {
            for v in row.iter_mut() {
                *v *= unit_mm;
            }
        }
        let descrip = &b[148..228];
        let end = descrip.iter().position(|&c| c == 0).unwrap_or(descrip.len());
        Ok(Self {
            big_endian,
            dim_raw,
            dims,
            datatype,
            vox_offset,
            scaling,
            geometry,
            ras,
            description: String::from_utf8_lossy(&descrip[..end]).trim_end().to_owned(),
        })
    }
}

fn parse_dims(path: &Path, dim: [i16; 8]) -> Result<[usize; 3], NiftiError> {
    let bad = |reason| NiftiError::BadDims {
        path: path.to_path_buf(),
        dims: dim,
        reason,
    };
    let nd = dim[0];
    if !(1..=7).contains(&nd) {
        return Err(bad("dim[0] must be between 1 and 7"));
    }
    let nd = nd as usize;
    let size = |a: usize| -> Result<usize, NiftiError> {
        if a > nd {
            return Ok(1);
        }
        match dim[a] {
            d if d >= 1 => Ok(d as usize),
            _ => Err(bad("every used dimension must be at least 1")),
        }
    };
    let dims = [size(1)?, size(2)?, size(3)?];
    if nd >= 4 && dim[4] != 1 {
        return Err(bad("only one time point is supported (dim[4] must be 1)"));
    }
    if (5..=nd).any(|a| dim[a] != 1) {
        return Err(bad("dimensions 5 to 7 must be 1"));
    }
    Ok(dims)
}

fn check_pixdim(path: &Path, s: [f64; 3], source_name: GeometrySource) -> Result<(), NiftiError> {
    if s.iter().all(|v| v.is_finite() && *v > 0.0) {
        Ok(())
    } else {
        Err(NiftiError::BadSpacing {
            path: path.to_path_buf(),
            spacing: s,
            source_name,
        })
    }
}

/// The NIfTI-1 "method 2" affine from the quaternion, `qoffset`, `pixdim` and `qfac`.
fn qform_affine(path: &Path, bcd: [f32; 3], offset: [f64; 3], pixdim: &[f64; 8]) -> Result<[[f64; 4]; 3], NiftiError> {
    if !bcd.iter().all(|v| v.is_finite()) || !offset.iter().all(|v| v.is_finite()) || !pixdim[0].is_finite() {
        return Err(NiftiError::NonFiniteAffine {
            path: path.to_path_buf(),
            source_name: GeometrySource::Qform,
        });
    }
    let [b, c, d] = bcd.map(f64::from);
    let sq = b * b + c * c + d * d;
    if sq > 1.0 + 1e-4 {
        return Err(NiftiError::BadQuaternion {
            path: path.to_path_buf(),
            bcd,
        });
    }
    // As nifti1_io: a tiny or negative radicand means a 180° rotation (a = 0).
    let (a, b, c, d) = if 1.0 - sq < 1e-7 {
        let s = 1.0 / libm::sqrt(sq);
        (0.0, b * s, c * s, d * s)
    } else {
        (libm::sqrt(1.0 - sq), b, c, d)
    };
    let r = [
        [
            a * a + b * b - c * c - d * d,
            2.0 * (b * c - a * d),
            2.0 * (b * d + a * c),
        ],
        [
            2.0 * (b * c + a * d),
            a * a + c * c - b * b - d * d,
            2.0 * (c * d - a * b),
        ],
        [
            2.0 * (b * d - a * c),
            2.0 * (c * d + a * b),
            a * a + d * d - c * c - b * b,
        ],
    ];
    let s = [pixdim[1], pixdim[2], pixdim[3]];
    check_pixdim(path, s, GeometrySource::Qform)?;
    let qfac = if pixdim[0] < 0.0 { -1.0 } else { 1.0 };
    let scale = [s[0], s[1], qfac * s[2]];
    Ok(core::array::from_fn(|row| {
        [
            r[row][0] * scale[0],
            r[row][1] * scale[1],
            r[row][2] * scale[2],
            offset[row],
        ]
    }))
}

/// Spacing, proper-rotation pose and the reversed axis derived from the RAS affine.
struct LpsGeometry {
    spacing: [f64; 3],
    pose: Pose<Ct, Voxel>,
    flipped_axis: Option<usize>,
}

fn lps_geometry(path: &Path, hdr: &Header) -> Result<LpsGeometry, NiftiError> {
    let ras = &hdr.ras;
    // x_LPS = diag(-1, -1, 1) x_RAS.
    let sign = [-1.0, -1.0, 1.0];
    let mut m = Matrix3::from_fn(|r, c| sign[r] * ras[r][c]);
    let mut t = Vector3::from_fn(|r, _| sign[r] * ras[r][3]);
    let spacing: [f64; 3] = core::array::from_fn(|c| m.column(c).norm());
    if !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(NiftiError::BadSpacing {
            path: path.to_path_buf(),
            spacing,
            source_name: hdr.geometry,
        });
    }
    let mut dir = Matrix3::from_fn(|r, c| m[(r, c)] / spacing[c]);
    let gram = dir.transpose() * dir - Matrix3::identity();
    let deviation = gram.iter().fold(0.0_f64, |acc, v| acc.max(v.abs()));
    if deviation > ORTHONORMAL_TOLERANCE {
        return Err(NiftiError::NotRigid {
            path: path.to_path_buf(),
            source_name: hdr.geometry,
            deviation,
        });
    }
    let mut flipped_axis = None;
    if dir.determinant() < 0.0 {
        // Reverse the axis whose direction column has the most negative diagonal entry.
        let mut axis = 0;
        for c in 1..3 {
            if dir[(c, c)] < dir[(axis, axis)] {
                axis = c;
            }
        }
        // Voxel value at stored index n-1-i' now sits at index i':
        // x = M (.., n-1-i', ..) + t = M' (.., i', ..) + t + M_c (n-1), with M'_c = -M_c.
        let last = (hdr.dims[axis] - 1) as f64;
        t += m.column(axis) * last;
        m.column_mut(axis).neg_mut();
        dir.column_mut(axis).neg_mut();
        flipped_axis = Some(axis);
    }
    // Orthonormalise (Gram-Schmidt; exact for axis-aligned grids) so the quaternion is exact.
    let x = dir.column(0).normalize();
    let y = (dir.column(1) - x * x.dot(&dir.column(1))).normalize();
    let z = x.cross(&y);
    let rot = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    let q = UnitQuaternion::from_rotation_matrix(&rot);
    if !t.iter().all(|v| v.is_finite()) || !q.coords.iter().all(|v| v.is_finite()) {
        return Err(NiftiError::NonFiniteAffine {
            path: path.to_path_buf(),
            source_name: hdr.geometry,
        });
    }
    Ok(LpsGeometry {
        spacing,
        pose: Pose::from_parts(t, q),
        flipped_axis,
    })
}

/// Decodes, scales and converts the voxel bytes. On a refused value returns the flat index of
/// the first one (in file order) and the value. Blocks run in parallel, the result does not
/// depend on the thread count.
fn decode<T, F>(
    body: &[u8],
    dt: NiftiDatatype,
    be: bool,
    scaling: Option<(f64, f64)>,
    convert: &F,
) -> Result<Vec<T>, (usize, f64)>
where
    T: Copy + Send + Sync + Default,
    F: Fn(f64) -> Option<T> + Sync,
{
    // One monomorphic loop per datatype and byte order.
    macro_rules! typed {
        ($ty:ty, $n:literal) => {
            if be {
                decode_typed::<$n, T, F, _>(body, scaling, convert, |b| f64::from(<$ty>::from_be_bytes(b)))
            } else {
                decode_typed::<$n, T, F, _>(body, scaling, convert, |b| f64::from(<$ty>::from_le_bytes(b)))
            }
        };
    }
    match dt {
        NiftiDatatype::U8 => typed!(u8, 1),
        NiftiDatatype::I8 => typed!(i8, 1),
        NiftiDatatype::I16 => typed!(i16, 2),
        NiftiDatatype::U16 => typed!(u16, 2),
        NiftiDatatype::I32 => typed!(i32, 4),
        NiftiDatatype::F32 => typed!(f32, 4),
        NiftiDatatype::F64 => typed!(f64, 8),
    }
}

fn decode_typed<const N: usize, T, F, G>(
    body: &[u8],
    scaling: Option<(f64, f64)>,
    convert: &F,
    read: G,
) -> Result<Vec<T>, (usize, f64)>
where
    T: Copy + Send + Sync + Default,
    F: Fn(f64) -> Option<T> + Sync,
    G: Fn([u8; N]) -> f64 + Sync,
{
    const BLOCK: usize = 1 << 16;
    let (slope, inter) = scaling.unwrap_or((1.0, 0.0));
    let mut data: Vec<T> = vec![T::default(); body.len() / N];
    // Blocks in parallel; within a block the first refused value wins, and blocks are
    // examined in order, so the error is the first in file order whatever the thread count.
    let refused: Vec<Option<(usize, f64)>> = data
        .par_chunks_mut(BLOCK)
        .zip(body.par_chunks(BLOCK * N))
        .enumerate()
        .map(|(bi, (out, chunk))| {
            for (vi, (o, b)) in out.iter_mut().zip(chunk.chunks_exact(N)).enumerate() {
                let mut a = [0u8; N];
                a.copy_from_slice(b);
                let v = slope * read(a) + inter;
                match convert(v) {
                    Some(x) => *o = x,
                    None => return Some((bi * BLOCK + vi, v)),
                }
            }
            None
        })
        .collect();
    match refused.into_iter().flatten().next() {
        Some(e) => Err(e),
        None => Ok(data),
    }
}

/// Reverses voxel axis `axis` of an x-fastest grid.
pub(crate) fn flip_axis<T: Copy + Send + Sync + Default>(data: &[T], dims: [usize; 3], axis: usize) -> Vec<T> {
    let [nx, ny, nz] = dims;
    let mut out = vec![T::default(); data.len()];
    out.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
        for j in 0..ny {
            let (sj, sk) = match axis {
                1 => (ny - 1 - j, k),
                2 => (j, nz - 1 - k),
                _ => (j, k),
            };
            let src = &data[(sk * ny + sj) * nx..][..nx];
            let dst = &mut slice[j * nx..][..nx];
            if axis == 0 {
                for (d, s) in dst.iter_mut().zip(src.iter().rev()) {
                    *d = *s;
                }
            } else {
                dst.copy_from_slice(src);
            }
        }
    });
    out
}

/// Writes a volume as NIfTI-1 float32: `.nii`, or gzip-compressed `.nii.gz`, by the name.
///
/// The header carries the same geometry twice, as sform and as qform (both code 1, scanner
/// anatomical; `qfac = 1`), converted from LPS back to RAS; spatial units mm. Header fields are
/// `f32`, so positions round-trip to `f32` precision.
///
/// # Errors
/// [`NiftiError::UnsupportedExtension`] for another name, [`NiftiError::Unwritable`] for a size
/// above 32767 or a non-finite pose, [`NiftiError::Io`] when the file cannot be written.
pub fn write_nifti(path: impl AsRef<Path>, volume: &Volume) -> Result<(), NiftiError> {
    let path = path.as_ref();
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let gz = if name.ends_with(".nii.gz") {
        true
    } else if name.ends_with(".nii") {
        false
    } else {
        return Err(NiftiError::UnsupportedExtension {
            path: path.to_path_buf(),
        });
    };
    let unwritable = |reason| NiftiError::Unwritable {
        path: path.to_path_buf(),
        reason,
    };
    if volume.dims.iter().any(|&d| d == 0 || d > i16::MAX as usize) {
        return Err(unwritable("every size must be between 1 and 32767"));
    }
    if !volume.frame_from_voxel.is_finite() || !volume.spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
        return Err(unwritable("the pose or the spacing is not finite and positive"));
    }
    let mut h = vec![0u8; WRITE_VOX_OFFSET];
    let put = |h: &mut [u8], at: usize, b: &[u8]| h[at..at + b.len()].copy_from_slice(b);
    put(&mut h, 0, &(HEADER_LEN as i32).to_le_bytes());
    h[38] = b'r';
    let mut dim = [1i16; 8];
    dim[0] = 3;
    for a in 0..3 {
        dim[a + 1] = volume.dims[a] as i16;
    }
    for (a, d) in dim.iter().enumerate() {
        put(&mut h, 40 + 2 * a, &d.to_le_bytes());
    }
    put(&mut h, 70, &NiftiDatatype::F32.code().to_le_bytes());
    put(&mut h, 72, &32i16.to_le_bytes());
    let pixdim = [
        1.0,
        volume.spacing[0],
        volume.spacing[1],
        volume.spacing[2],
        0.0,
        0.0,
        0.0,
        0.0,
    ];
    for (a, p) in pixdim.iter().enumerate() {
        put(&mut h, 76 + 4 * a, &(*p as f32).to_le_bytes());
    }
    put(&mut h, 108, &(WRITE_VOX_OFFSET as f32).to_le_bytes());
    put(&mut h, 112, &1.0f32.to_le_bytes());
    h[123] = 2; // mm
    let descrip = b"foramen write_nifti (LPS volume, RAS header)";
    put(&mut h, 148, descrip);
    put(&mut h, 252, &1i16.to_le_bytes());
    put(&mut h, 254, &1i16.to_le_bytes());

    // RAS = diag(-1, -1, 1) (R diag(s) ijk + t); diag(-1, -1, 1) R is again a rotation.
    let flip = Matrix3::from_diagonal(&Vector3::new(-1.0, -1.0, 1.0));
    let r_ras = flip * volume.frame_from_voxel.rotation().to_rotation_matrix().into_inner();
    let t_ras = flip * volume.frame_from_voxel.translation();
    let mut q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r_ras));
    if q.w < 0.0 {
        q = UnitQuaternion::new_unchecked(-q.into_inner());
    }
    for (a, v) in [q.i, q.j, q.k, t_ras.x, t_ras.y, t_ras.z].iter().enumerate() {
        put(&mut h, 256 + 4 * a, &(*v as f32).to_le_bytes());
    }
    for row in 0..3 {
        for col in 0..4 {
            let v = if col < 3 {
                r_ras[(row, col)] * volume.spacing[col]
            } else {
                t_ras[row]
            };
            put(&mut h, 280 + 16 * row + 4 * col, &(v as f32).to_le_bytes());
        }
    }
    put(&mut h, 344, b"n+1\0");

    let mut bytes = h;
    bytes.reserve(volume.data.len() * 4);
    for v in &volume.data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let io = |source| NiftiError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = fs::File::create(path).map_err(io)?;
    let mut w = std::io::BufWriter::new(file);
    if gz {
        let mut enc = GzEncoder::new(w, Compression::default());
        enc.write_all(&bytes).map_err(io)?;
        w = enc.finish().map_err(io)?;
    } else {
        w.write_all(&bytes).map_err(io)?;
    }
    w.flush().map_err(io)
}
