//! X-ray image files: 16-bit grayscale PNG and NumPy `.npy`, each with a JSON geometry sidecar.
//!
//! An image `<name>.png` or `<name>.npy` has its sidecar at `<name>.json` ([`sidecar_path`]; so
//! a PNG and an `.npy` of the same name share one sidecar and must not both be written). Reading
//! returns an [`XrayImage`]: the pixels ([`Image`], `f32`, row-major), the C-arm geometry
//! ([`CarmGeometry`]) and the [`XrayMetadata`] (what the values mean, positioner angles).
//!
//! # The sidecar ([`XraySidecar`], `"format": "foramen-xray"`, `"version": 1`)
//!
//! ```json
//! {
//!   "format": "foramen-xray",
//!   "version": 1,
//!   "width": 384,
//!   "height": 384,
//!   "pixel_mm": 0.776,
//!   "sdd_mm": 1020.0,
//!   "principal_point_px": [191.5, 191.5],
//!   "values": "line_integral",
//!   "positioner": { "primary_deg": -20.0, "secondary_deg": 0.0 },
//!   "png_scale": { "offset": 0.0, "scale": 0.0001 }
//! }
//! ```
//!
//! * `pixel_mm`, `sdd_mm`, `principal_point_px`: as [`CarmGeometry`] (pixel centres at
//!   integers, `(0, 0)` top-left, principal point in pixels).
//! * `values`: `"intensity"` (detected counts or any raw detector intensity, bright = more
//!   photons) or `"line_integral"` (`∫ μ dl` or `−ln(I/I0)`, bright = more attenuation).
//! * `photons_per_pixel` (optional): the unattenuated level `N0` of an intensity image.
//! * `positioner` (optional): DICOM's PositionerPrimaryAngle (LAO positive) and
//!   PositionerSecondaryAngle (cranial positive), degrees.
//! * `png_scale` (PNG only): stored value `s` (0..=65535) means `offset + scale · s`. The writer
//!   stores integer images in 0..=65535 as they are (offset 0, scale 1) and maps any other
//!   image's `[min, max]` linearly onto `0..=65535` (quantisation error at most `scale / 2`).
//! * `description` (optional): free text. Other fields are rejected.
//!
//! # Formats
//!
//! * **PNG**: grayscale, 16-bit (8-bit is read too), not interlaced or interlaced, any
//!   compression; colour, palette and alpha images are refused. Written 16-bit grayscale.
//! * **npy**: format versions 1.0–3.0, a 2-D C-order array of shape `(height, width)`, dtype
//!   `<f4`, `<f8` or `<u2` (little-endian). Written as version 1.0 with the header padded to 64
//!   bytes, dtype `<f4` by default ([`NpyDtype`]).
//!
//! Every problem is an [`XrayIoError`] naming the file; readers never panic on bad input and
//! refuse non-finite pixels (writers refuse them too, so nothing is written that cannot be
//! read back).
//!
//! * **DICOM** (`.dcm`, `.dicom`): single-frame uncompressed grayscale images, read and
//!   written by [`crate::xray_dicom`]; the geometry comes from the DICOM attributes, so there is
//!   no sidecar (and `photons_per_pixel` is not kept).

use std::fs;
use std::io::{BufReader, BufWriter, Cursor, Write};
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::CarmGeometry;
use crate::image::Image;

/// What an image's pixel values mean.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PixelMeaning {
    /// Raw intensity (counts): bright = more photons reached the detector.
    Intensity,
    /// A line integral `∫ μ dl` or `−ln(I/I0)`: bright = more attenuation.
    LineIntegral,
}

/// The C-arm's positioner angles (degrees), as DICOM (0018,1510) and (0018,1511).
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PositionerAngles {
    /// PositionerPrimaryAngle: LAO positive, RAO negative.
    pub primary_deg: f64,
    /// PositionerSecondaryAngle: cranial positive, caudal negative.
    pub secondary_deg: f64,
}

/// What an image file says beyond its pixels and geometry.
#[derive(Clone, Debug, PartialEq)]
pub struct XrayMetadata {
    /// What the pixels mean.
    pub values: PixelMeaning,
    /// The unattenuated level `N0` of an intensity image, when known.
    pub photons_per_pixel: Option<f64>,
    /// Positioner angles, when known.
    pub positioner: Option<PositionerAngles>,
    /// Free text.
    pub description: Option<String>,
}

