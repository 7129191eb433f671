//! Single-frame, uncompressed X-ray DICOM (XA, RF, DX, CR, SC …) as an [`XrayImage`], and a
//! minimal Secondary Capture writer (for `foramen drr` output), with dicom-rs
//! (`dicom-object`, no compression codecs).
//!
//! # Reading
//!
//! * Transfer syntax: Implicit VR Little Endian, Explicit VR Little or Big Endian (native pixel
//!   data); an encapsulated (compressed) syntax is refused with its UID.
//! * Pixels: one frame (`NumberOfFrames` absent or 1), `SamplesPerPixel` 1, `MONOCHROME1` or
//!   `MONOCHROME2` (values are not inverted for `MONOCHROME1`), `BitsAllocated` 8 or 16,
//!   unsigned or signed (`PixelRepresentation`), only the low `BitsStored` bits used; then
//!   `value = RescaleSlope · stored + RescaleIntercept` when present.
//! * Geometry: `DistanceSourceToDetector` (0018,1110) is the SDD, `ImagerPixelSpacing`
//!   (0018,1164, at the detector plane) the pitch, which must be isotropic (within 10⁻⁶
//!   relative; [`CarmGeometry`] is isotropic). Both are required: `PixelSpacing` (often
//!   calibrated at the isocentre) is not a substitute. DICOM has no principal point: it is
//!   taken at the image centre, as for the CIOS Fusion.
//! * Metadata: `PositionerPrimaryAngle` / `PositionerSecondaryAngle` (0018,1510/1511) when
//!   both are present; the values are [`PixelMeaning::Intensity`] unless `ImageComments`
//!   starts with `foramen:line_integral` (what the writer puts there).
//!
//! # Writing
//!
//! Secondary Capture Image Storage (1.2.840.10008.5.1.4.1.1.7), Explicit VR Little Endian,
//! `Modality` XA, `ConversionType` SYN (synthetic), 16-bit unsigned `MONOCHROME2` pixels with
//! `RescaleSlope`/`RescaleIntercept` chosen as for PNG (integers in 0..=65535 as they are, any
//! other image's range onto 0..=65535), plus `DistanceSourceToDetector`,
//! `ImagerPixelSpacing`, the positioner angles and `ImageComments` =
//! `foramen:<values>` (+ the description). Patient and study attributes are present and empty.
//! Decimal strings hold at most 16 characters, so the SDD, pitch, angles and rescale are
//! rounded to about 10 significant digits when their exact form is longer (the quantisation
//! uses the rounded rescale, so the stored values stay consistent).
//! The UIDs are `2.25.<n>` with `n` a 128-bit hash of the pixels and the geometry, so the same
//! image gives the same file (no clock, no randomness). A principal point away from the
//! image centre cannot be represented and is refused.

use std::path::Path;

use dicom_core::header::HasLength;
use dicom_core::smallvec::SmallVec;
use dicom_core::value::{DicomValueType, PrimitiveValue};
use dicom_core::{DataElement, Tag, VR};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject, OpenFileOptions};

use crate::camera::CarmGeometry;
use crate::image::Image;
use crate::xray_io::{PixelMeaning, PositionerAngles, XrayImage, XrayIoError, XrayMetadata, png_scale_for};

use dicom_dictionary_std::tags as tag;
/// The tags and UIDs used here, from the standard dictionary.
use dicom_dictionary_std::uids;

/// Explicit VR Big Endian: retired from the standard (so the dictionary marks it deprecated) but
/// still found in archives, and read here.
pub(crate) const EXPLICIT_VR_BIG_ENDIAN: &str = "1.2.840.10008.1.2.2";

/// The `ImageComments` prefix the writer uses for each meaning.
fn comment_prefix(values: PixelMeaning) -> &'static str {
    match values {
        PixelMeaning::Intensity => "foramen:intensity",
        PixelMeaning::LineIntegral => "foramen:line_integral",
    }
}

/// Reads a single-frame uncompressed grayscale DICOM image (module docs).
///
/// # Errors
/// [`XrayIoError::Dicom`] naming the file and the problem: not DICOM or corrupt, a compressed
/// transfer syntax, a missing or invalid attribute, several frames or samples, pixel data of
/// the wrong length; [`XrayIoError::NonFinite`] if the rescale makes a pixel non-finite.
pub fn read_dicom(path: &Path) -> Result<XrayImage, XrayIoError> {
    let bad = |reason: String| XrayIoError::Dicom {
        path: path.to_path_buf(),
        reason,
    };
    let obj = OpenFileOptions::new()
        .open_file(path)
        .map_err(|e| bad(format!("not a readable DICOM file: {e}")))?;
    let ts = obj.meta().transfer_syntax().trim_end_matches('\0').trim().to_owned();
    xray_from_dataset(&obj, &ts, path)
}

