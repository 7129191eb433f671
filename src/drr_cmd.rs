//! `foramen drr`: a DRR of a CT (NIfTI file or DICOM series folder) for an explicit C-arm
//! geometry, written as `.npy`, `.png` (each with its JSON sidecar) or `.dcm` (docs/drr.md
//! documents the geometry conventions).

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use foramen_geometry::nalgebra::{Matrix3, Rotation3, UnitQuaternion, Vector3};
use foramen_geometry::{Carm, Ct, Point, Pose, RawPose};
use foramen_imaging::CarmGeometry;
use foramen_imaging::dicom_ct::{SeriesOptions, read_ct_with};
use foramen_imaging::drr::{DrrObject, DrrSettings, render};
use foramen_imaging::labels::{HuToMu, LabelTable, LabelVolume, extract_objects};
use foramen_imaging::volume::Volume;
use foramen_imaging::xray::{XrayOutput, XraySettings, expose};
use foramen_imaging::xray_io::{PixelMeaning, XrayImage, XrayMetadata, write_xray};
use serde::{Deserialize, Serialize};

/// The crop margin around each structure's label (mm): room for the trilinear support (as the
/// study's vertebrae).
const LABEL_MARGIN_MM: f64 = 3.0;
/// Relative tolerance of the consistency checks of a geometry (square pixels, orthogonal
/// detector edges, an intrinsic matrix that agrees with the pixel pitch and SDD).
const GEOMETRY_TOLERANCE: f64 = 1e-6;
/// The largest image rendered (pixels): 8192² (256 MiB of `f32`).
const MAX_PIXELS: usize = 1 << 26;
/// The default source-to-isocentre distance (mm), the study's.
const DEFAULT_ISO_MM: f64 = 700.0;

/// Arguments of `foramen drr`.
#[derive(clap::Args, Debug)]
pub struct DrrArgs {
    /// The CT (HU): a NIfTI file (`.nii`, `.nii.gz`) or a folder holding one DICOM CT series.
    #[arg(long)]
    ct: PathBuf,
    /// With a DICOM folder of several series: the SeriesInstanceUID to read.
    #[arg(long)]
    series: Option<String>,
    /// Render only some structures: the labelmap (NIfTI, TotalSegmentator convention, on the
    /// CT's grid); its names table is `--structures` or `structures.csv` beside it.
    #[arg(long, requires = "names")]
    labels: Option<PathBuf>,
    /// The labelmap's names table (CSV `id,name`; default `structures.csv` beside `--labels`).
    #[arg(long, requires = "labels")]
    structures: Option<PathBuf>,
    /// The structures to render, comma-separated (e.g. `vertebrae_L1,vertebrae_L2`).
    #[arg(long, visible_alias = "vertebrae", requires = "labels", value_delimiter = ',')]
    names: Vec<String>,
    /// A JSON geometry file (docs/drr.md); the options below override its fields.
    #[arg(long)]
    geometry: Option<PathBuf>,
    /// Image size `W,H` (pixels).
    #[arg(long)]
    size: Option<String>,
    /// Detector pixel pitch (mm, square pixels).
    #[arg(long)]
    pixel_mm: Option<String>,
    /// Source-to-detector distance (mm).
    #[arg(long)]
    sdd_mm: Option<String>,
    /// Principal point `cu,cv` (pixels; default the image centre).
    #[arg(long, allow_hyphen_values = true)]
    principal_point: Option<String>,
    /// The intrinsic matrix K, 9 numbers row-major (`f,0,cu,0,f,cv,0,0,1`, f in pixels), with
    /// `--pixel-mm` or `--sdd-mm` (SDD = f · pitch).
    #[arg(long, allow_hyphen_values = true)]
    intrinsics: Option<String>,
    /// `T_{Carm←CT}`: 7 numbers `tx,ty,tz,qw,qx,qy,qz` (mm, unit quaternion) or 16 (a 4×4
    /// matrix, row-major). Default: the CT's centre at the isocentre in the AP view.
    #[arg(long, allow_hyphen_values = true)]
    pose: Option<String>,
    /// Source-to-isocentre distance for the default pose (mm, default 700).
    #[arg(long)]
    iso_mm: Option<String>,
    /// The X-ray source `x,y,z` in CT coordinates (LPS, mm); with `--detector-corners`.
    #[arg(long, allow_hyphen_values = true)]
    source: Option<String>,
    /// The detector's outer corners in CT coordinates (mm), 9 numbers: the corner at pixel
    /// (0, 0), the end of the first row (u edge), the end of the first column (v edge).
    #[arg(long, allow_hyphen_values = true)]
    detector_corners: Option<String>,
    /// The DRR step along each ray (mm).
    #[arg(long, default_value = "1.0")]
    step_mm: String,
    /// Expose with Poisson noise at this many photons per pixel, then `−ln(I/N0)`.
    #[arg(long)]
    photons: Option<String>,
    /// Seed of the photon noise.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output image: `.npy` (f32 line integrals) or `.png` (16-bit), each with a JSON sidecar
    /// `<name>.json`, or `.dcm` (Secondary Capture).
    #[arg(long)]
    out: PathBuf,
}