impl XrayMetadata {
    /// Metadata saying only what the values mean.
    #[must_use]
    pub fn new(values: PixelMeaning) -> Self {
        Self {
            values,
            photons_per_pixel: None,
            positioner: None,
            description: None,
        }
    }
}

/// An X-ray image with its geometry and metadata.
#[derive(Clone, Debug, PartialEq)]
pub struct XrayImage {
    /// The pixels.
    pub image: Image,
    /// The C-arm intrinsics (its width and height equal the image's).
    pub geometry: CarmGeometry,
    /// What the file said about the values.
    pub metadata: XrayMetadata,
}

/// The linear map of PNG samples to values: `value = offset + scale · stored`.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PngScale {
    /// Value of a stored 0.
    pub offset: f64,
    /// Value step of one stored unit.
    pub scale: f64,
}

/// The JSON sidecar (module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct XraySidecar {
    /// Always [`XraySidecar::FORMAT`].
    pub format: String,
    /// Always [`XraySidecar::VERSION`].
    pub version: u32,
    /// Image columns.
    pub width: usize,
    /// Image rows.
    pub height: usize,
    /// Detector pixel pitch (mm).
    pub pixel_mm: f64,
    /// Source-to-detector distance (mm).
    pub sdd_mm: f64,
    /// Principal point `[column, row]` (pixels).
    pub principal_point_px: [f64; 2],
    /// What the pixels mean.
    pub values: PixelMeaning,
    /// `N0` of an intensity image.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub photons_per_pixel: Option<f64>,
    /// Positioner angles.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub positioner: Option<PositionerAngles>,
    /// PNG sample scaling (PNG only; absent means offset 0, scale 1).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub png_scale: Option<PngScale>,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
}

impl XraySidecar {
    /// The `format` tag.
    pub const FORMAT: &'static str = "foramen-xray";
    /// The schema version this code reads and writes.
    pub const VERSION: u32 = 1;

    /// The sidecar of an image (without PNG scaling).
    #[must_use]
    pub fn of(x: &XrayImage) -> Self {
        let g = &x.geometry;
        Self {
            format: Self::FORMAT.to_owned(),
            version: Self::VERSION,
            width: g.width,
            height: g.height,
            pixel_mm: g.pixel_mm,
            sdd_mm: g.sdd_mm,
            principal_point_px: [g.cu, g.cv],
            values: x.metadata.values,
            photons_per_pixel: x.metadata.photons_per_pixel,
            positioner: x.metadata.positioner,
            png_scale: None,
            description: x.metadata.description.clone(),
        }
    }

    /// The geometry and metadata, after checking the fields (`path` names the sidecar in
    /// errors).
    ///
    /// # Errors
    /// [`XrayIoError::BadSidecar`] for a wrong format or version, a zero size, a pitch, SDD or
    /// `N0` that is not finite and positive, or a non-finite principal point, angle or scale.
    pub fn to_parts(&self, path: &Path) -> Result<(CarmGeometry, XrayMetadata), XrayIoError> {
        let bad = |reason: String| XrayIoError::BadSidecar {
            path: path.to_path_buf(),
            reason,
        };
        if self.format != Self::FORMAT {
            return Err(bad(format!("format is {:?}, expected {:?}", self.format, Self::FORMAT)));
        }
        if self.version != Self::VERSION {
            return Err(bad(format!(
                "version {} is not supported (this reader knows version {})",
                self.version,
                Self::VERSION
            )));
        }
        if self.width == 0 || self.height == 0 {
            return Err(bad(format!("size {}x{} has no pixels", self.width, self.height)));
        }
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !pos(self.pixel_mm) {
            return Err(bad(format!("pixel_mm {} must be finite and positive", self.pixel_mm)));
        }
        if !pos(self.sdd_mm) {
            return Err(bad(format!("sdd_mm {} must be finite and positive", self.sdd_mm)));
        }
        if !self.principal_point_px.iter().all(|c| c.is_finite()) {
            return Err(bad(format!(
                "principal_point_px {:?} is not finite",
                self.principal_point_px
            )));
        }
        if let Some(n0) = self.photons_per_pixel
            && !pos(n0)
        {
            return Err(bad(format!("photons_per_pixel {n0} must be finite and positive")));
        }
        if let Some(a) = self.positioner
            && !(a.primary_deg.is_finite() && a.secondary_deg.is_finite())
        {
            return Err(bad(format!("positioner angles {a:?} are not finite")));
        }
        if let Some(s) = self.png_scale
            && !(s.offset.is_finite() && pos(s.scale))
        {
            return Err(bad(format!(
                "png_scale {s:?}: offset must be finite, scale finite and positive"
            )));
        }
        let geometry = CarmGeometry {
            width: self.width,
            height: self.height,
            pixel_mm: self.pixel_mm,
            sdd_mm: self.sdd_mm,
            cu: self.principal_point_px[0],
            cv: self.principal_point_px[1],
        };
        let metadata = XrayMetadata {
            values: self.values,
            photons_per_pixel: self.photons_per_pixel,
            positioner: self.positioner,
            description: self.description.clone(),
        };
        Ok((geometry, metadata))
    }
}

