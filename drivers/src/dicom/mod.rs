//! C-arm images over DICOM: a Storage SCP the C-arm pushes to ([`scp`]), a folder watcher for
//! systems that export files ([`watcher`]), and the push C-arm driver that hands the images to
//! the procedure through the [`Carm`](crate::Carm) trait ([`push`]).
//!
//! Association negotiation (A-ASSOCIATE, P-DATA, release, abort) is `dicom-ul`'s; the DIMSE
//! command set is [`dimse`] (hand-written, sans-I/O); the dataset is read by `dicom-object`
//! and turned into an image with its geometry by `foramen_imaging::xray_dicom` (the same rules
//! as for files: SID (0018,1110), ImagerPixelSpacing (0018,1164) — or PixelSpacing (0028,0030)
//! × SID / SOD when the C-arm only sends the isocentre spacing —, the positioner angles, rows,
//! columns and the native pixels).

pub mod dimse;
pub mod push;
pub mod scp;
pub mod watcher;

use std::path::{Path, PathBuf};

use dicom_core::Tag;
use dicom_core::dictionary::{DataDictionary, DataDictionaryEntry};
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, VR};
use dicom_dictionary_std::StandardDataDictionary;
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::entries;
use foramen_imaging::xray_dicom::xray_from_dataset;
use foramen_imaging::xray_io::{XrayImage as ImagingXray, XrayIoError};

/// The Verification SOP class (C-ECHO).
pub const VERIFICATION_SOP_CLASS: &str = "1.2.840.10008.1.1";
/// Implicit VR Little Endian.
pub const IMPLICIT_VR_LE: &str = "1.2.840.10008.1.2";
/// Explicit VR Little Endian.
pub const EXPLICIT_VR_LE: &str = "1.2.840.10008.1.2.1";

/// X-Ray Angiographic Image Storage.
pub const XA_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.12.1";
/// X-Ray Radiofluoroscopic Image Storage.
pub const RF_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.12.2";
/// Secondary Capture Image Storage.
pub const SC_IMAGE_STORAGE: &str = "1.2.840.10008.5.1.4.1.1.7";

/// The storage SOP classes the SCP accepts: XA, Enhanced XA, RF, Enhanced XRF, DX for
/// presentation and for processing, Secondary Capture.
pub const STORAGE_SOP_CLASSES: &[(&str, &str)] = &[
    (XA_IMAGE_STORAGE, "X-Ray Angiographic Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.12.1.1", "Enhanced XA Image Storage"),
    (RF_IMAGE_STORAGE, "X-Ray Radiofluoroscopic Image Storage"),
    ("1.2.840.10008.5.1.4.1.1.12.2.1", "Enhanced XRF Image Storage"),
    (
        "1.2.840.10008.5.1.4.1.1.1.1",
        "Digital X-Ray Image Storage - For Presentation",
    ),
    (
        "1.2.840.10008.5.1.4.1.1.1.1.1",
        "Digital X-Ray Image Storage - For Processing",
    ),
    (SC_IMAGE_STORAGE, "Secondary Capture Image Storage"),
];

/// The transfer syntaxes the SCP accepts (native pixel data only).
pub const TRANSFER_SYNTAXES: &[&str] = &[EXPLICIT_VR_LE, IMPLICIT_VR_LE];

/// Largest dataset the SCP or the watcher reads (bytes): a 2048² 16-bit image is 8 MiB.
pub const MAX_DATASET_LEN: usize = 64 * 1024 * 1024;

/// Whether `uid` is one of [`STORAGE_SOP_CLASSES`].
#[must_use]
pub fn is_supported_storage(uid: &str) -> bool {
    let uid = uid.trim_end_matches(['\0', ' ']);
    STORAGE_SOP_CLASSES.iter().any(|(u, _)| *u == uid)
}

/// A C-STORE-RSP status (PS3.7 Annex C and B.2.3).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum StoreStatus {
    /// 0x0000: stored.
    Success,
    /// 0x0122: refused, the SOP class is not one we store.
    SopClassNotSupported,
    /// 0xA700: refused, out of resources (the dataset is larger than [`MAX_DATASET_LEN`]).
    OutOfResources,
    /// 0xA900: the dataset does not match the command (its SOP class or instance UID differ).
    DataSetMismatch,
    /// 0xC000: the dataset cannot be parsed.
    CannotUnderstand,
    /// 0xC001: the dataset parses but is not a usable X-ray image (e.g. a geometry tag is
    /// missing or invalid, compressed pixels).
    NotAnXray,
}

