//! X-ray image files: PNG and npy round trips with their sidecars, files built byte by byte as
//! numpy writes them, and every kind of corrupt or inconsistent file.

use std::path::PathBuf;
use std::sync::atomic::{AtomicUsize, Ordering};

use foramen_imaging::xray_io::{
    NpyDtype, PixelMeaning, PositionerAngles, XrayImage, XrayIoError, XrayMetadata, read_npy, read_xray, sidecar_path,
    write_xray, write_xray_with,
};
use foramen_imaging::{CarmGeometry, Image};

fn tmp(name: &str) -> PathBuf {
    static N: AtomicUsize = AtomicUsize::new(0);
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("xray_io");
    std::fs::create_dir_all(&dir).unwrap();
    dir.join(format!(
        "{}-{}-{name}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    ))
}

fn geometry(w: usize, h: usize) -> CarmGeometry {
    CarmGeometry {
        width: w,
        height: h,
        pixel_mm: 0.776,
        sdd_mm: 1020.0,
        cu: 20.25,
        cv: 11.5,
    }
}

/// A line-integral image with fractional values.
fn line_integral(w: usize, h: usize) -> XrayImage {
    let pixels = (0..w * h).map(|i| (i as f32 * 0.37).sin().abs() * 4.0 + 0.01).collect();
    XrayImage {
        image: Image::from_pixels(w, h, pixels).unwrap(),
        geometry: geometry(w, h),
        metadata: XrayMetadata {
            values: PixelMeaning::LineIntegral,
            photons_per_pixel: None,
            positioner: Some(PositionerAngles {
                primary_deg: -22.5,
                secondary_deg: 3.0,
            }),
            description: Some("foramen drr".into()),
        },
    }
}

/// A counts image (integers up to 65535).
fn counts(w: usize, h: usize) -> XrayImage {
    let pixels = (0..w * h).map(|i| ((i * 7919) % 65536) as f32).collect();
    XrayImage {
        image: Image::from_pixels(w, h, pixels).unwrap(),
        geometry: geometry(w, h),
        metadata: XrayMetadata {
            values: PixelMeaning::Intensity,
            photons_per_pixel: Some(2000.0),
            positioner: None,
            description: None,
        },
    }
}

#[test]
fn npy_round_trips_exactly() {
    let x = line_integral(37, 23);
    for dtype in [NpyDtype::F4, NpyDtype::F8] {
        let p = tmp("li.npy");
        write_xray_with(&p, &x, dtype).unwrap();
        assert_eq!(read_xray(&p).unwrap(), x, "{dtype:?}");
        // The header is padded to 64 bytes, as numpy does.
        let bytes = std::fs::read(&p).unwrap();
        let hlen = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + hlen) % 64, 0);
        assert_eq!(
            bytes.len(),
            10 + hlen + 37 * 23 * if dtype == NpyDtype::F4 { 4 } else { 8 }
        );
    }
    let c = counts(16, 9);
    let p = tmp("c.npy");
    write_xray_with(&p, &c, NpyDtype::U2).unwrap();
    assert_eq!(read_xray(&p).unwrap(), c);
    // '<u2' refuses what it cannot hold.
    let e = write_xray_with(tmp("bad.npy"), &x, NpyDtype::U2).unwrap_err();
    assert!(matches!(e, XrayIoError::Unrepresentable { u: 0, v: 0, .. }), "{e}");
}

#[test]
fn png_round_trips() {
    // Integer counts are stored as they are: exact.
    let c = counts(33, 20);
    let p = tmp("c.png");
    write_xray(&p, &c).unwrap();
    assert_eq!(read_xray(&p).unwrap(), c);
    let side: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(sidecar_path(&p)).unwrap()).unwrap();
    assert_eq!(side["png_scale"]["scale"], 1.0);
    assert_eq!(side["values"], "intensity");
    assert_eq!(side["photons_per_pixel"], 2000.0);

    // Fractional values are quantised onto 0..=65535 over their range.
    let x = line_integral(40, 25);
    let p = tmp("li.png");
    write_xray(&p, &x).unwrap();
    let back = read_xray(&p).unwrap();
    assert_eq!(back.geometry, x.geometry);
    assert_eq!(back.metadata, x.metadata);
    let (lo, hi) = x
        .image
        .pixels
        .iter()
        .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
    let step = f64::from(hi - lo) / 65535.0;
    let worst = x
        .image
        .pixels
        .iter()
        .zip(&back.image.pixels)
        .map(|(a, b)| f64::from((a - b).abs()))
        .fold(0.0, f64::max);
    eprintln!("PNG quantisation: largest error {worst:.3e} (step {step:.3e})");
    assert!(worst <= 0.5 * step + 1e-6, "{worst} vs {step}");
    let side: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(sidecar_path(&p)).unwrap()).unwrap();
    assert_eq!(side["format"], "foramen-xray");
    assert_eq!(side["values"], "line_integral");
    assert_eq!(side["positioner"]["primary_deg"], -22.5);
}