/// The element type of a written `.npy`.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Default)]
pub enum NpyDtype {
    /// `<f4` (the default): the `f32` pixels exactly.
    #[default]
    F4,
    /// `<f8`: the `f32` pixels widened.
    F8,
    /// `<u2`: pixels that are integers in 0..=65535 (counts); others are refused.
    U2,
}

impl NpyDtype {
    /// The numpy `descr` string.
    #[must_use]
    pub fn descr(self) -> &'static str {
        match self {
            Self::F4 => "<f4",
            Self::F8 => "<f8",
            Self::U2 => "<u2",
        }
    }

    fn size(self) -> usize {
        match self {
            Self::F4 => 4,
            Self::F8 => 8,
            Self::U2 => 2,
        }
    }
}

/// Why an X-ray image could not be read or written. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum XrayIoError {
    /// The name ends in none of `.png`, `.npy`, `.dcm`, `.dicom`.
    #[error("{path}: cannot tell the format from the name (expected .png, .npy, .dcm or .dicom)")]
    UnsupportedExtension {
        /// The file.
        path: PathBuf,
    },
    /// The file could not be opened, read, created or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The PNG decoder refused the file (not a PNG, corrupt, truncated).
    #[error("{path}: not a readable PNG: {source}")]
    PngDecode {
        /// The file.
        path: PathBuf,
        /// The decoder's error.
        #[source]
        source: png::DecodingError,
    },
    /// The PNG encoder failed.
    #[error("{path}: PNG encoding failed: {source}")]
    PngEncode {
        /// The file.
        path: PathBuf,
        /// The encoder's error.
        #[source]
        source: png::EncodingError,
    },
    /// The PNG is not 8- or 16-bit grayscale.
    #[error("{path}: PNG is {color} at {bits} bits; only 8- or 16-bit grayscale is read")]
    PngFormat {
        /// The file.
        path: PathBuf,
        /// The colour type found.
        color: String,
        /// The bit depth found.
        bits: u8,
    },
    /// The `.npy` magic, version or header is malformed.
    #[error("{path}: bad .npy header: {reason}")]
    NpyHeader {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The `.npy` dtype is not `<f4`, `<f8` or `<u2`.
    #[error("{path}: .npy dtype {descr:?} is not supported (expected '<f4', '<f8' or '<u2')")]
    NpyDtype {
        /// The file.
        path: PathBuf,
        /// The header's `descr`.
        descr: String,
    },
    /// The `.npy` array is not a 2-D C-order `(height, width)` array with pixels.
    #[error("{path}: .npy array {shape} is not a 2-D C-order (height, width) image")]
    NpyShape {
        /// The file.
        path: PathBuf,
        /// The shape (and order) found.
        shape: String,
    },
    /// The data is shorter or longer than the header says.
    #[error("{path}: the header announces {expected} data bytes but the file has {found}")]
    DataLength {
        /// The file.
        path: PathBuf,
        /// Bytes announced.
        expected: usize,
        /// Bytes present.
        found: usize,
    },
    /// The sidecar is not valid JSON or lacks the sidecar's fields.
    #[error("{path}: not an X-ray sidecar: {source}")]
    Json {
        /// The sidecar.
        path: PathBuf,
        /// The parser's error (with line and column).
        #[source]
        source: serde_json::Error,
    },
    /// The sidecar parses but a value is invalid.
    #[error("{path}: {reason}")]
    BadSidecar {
        /// The sidecar.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The sidecar's size disagrees with the image's.
    #[error("{path}: the sidecar says {sidecar_width}x{sidecar_height} but the image is {width}x{height}")]
    SizeMismatch {
        /// The sidecar.
        path: PathBuf,
        /// Width in the sidecar.
        sidecar_width: usize,
        /// Height in the sidecar.
        sidecar_height: usize,
        /// Width of the image.
        width: usize,
        /// Height of the image.
        height: usize,
    },
    /// A pixel is NaN or infinite.
    #[error("{path}: pixel (u {u}, v {v}) is {value}, not finite")]
    NonFinite {
        /// The file.
        path: PathBuf,
        /// Column.
        u: usize,
        /// Row.
        v: usize,
        /// The value.
        value: f64,
    },
    /// A pixel cannot be stored in the chosen format (e.g. not an integer for `<u2`).
    #[error("{path}: pixel (u {u}, v {v}) = {value} cannot be stored: {reason}")]
    Unrepresentable {
        /// The file.
        path: PathBuf,
        /// Column.
        u: usize,
        /// Row.
        v: usize,
        /// The value.
        value: f64,
        /// Why not.
        reason: &'static str,
    },
    /// The DICOM file cannot be read as a single-frame uncompressed grayscale X-ray, or written.
    #[error("{path}: {reason}")]
    Dicom {
        /// The file.
        path: PathBuf,
        /// What is wrong (the attribute and the value).
        reason: String,
    },
    /// The image to write is inconsistent (pixel count, or a geometry of another size).
    #[error("{path}: cannot write this image: {reason}")]
    BadImage {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// The sidecar of an image file: the same name with the extension replaced by `.json`.
#[must_use]
pub fn sidecar_path(image_path: &Path) -> PathBuf {
    image_path.with_extension("json")
}

#[derive(Copy, Clone, PartialEq, Eq)]
enum Kind {
    Png,
    Npy,
    Dicom,
}

fn kind_of(path: &Path) -> Result<Kind, XrayIoError> {
    let ext = path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    match ext.as_str() {
        "png" => Ok(Kind::Png),
        "npy" => Ok(Kind::Npy),
        "dcm" | "dicom" => Ok(Kind::Dicom),
        _ => Err(XrayIoError::UnsupportedExtension {
            path: path.to_path_buf(),
        }),
    }
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> XrayIoError + '_ {
    move |source| XrayIoError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// Reads an image (`.png` or `.npy` with its sidecar ([`sidecar_path`]), or DICOM, by the
/// name).
///
/// # Errors
/// See [`XrayIoError`]: the image file's problems name the image, the sidecar's name the
/// sidecar; [`XrayIoError::SizeMismatch`] when they disagree.
pub fn read_xray(path: impl AsRef<Path>) -> Result<XrayImage, XrayIoError> {
    let path = path.as_ref();
    let kind = kind_of(path)?;
    if kind == Kind::Dicom {
        return crate::xray_dicom::read_dicom(path);
    }
    let side_path = sidecar_path(path);
    let text = fs::read_to_string(&side_path).map_err(io_err(&side_path))?;
    let sidecar: XraySidecar = serde_json::from_str(&text).map_err(|source| XrayIoError::Json {
        path: side_path.clone(),
        source,
    })?;
    let (geometry, metadata) = sidecar.to_parts(&side_path)?;
    let image = match kind {
        Kind::Png => {
            let scale = sidecar.png_scale.unwrap_or(PngScale {
                offset: 0.0,
                scale: 1.0,
            });
            read_png(path, scale)?
        }
        // Handled above, before the sidecar.
        Kind::Dicom => return crate::xray_dicom::read_dicom(path),
        Kind::Npy => {
            if sidecar.png_scale.is_some() {
                return Err(XrayIoError::BadSidecar {
                    path: side_path,
                    reason: "png_scale is only for PNG images".to_owned(),
                });
            }
            read_npy(path)?
        }
    };
    if (image.width, image.height) != (geometry.width, geometry.height) {
        return Err(XrayIoError::SizeMismatch {
            path: side_path,
            sidecar_width: geometry.width,
            sidecar_height: geometry.height,
            width: image.width,
            height: image.height,
        });
    }
    Ok(XrayImage {
        image,
        geometry,
        metadata,
    })
}

/// Writes an image and its sidecar: a 16-bit PNG (scaled as in the module docs) or an `.npy`
/// of dtype `<f4`, by the name; or a DICOM file (no sidecar, [`crate::xray_dicom`]).
///
/// # Errors
/// As [`write_xray_with`].
pub fn write_xray(path: impl AsRef<Path>, x: &XrayImage) -> Result<(), XrayIoError> {
    write_xray_with(path, x, NpyDtype::F4)
}

/// [`write_xray`] with the `.npy` dtype chosen (ignored for PNG).
///
/// # Errors
/// [`XrayIoError::UnsupportedExtension`]; [`XrayIoError::BadImage`] when the pixel count or
/// the geometry's size does not match the image, or the geometry is invalid;
/// [`XrayIoError::NonFinite`] / [`XrayIoError::Unrepresentable`] for pixels the format cannot
/// hold; [`XrayIoError::Io`] / [`XrayIoError::PngEncode`] when writing fails.
pub fn write_xray_with(path: impl AsRef<Path>, x: &XrayImage, dtype: NpyDtype) -> Result<(), XrayIoError> {
    let path = path.as_ref();
    let kind = kind_of(path)?;
    let img = &x.image;
    let bad = |reason: String| XrayIoError::BadImage {
        path: path.to_path_buf(),
        reason,
    };
    if img.pixels.len() != img.width * img.height || img.width == 0 || img.height == 0 {
        return Err(bad(format!(
            "{} pixels for {}x{} (an image must have pixels)",
            img.pixels.len(),
            img.width,
            img.height
        )));
    }
    if (x.geometry.width, x.geometry.height) != (img.width, img.height) {
        return Err(bad(format!(
            "geometry is {}x{} but the image is {}x{}",
            x.geometry.width, x.geometry.height, img.width, img.height
        )));
    }
    let mut sidecar = XraySidecar::of(x);
    // The same checks as on reading, so that whatever is written can be read back.
    sidecar
        .to_parts(path)
        .map_err(|e| bad(format!("invalid geometry or metadata: {e}")))?;
    check_finite(path, img)?;
    match kind {
        Kind::Dicom => return crate::xray_dicom::write_dicom(path, x),
        Kind::Png => {
            let scale = png_scale_for(img);
            sidecar.png_scale = Some(scale);
            write_png(path, img, scale)?;
        }
        Kind::Npy => write_npy(path, img, dtype)?,
    }
    let side_path = sidecar_path(path);
    let mut text = serde_json::to_string_pretty(&sidecar).map_err(|source| XrayIoError::Json {
        path: side_path.clone(),
        source,
    })?;
    text.push('\n');
    fs::write(&side_path, text).map_err(io_err(&side_path))
}

fn check_finite(path: &Path, img: &Image) -> Result<(), XrayIoError> {
    match img.pixels.iter().position(|v| !v.is_finite()) {
        Some(i) => Err(XrayIoError::NonFinite {
            path: path.to_path_buf(),
            u: i % img.width,
            v: i / img.width,
            value: f64::from(img.pixels[i]),
        }),
        None => Ok(()),
    }
}

/// Identity for integer images in 0..=65535, else `[min, max] → 0..=65535`.
pub(crate) fn png_scale_for(img: &Image) -> PngScale {
    let integral = img
        .pixels
        .iter()
        .all(|&v| v.fract() == 0.0 && (0.0..=65535.0).contains(&v));
    if integral {
        return PngScale {
            offset: 0.0,
            scale: 1.0,
        };
    }
    let (lo, hi) = img
        .pixels
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &v| {
            (a.min(f64::from(v)), b.max(f64::from(v)))
        });
    let scale = if hi > lo { (hi - lo) / 65535.0 } else { 1.0 };
    PngScale { offset: lo, scale }
}

// ---------------------------------------------------------------------------------------------
// PNG

/// Reads a grayscale PNG (8 or 16 bit) as `offset + scale · sample`.
///
/// # Errors
/// [`XrayIoError::Io`], [`XrayIoError::PngDecode`], [`XrayIoError::PngFormat`].
pub fn read_png(path: &Path, scale: PngScale) -> Result<Image, XrayIoError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    let dec_err = |source| XrayIoError::PngDecode {
        path: path.to_path_buf(),
        source,
    };
    let mut decoder = png::Decoder::new(BufReader::new(Cursor::new(bytes)));
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder.read_info().map_err(dec_err)?;
    let info = reader.info();
    let (color, depth) = (info.color_type, info.bit_depth);
    let (width, height) = (info.width as usize, info.height as usize);
    let bits = match depth {
        png::BitDepth::Eight => 8,
        png::BitDepth::Sixteen => 16,
        png::BitDepth::One => 1,
        png::BitDepth::Two => 2,
        png::BitDepth::Four => 4,
    };
    if color != png::ColorType::Grayscale || !(bits == 8 || bits == 16) {
        return Err(XrayIoError::PngFormat {
            path: path.to_path_buf(),
            color: format!("{color:?}"),
            bits,
        });
    }
    let size = reader.output_buffer_size().ok_or_else(|| XrayIoError::PngFormat {
        path: path.to_path_buf(),
        color: "an image too large for memory".to_owned(),
        bits,
    })?;
    let mut buf = vec![0u8; size];
    let frame = reader.next_frame(&mut buf).map_err(dec_err)?;
    let line = frame.line_size;
    let mut pixels = Vec::with_capacity(width * height);
    for v in 0..height {
        let row = &buf[v * line..v * line + line];
        for u in 0..width {
            let s = if bits == 16 {
                u16::from_be_bytes([row[2 * u], row[2 * u + 1]])
            } else {
                u16::from(row[u])
            };
            pixels.push((scale.offset + scale.scale * f64::from(s)) as f32);
        }
    }
    let image = Image { width, height, pixels };
    check_finite(path, &image)?;
    Ok(image)
}

/// Writes a 16-bit grayscale PNG: `stored = round((value − offset) / scale)`.
///
/// # Errors
/// [`XrayIoError::Unrepresentable`] for a value outside `0..=65535` after scaling,
/// [`XrayIoError::Io`] / [`XrayIoError::PngEncode`] when writing fails.
pub fn write_png(path: &Path, img: &Image, scale: PngScale) -> Result<(), XrayIoError> {
    let mut data = Vec::with_capacity(img.pixels.len() * 2);
    for (i, &v) in img.pixels.iter().enumerate() {
        let s = ((f64::from(v) - scale.offset) / scale.scale).round();
        if !(0.0..=65535.0).contains(&s) {
            return Err(XrayIoError::Unrepresentable {
                path: path.to_path_buf(),
                u: i % img.width,
                v: i / img.width,
                value: f64::from(v),
                reason: "outside 0..=65535 after the PNG scaling",
            });
        }
        data.extend_from_slice(&(s as u16).to_be_bytes());
    }
    let (w, h) = match (u32::try_from(img.width), u32::try_from(img.height)) {
        (Ok(w), Ok(h)) => (w, h),
        _ => {
            return Err(XrayIoError::BadImage {
                path: path.to_path_buf(),
                reason: "too large for PNG".to_owned(),
            });
        }
    };
    let enc_err = |source| XrayIoError::PngEncode {
        path: path.to_path_buf(),
        source,
    };
    let file = fs::File::create(path).map_err(io_err(path))?;
    let mut encoder = png::Encoder::new(BufWriter::new(file), w, h);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Sixteen);
    let mut writer = encoder.write_header().map_err(enc_err)?;
    writer.write_image_data(&data).map_err(enc_err)?;
    writer.finish().map_err(enc_err)
}

// ---------------------------------------------------------------------------------------------
// npy

const NPY_MAGIC: &[u8; 6] = b"\x93NUMPY";

/// Reads a 2-D `.npy` (dtype `<f4`, `<f8` or `<u2`) as an image.
///
/// # Errors
/// [`XrayIoError::Io`], [`XrayIoError::NpyHeader`], [`XrayIoError::NpyDtype`],
/// [`XrayIoError::NpyShape`], [`XrayIoError::DataLength`], [`XrayIoError::NonFinite`].
pub fn read_npy(path: &Path) -> Result<Image, XrayIoError> {
    let bytes = fs::read(path).map_err(io_err(path))?;
    let header_err = |reason: String| XrayIoError::NpyHeader {
        path: path.to_path_buf(),
        reason,
    };
    if bytes.len() < 10 || &bytes[..6] != NPY_MAGIC {
        return Err(header_err("missing the \\x93NUMPY magic".to_owned()));
    }
    let (major, minor) = (bytes[6], bytes[7]);
    let (hlen, start): (usize, usize) = match major {
        1 => (usize::from(u16::from_le_bytes([bytes[8], bytes[9]])), 10),
        2 | 3 => {
            if bytes.len() < 12 {
                return Err(header_err("truncated before the header length".to_owned()));
            }
            (
                u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize,
                12,
            )
        }
        _ => return Err(header_err(format!("format version {major}.{minor} is not supported"))),
    };
    let end = start
        .checked_add(hlen)
        .filter(|&e| e <= bytes.len())
        .ok_or_else(|| header_err(format!("header of {hlen} bytes runs past the end of the file")))?;
    let text = std::str::from_utf8(&bytes[start..end]).map_err(|_| header_err("header is not text".to_owned()))?;
    let header = parse_npy_header(text).map_err(header_err)?;
    let dtype = match header.descr.as_str() {
        "<f4" => NpyDtype::F4,
        "<f8" => NpyDtype::F8,
        "<u2" => NpyDtype::U2,
        _ => {
            return Err(XrayIoError::NpyDtype {
                path: path.to_path_buf(),
                descr: header.descr,
            });
        }
    };
    let shape_err = |why: &str| XrayIoError::NpyShape {
        path: path.to_path_buf(),
        shape: format!(
            "of shape {:?}{}{why}",
            header.shape,
            if header.fortran_order { " in Fortran order" } else { "" }
        ),
    };
    if header.fortran_order || header.shape.len() != 2 || header.shape.contains(&0) {
        return Err(shape_err(""));
    }
    let (height, width) = (header.shape[0], header.shape[1]);
    let expected = height
        .checked_mul(width)
        .and_then(|n| n.checked_mul(dtype.size()))
        .ok_or_else(|| shape_err(" (too large to address)"))?;
    let data = &bytes[end..];
    if data.len() != expected {
        return Err(XrayIoError::DataLength {
            path: path.to_path_buf(),
            expected,
            found: data.len(),
        });
    }
    let pixels: Vec<f32> = match dtype {
        NpyDtype::F4 => data
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        NpyDtype::F8 => data
            .chunks_exact(8)
            .map(|c| f64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]) as f32)
            .collect(),
        NpyDtype::U2 => data
            .chunks_exact(2)
            .map(|c| f32::from(u16::from_le_bytes([c[0], c[1]])))
            .collect(),
    };
    let image = Image { width, height, pixels };
    check_finite(path, &image)?;
    Ok(image)
}