/// The geometry of one DRR, as the JSON file gives it (docs/drr.md). Every field is
/// optional; which ones are needed depends on the form.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GeometrySpec {
    /// Image size `[W, H]` (pixels).
    #[serde(default)]
    pub size: Option<[usize; 2]>,
    /// Pixel pitch (mm).
    #[serde(default)]
    pub pixel_mm: Option<f64>,
    /// Source-to-detector distance (mm).
    #[serde(default)]
    pub sdd_mm: Option<f64>,
    /// Principal point (pixels).
    #[serde(default)]
    pub principal_point_px: Option<[f64; 2]>,
    /// Intrinsic matrix, rows.
    #[serde(default)]
    pub intrinsics: Option<[[f64; 3]; 3]>,
    /// `T_{Carm←CT}`: 7 numbers (translation, quaternion `w, x, y, z`) or 16 (4×4 row-major).
    #[serde(default)]
    pub pose: Option<Vec<f64>>,
    /// Source-to-isocentre distance of the default pose (mm).
    #[serde(default)]
    pub iso_mm: Option<f64>,
    /// The source in CT coordinates (mm).
    #[serde(default)]
    pub source: Option<[f64; 3]>,
    /// The detector's corners in CT coordinates: origin, u-edge end, v-edge end.
    #[serde(default)]
    pub detector_corners: Option<[[f64; 3]; 3]>,
}

/// Runs `foramen drr`.
pub fn drr_cmd(args: &DrrArgs) -> ExitCode {
    match drr(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("foramen drr: {e}");
            ExitCode::from(2)
        }
    }
}

/// Parses `n` comma-separated finite numbers of option `name`.
fn numbers(name: &str, s: &str, counts: &[usize]) -> Result<Vec<f64>, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|t| {
            let t = t.trim();
            t.parse::<f64>()
                .map_err(|_| format!("{name} {s:?}: {t:?} is not a number"))
        })
        .collect::<Result<_, _>>()?;
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(format!("{name} {s:?}: {x} is not finite"));
    }
    if !counts.contains(&v.len()) {
        let want: Vec<String> = counts.iter().map(ToString::to_string).collect();
        return Err(format!(
            "{name} {s:?}: {} numbers, expected {}",
            v.len(),
            want.join(" or ")
        ));
    }
    Ok(v)
}

fn number(name: &str, s: &str) -> Result<f64, String> {
    Ok(numbers(name, s, &[1])?[0])
}

fn positive(name: &str, v: f64) -> Result<f64, String> {
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(format!("{name} {v}: must be finite and positive"))
    }
}

/// The geometry file's fields, overridden by the options given.
fn spec_of(args: &DrrArgs) -> Result<GeometrySpec, String> {
    let mut g = match &args.geometry {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|e| format!("{}: {e}", p.display()))?;
            serde_json::from_str::<GeometrySpec>(&text).map_err(|e| format!("{}: {e}", p.display()))?
        }
        None => GeometrySpec::default(),
    };
    if let Some(s) = &args.size {
        let v = numbers("--size", s, &[2])?;
        let dim = |x: f64| -> Result<usize, String> {
            if x.fract() == 0.0 && (1.0..=65535.0).contains(&x) {
                Ok(x as usize)
            } else {
                Err(format!(
                    "--size {s:?}: {x} is not a whole number of pixels in 1..=65535"
                ))
            }
        };
        g.size = Some([dim(v[0])?, dim(v[1])?]);
    }
    if let Some(s) = &args.pixel_mm {
        g.pixel_mm = Some(number("--pixel-mm", s)?);
    }
    if let Some(s) = &args.sdd_mm {
        g.sdd_mm = Some(number("--sdd-mm", s)?);
    }
    if let Some(s) = &args.principal_point {
        let v = numbers("--principal-point", s, &[2])?;
        g.principal_point_px = Some([v[0], v[1]]);
    }
    if let Some(s) = &args.intrinsics {
        let v = numbers("--intrinsics", s, &[9])?;
        g.intrinsics = Some([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]);
    }
    if let Some(s) = &args.pose {
        g.pose = Some(numbers("--pose", s, &[7, 16])?);
    }
    if let Some(s) = &args.iso_mm {
        g.iso_mm = Some(number("--iso-mm", s)?);
    }
    if let Some(s) = &args.source {
        let v = numbers("--source", s, &[3])?;
        g.source = Some([v[0], v[1], v[2]]);
    }
    if let Some(s) = &args.detector_corners {
        let v = numbers("--detector-corners", s, &[9])?;
        g.detector_corners = Some([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]]);
    }
    Ok(g)
}