impl StoreStatus {
    /// The status code.
    #[must_use]
    pub fn code(self) -> u16 {
        match self {
            StoreStatus::Success => 0x0000,
            StoreStatus::SopClassNotSupported => 0x0122,
            StoreStatus::OutOfResources => 0xA700,
            StoreStatus::DataSetMismatch => 0xA900,
            StoreStatus::CannotUnderstand => 0xC000,
            StoreStatus::NotAnXray => 0xC001,
        }
    }
}

/// Why a received or exported dataset gave no image.
#[derive(Debug, thiserror::Error)]
pub enum DicomError {
    /// The SOP class is not one of [`STORAGE_SOP_CLASSES`].
    #[error("{origin}: SOP class {uid} is not an X-ray storage class we accept")]
    UnsupportedSopClass {
        /// Where the dataset came from.
        origin: String,
        /// Its SOP class UID.
        uid: String,
    },
    /// The dataset is larger than [`MAX_DATASET_LEN`].
    #[error("{origin}: dataset of {len} bytes exceeds the {MAX_DATASET_LEN}-byte cap")]
    TooLarge {
        /// Where the dataset came from.
        origin: String,
        /// Its length so far.
        len: usize,
    },
    /// The dataset does not parse as DICOM in its transfer syntax.
    #[error("{origin}: dataset does not parse ({reason})")]
    Unreadable {
        /// Where the dataset came from.
        origin: String,
        /// The parser's message.
        reason: String,
    },
    /// The dataset's SOP class or instance UID differ from the command's.
    #[error("{origin}: the dataset's {what} {dataset} differs from the command's {command}")]
    Mismatch {
        /// Where the dataset came from.
        origin: String,
        /// Which UID.
        what: &'static str,
        /// The dataset's.
        dataset: String,
        /// The command's.
        command: String,
    },
    /// The dataset is not a usable X-ray image (missing geometry, compressed, several frames…).
    #[error(transparent)]
    Image(#[from] XrayIoError),
    /// The transfer syntax is not one of [`TRANSFER_SYNTAXES`].
    #[error("{origin}: transfer syntax {uid} is not supported (native little endian only)")]
    TransferSyntax {
        /// Where the dataset came from.
        origin: String,
        /// Its UID.
        uid: String,
    },
}

impl DicomError {
    /// The C-STORE-RSP status this failure is answered with.
    #[must_use]
    pub fn status(&self) -> StoreStatus {
        match self {
            DicomError::UnsupportedSopClass { .. } => StoreStatus::SopClassNotSupported,
            DicomError::TooLarge { .. } => StoreStatus::OutOfResources,
            DicomError::Mismatch { .. } => StoreStatus::DataSetMismatch,
            DicomError::Unreadable { .. } | DicomError::TransferSyntax { .. } => StoreStatus::CannotUnderstand,
            DicomError::Image(_) => StoreStatus::NotAnXray,
        }
    }
}

impl DicomError {
    /// A short account of the problem without the origin, for a C-STORE-RSP `ErrorComment`
    /// (a LO of at most 64 characters: the tag and the problem come first).
    #[must_use]
    pub fn comment(&self) -> String {
        match self {
            DicomError::UnsupportedSopClass { uid, .. } => format!("SOP class {uid} is not accepted"),
            DicomError::TooLarge { len, .. } => format!("dataset of {len} bytes is too large"),
            DicomError::Unreadable { reason, .. } => format!("dataset does not parse: {reason}"),
            DicomError::Mismatch { what, .. } => format!("{what} differs from the command's"),
            DicomError::Image(XrayIoError::Dicom { reason, .. }) => reason.clone(),
            DicomError::Image(e) => e.to_string(),
            DicomError::TransferSyntax { uid, .. } => format!("transfer syntax {uid} is not supported"),
        }
    }
}

/// One X-ray image received (C-STORE) or picked up (folder), with what the geometry tags said.
#[derive(Clone, Debug, PartialEq)]
pub struct ReceivedImage {
    /// Its SOP class UID.
    pub sop_class_uid: String,
    /// Its SOP instance UID.
    pub sop_instance_uid: String,
    /// The pixels, the detector geometry (SID, pitch, rows × columns) and the positioner
    /// angles.
    pub xray: ImagingXray,
    /// DistanceSourceToPatient (0018,1111), mm, when present.
    pub sod_mm: Option<f64>,
}

fn text(obj: &InMemDicomObject, t: Tag) -> Option<String> {
    obj.element_opt(t)
        .ok()
        .flatten()
        .and_then(|e| {
            e.to_str()
                .ok()
                .map(|s| s.trim_end_matches(['\0', ' ']).trim().to_owned())
        })
        .filter(|s| !s.is_empty())
}

fn float(obj: &InMemDicomObject, t: Tag) -> Option<Vec<f64>> {
    obj.element_opt(t)
        .ok()
        .flatten()
        .and_then(|e| e.to_multi_float64().ok())
        .filter(|v| !v.is_empty())
}

/// Reads a dataset (no file meta group) encoded in `transfer_syntax` into an image; `origin`
/// names it in errors. When the command gave the SOP class and instance UIDs they must match
/// the dataset's.
///
/// # Errors
/// [`DicomError`] (each maps to a C-STORE status with [`DicomError::status`]).
pub fn decode_dataset(
    bytes: &[u8],
    transfer_syntax: &str,
    origin: &str,
    command: Option<(&str, &str)>,
) -> Result<ReceivedImage, DicomError> {
    let ts_uid = transfer_syntax.trim_end_matches(['\0', ' ']);
    if bytes.len() > MAX_DATASET_LEN {
        return Err(DicomError::TooLarge {
            origin: origin.to_owned(),
            len: bytes.len(),
        });
    }
    let ts = match ts_uid {
        IMPLICIT_VR_LE => entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
        EXPLICIT_VR_LE => entries::EXPLICIT_VR_LITTLE_ENDIAN.erased(),
        _ => {
            return Err(DicomError::TransferSyntax {
                origin: origin.to_owned(),
                uid: ts_uid.to_owned(),
            });
        }
    };
    check_lengths(bytes, ts_uid == EXPLICIT_VR_LE).map_err(|reason| DicomError::Unreadable {
        origin: origin.to_owned(),
        reason,
    })?;
    let obj = InMemDicomObject::read_dataset_with_ts(bytes, &ts).map_err(|e| DicomError::Unreadable {
        origin: origin.to_owned(),
        reason: e.to_string(),
    })?;
    from_object(obj, ts_uid, origin, command)
}

/// Walks the element headers of a little-endian dataset and checks that no defined length runs
/// past the end of the bytes, before the parser sees them (the parser allocates a value's
/// length before reading it, so a forged 4 GiB length would otherwise be allocated).
/// Sequences and items are entered, other values skipped.
pub(crate) fn check_lengths(bytes: &[u8], explicit: bool) -> Result<(), String> {
    let mut at = 0usize;
    while at < bytes.len() {
        let rest = bytes.len() - at;
        if rest < 8 {
            return Err(format!("element header at byte {at} is truncated"));
        }
        let group = u16::from_le_bytes([bytes[at], bytes[at + 1]]);
        let element = u16::from_le_bytes([bytes[at + 2], bytes[at + 3]]);
        let (header, len, descend) = if group == 0xFFFE {
            // Item / delimiters: always tag + u32 length; an item's content is elements.
            let len = u32::from_le_bytes([bytes[at + 4], bytes[at + 5], bytes[at + 6], bytes[at + 7]]);
            (8usize, len, element == 0xE000)
        } else if explicit {
            let vr = [bytes[at + 4], bytes[at + 5]];
            let long = matches!(
                &vr,
                b"OB" | b"OD" | b"OF" | b"OL" | b"OV" | b"OW" | b"SQ" | b"SV" | b"UC" | b"UN" | b"UR" | b"UT" | b"UV"
            );
            if long {
                if rest < 12 {
                    return Err(format!("element ({group:04X},{element:04X}) header is truncated"));
                }
                let len = u32::from_le_bytes([bytes[at + 8], bytes[at + 9], bytes[at + 10], bytes[at + 11]]);
                (12, len, &vr == b"SQ")
            } else {
                (8, u32::from(u16::from_le_bytes([bytes[at + 6], bytes[at + 7]])), false)
            }
        } else {
            let len = u32::from_le_bytes([bytes[at + 4], bytes[at + 5], bytes[at + 6], bytes[at + 7]]);
            let sq = StandardDataDictionary
                .by_tag(Tag(group, element))
                .is_some_and(|e| e.vr().relaxed() == VR::SQ);
            (8, len, sq)
        };
        at += header;
        if len == u32::MAX {
            continue; // undefined length: the content (items or fragments) follows
        }
        let len = len as usize;
        if len > bytes.len() - at {
            return Err(format!(
                "element ({group:04X},{element:04X}) claims {len} bytes, {} are left",
                bytes.len() - at
            ));
        }
        if !descend {
            at += len;
        }
    }
    Ok(())
}

/// The geometry tags an Enhanced XA / XRF object carries in its functional groups rather than
/// at the top level.
const GEOMETRY_TAGS: [Tag; 6] = [
    tags::DISTANCE_SOURCE_TO_DETECTOR,
    tags::DISTANCE_SOURCE_TO_PATIENT,
    tags::IMAGER_PIXEL_SPACING,
    tags::PIXEL_SPACING,
    tags::POSITIONER_PRIMARY_ANGLE,
    tags::POSITIONER_SECONDARY_ANGLE,
];

/// Finds `t` in the items of `obj`'s sequences, depth first, at most `depth` levels down
/// (the first item of each sequence: the first frame of a per-frame group).
fn find_nested(obj: &InMemDicomObject, t: Tag, depth: u8) -> Option<dicom_object::mem::InMemElement> {
    if depth == 0 {
        return None;
    }
    for e in obj {
        if let Some(item) = e.items().and_then(<[InMemDicomObject]>::first) {
            if let Ok(Some(found)) = item.element_opt(t) {
                return Some(found.clone());
            }
            if let Some(found) = find_nested(item, t, depth - 1) {
                return Some(found);
            }
        }
    }
    None
}

/// Enhanced XA / XRF (and other multi-frame "enhanced" objects) keep the geometry in
/// SharedFunctionalGroupsSequence (5200,9229) or PerFrameFunctionalGroupsSequence (5200,9230);
/// copies each geometry tag that is not at the top level from there (shared groups first,
/// then the first frame's), and DistanceSourceToIsocenter (0018,9402) as the
/// DistanceSourceToPatient when that is absent.
fn hoist_functional_groups(obj: &mut InMemDicomObject) {
    let groups: Vec<InMemDicomObject> = [
        tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE,
        tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE,
    ]
    .iter()
    .filter_map(|t| obj.element_opt(*t).ok().flatten())
    .filter_map(|e| e.items().and_then(<[InMemDicomObject]>::first).cloned())
    .collect();
    if groups.is_empty() {
        return;
    }
    for t in GEOMETRY_TAGS {
        if obj.element_opt(t).ok().flatten().is_some() {
            continue;
        }
        if let Some(e) = groups.iter().find_map(|g| find_nested(g, t, 4)) {
            obj.put(e);
        }
    }
    if obj
        .element_opt(tags::DISTANCE_SOURCE_TO_PATIENT)
        .ok()
        .flatten()
        .is_none()
        && let Some(iso) = std::iter::once(&*obj)
            .chain(groups.iter())
            .find_map(|g| {
                g.element_opt(tags::DISTANCE_SOURCE_TO_ISOCENTER)
                    .ok()
                    .flatten()
                    .cloned()
                    .or_else(|| find_nested(g, tags::DISTANCE_SOURCE_TO_ISOCENTER, 4))
            })
            .and_then(|e| e.to_float64().ok())
    {
        obj.put(DataElement::new(
            tags::DISTANCE_SOURCE_TO_PATIENT,
            VR::DS,
            PrimitiveValue::from(format!("{iso}")),
        ));
    }
}

/// [`decode_dataset`] for a parsed object.
///
/// # Errors
/// As [`decode_dataset`].
pub fn from_object(
    mut obj: InMemDicomObject,
    transfer_syntax: &str,
    origin: &str,
    command: Option<(&str, &str)>,
) -> Result<ReceivedImage, DicomError> {
    let sop_class_uid = text(&obj, tags::SOP_CLASS_UID).unwrap_or_default();
    let sop_instance_uid = text(&obj, tags::SOP_INSTANCE_UID).unwrap_or_default();
    if let Some((class, instance)) = command {
        let (class, instance) = (
            class.trim_end_matches(['\0', ' ']),
            instance.trim_end_matches(['\0', ' ']),
        );
        for (what, dataset, command) in [
            ("SOP class UID", &sop_class_uid, class),
            ("SOP instance UID", &sop_instance_uid, instance),
        ] {
            if dataset != command {
                return Err(DicomError::Mismatch {
                    origin: origin.to_owned(),
                    what,
                    dataset: dataset.clone(),
                    command: command.to_owned(),
                });
            }
        }
    }
    if !is_supported_storage(&sop_class_uid) {
        return Err(DicomError::UnsupportedSopClass {
            origin: origin.to_owned(),
            uid: sop_class_uid,
        });
    }
    hoist_functional_groups(&mut obj);
    let sod_mm = float(&obj, tags::DISTANCE_SOURCE_TO_PATIENT)
        .and_then(|v| v.first().copied())
        .filter(|v| v.is_finite() && *v > 0.0);
    // PixelSpacing at the isocentre × magnification when the detector pitch is not sent.
    if float(&obj, tags::IMAGER_PIXEL_SPACING).is_none()
        && let (Some(ps), Some(sid), Some(sod)) = (
            float(&obj, tags::PIXEL_SPACING),
            float(&obj, tags::DISTANCE_SOURCE_TO_DETECTOR).and_then(|v| v.first().copied()),
            sod_mm,
        )
        && sid.is_finite()
        && sid > 0.0
    {
        let m = sid / sod;
        let vals: Vec<String> = ps.iter().map(|p| format!("{:.10}", p * m)).collect();
        obj.put(DataElement::new(
            tags::IMAGER_PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::Strs(vals.into_iter().collect()),
        ));
    }
    let path: PathBuf = Path::new(origin).to_path_buf();
    let xray = xray_from_dataset(&obj, transfer_syntax, &path)?;
    Ok(ReceivedImage {
        sop_class_uid,
        sop_instance_uid,
        xray,
        sod_mm,
    })
}

#[cfg(test)]
pub(crate) mod test_data {
    //! Datasets for the tests: an XA image built with dicom-object.
    use dicom_core::smallvec::SmallVec;
    use dicom_core::value::PrimitiveValue;
    use dicom_core::{DataElement, Tag, VR};
    use dicom_dictionary_std::tags;
    use dicom_object::InMemDicomObject;