/// Writes an image as a 2-D `.npy` of shape `(height, width)`.
///
/// # Errors
/// [`XrayIoError::NonFinite`] for a non-finite pixel, [`XrayIoError::Unrepresentable`] for a
/// `<u2` pixel that is not an integer in 0..=65535, [`XrayIoError::Io`].
pub fn write_npy(path: &Path, img: &Image, dtype: NpyDtype) -> Result<(), XrayIoError> {
    check_finite(path, img)?;
    let mut dict = format!(
        "{{'descr': '{}', 'fortran_order': False, 'shape': ({}, {}), }}",
        dtype.descr(),
        img.height,
        img.width
    );
    // Pad with spaces so that magic + version + length + header (ending in '\n') is a multiple
    // of 64 bytes, as numpy does.
    while (10 + dict.len() + 1) % 64 != 0 {
        dict.push(' ');
    }
    dict.push('\n');
    let hlen = u16::try_from(dict.len()).map_err(|_| XrayIoError::BadImage {
        path: path.to_path_buf(),
        reason: "the .npy header would be too long".to_owned(),
    })?;
    let mut out = Vec::with_capacity(10 + dict.len() + img.pixels.len() * dtype.size());
    out.extend_from_slice(NPY_MAGIC);
    out.extend_from_slice(&[1, 0]);
    out.extend_from_slice(&hlen.to_le_bytes());
    out.extend_from_slice(dict.as_bytes());
    for (i, &v) in img.pixels.iter().enumerate() {
        match dtype {
            NpyDtype::F4 => out.extend_from_slice(&v.to_le_bytes()),
            NpyDtype::F8 => out.extend_from_slice(&f64::from(v).to_le_bytes()),
            NpyDtype::U2 => {
                if !(v.fract() == 0.0 && (0.0..=65535.0).contains(&v)) {
                    return Err(XrayIoError::Unrepresentable {
                        path: path.to_path_buf(),
                        u: i % img.width,
                        v: i / img.width,
                        value: f64::from(v),
                        reason: "'<u2' holds only integers in 0..=65535",
                    });
                }
                out.extend_from_slice(&(v as u16).to_le_bytes());
            }
        }
    }
    let file = fs::File::create(path).map_err(io_err(path))?;
    let mut w = BufWriter::new(file);
    w.write_all(&out).map_err(io_err(path))?;
    w.flush().map_err(io_err(path))
}