/// The reference AP view's rotation `R_{Carm←CT}` (the study's, `foramen_study::trial`).
fn ap_rotation() -> UnitQuaternion<f64> {
    foramen_study::trial::ap_rotation()
}

/// The default pose: the centre of the CT's box at the isocentre, `iso_mm` from the source on
/// the principal ray, in the AP view.
pub fn default_pose(ct: &Volume, iso_mm: f64) -> Pose<Carm, Ct> {
    let e = ct.extent_mm();
    let centre = ct
        .frame_from_voxel
        .transform_point(&Point::new(e[0] / 2.0, e[1] / 2.0, e[2] / 2.0));
    let r = ap_rotation();
    let t = Vector3::new(0.0, 0.0, iso_mm) - r * centre.coords.coords;
    Pose::from_parts(t, r)
}

/// A pose from 7 numbers (translation, quaternion `w, x, y, z`) or a 4×4 row-major matrix.
fn pose_of(v: &[f64]) -> Result<Pose<Carm, Ct>, String> {
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(format!("pose: {x} is not finite"));
    }
    match v.len() {
        7 => RawPose::<Carm, Ct>::new([v[0], v[1], v[2]], [v[3], v[4], v[5], v[6]])
            .validate()
            .map_err(|e| format!("pose: {e}")),
        16 => {
            if v[12..16] != [0.0, 0.0, 0.0, 1.0] {
                return Err(format!(
                    "pose: the last row of the 4x4 matrix is {:?}, not [0, 0, 0, 1]",
                    &v[12..16]
                ));
            }
            let m = Matrix3::new(v[0], v[1], v[2], v[4], v[5], v[6], v[8], v[9], v[10]);
            let dev = (m.transpose() * m - Matrix3::identity()).abs().max();
            if dev > GEOMETRY_TOLERANCE || m.determinant() <= 0.0 {
                return Err(format!(
                    "pose: the 3x3 part of the matrix is not a rotation (|RᵀR − I| = {dev:.2e}, det {:.6})",
                    m.determinant()
                ));
            }
            let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m));
            Ok(Pose::from_parts(Vector3::new(v[3], v[7], v[11]), q))
        }
        n => Err(format!("pose: {n} numbers, expected 7 or 16")),
    }
}

/// The pinhole of a source and three detector corners (all in CT mm): the `Carm` frame has
/// its origin at the source, x along the u edge, y along the v edge, z = x × y towards the
/// detector.
fn from_corners(
    size: [usize; 2],
    source: [f64; 3],
    corners: [[f64; 3]; 3],
) -> Result<(CarmGeometry, Pose<Carm, Ct>), String> {
    let [w, h] = size;
    let s = Vector3::from(source);
    let [o, u, v] = corners.map(Vector3::from);
    let (eu, ev) = (u - o, v - o);
    let (lu, lv) = (eu.norm(), ev.norm());
    if !(lu > 0.0 && lv > 0.0) {
        return Err("detector corners: an edge has zero length".into());
    }
    let (x, y) = (eu / lu, ev / lv);
    let cos = x.dot(&y);
    if cos.abs() > GEOMETRY_TOLERANCE {
        return Err(format!(
            "detector corners: the u and v edges are not perpendicular (cos = {cos:.3e})"
        ));
    }
    let (pu, pv) = (lu / w as f64, lv / h as f64);
    if ((pu - pv) / pu).abs() > GEOMETRY_TOLERANCE {
        return Err(format!(
            "detector corners: pixels are {pu} mm wide and {pv} mm high for {w}x{h}; they must be square"
        ));
    }
    let y = (y - x * x.dot(&y)).normalize();
    let z = x.cross(&y);
    let sdd = (o - s).dot(&z);
    if sdd.is_nan() || sdd <= 0.0 {
        return Err(format!(
            "source and detector corners: the detector plane is {sdd} mm from the source along u × v; it must be in front of the source (positive): swap the u and v corners or move the source"
        ));
    }
    let foot = s + z * sdd;
    let cu = (foot - o).dot(&x) / pu - 0.5;
    let cv = (foot - o).dot(&y) / pu - 0.5;
    let r = Matrix3::from_columns(&[x, y, z]).transpose();
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let pose = Pose::from_parts(-(q * s), q);
    let g = CarmGeometry {
        width: w,
        height: h,
        pixel_mm: pu,
        sdd_mm: sdd,
        cu,
        cv,
    };
    Ok((g, pose))
}