/// An npy file as numpy 1.x writes it: version 1.0, header padded with spaces to a multiple of
/// 64 bytes and ended by '\n'.
fn numpy_bytes(descr: &str, shape: &str, fortran: bool, data: &[u8]) -> Vec<u8> {
    let mut header = format!(
        "{{'descr': '{descr}', 'fortran_order': {}, 'shape': {shape}, }}",
        if fortran { "True" } else { "False" }
    );
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    out.extend_from_slice(data);
    out
}

/// Says whether an error is the expected kind.
type Check = fn(&XrayIoError) -> bool;

fn f4(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

#[test]
fn numpy_files_are_read() {
    // np.arange(6, dtype='<f4').reshape(2, 3): rows first.
    let p = tmp("np.npy");
    std::fs::write(
        &p,
        numpy_bytes("<f4", "(2, 3)", false, &f4(&[0.0, 1.0, 2.0, 3.0, 4.0, 5.0])),
    )
    .unwrap();
    let img = read_npy(&p).unwrap();
    assert_eq!((img.width, img.height), (3, 2));
    assert_eq!(img.get(2, 0), Some(2.0));
    assert_eq!(img.get(0, 1), Some(3.0));
    // Version 2.0 (4-byte header length).
    let header = "{'descr': '<u2', 'fortran_order': False, 'shape': (1, 2), }\n";
    let mut v2 = b"\x93NUMPY\x02\x00".to_vec();
    v2.extend_from_slice(&(header.len() as u32).to_le_bytes());
    v2.extend_from_slice(header.as_bytes());
    v2.extend_from_slice(&[7, 0, 0, 1]);
    std::fs::write(&p, v2).unwrap();
    assert_eq!(read_npy(&p).unwrap().pixels, vec![7.0, 256.0]);
}

fn write_sidecar(image: &std::path::Path, w: usize, h: usize, edit: impl FnOnce(&mut serde_json::Value)) {
    let mut v = serde_json::json!({
        "format": "foramen-xray",
        "version": 1,
        "width": w,
        "height": h,
        "pixel_mm": 0.5,
        "sdd_mm": 1000.0,
        "principal_point_px": [1.0, 0.5],
        "values": "line_integral"
    });
    edit(&mut v);
    std::fs::write(sidecar_path(image), serde_json::to_string(&v).unwrap()).unwrap();
}

fn err_for(bytes: Vec<u8>, edit: impl FnOnce(&mut serde_json::Value)) -> (XrayIoError, String) {
    let p = tmp("case.npy");
    std::fs::write(&p, bytes).unwrap();
    write_sidecar(&p, 3, 2, edit);
    let e = read_xray(&p).unwrap_err();
    let text = e.to_string();
    (e, text)
}

#[test]
fn corrupt_npy_files_are_clear_errors() {
    let good = f4(&[0.0; 6]);
    let cases: Vec<(&str, Vec<u8>, Check)> = vec![
        ("bad magic", b"not an npy file at all".to_vec(), |e| {
            matches!(e, XrayIoError::NpyHeader { .. })
        }),
        ("empty", Vec::new(), |e| matches!(e, XrayIoError::NpyHeader { .. })),
        (
            "version 9",
            {
                let mut b = numpy_bytes("<f4", "(2, 3)", false, &good);
                b[6] = 9;
                b
            },
            |e| matches!(e, XrayIoError::NpyHeader { .. }),
        ),
        (
            "header past the end",
            numpy_bytes("<f4", "(2, 3)", false, &good)[..40].to_vec(),
            |e| matches!(e, XrayIoError::NpyHeader { .. }),
        ),
        ("int32", numpy_bytes("<i4", "(2, 3)", false, &good), |e| {
            matches!(e, XrayIoError::NpyDtype { .. })
        }),
        ("big-endian", numpy_bytes(">f4", "(2, 3)", false, &good), |e| {
            matches!(e, XrayIoError::NpyDtype { .. })
        }),
        ("3-D", numpy_bytes("<f4", "(1, 2, 3)", false, &good), |e| {
            matches!(e, XrayIoError::NpyShape { .. })
        }),
        ("1-D", numpy_bytes("<f4", "(6,)", false, &good), |e| {
            matches!(e, XrayIoError::NpyShape { .. })
        }),
        ("Fortran order", numpy_bytes("<f4", "(2, 3)", true, &good), |e| {
            matches!(e, XrayIoError::NpyShape { .. })
        }),
        ("empty array", numpy_bytes("<f4", "(0, 3)", false, &[]), |e| {
            matches!(e, XrayIoError::NpyShape { .. })
        }),
        (
            "huge shape",
            numpy_bytes("<f4", "(18446744073709551615, 3)", false, &good),
            |e| matches!(e, XrayIoError::NpyShape { .. }),
        ),
        (
            "truncated data",
            numpy_bytes("<f4", "(2, 3)", false, &good[..20]),
            |e| {
                matches!(
                    e,
                    XrayIoError::DataLength {
                        expected: 24,
                        found: 20,
                        ..
                    }
                )
            },
        ),
        (
            "trailing data",
            numpy_bytes("<f4", "(2, 3)", false, &f4(&[0.0; 7])),
            |e| matches!(e, XrayIoError::DataLength { .. }),
        ),
        (
            "NaN",
            numpy_bytes("<f4", "(2, 3)", false, &f4(&[0.0, 1.0, 2.0, 3.0, f32::NAN, 5.0])),
            |e| matches!(e, XrayIoError::NonFinite { u: 1, v: 1, .. }),
        ),
        (
            "infinity in f8",
            numpy_bytes("<f8", "(2, 3)", false, &{
                let mut b: Vec<u8> = [0.0f64; 6].iter().flat_map(|v| v.to_le_bytes()).collect();
                b[8..16].copy_from_slice(&1e300f64.to_le_bytes());
                b
            }),
            |e| matches!(e, XrayIoError::NonFinite { u: 1, v: 0, .. }),
        ),
        (
            "garbage header",
            {
                let mut b = numpy_bytes("<f4", "(2, 3)", false, &good);
                b[12] = b'#';
                b
            },
            |e| matches!(e, XrayIoError::NpyHeader { .. }),
        ),
    ];
    for (what, bytes, ok) in cases {
        let (e, text) = err_for(bytes, |_| {});
        assert!(ok(&e), "{what}: {e:?}");
        assert!(text.contains("case.npy"), "{what}: {text}");
        eprintln!("{what}: {text}");
    }
}

#[test]
fn bad_sidecars_are_clear_errors() {
    let good = numpy_bytes("<f4", "(2, 3)", false, &f4(&[0.0; 6]));
    type Edit = fn(&mut serde_json::Value);
    let cases: Vec<(&str, Edit, Check)> = vec![
        (
            "size",
            |v| v["width"] = 4.into(),
            |e| {
                matches!(
                    e,
                    XrayIoError::SizeMismatch {
                        sidecar_width: 4,
                        sidecar_height: 2,
                        width: 3,
                        height: 2,
                        ..
                    }
                )
            },
        ),
        (
            "format",
            |v| v["format"] = "other".into(),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "version",
            |v| v["version"] = 3.into(),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "pixel",
            |v| v["pixel_mm"] = (-0.2).into(),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "sdd",
            |v| v["sdd_mm"] = 0.into(),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "zero size",
            |v| v["height"] = 0.into(),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "png scale on npy",
            |v| v["png_scale"] = serde_json::json!({"offset": 0.0, "scale": 1.0}),
            |e| matches!(e, XrayIoError::BadSidecar { .. }),
        ),
        (
            "values",
            |v| v["values"] = "hounsfield".into(),
            |e| matches!(e, XrayIoError::Json { .. }),
        ),
        (
            "unknown field",
            |v| v["pixel_spacing"] = 0.5.into(),
            |e| matches!(e, XrayIoError::Json { .. }),
        ),
        (
            "missing field",
            |v| {
                v.as_object_mut().unwrap().remove("sdd_mm");
            },
            |e| matches!(e, XrayIoError::Json { .. }),
        ),
    ];
    for (what, edit, ok) in cases {
        let (e, text) = err_for(good.clone(), edit);
        assert!(ok(&e), "{what}: {e:?}");
        assert!(text.contains("case.json"), "{what}: {text}");
        eprintln!("{what}: {text}");
    }
    // No sidecar at all.
    let p = tmp("lonely.npy");
    std::fs::write(&p, &good).unwrap();
    let e = read_xray(&p).unwrap_err();
    assert!(
        matches!(e, XrayIoError::Io { .. }) && e.to_string().contains("lonely.json"),
        "{e}"
    );
    // Not JSON.
    std::fs::write(sidecar_path(&p), "{").unwrap();
    let e = read_xray(&p).unwrap_err();
    assert!(
        matches!(e, XrayIoError::Json { .. }) && e.to_string().contains("lonely.json"),
        "{e}"
    );
}

#[test]
fn corrupt_pngs_are_clear_errors() {
    let c = counts(12, 8);
    let p = tmp("c.png");
    write_xray(&p, &c).unwrap();
    let bytes = std::fs::read(&p).unwrap();
    // Cut short.
    std::fs::write(&p, &bytes[..bytes.len() / 2]).unwrap();
    let e = read_xray(&p).unwrap_err();
    assert!(
        matches!(e, XrayIoError::PngDecode { .. }) && e.to_string().contains("c.png"),
        "{e}"
    );
    // Not a PNG at all.
    std::fs::write(&p, b"GIF89a...").unwrap();
    assert!(matches!(read_xray(&p).unwrap_err(), XrayIoError::PngDecode { .. }));
    // A flipped byte in the image data (CRC error).
    let mut flipped = bytes.clone();
    let n = flipped.len();
    flipped[n - 20] ^= 0x55;
    std::fs::write(&p, &flipped).unwrap();
    assert!(matches!(read_xray(&p).unwrap_err(), XrayIoError::PngDecode { .. }));
    // An RGB PNG.
    let rgb = tmp("rgb.png");
    {
        let f = std::fs::File::create(&rgb).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), 2, 2);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[0u8; 12]).unwrap();
        w.finish().unwrap();
    }
    write_sidecar(&rgb, 2, 2, |_| {});
    let e = read_xray(&rgb).unwrap_err();
    assert!(
        matches!(e, XrayIoError::PngFormat { bits: 8, .. }) && e.to_string().contains("Rgb"),
        "{e}"
    );
    // An 8-bit grayscale PNG is read, through the sidecar's scale.
    let gray = tmp("gray.png");
    {
        let f = std::fs::File::create(&gray).unwrap();
        let mut enc = png::Encoder::new(std::io::BufWriter::new(f), 2, 1);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(&[10, 200]).unwrap();
        w.finish().unwrap();
    }
    write_sidecar(&gray, 2, 1, |v| {
        v["png_scale"] = serde_json::json!({"offset": -1.0, "scale": 0.5})
    });
    assert_eq!(read_xray(&gray).unwrap().image.pixels, vec![4.0, 99.0]);
}