/// The three keys of an `.npy` header.
#[derive(Debug, PartialEq)]
struct NpyHeader {
    descr: String,
    fortran_order: bool,
    shape: Vec<usize>,
}

/// Parses the Python dict literal of an `.npy` header: string keys; values a string, `True` /
/// `False`, or a tuple of non-negative integers. Exactly the keys `descr`, `fortran_order`
/// and `shape` must appear, once each.
fn parse_npy_header(text: &str) -> Result<NpyHeader, String> {
    let mut p = Parser {
        s: text.as_bytes(),
        i: 0,
    };
    let (mut descr, mut fortran, mut shape) = (None, None, None);
    p.expect(b'{')?;
    loop {
        p.ws();
        if p.eat(b'}') {
            break;
        }
        let key = p.string()?;
        p.expect(b':')?;
        p.ws();
        match key.as_str() {
            "descr" if descr.is_none() => descr = Some(p.string()?),
            "fortran_order" if fortran.is_none() => fortran = Some(p.boolean()?),
            "shape" if shape.is_none() => shape = Some(p.tuple()?),
            _ => return Err(format!("unexpected or repeated key {key:?}")),
        }
        p.ws();
        if p.eat(b',') {
            continue;
        }
        p.expect(b'}')?;
        break;
    }
    p.ws();
    if p.i != p.s.len() {
        return Err("text after the header dict".to_owned());
    }
    match (descr, fortran, shape) {
        (Some(descr), Some(fortran_order), Some(shape)) => Ok(NpyHeader {
            descr,
            fortran_order,
            shape,
        }),
        _ => Err("the header must give 'descr', 'fortran_order' and 'shape'".to_owned()),
    }
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        if self.s.get(self.i) == Some(&c) {
            self.i += 1;
            true
        } else {
            false
        }
    }

    fn expect(&mut self, c: u8) -> Result<(), String> {
        self.ws();
        if self.eat(c) {
            Ok(())
        } else {
            Err(format!("expected '{}' at byte {}", c as char, self.i))
        }
    }

    fn string(&mut self) -> Result<String, String> {
        self.ws();
        let q = match self.s.get(self.i) {
            Some(&c @ (b'\'' | b'"')) => c,
            _ => return Err(format!("expected a quoted string at byte {}", self.i)),
        };
        self.i += 1;
        let start = self.i;
        while self.i < self.s.len() && self.s[self.i] != q {
            if self.s[self.i] == b'\\' {
                return Err("escapes in header strings are not supported".to_owned());
            }
            self.i += 1;
        }
        if self.i >= self.s.len() {
            return Err("unterminated string".to_owned());
        }
        let out = String::from_utf8_lossy(&self.s[start..self.i]).into_owned();
        self.i += 1;
        Ok(out)
    }

    fn boolean(&mut self) -> Result<bool, String> {
        for (word, value) in [(&b"True"[..], true), (&b"False"[..], false)] {
            if self.s[self.i..].starts_with(word) {
                self.i += word.len();
                return Ok(value);
            }
        }
        Err(format!("expected True or False at byte {}", self.i))
    }

    fn tuple(&mut self) -> Result<Vec<usize>, String> {
        self.expect(b'(')?;
        let mut out = Vec::new();
        loop {
            self.ws();
            if self.eat(b')') {
                return Ok(out);
            }
            let start = self.i;
            while self.i < self.s.len() && self.s[self.i].is_ascii_digit() {
                self.i += 1;
            }
            let digits = std::str::from_utf8(&self.s[start..self.i]).unwrap_or("");
            let n: usize = digits
                .parse()
                .map_err(|_| format!("expected a non-negative integer at byte {start}"))?;
            out.push(n);
            self.ws();
            if !self.eat(b',') {
                self.expect(b')')?;
                return Ok(out);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_numpy_headers() {
        let h = parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': (3, 4), }   \n").unwrap();
        assert_eq!(
            h,
            NpyHeader {
                descr: "<f4".into(),
                fortran_order: false,
                shape: vec![3, 4]
            }
        );
        let h = parse_npy_header("{\"shape\": (7,), \"fortran_order\": True, \"descr\": \"<u2\"}").unwrap();
        assert_eq!(h.shape, vec![7]);
        assert!(h.fortran_order);
        assert!(parse_npy_header("{'descr': '<f4', 'shape': (3, 4)}").is_err());
        assert!(parse_npy_header("{'descr': '<f4', 'descr': '<f4', 'fortran_order': False, 'shape': ()}").is_err());
        assert!(parse_npy_header("{'descr': '<f4', 'fortran_order': Maybe, 'shape': (1, 1)}").is_err());
        assert!(parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': (-1, 1)}").is_err());
        assert!(parse_npy_header("{'descr': '<f4', 'fortran_order': False, 'shape': (1, 1)} x").is_err());
        assert!(parse_npy_header("").is_err());
    }
}