/// Resolves a geometry spec for the CT (docs/drr.md): intrinsics and the pose
/// `T_{Carm←CT}`.
///
/// # Errors
/// A message naming the field and the problem.
pub fn resolve(spec: &GeometrySpec, ct: &Volume) -> Result<(CarmGeometry, Pose<Carm, Ct>), String> {
    let [w, h] = spec.size.ok_or("the image size is missing (--size W,H or \"size\")")?;
    if w == 0 || h == 0 {
        return Err(format!("size {w}x{h}: both must be at least 1"));
    }
    if w.saturating_mul(h) > MAX_PIXELS {
        return Err(format!("size {w}x{h}: more than {MAX_PIXELS} pixels"));
    }
    if spec.source.is_some() || spec.detector_corners.is_some() {
        let (Some(source), Some(corners)) = (spec.source, spec.detector_corners) else {
            return Err("give both the source and the detector corners".into());
        };
        let others = [
            ("pixel_mm", spec.pixel_mm.is_some()),
            ("sdd_mm", spec.sdd_mm.is_some()),
            ("principal_point", spec.principal_point_px.is_some()),
            ("intrinsics", spec.intrinsics.is_some()),
            ("pose", spec.pose.is_some()),
            ("iso_mm", spec.iso_mm.is_some()),
        ];
        if let Some((name, _)) = others.iter().find(|(_, given)| *given) {
            return Err(format!(
                "{name} cannot be given with the source and detector corners (they define the whole geometry)"
            ));
        }
        if let Some(x) = source.iter().chain(corners.iter().flatten()).find(|x| !x.is_finite()) {
            return Err(format!("source and detector corners: {x} is not finite"));
        }
        return from_corners([w, h], source, corners);
    }
    let g = match spec.intrinsics {
        Some(k) => {
            if let Some(x) = k.iter().flatten().find(|x| !x.is_finite()) {
                return Err(format!("intrinsics: {x} is not finite"));
            }
            if spec.principal_point_px.is_some() {
                return Err("the principal point is in the intrinsic matrix; do not give it twice".into());
            }
            let f = k[0][0];
            if f <= 0.0 || k[0][1] != 0.0 || k[1][0] != 0.0 || k[2] != [0.0, 0.0, 1.0] {
                return Err(format!(
                    "intrinsics {k:?}: expected [[f, 0, cu], [0, f, cv], [0, 0, 1]] with f > 0"
                ));
            }
            if ((k[1][1] - f) / f).abs() > GEOMETRY_TOLERANCE {
                return Err(format!(
                    "intrinsics: fx = {f} and fy = {} differ; pixels must be square",
                    k[1][1]
                ));
            }
            let (pixel, sdd) = match (spec.pixel_mm, spec.sdd_mm) {
                (Some(p), None) => (positive("pixel_mm", p)?, p * f),
                (None, Some(d)) => (positive("sdd_mm", d)? / f, d),
                (Some(p), Some(d)) => {
                    positive("pixel_mm", p)?;
                    positive("sdd_mm", d)?;
                    if ((p * f - d) / d).abs() > GEOMETRY_TOLERANCE {
                        return Err(format!("intrinsics: f = {f} px but sdd_mm / pixel_mm = {}", d / p));
                    }
                    (p, d)
                }
                (None, None) => {
                    return Err("intrinsics need pixel_mm or sdd_mm too (f = sdd_mm / pixel_mm)".into());
                }
            };
            CarmGeometry {
                width: w,
                height: h,
                pixel_mm: pixel,
                sdd_mm: sdd,
                cu: k[0][2],
                cv: k[1][2],
            }
        }
        None => {
            let pixel = positive(
                "pixel_mm",
                spec.pixel_mm.ok_or("the pixel pitch is missing (--pixel-mm)")?,
            )?;
            let sdd = positive("sdd_mm", spec.sdd_mm.ok_or("the SDD is missing (--sdd-mm)")?)?;
            let mut g = CarmGeometry::centred(w, h, pixel, sdd);
            if let Some([cu, cv]) = spec.principal_point_px {
                if !(cu.is_finite() && cv.is_finite()) {
                    return Err(format!("principal point ({cu}, {cv}) is not finite"));
                }
                g.cu = cu;
                g.cv = cv;
            }
            g
        }
    };
    let pose = match &spec.pose {
        Some(v) => {
            if spec.iso_mm.is_some() {
                return Err("iso_mm is for the default pose; do not give it with a pose".into());
            }
            pose_of(v)?
        }
        None => default_pose(ct, positive("iso_mm", spec.iso_mm.unwrap_or(DEFAULT_ISO_MM))?),
    };
    Ok((g, pose))
}