/// Reads an X-ray image from a dataset already in memory (e.g. received by a DICOM C-STORE),
/// encoded in transfer syntax `transfer_syntax`, with the rules of [`read_dicom`]. `origin`
/// names where the dataset came from in errors (a file, or a pseudo-path such as
/// `c-store/<SOP instance UID>`).
///
/// # Errors
/// As [`read_dicom`], naming `origin`.
pub fn xray_from_dataset(
    obj: &InMemDicomObject,
    transfer_syntax: &str,
    origin: &Path,
) -> Result<XrayImage, XrayIoError> {
    let path = origin;
    let bad = |reason: String| XrayIoError::Dicom {
        path: path.to_path_buf(),
        reason,
    };
    let ts = transfer_syntax.trim_end_matches('\0').trim().to_owned();
    if ![
        uids::IMPLICIT_VR_LITTLE_ENDIAN,
        uids::EXPLICIT_VR_LITTLE_ENDIAN,
        EXPLICIT_VR_BIG_ENDIAN,
    ]
    .contains(&ts.as_str())
    {
        return Err(bad(format!(
            "transfer syntax {ts} is not uncompressed (only native pixel data is read)"
        )));
    }
    let uint = |t: Tag, name: &str| -> Result<u32, XrayIoError> {
        let e = obj.element(t).map_err(|_| bad(format!("{name} {t} is missing")))?;
        e.to_int::<u32>()
            .map_err(|err| bad(format!("{name} {t} is not an integer: {err}")))
    };
    let opt_f64s = |t: Tag, name: &str| -> Result<Option<Vec<f64>>, XrayIoError> {
        match obj.element_opt(t) {
            Ok(Some(e)) if e.is_empty() => Ok(None),
            Ok(Some(e)) => e
                .to_multi_float64()
                .map(Some)
                .map_err(|err| bad(format!("{name} {t} is not a number: {err}"))),
            _ => Ok(None),
        }
    };
    let text = |t: Tag| -> Option<String> {
        obj.element_opt(t)
            .ok()
            .flatten()
            .and_then(|e| e.to_str().ok().map(|s| s.trim().to_owned()))
    };

    let rows = uint(tag::ROWS, "Rows")? as usize;
    let cols = uint(tag::COLUMNS, "Columns")? as usize;
    if rows == 0 || cols == 0 {
        return Err(bad(format!("image of {cols}x{rows} has no pixels")));
    }
    let samples = uint(tag::SAMPLES_PER_PIXEL, "SamplesPerPixel")?;
    if samples != 1 {
        return Err(bad(format!("{samples} samples per pixel; only grayscale (1) is read")));
    }
    let photometric = text(tag::PHOTOMETRIC_INTERPRETATION).unwrap_or_default();
    if photometric != "MONOCHROME1" && photometric != "MONOCHROME2" {
        return Err(bad(format!(
            "PhotometricInterpretation {photometric:?}; only MONOCHROME1/2 is read"
        )));
    }
    if let Some(frames) = text(tag::NUMBER_OF_FRAMES)
        && !frames.is_empty()
        && frames != "1"
    {
        return Err(bad(format!("{frames} frames; only single-frame images are read")));
    }
    let allocated = uint(tag::BITS_ALLOCATED, "BitsAllocated")?;
    if allocated != 8 && allocated != 16 {
        return Err(bad(format!("BitsAllocated {allocated}; only 8 or 16 is read")));
    }
    let stored = obj
        .element_opt(tag::BITS_STORED)
        .ok()
        .flatten()
        .and_then(|e| e.to_int::<u32>().ok())
        .unwrap_or(allocated);
    if stored == 0 || stored > allocated {
        return Err(bad(format!("BitsStored {stored} with BitsAllocated {allocated}")));
    }
    let signed = uint(tag::PIXEL_REPRESENTATION, "PixelRepresentation")? == 1;

    let sdd = opt_f64s(tag::DISTANCE_SOURCE_TO_DETECTOR, "DistanceSourceToDetector")?
        .and_then(|v| v.first().copied())
        .ok_or_else(|| bad("DistanceSourceToDetector (0018,1110) is missing: the SDD is needed".to_owned()))?;
    if !(sdd.is_finite() && sdd > 0.0) {
        return Err(bad(format!(
            "DistanceSourceToDetector {sdd} must be finite and positive"
        )));
    }
    let spacing = opt_f64s(tag::IMAGER_PIXEL_SPACING, "ImagerPixelSpacing")?
        .ok_or_else(|| bad("ImagerPixelSpacing (0018,1164) is missing: the detector pitch is needed".to_owned()))?;
    let (sr, sc) = match spacing.as_slice() {
        [a, b] => (*a, *b),
        [a] => (*a, *a),
        _ => return Err(bad(format!("ImagerPixelSpacing {spacing:?} must have 2 values"))),
    };
    if !(sr.is_finite() && sr > 0.0 && sc.is_finite() && sc > 0.0) {
        return Err(bad(format!(
            "ImagerPixelSpacing {spacing:?} must be finite and positive"
        )));
    }
    if ((sr - sc) / sr).abs() > 1e-6 {
        return Err(bad(format!(
            "ImagerPixelSpacing {sr} \\ {sc} is not isotropic (the camera model needs square pixels)"
        )));
    }
    let slope = opt_f64s(tag::RESCALE_SLOPE, "RescaleSlope")?
        .and_then(|v| v.first().copied())
        .unwrap_or(1.0);
    let intercept = opt_f64s(tag::RESCALE_INTERCEPT, "RescaleIntercept")?
        .and_then(|v| v.first().copied())
        .unwrap_or(0.0);
    if !(slope.is_finite() && intercept.is_finite() && slope != 0.0) {
        return Err(bad(format!("rescale slope {slope} / intercept {intercept} not usable")));
    }

    let pixel = obj
        .element(tag::PIXEL_DATA)
        .map_err(|_| bad("PixelData (7FE0,0010) is missing".to_owned()))?;
    let prim = pixel
        .value()
        .primitive()
        .ok_or_else(|| bad("PixelData is encapsulated (compressed); only native pixel data is read".to_owned()))?;
    let bytes: Vec<u8> = match prim {
        PrimitiveValue::U8(v) => v.to_vec(),
        PrimitiveValue::U16(v) => v.iter().flat_map(|w| w.to_le_bytes()).collect(),
        PrimitiveValue::I16(v) => v.iter().flat_map(|w| w.to_le_bytes()).collect(),
        other => {
            return Err(bad(format!(
                "PixelData holds {:?} values, not bytes or words",
                other.value_type()
            )));
        }
    };
    let bpp = (allocated / 8) as usize;
    let n = rows * cols;
    let needed = n * bpp;
    // The value may carry one padding byte (odd lengths are padded to even).
    if bytes.len() != needed && bytes.len() != needed + (needed % 2) {
        return Err(bad(format!(
            "PixelData has {} bytes, {cols}x{rows} at {allocated} bits needs {needed}",
            bytes.len()
        )));
    }
    let mut pixels = Vec::with_capacity(n);
    for i in 0..n {
        let v = stored_pixel(&bytes, i, bpp, stored, signed);
        pixels.push((slope * v + intercept) as f32);
    }
    let image = Image {
        width: cols,
        height: rows,
        pixels,
    };
    if let Some(i) = image.pixels.iter().position(|v| !v.is_finite()) {
        return Err(XrayIoError::NonFinite {
            path: path.to_path_buf(),
            u: i % cols,
            v: i / cols,
            value: f64::from(image.pixels[i]),
        });
    }
    let geometry = CarmGeometry::centred(cols, rows, sr, sdd);
    let angle = |t: Tag, name: &str| opt_f64s(t, name).map(|v| v.and_then(|v| v.first().copied()));
    let positioner = match (
        angle(tag::POSITIONER_PRIMARY_ANGLE, "PositionerPrimaryAngle")?,
        angle(tag::POSITIONER_SECONDARY_ANGLE, "PositionerSecondaryAngle")?,
    ) {
        (Some(primary_deg), Some(secondary_deg)) if primary_deg.is_finite() && secondary_deg.is_finite() => {
            Some(PositionerAngles {
                primary_deg,
                secondary_deg,
            })
        }
        _ => None,
    };
    let comments = text(tag::IMAGE_COMMENTS).unwrap_or_default();
    let values = if comments.starts_with(comment_prefix(PixelMeaning::LineIntegral)) {
        PixelMeaning::LineIntegral
    } else {
        PixelMeaning::Intensity
    };
    let description = [
        comment_prefix(PixelMeaning::LineIntegral),
        comment_prefix(PixelMeaning::Intensity),
    ]
    .iter()
    .find_map(|p| comments.strip_prefix(p))
    .map_or(comments.as_str(), |rest| rest.trim_start_matches(' '))
    .to_owned();
    Ok(XrayImage {
        image,
        geometry,
        metadata: XrayMetadata {
            values,
            photons_per_pixel: None,
            positioner,
            description: (!description.is_empty()).then_some(description),
        },
    })
}