    /// A 6 × 4 16-bit XA image, pixel (u, v) = 100·v + u, SID 1020, SOD 700, pitch 0.194,
    /// angles −30.5 / 2.
    pub fn xa_object(sop_class: &str, instance: &str) -> InMemDicomObject {
        let s = |t: Tag, vr: VR, v: &str| DataElement::new(t, vr, PrimitiveValue::from(v));
        let us = |t: Tag, v: u16| DataElement::new(t, VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
        let pixels: Vec<u16> = (0..4u16).flat_map(|v| (0..6u16).map(move |u| 100 * v + u)).collect();
        InMemDicomObject::from_element_iter([
            s(tags::SOP_CLASS_UID, VR::UI, sop_class),
            s(tags::SOP_INSTANCE_UID, VR::UI, instance),
            s(tags::MODALITY, VR::CS, "XA"),
            s(tags::DISTANCE_SOURCE_TO_DETECTOR, VR::DS, "1020"),
            s(tags::DISTANCE_SOURCE_TO_PATIENT, VR::DS, "700"),
            DataElement::new(
                tags::IMAGER_PIXEL_SPACING,
                VR::DS,
                PrimitiveValue::Strs(SmallVec::from_vec(vec!["0.194".into(), "0.194".into()])),
            ),
            s(tags::POSITIONER_PRIMARY_ANGLE, VR::DS, "-30.5"),
            s(tags::POSITIONER_SECONDARY_ANGLE, VR::DS, "2"),
            us(tags::SAMPLES_PER_PIXEL, 1),
            s(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
            us(tags::ROWS, 4),
            us(tags::COLUMNS, 6),
            us(tags::BITS_ALLOCATED, 16),
            us(tags::BITS_STORED, 16),
            us(tags::HIGH_BIT, 15),
            us(tags::PIXEL_REPRESENTATION, 0),
            DataElement::new(
                tags::PIXEL_DATA,
                VR::OW,
                PrimitiveValue::U16(SmallVec::from_vec(pixels)),
            ),
        ])
    }

    /// The object's dataset bytes in Explicit VR Little Endian.
    pub fn dataset_bytes(obj: &InMemDicomObject) -> Vec<u8> {
        let mut out = Vec::new();
        obj.write_dataset_with_ts(
            &mut out,
            &dicom_transfer_syntax_registry::entries::EXPLICIT_VR_LITTLE_ENDIAN.erased(),
        )
        .expect("writes");
        out
    }
}

#[cfg(test)]
mod tests {
    use dicom_dictionary_std::tags;
    use proptest::prelude::*;

    use super::test_data::{dataset_bytes, xa_object};
    use super::{DicomError, EXPLICIT_VR_LE, StoreStatus, XA_IMAGE_STORAGE, decode_dataset};

    #[test]
    fn an_xa_dataset_gives_its_geometry_and_pixels() {
        let bytes = dataset_bytes(&xa_object(XA_IMAGE_STORAGE, "2.25.5"));
        let r = decode_dataset(&bytes, EXPLICIT_VR_LE, "test", Some((XA_IMAGE_STORAGE, "2.25.5"))).expect("decodes");
        assert_eq!(r.sop_instance_uid, "2.25.5");
        assert_eq!(r.sod_mm, Some(700.0));
        let g = r.xray.geometry;
        assert_eq!((g.width, g.height, g.pixel_mm, g.sdd_mm), (6, 4, 0.194, 1020.0));
        assert_eq!(r.xray.image.pixels[2 * 6 + 5], 205.0);
        let a = r.xray.metadata.positioner.expect("angles");
        assert_eq!((a.primary_deg, a.secondary_deg), (-30.5, 2.0));
    }

    #[test]
    fn pixel_spacing_times_magnification_stands_in_for_the_detector_pitch() {
        let mut obj = xa_object(XA_IMAGE_STORAGE, "2.25.5");
        obj.remove_element(tags::IMAGER_PIXEL_SPACING);
        obj.put(dicom_core::DataElement::new(
            tags::PIXEL_SPACING,
            dicom_core::VR::DS,
            dicom_core::value::PrimitiveValue::from("0.1"),
        ));
        let r = decode_dataset(&dataset_bytes(&obj), EXPLICIT_VR_LE, "t", None).expect("decodes");
        assert!((r.xray.geometry.pixel_mm - 0.1 * 1020.0 / 700.0).abs() < 1e-9);
    }

    #[test]
    fn bad_datasets_map_to_refusal_statuses() {
        let ct = dataset_bytes(&xa_object("1.2.840.10008.5.1.4.1.1.2", "2.25.5"));
        let e = decode_dataset(&ct, EXPLICIT_VR_LE, "t", None).expect_err("CT refused");
        assert!(matches!(e, DicomError::UnsupportedSopClass { .. }), "{e}");
        assert_eq!(e.status(), StoreStatus::SopClassNotSupported);
        assert_eq!(e.status().code(), 0x0122);

        let mut obj = xa_object(XA_IMAGE_STORAGE, "2.25.5");
        obj.remove_element(tags::DISTANCE_SOURCE_TO_DETECTOR);
        let e = decode_dataset(&dataset_bytes(&obj), EXPLICIT_VR_LE, "c-store/2.25.5", None).expect_err("no SID");
        assert_eq!(e.status(), StoreStatus::NotAnXray);
        assert!(e.to_string().contains("DistanceSourceToDetector"), "{e}");
        assert!(e.to_string().contains("c-store/2.25.5"), "{e}");

        let e = decode_dataset(&[1, 2, 3], EXPLICIT_VR_LE, "t", None).expect_err("junk");
        assert_eq!(e.status(), StoreStatus::CannotUnderstand, "{e}");

        let bytes = dataset_bytes(&xa_object(XA_IMAGE_STORAGE, "2.25.5"));
        let e = decode_dataset(&bytes, EXPLICIT_VR_LE, "t", Some((XA_IMAGE_STORAGE, "2.25.6"))).expect_err("mismatch");
        assert_eq!(e.status(), StoreStatus::DataSetMismatch);
        let e = decode_dataset(&bytes, "1.2.840.10008.1.2.4.50", "t", None).expect_err("jpeg");
        assert_eq!(e.status(), StoreStatus::CannotUnderstand);
    }

    #[test]
    fn every_accepted_storage_class_decodes() {
        for (uid, name) in super::STORAGE_SOP_CLASSES {
            let bytes = dataset_bytes(&xa_object(uid, "2.25.5"));
            let r = decode_dataset(&bytes, EXPLICIT_VR_LE, "t", Some((uid, "2.25.5")));
            assert!(r.is_ok(), "{name}: {r:?}");
            let r = decode_dataset(&bytes, EXPLICIT_VR_LE, "t", None).expect("decodes");
            assert_eq!(r.sop_class_uid, *uid);
        }
    }

    #[test]
    fn enhanced_xa_geometry_is_read_from_the_functional_groups() {
        use dicom_core::value::{DataSetSequence, PrimitiveValue};
        use dicom_core::{DataElement, VR};
        use dicom_object::InMemDicomObject;
        let enhanced = "1.2.840.10008.5.1.4.1.1.12.1.1";
        let mut obj = xa_object(enhanced, "2.25.6");
        for t in [
            tags::DISTANCE_SOURCE_TO_DETECTOR,
            tags::DISTANCE_SOURCE_TO_PATIENT,
            tags::IMAGER_PIXEL_SPACING,
            tags::POSITIONER_PRIMARY_ANGLE,
            tags::POSITIONER_SECONDARY_ANGLE,
        ] {
            obj.remove_element(t);
        }
        let ds = |t, v: &str| DataElement::new(t, VR::DS, PrimitiveValue::from(v));
        let seq = |t, item: InMemDicomObject| DataElement::new(t, VR::SQ, DataSetSequence::from(vec![item]));
        let geometry = InMemDicomObject::from_element_iter([
            ds(tags::DISTANCE_SOURCE_TO_DETECTOR, "1100"),
            DataElement::new(
                tags::DISTANCE_SOURCE_TO_ISOCENTER,
                VR::FL,
                PrimitiveValue::from(750.0f32),
            ),
        ]);
        let measures = InMemDicomObject::from_element_iter([DataElement::new(
            tags::IMAGER_PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::Strs(dicom_core::smallvec::SmallVec::from_vec(vec![
                "0.3".into(),
                "0.3".into(),
            ])),
        )]);
        let shared = InMemDicomObject::from_element_iter([
            seq(tags::X_RAY_GEOMETRY_SEQUENCE, geometry),
            seq(tags::PIXEL_MEASURES_SEQUENCE, measures),
        ]);
        let positioner = InMemDicomObject::from_element_iter([
            ds(tags::POSITIONER_PRIMARY_ANGLE, "12.5"),
            ds(tags::POSITIONER_SECONDARY_ANGLE, "-3"),
        ]);
        let frame = InMemDicomObject::from_element_iter([seq(tags::POSITIONER_POSITION_SEQUENCE, positioner)]);
        obj.put(seq(tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE, shared));
        obj.put(seq(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE, frame));
        obj.put(DataElement::new(
            tags::NUMBER_OF_FRAMES,
            VR::IS,
            PrimitiveValue::from("1"),
        ));
        let bytes = dataset_bytes(&obj);
        let r = decode_dataset(&bytes, EXPLICIT_VR_LE, "t", None).expect("decodes");
        let g = r.xray.geometry;
        assert_eq!((g.sdd_mm, g.pixel_mm), (1100.0, 0.3));
        assert_eq!(r.sod_mm, Some(750.0));
        let a = r.xray.metadata.positioner.expect("angles");
        assert_eq!((a.primary_deg, a.secondary_deg), (12.5, -3.0));
        // In Implicit VR too (our length pre-check descends into the sequences by dictionary).
        let mut implicit = Vec::new();
        obj.write_dataset_with_ts(
            &mut implicit,
            &dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
        )
        .expect("writes");
        let r = decode_dataset(&implicit, super::IMPLICIT_VR_LE, "t", None).expect("decodes implicit");
        assert_eq!(r.xray.geometry.sdd_mm, 1100.0);
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 500, ..ProptestConfig::default() })]
        #[test]
        fn fuzz_dicom_dataset_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = decode_dataset(&bytes, EXPLICIT_VR_LE, "fuzz", None);
            let _ = decode_dataset(&bytes, super::IMPLICIT_VR_LE, "fuzz", None);
        }

        #[test]
        fn fuzz_dicom_dataset_mutated_never_panics(at in 0usize..10_000, v in any::<u8>(), cut in 0usize..400) {
            let mut b = dataset_bytes(&xa_object(XA_IMAGE_STORAGE, "2.25.5"));
            let n = b.len();
            b[at % n] = v;
            b.truncate(n - cut % n);
            let _ = decode_dataset(&b, EXPLICIT_VR_LE, "fuzz", None);
        }
    }
}