#[test]
fn writers_refuse_what_readers_would() {
    let mut x = line_integral(5, 4);
    x.image.pixels[7] = f32::INFINITY;
    for name in ["inf.npy", "inf.png"] {
        let p = tmp(name);
        let e = write_xray(&p, &x).unwrap_err();
        assert!(matches!(e, XrayIoError::NonFinite { u: 2, v: 1, .. }), "{e}");
        assert!(!p.exists() && !sidecar_path(&p).exists());
    }
    let mut x = line_integral(5, 4);
    x.geometry.width = 6;
    assert!(matches!(
        write_xray(tmp("g.npy"), &x).unwrap_err(),
        XrayIoError::BadImage { .. }
    ));
    let mut x = line_integral(5, 4);
    x.geometry.pixel_mm = f64::NAN;
    assert!(matches!(
        write_xray(tmp("g.npy"), &x).unwrap_err(),
        XrayIoError::BadImage { .. }
    ));
    let mut x = line_integral(5, 4);
    x.image.pixels.pop();
    assert!(matches!(
        write_xray(tmp("g.npy"), &x).unwrap_err(),
        XrayIoError::BadImage { .. }
    ));
    let x = line_integral(5, 4);
    for name in ["x.tiff", "x", "x.nii"] {
        let e = write_xray(tmp(name), &x).unwrap_err();
        assert!(matches!(e, XrayIoError::UnsupportedExtension { .. }), "{e}");
        assert!(matches!(
            read_xray(tmp(name)).unwrap_err(),
            XrayIoError::UnsupportedExtension { .. }
        ));
    }
    // A flat fractional image still round-trips through PNG (scale 1 around its value).
    let flat = XrayImage {
        image: Image::from_pixels(3, 3, vec![0.25; 9]).unwrap(),
        geometry: geometry(3, 3),
        metadata: XrayMetadata::new(PixelMeaning::LineIntegral),
    };
    let p = tmp("flat.png");
    write_xray(&p, &flat).unwrap();
    assert_eq!(read_xray(&p).unwrap(), flat);
}