/// Writes a minimal Secondary Capture DICOM (module docs). The caller has checked the image
/// (pixel count, finite values, geometry size).
///
/// # Errors
/// [`XrayIoError::BadImage`] for a principal point away from the image centre or a size above
/// 65535; [`XrayIoError::Dicom`] when dicom-rs cannot build or write the file.
pub(crate) fn write_dicom(path: &Path, x: &XrayImage) -> Result<(), XrayIoError> {
    let img = &x.image;
    let g = &x.geometry;
    let bad_image = |reason: String| XrayIoError::BadImage {
        path: path.to_path_buf(),
        reason,
    };
    let centred = CarmGeometry::centred(g.width, g.height, g.pixel_mm, g.sdd_mm);
    if (g.cu - centred.cu).abs() > 1e-9 || (g.cv - centred.cv).abs() > 1e-9 {
        return Err(bad_image(format!(
            "principal point ({}, {}) is not the image centre ({}, {}); DICOM cannot say so",
            g.cu, g.cv, centred.cu, centred.cv
        )));
    }
    let (Ok(rows), Ok(cols)) = (u16::try_from(img.height), u16::try_from(img.width)) else {
        return Err(bad_image("larger than 65535 pixels per side".to_owned()));
    };
    // The rescale as it will be read back (DS text), so that the quantisation uses it.
    let scale = png_scale_for(img);
    let (offset_text, slope_text) = (ds(scale.offset), ds(scale.scale));
    let scale = crate::xray_io::PngScale {
        offset: offset_text.parse().unwrap_or(scale.offset),
        scale: slope_text.parse().unwrap_or(scale.scale),
    };
    let mut words = Vec::with_capacity(img.pixels.len());
    for (i, &v) in img.pixels.iter().enumerate() {
        let s = ((f64::from(v) - scale.offset) / scale.scale).round();
        if !(0.0..=65535.0).contains(&s) {
            return Err(XrayIoError::Unrepresentable {
                path: path.to_path_buf(),
                u: i % img.width,
                v: i / img.width,
                value: f64::from(v),
                reason: "outside 0..=65535 after the rescale",
            });
        }
        words.push(s as u16);
    }
    let uid = uid_for(x);
    let mut comments = comment_prefix(x.metadata.values).to_owned();
    if let Some(d) = &x.metadata.description {
        comments.push(' ');
        comments.push_str(d);
    }
    let s = |t: Tag, vr: VR, v: &str| DataElement::new(t, vr, PrimitiveValue::from(v));
    let empty = |t: Tag, vr: VR| DataElement::new(t, vr, PrimitiveValue::Empty);
    let u16v = |t: Tag, v: u16| DataElement::new(t, VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    let mut elements = vec![
        s(tag::SOP_CLASS_UID, VR::UI, uids::SECONDARY_CAPTURE_IMAGE_STORAGE),
        s(tag::SOP_INSTANCE_UID, VR::UI, &format!("{uid}.3")),
        empty(tag::STUDY_DATE, VR::DA),
        empty(tag::STUDY_TIME, VR::TM),
        empty(tag::ACCESSION_NUMBER, VR::SH),
        s(tag::MODALITY, VR::CS, "XA"),
        s(tag::CONVERSION_TYPE, VR::CS, "SYN"),
        empty(tag::REFERRING_PHYSICIAN_NAME, VR::PN),
        empty(tag::PATIENT_NAME, VR::PN),
        empty(tag::PATIENT_ID, VR::LO),
        empty(tag::PATIENT_BIRTH_DATE, VR::DA),
        empty(tag::PATIENT_SEX, VR::CS),
        s(tag::DISTANCE_SOURCE_TO_DETECTOR, VR::DS, &ds(g.sdd_mm)),
        DataElement::new(
            tag::IMAGER_PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::Strs(SmallVec::from_vec(vec![ds(g.pixel_mm), ds(g.pixel_mm)])),
        ),
        s(tag::STUDY_INSTANCE_UID, VR::UI, &format!("{uid}.1")),
        s(tag::SERIES_INSTANCE_UID, VR::UI, &format!("{uid}.2")),
        empty(tag::STUDY_ID, VR::SH),
        s(tag::SERIES_NUMBER, VR::IS, "1"),
        s(tag::INSTANCE_NUMBER, VR::IS, "1"),
        empty(tag::PATIENT_ORIENTATION, VR::CS),
        s(tag::IMAGE_COMMENTS, VR::LT, &comments),
        u16v(tag::SAMPLES_PER_PIXEL, 1),
        s(tag::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        u16v(tag::ROWS, rows),
        u16v(tag::COLUMNS, cols),
        u16v(tag::BITS_ALLOCATED, 16),
        u16v(tag::BITS_STORED, 16),
        u16v(tag::HIGH_BIT, 15),
        u16v(tag::PIXEL_REPRESENTATION, 0),
        s(tag::RESCALE_INTERCEPT, VR::DS, &offset_text),
        s(tag::RESCALE_SLOPE, VR::DS, &slope_text),
        s(tag::RESCALE_TYPE, VR::LO, "US"),
        DataElement::new(tag::PIXEL_DATA, VR::OW, PrimitiveValue::U16(SmallVec::from_vec(words))),
    ];
    if let Some(a) = x.metadata.positioner {
        elements.push(s(tag::POSITIONER_PRIMARY_ANGLE, VR::DS, &ds(a.primary_deg)));
        elements.push(s(tag::POSITIONER_SECONDARY_ANGLE, VR::DS, &ds(a.secondary_deg)));
    }
    let obj = InMemDicomObject::from_element_iter(elements);
    let dicom_err = |reason: String| XrayIoError::Dicom {
        path: path.to_path_buf(),
        reason,
    };
    let file = obj
        .with_meta(FileMetaTableBuilder::new().transfer_syntax(uids::EXPLICIT_VR_LITTLE_ENDIAN))
        .map_err(|e| dicom_err(format!("cannot build the file meta group: {e}")))?;
    file.write_to_file(path)
        .map_err(|e| dicom_err(format!("cannot write: {e}")))
}

/// A decimal string (VR DS) of at most 16 characters: the shortest exact form when it fits,
/// else scientific notation with as many digits as fit.
pub(crate) fn ds(v: f64) -> String {
    let plain = format!("{v}");
    if plain.len() <= 16 {
        return plain;
    }
    (0..=15)
        .rev()
        .map(|p| format!("{v:.p$e}"))
        .find(|t| t.len() <= 16)
        .unwrap_or_else(|| format!("{v:.0e}"))
}

/// `2.25.<n>`: `n` a 128-bit FNV-1a hash of the pixels, size and geometry (decimal, ≤ 39
/// digits, so the UIDs with their `.1`–`.3` suffixes stay under 64 characters).
fn uid_for(x: &XrayImage) -> String {
    let mut h: u128 = 0x6c62_272e_07bb_0142_62b8_2175_6295_c58d;
    let prime: u128 = 0x0000_0000_0100_0000_0000_0000_0000_013B;
    let mut eat = |bytes: &[u8]| {
        for b in bytes {
            h ^= u128::from(*b);
            h = h.wrapping_mul(prime);
        }
    };
    let g = &x.geometry;
    eat(&(g.width as u64).to_le_bytes());
    eat(&(g.height as u64).to_le_bytes());
    for v in [g.pixel_mm, g.sdd_mm, g.cu, g.cv] {
        eat(&v.to_le_bytes());
    }
    for p in &x.image.pixels {
        eat(&p.to_le_bytes());
    }
    // Keep the first digit after "2.25." non-zero and the number at most 39 digits.
    format!("2.25.{}", (h >> 1) | (1u128 << 126))
}

/// The stored value of pixel `i` of little-endian pixel data with `bpp` (1 or 2) bytes per
/// pixel: masked to its `stored` bits (1..=16) and, when `signed`, sign-extended. Shared by the
/// X-ray and CT readers.
pub(crate) fn stored_pixel(bytes: &[u8], i: usize, bpp: usize, stored: u32, signed: bool) -> f64 {
    let mask: u32 = if stored >= 32 { u32::MAX } else { (1u32 << stored) - 1 };
    let raw = if bpp == 2 {
        u32::from(u16::from_le_bytes([bytes[2 * i], bytes[2 * i + 1]]))
    } else {
        u32::from(bytes[i])
    } & mask;
    if signed && (1..32).contains(&stored) && raw & (1 << (stored - 1)) != 0 {
        f64::from(raw) - f64::from(1u32 << stored)
    } else {
        f64::from(raw)
    }
}
