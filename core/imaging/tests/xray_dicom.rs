//! X-ray DICOM: the Secondary Capture writer round trip, files built attribute by attribute as
//! a C-arm would send them (8/16-bit, signed, BitsStored < BitsAllocated, implicit VR, rescale),
//! and the errors for what cannot be read.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use dicom_core::smallvec::SmallVec;
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, Tag, VR};
use dicom_object::{FileMetaTableBuilder, InMemDicomObject};
use foramen_imaging::xray_io::{
    PixelMeaning, PositionerAngles, XrayImage, XrayIoError, XrayMetadata, read_xray, sidecar_path, write_xray,
};
use foramen_imaging::{CarmGeometry, Image};

fn tmp(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("xray_dicom");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!(
        "{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

fn image(values: PixelMeaning, w: usize, h: usize, f: impl Fn(usize) -> f32) -> XrayImage {
    XrayImage {
        image: Image::from_pixels(w, h, (0..w * h).map(f).collect()).unwrap(),
        geometry: CarmGeometry::centred(w, h, 0.776, 1020.0),
        metadata: XrayMetadata {
            values,
            photons_per_pixel: None,
            positioner: Some(PositionerAngles {
                primary_deg: 21.5,
                secondary_deg: -4.0,
            }),
            description: Some("simulated view 1".into()),
        },
    }
}

#[test]
fn secondary_capture_round_trips() {
    // Counts: exact.
    let counts = image(PixelMeaning::Intensity, 31, 17, |i| ((i * 2971) % 65536) as f32);
    let p = tmp("counts.dcm");
    write_xray(&p, &counts).unwrap();
    assert!(!sidecar_path(&p).exists(), "DICOM has no sidecar");
    assert_eq!(read_xray(&p).unwrap(), counts);

    // A line integral: quantised over its range, meaning and description kept.
    let li = image(PixelMeaning::LineIntegral, 40, 24, |i| {
        (i as f32 * 0.123).cos() * 3.0 + 3.5
    });
    let p = tmp("li.dicom");
    write_xray(&p, &li).unwrap();
    let back = read_xray(&p).unwrap();
    assert_eq!(back.geometry, li.geometry);
    assert_eq!(back.metadata, li.metadata);
    let step = 6.0 / 65535.0;
    let worst = li
        .image
        .pixels
        .iter()
        .zip(&back.image.pixels)
        .map(|(a, b)| f64::from((a - b).abs()))
        .fold(0.0, f64::max);
    eprintln!("DICOM quantisation: largest error {worst:.3e} (step {step:.3e})");
    assert!(worst <= 0.51 * step + 1e-6, "{worst}");

    // The same image gives the same bytes (UIDs from a hash, no clock).
    let q = tmp("li-again.dcm");
    write_xray(&q, &li).unwrap();
    assert_eq!(std::fs::read(&p).unwrap(), std::fs::read(&q).unwrap());
    // It is a Secondary Capture with the geometry attributes.
    let obj = dicom_object::open_file(&p).unwrap();
    let text = |g, e| obj.element(Tag(g, e)).unwrap().to_str().unwrap().trim().to_owned();
    assert_eq!(text(0x0008, 0x0016), "1.2.840.10008.5.1.4.1.1.7");
    assert_eq!(text(0x0008, 0x0064), "SYN");
    assert_eq!(text(0x0018, 0x1110), "1020");
    assert!(text(0x0008, 0x0018).starts_with("2.25."));
    assert!(text(0x0008, 0x0018).len() <= 64);
}

#[test]
fn writer_refuses_what_dicom_cannot_say() {
    let mut x = image(PixelMeaning::Intensity, 8, 8, |_| 1.0);
    x.geometry.cu += 0.5;
    let e = write_xray(tmp("off.dcm"), &x).unwrap_err();
    assert!(
        matches!(e, XrayIoError::BadImage { .. }) && e.to_string().contains("principal point"),
        "{e}"
    );
    let mut x = image(PixelMeaning::Intensity, 8, 8, |_| 1.0);
    x.image.pixels[3] = f32::NAN;
    assert!(matches!(
        write_xray(tmp("nan.dcm"), &x).unwrap_err(),
        XrayIoError::NonFinite { .. }
    ));
}

/// The attributes of a typical uncompressed XA frame; `edit` may change or remove any.
fn xa_elements(rows: u16, cols: u16) -> Vec<DataElement<InMemDicomObject>> {
    let s = |g, e, vr, v: &str| DataElement::new(Tag(g, e), vr, PrimitiveValue::from(v));
    let us = |g, e, v: u16| DataElement::new(Tag(g, e), VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    vec![
        s(0x0008, 0x0016, VR::UI, "1.2.840.10008.5.1.4.1.1.12.1"),
        s(0x0008, 0x0018, VR::UI, "1.2.3.4.5"),
        s(0x0008, 0x0060, VR::CS, "XA"),
        s(0x0018, 0x1110, VR::DS, "1150"),
        DataElement::new(
            Tag(0x0018, 0x1164),
            VR::DS,
            PrimitiveValue::Strs(SmallVec::from_vec(vec!["0.154".to_owned(), "0.154".to_owned()])),
        ),
        s(0x0018, 0x1510, VR::DS, "-30.5"),
        s(0x0018, 0x1511, VR::DS, "2.0"),
        us(0x0028, 0x0002, 1),
        s(0x0028, 0x0004, VR::CS, "MONOCHROME2"),
        us(0x0028, 0x0010, rows),
        us(0x0028, 0x0011, cols),
        us(0x0028, 0x0100, 16),
        us(0x0028, 0x0101, 12),
        us(0x0028, 0x0102, 11),
        us(0x0028, 0x0103, 0),
    ]
}

fn write_dataset(
    elements: Vec<DataElement<InMemDicomObject>>,
    pixel: PrimitiveValue,
    ts: &str,
    edit: impl FnOnce(&mut InMemDicomObject),
) -> PathBuf {
    let mut obj = InMemDicomObject::from_element_iter(elements);
    obj.put(DataElement::new(Tag(0x7FE0, 0x0010), VR::OW, pixel));
    edit(&mut obj);
    let file = obj.with_meta(FileMetaTableBuilder::new().transfer_syntax(ts)).unwrap();
    let p = tmp("xa.dcm");
    file.write_to_file(&p).unwrap();
    p
}

const EXPLICIT: &str = "1.2.840.10008.1.2.1";
const IMPLICIT: &str = "1.2.840.10008.1.2";

#[test]
fn c_arm_style_files_are_read() {
    // 16 bits allocated, 12 stored: the high nibble is masked off.
    let words: Vec<u16> = (0..12u16).map(|i| 0xF000 | (i * 300)).collect();
    let p = write_dataset(
        xa_elements(3, 4),
        PrimitiveValue::U16(SmallVec::from_vec(words)),
        EXPLICIT,
        |_| {},
    );
    let x = read_xray(&p).unwrap();
    assert_eq!((x.image.width, x.image.height), (4, 3));
    assert_eq!(x.image.get(1, 0), Some(300.0));
    assert_eq!(x.image.get(3, 2), Some(3300.0));
    assert_eq!(x.geometry, CarmGeometry::centred(4, 3, 0.154, 1150.0));
    assert_eq!(
        x.metadata,
        XrayMetadata {
            values: PixelMeaning::Intensity,
            photons_per_pixel: None,
            positioner: Some(PositionerAngles {
                primary_deg: -30.5,
                secondary_deg: 2.0
            }),
            description: None,
        }
    );

    // Signed 12-bit in implicit VR with a rescale: −1 stored as 0xFFF.
    let words: Vec<u16> = vec![0x0FFF, 0x0001, 0x0800, 0x07FF, 0, 0];
    let p = write_dataset(
        xa_elements(2, 3),
        PrimitiveValue::U16(SmallVec::from_vec(words)),
        IMPLICIT,
        |o| {
            o.put(DataElement::new(
                Tag(0x0028, 0x0103),
                VR::US,
                PrimitiveValue::U16(SmallVec::from_elem(1, 1)),
            ));
            o.put(DataElement::new(
                Tag(0x0028, 0x1053),
                VR::DS,
                PrimitiveValue::from("0.5"),
            ));
            o.put(DataElement::new(
                Tag(0x0028, 0x1052),
                VR::DS,
                PrimitiveValue::from("10"),
            ));
        },
    );
    let x = read_xray(&p).unwrap();
    assert_eq!(x.image.pixels, vec![9.5, 10.5, -1014.0, 1033.5, 10.0, 10.0]);

    // 8 bits, an odd pixel count (the value is padded to an even length).
    let mut el = xa_elements(1, 5);
    el.retain(|e| ![Tag(0x0028, 0x0100), Tag(0x0028, 0x0101), Tag(0x0028, 0x0102)].contains(&e.header().tag));
    let us = |e, v| DataElement::new(Tag(0x0028, e), VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    el.extend([us(0x0100, 8), us(0x0101, 8), us(0x0102, 7)]);
    let p = write_dataset(
        el,
        PrimitiveValue::U8(SmallVec::from_vec(vec![0, 1, 2, 200, 255, 0])),
        EXPLICIT,
        |o| {
            o.put(DataElement::new(
                Tag(0x7FE0, 0x0010),
                VR::OB,
                PrimitiveValue::U8(SmallVec::from_vec(vec![0, 1, 2, 200, 255, 0])),
            ));
        },
    );
    assert_eq!(read_xray(&p).unwrap().image.pixels, vec![0.0, 1.0, 2.0, 200.0, 255.0]);
}

#[test]
fn unreadable_dicom_files_are_clear_errors() {
    let px = || PrimitiveValue::U16(SmallVec::from_vec(vec![0u16; 12]));
    let remove = |t: Tag| {
        move |o: &mut InMemDicomObject| {
            o.remove_element(t);
        }
    };
    let set = |t: Tag, vr: VR, v: &'static str| {
        move |o: &mut InMemDicomObject| {
            o.put(DataElement::new(t, vr, PrimitiveValue::from(v)));
        }
    };
    type Edit = Box<dyn FnOnce(&mut InMemDicomObject)>;
    let cases: Vec<(&str, Edit, &str)> = vec![
        (
            "no SDD",
            Box::new(remove(Tag(0x0018, 0x1110))),
            "DistanceSourceToDetector",
        ),
        ("no pitch", Box::new(remove(Tag(0x0018, 0x1164))), "ImagerPixelSpacing"),
        (
            "anisotropic",
            Box::new(set(Tag(0x0018, 0x1164), VR::DS, "0.154\\0.2")),
            "isotropic",
        ),
        (
            "RGB",
            Box::new(|o: &mut InMemDicomObject| {
                o.put(DataElement::new(
                    Tag(0x0028, 0x0002),
                    VR::US,
                    PrimitiveValue::U16(SmallVec::from_elem(3, 1)),
                ));
            }),
            "samples per pixel",
        ),
        (
            "palette",
            Box::new(set(Tag(0x0028, 0x0004), VR::CS, "PALETTE COLOR")),
            "PhotometricInterpretation",
        ),
        ("frames", Box::new(set(Tag(0x0028, 0x0008), VR::IS, "2")), "frames"),
        ("no rows", Box::new(remove(Tag(0x0028, 0x0010))), "Rows"),
        (
            "32 bits",
            Box::new(|o: &mut InMemDicomObject| {
                o.put(DataElement::new(
                    Tag(0x0028, 0x0100),
                    VR::US,
                    PrimitiveValue::U16(SmallVec::from_elem(32, 1)),
                ));
            }),
            "BitsAllocated",
        ),
        (
            "short pixel data",
            Box::new(|o: &mut InMemDicomObject| {
                o.put(DataElement::new(
                    Tag(0x7FE0, 0x0010),
                    VR::OW,
                    PrimitiveValue::U16(SmallVec::from_vec(vec![0u16; 5])),
                ));
            }),
            "PixelData has 10 bytes",
        ),
        ("no pixel data", Box::new(remove(Tag(0x7FE0, 0x0010))), "PixelData"),
    ];
    for (what, edit, needle) in cases {
        let p = write_dataset(xa_elements(3, 4), px(), EXPLICIT, edit);
        let e = read_xray(&p).unwrap_err();
        let text = e.to_string();
        eprintln!("{what}: {text}");
        assert!(matches!(e, XrayIoError::Dicom { .. }), "{what}: {e:?}");
        assert!(text.contains(needle) && text.contains("xa.dcm"), "{what}: {text}");
    }
    // Not DICOM, and a good file cut short.
    let p = tmp("junk.dcm");
    std::fs::write(&p, b"this is not a DICOM file").unwrap();
    let e = read_xray(&p).unwrap_err();
    assert!(
        matches!(e, XrayIoError::Dicom { .. }) && e.to_string().contains("junk.dcm"),
        "{e}"
    );
    let good = write_dataset(xa_elements(3, 4), px(), EXPLICIT, |_| {});
    let bytes = std::fs::read(&good).unwrap();
    for cut in [100, bytes.len() - 7] {
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let e = read_xray(&p).unwrap_err();
        assert!(matches!(e, XrayIoError::Dicom { .. }), "cut at {cut}: {e:?}");
    }
    let missing = tmp("missing.dcm");
    assert!(matches!(read_xray(&missing).unwrap_err(), XrayIoError::Dicom { .. }));
}