/// The output format, from the name.
fn check_extension(out: &Path) -> Result<(), String> {
    let name = out
        .file_name()
        .map(|n| n.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    if [".npy", ".png", ".dcm", ".dicom"].iter().any(|e| name.ends_with(e)) {
        Ok(())
    } else {
        Err(format!(
            "--out {}: unknown format (expected .npy, .png or .dcm)",
            out.display()
        ))
    }
}

fn drr(args: &DrrArgs) -> Result<(), String> {
    check_extension(&args.out)?;
    let step = positive("--step-mm", number("--step-mm", &args.step_mm)?)?;
    let photons = match &args.photons {
        Some(s) => Some(positive("--photons", number("--photons", s)?)?),
        None => None,
    };
    let spec = spec_of(args)?;
    let t_load = Instant::now();
    let options = SeriesOptions {
        series_uid: args.series.clone(),
    };
    let ct = read_ct_with(&args.ct, &options).map_err(|e| e.to_string())?;
    let (geometry, pose) = resolve(&spec, &ct)?;
    let mu = HuToMu::default().apply(&ct);
    let objects = match &args.labels {
        Some(mask) => {
            let csv = args
                .structures
                .clone()
                .unwrap_or_else(|| mask.with_file_name("structures.csv"));
            let table = LabelTable::read_csv(&csv).map_err(|e| format!("{}: {e}", csv.display()))?;
            let labels = LabelVolume::read_nifti(mask)
                .map_err(|e| format!("{}: {e}", mask.display()))?
                .with_table(table);
            let names: Vec<&str> = args.names.iter().map(String::as_str).collect();
            extract_objects(&mu, &labels, &names, LABEL_MARGIN_MM)
                .map_err(|e| format!("{}: {e}", mask.display()))?
                .into_iter()
                .map(|o| o.volume)
                .collect()
        }
        None => vec![mu],
    };
    let load_s = t_load.elapsed().as_secs_f64();
    let drr_objects: Vec<DrrObject<'_>> = objects.iter().map(|v| DrrObject::new(v, pose)).collect();
    let t_render = Instant::now();
    let mut image = render(&geometry, &drr_objects, &DrrSettings { step_mm: step });
    let render_s = t_render.elapsed().as_secs_f64();
    let mut description = format!("foramen drr {} step {step} mm", args.ct.display());
    let mut expose_s = None;
    if let Some(n0) = photons {
        let t = Instant::now();
        image = expose(
            &image,
            &XraySettings {
                photons_per_pixel: n0,
                seed: args.seed,
                noise: true,
                blur_sigma_px: None,
                output: XrayOutput::NegLog,
            },
        )
        .map_err(|e| e.to_string())?;
        expose_s = Some(t.elapsed().as_secs_f64());
        description.push_str(&format!(" photons {n0} seed {}", args.seed));
    }
    let mut metadata = XrayMetadata::new(PixelMeaning::LineIntegral);
    metadata.description = Some(description);
    let t_write = Instant::now();
    write_xray(
        &args.out,
        &XrayImage {
            image,
            geometry,
            metadata,
        },
    )
    .map_err(|e| e.to_string())?;
    let write_s = t_write.elapsed().as_secs_f64();
    println!(
        "geometry: {}x{} px, pixel {} mm, SDD {} mm, principal point ({}, {}) px",
        geometry.width, geometry.height, geometry.pixel_mm, geometry.sdd_mm, geometry.cu, geometry.cv
    );
    println!("T_Carm<-CT: {:?} (tx, ty, tz, qw, qx, qy, qz)", pose.to_array());
    if let Some(n0) = photons {
        println!("photon noise: N0 = {n0} per pixel, seed {}", args.seed);
    }
    println!(
        "timing: read CT {:.3} s, render {:.3} s ({} object{}, step {step} mm){}, write {:.3} s",
        load_s,
        render_s,
        drr_objects.len(),
        if drr_objects.len() == 1 { "" } else { "s" },
        expose_s.map_or(String::new(), |s| format!(", expose {s:.3} s")),
        write_s
    );
    println!("wrote {}", args.out.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::Voxel;

    fn ct() -> Volume {
        let p: Pose<Ct, Voxel> = Pose::from_parts(Vector3::new(-20.0, 10.0, 5.0), UnitQuaternion::identity());
        Volume::new([5, 6, 7], [1.0, 2.0, 3.0], p, vec![0.0; 210]).unwrap()
    }

    /// The corners of a pinhole and pose, in CT mm.
    fn corners(g: &CarmGeometry, pose: &Pose<Carm, Ct>) -> ([f64; 3], [[f64; 3]; 3]) {
        let inv = pose.inverse();
        let c = |u: f64, v: f64| {
            let p = inv.transform_point(&g.detector_point(u, v)).coords.coords;
            [p.x, p.y, p.z]
        };
        let s = inv.translation();
        (
            [s.x, s.y, s.z],
            [
                c(-0.5, -0.5),
                c(g.width as f64 - 0.5, -0.5),
                c(-0.5, g.height as f64 - 0.5),
            ],
        )
    }

    #[test]
    fn corners_give_back_the_pinhole_and_pose() {
        let g = CarmGeometry {
            width: 64,
            height: 48,
            pixel_mm: 0.8,
            sdd_mm: 1000.0,
            cu: 30.25,
            cv: 20.5,
        };
        let q = UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1);
        let pose: Pose<Carm, Ct> = Pose::from_parts(Vector3::new(5.0, -7.0, 650.0), q);
        let (source, corners) = corners(&g, &pose);
        let spec = GeometrySpec {
            size: Some([64, 48]),
            source: Some(source),
            detector_corners: Some(corners),
            ..GeometrySpec::default()
        };
        let (g2, p2) = resolve(&spec, &ct()).unwrap();
        assert_eq!((g2.width, g2.height), (64, 48));
        for (a, b) in [(g2.pixel_mm, 0.8), (g2.sdd_mm, 1000.0), (g2.cu, 30.25), (g2.cv, 20.5)] {
            assert!((a - b).abs() < 1e-9, "{g2:?}");
        }
        let (mm, rad) = p2.difference(&pose);
        assert!(mm < 1e-9 && rad < 1e-12, "{mm} {rad}");
    }

    #[test]
    fn intrinsics_matrix_pose_matrix_and_parts_agree() {
        let q = UnitQuaternion::from_euler_angles(0.1, 0.2, -0.4);
        let t = Vector3::new(1.0, 2.0, 700.0);
        let r = q.to_rotation_matrix().into_inner();
        let m: Vec<f64> = (0..4)
            .flat_map(|i| {
                (0..4).map(move |j| match (i, j) {
                    (3, 3) => 1.0,
                    (3, _) => 0.0,
                    (_, 3) => t[i],
                    _ => r[(i, j)],
                })
            })
            .collect();
        let quat = vec![t.x, t.y, t.z, q.w, q.i, q.j, q.k];
        let by_parts = GeometrySpec {
            size: Some([40, 30]),
            pixel_mm: Some(0.5),
            sdd_mm: Some(1000.0),
            principal_point_px: Some([19.0, 14.0]),
            pose: Some(quat),
            ..GeometrySpec::default()
        };
        let by_k = GeometrySpec {
            size: Some([40, 30]),
            sdd_mm: Some(1000.0),
            intrinsics: Some([[2000.0, 0.0, 19.0], [0.0, 2000.0, 14.0], [0.0, 0.0, 1.0]]),
            pose: Some(m),
            ..GeometrySpec::default()
        };
        let (ga, pa) = resolve(&by_parts, &ct()).unwrap();
        let (gb, pb) = resolve(&by_k, &ct()).unwrap();
        assert_eq!(ga, gb);
        let (mm, rad) = pa.difference(&pb);
        assert!(mm < 1e-12 && rad < 1e-12);
    }

    #[test]
    fn the_default_pose_puts_the_ct_centre_at_the_isocentre() {
        let spec = GeometrySpec {
            size: Some([8, 8]),
            pixel_mm: Some(1.0),
            sdd_mm: Some(1000.0),
            iso_mm: Some(650.0),
            ..GeometrySpec::default()
        };
        let v = ct();
        let (_, pose) = resolve(&spec, &v).unwrap();
        let centre = Point::<Ct>::new(-20.0 + 2.0, 10.0 + 5.0, 5.0 + 9.0);
        let c = pose.transform_point(&centre).coords.coords;
        assert!((c - Vector3::new(0.0, 0.0, 650.0)).norm() < 1e-12, "{c}");
        // AP: CT +y (posterior) along the rays.
        let d = pose.rotation() * Vector3::y();
        assert!((d - Vector3::z()).norm() < 1e-12);
    }

    #[test]
    fn bad_geometries_are_refused() {
        let v = ct();
        let base = GeometrySpec {
            size: Some([8, 8]),
            pixel_mm: Some(1.0),
            sdd_mm: Some(1000.0),
            ..GeometrySpec::default()
        };
        let bad = |s: GeometrySpec| resolve(&s, &v).unwrap_err();
        assert!(
            bad(GeometrySpec {
                size: None,
                ..base.clone()
            })
            .contains("size")
        );
        assert!(
            bad(GeometrySpec {
                size: Some([0, 8]),
                ..base.clone()
            })
            .contains("at least 1")
        );
        assert!(
            bad(GeometrySpec {
                size: Some([65535, 65535]),
                ..base.clone()
            })
            .contains("more than")
        );
        assert!(
            bad(GeometrySpec {
                pixel_mm: Some(-1.0),
                ..base.clone()
            })
            .contains("pixel_mm")
        );
        assert!(
            bad(GeometrySpec {
                pose: Some(vec![0.0, 0.0, 0.0, 2.0, 0.0, 0.0, 0.0]),
                ..base.clone()
            })
            .contains("unit")
        );
        let mut skew = vec![0.0; 16];
        skew[0] = 1.0;
        skew[5] = 1.0;
        skew[10] = -1.0;
        skew[15] = 1.0;
        assert!(
            bad(GeometrySpec {
                pose: Some(skew),
                ..base.clone()
            })
            .contains("not a rotation")
        );
        // Degenerate corners: a zero edge, parallel edges, non-square pixels, source behind.
        let corners = |c: [[f64; 3]; 3], s: [f64; 3]| GeometrySpec {
            size: Some([8, 8]),
            source: Some(s),
            detector_corners: Some(c),
            ..GeometrySpec::default()
        };
        let o = [0.0, 0.0, 100.0];
        assert!(bad(corners([o, o, [0.0, 8.0, 100.0]], [4.0, 4.0, 0.0])).contains("zero length"));
        assert!(bad(corners([o, [8.0, 0.0, 100.0], [16.0, 0.0, 100.0]], [4.0, 4.0, 0.0])).contains("perpendicular"));
        assert!(bad(corners([o, [8.0, 0.0, 100.0], [0.0, 4.0, 100.0]], [4.0, 4.0, 0.0])).contains("square"));
        assert!(bad(corners([o, [8.0, 0.0, 100.0], [0.0, 8.0, 100.0]], [4.0, 4.0, 200.0])).contains("in front"));
        let mut mixed = corners([o, [8.0, 0.0, 100.0], [0.0, 8.0, 100.0]], [4.0, 4.0, 0.0]);
        assert!(resolve(&mixed, &v).is_ok());
        mixed.pixel_mm = Some(1.0);
        assert!(bad(mixed).contains("cannot be given"));
        assert!(numbers("--size", "nan,3", &[2]).unwrap_err().contains("not finite"));
        assert!(numbers("--pose", "1,2,3", &[7, 16]).unwrap_err().contains("7 or 16"));
        assert!(
            check_extension(Path::new("a.tiff"))
                .unwrap_err()
                .contains("unknown format")
        );
    }
}
