//! The injection-device model: a parametric steel guide tube, a PEEK housing, steel BBs and the
//! needle axis, rasterised into an attenuation volume in the device frame; a thin steel needle
//! in its own frame; and the loader for a real device model (NIfTI volume + JSON sidecar).
//!
//! # The device frame `D` (paper §III-B: "the reference frame of the injection device model at
//! the center of the injector tube")
//!
//! * **Origin**: the centre of the guide tube, i.e. the midpoint of its axis.
//! * **+z**: along the tube axis, in the insertion direction (the needle leaves the tube at its
//!   `+z` end, [`NeedleAxis::entry`]).
//! * **+x**: from the tube axis towards the housing (the housing sits on the `+x` side).
//! * **+y** = z × x (right-handed).
//! * Units: millimetres; attenuation μ in mm⁻¹, so a DRR of the volume is `∫ μ dl`
//!   (dimensionless), like the CT's ([`crate::labels::HuToMu`]).
//!
//! # The parametric design ([`DeviceDesign::default`])
//!
//! | part | material | geometry (device frame, mm) |
//! | --- | --- | --- |
//! | guide tube | steel | hollow cylinder about the z axis, outer radius 3.0, inner radius 1.5, `z ∈ [−40, 40]` |
//! | housing block | PEEK | box `x ∈ [8, 38]`, `y ∈ [−14, 14]`, `z ∈ [−36, 28]` |
//! | step cut (air) | — | box `x ∈ [26, 38]`, `y ∈ [−14, 14]`, `z ∈ [12, 28]` removed from the block |
//! | through hole (air) | — | cylinder along y, radius 4, centred at `x = 17, z = −18`, through the block |
//! | clamp | PEEK | box `x ∈ [−6, 8]`, `y ∈ [−6, 6]`, `z ∈ [−30, −6]` around the tube (the tube and its bore excluded) |
//! | 9 BBs | steel | spheres of radius 1.25 (diameter 2.5) glued on the housing's faces, see [`DEFAULT_BB_CENTRES`] |
//!
//! The step, the hole, the one-sided clamp and the BB layout make the model's projections
//! asymmetric, so neither an intensity registration nor a PnP on the BBs has a mirror solution.
//! The BBs lie on four different faces (not coplanar) at pairwise distinct spacings.
//!
//! # Attenuation values ([`Materials`])
//!
//! Linear attenuation μ = (μ/ρ) · ρ with mass attenuation coefficients μ/ρ (coherent scattering
//! included) from the NIST X-ray mass attenuation tables (J. H. Hubbell and S. M. Seltzer, NIST
//! Standard Reference Database 126, "Tables of X-Ray Mass Attenuation Coefficients …"), for
//! the elements, mixed by mass fraction. Values were taken to three digits and rounded:
//!
//! * **60 keV** (the default, [`Materials::at_60_kev`], close to the mean energy of a
//!   fluoroscopy spectrum at 70–80 kVp after filtration): stainless steel 304 (Fe 0.70, Cr
//!   0.19, Ni 0.09; μ/ρ ≈ 1.17 cm²/g, ρ = 8.0 g/cm³) **μ = 0.94 mm⁻¹**; PEEK (C₁₉H₁₂O₃: C 0.792,
//!   H 0.042, O 0.166; μ/ρ ≈ 0.184 cm²/g, ρ = 1.32 g/cm³) **μ = 0.0242 mm⁻¹**.
//! * **40 keV** ([`Materials::at_40_kev`], the energy of xreg's μ_water = 0.02683 mm⁻¹ used by
//!   [`crate::labels::HuToMu`], for a consistent device/anatomy contrast): steel (μ/ρ ≈ 3.6
//!   cm²/g) **μ = 2.9 mm⁻¹**; PEEK (μ/ρ ≈ 0.218 cm²/g) **μ = 0.0288 mm⁻¹**.
//!
//! These are monochromatic values; beam hardening, scatter and the spectrum are not modelled.
//!
//! # Rasterisation
//!
//! Each voxel's value is the mean of μ over the voxel's cube, estimated by stratified
//! supersampling: the cube is divided into `s × s × s` cells ([`RasterSettings::supersample`])
//! and each cell is sampled once at a jittered position (a fixed hash of the voxel and cell
//! index, so the result is deterministic). Jitter instead of cell centres keeps the estimate
//! unbiased: with a regular lattice, a long axis-aligned feature (the tube) repeats the same
//! lattice-count error of its cross-section in every slice, a bias of ~0.3% of its volume at
//! 0.6 mm voxels. Voxels whose centre is farther than half the voxel
//! diagonal from the boundary of every part (an exact distance: every part is a sphere, a box,
//! a capped cylinder or a cone, for which the signed distance is exact) are wholly inside one
//! material and take the centre's value. The result is exact for uniform voxels and a
//! partial-volume estimate at edges, so DRRs of the model are smooth. The grid has a margin of
//! [`GRID_MARGIN_VOXELS`] empty voxels on every side, so the DRR's box (between the outermost
//! voxel centres) holds the whole device.
//!
//! # Files (a real device model)
//!
//! A device model on disk is a NIfTI-1 attenuation volume (μ in mm⁻¹, read with
//! [`crate::nifti::read_nifti`]) and a JSON sidecar ([`DeviceSidecar`]) with the BB centres,
//! the BB radius, the needle axis and the rotation centre, all in the device frame. The device
//! frame *is* the NIfTI world frame in the LPS convention that [`crate::nifti`] reads
//! (`x_D = −x_RAS`, `y_D = −y_RAS`, `z_D = z_RAS`, see [`device_volume_from_file`]); a sidecar
//! may give its points in RAS instead (`"coordinates": "RAS"`, e.g. fiducials exported from
//! 3D Slicer), and they are converted on reading.

use std::fs;
use std::path::{Path, PathBuf};

use foramen_geometry::{Ct, Device, Direction, Frame, NeedleTip, Point, Pose, Voxel};
use nalgebra::{UnitQuaternion, Vector3};
use rayon::prelude::{IndexedParallelIterator, ParallelIterator, ParallelSliceMut};
use serde::{Deserialize, Serialize};

use crate::nifti::{NiftiError, read_nifti, write_nifti};
use crate::volume::Volume;

/// Empty voxels added around the parts on every side of a rasterised grid.
pub const GRID_MARGIN_VOXELS: usize = 2;

/// The BB centres of the default design (device frame, mm): each sphere touches one housing
/// face from outside (centre one radius, 1.25 mm, off the face). Seen along y (through the
/// two large faces) no two are closer than 8 mm; their 36 pairwise distances differ from each
/// other by at least 0.6 mm, so no isometry other than the identity maps the set onto itself.
pub const DEFAULT_BB_CENTRES: [[f64; 3]; 9] = [
    // On the +y face (y = 14).
    [11.25, 15.25, -29.5],
    [28.75, 15.25, -8.0],
    [19.25, 15.25, 20.75],
    // On the −y face (y = −14).
    [36.0, -15.25, -28.0],
    [14.5, -15.25, 4.0],
    [33.75, -15.25, 3.5],
    // On the +x face (x = 38).
    [39.25, 6.25, -20.0],
    [39.25, -8.5, -4.5],
    // On the inner face of the step cut (x = 26, z ∈ [12, 28]).
    [27.25, -7.0, 17.75],
];

/// Why a device or needle model could not be built, read or written.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    /// The design's dimensions are invalid or its parts overlap where they must not.
    #[error("invalid device design: {reason}")]
    BadDesign {
        /// What is wrong.
        reason: String,
    },
    /// The raster settings are invalid (voxel size, supersampling, voxel too coarse).
    #[error("invalid raster settings: {reason}")]
    BadRaster {
        /// What is wrong.
        reason: String,
    },
    /// The device volume's NIfTI file could not be read or written.
    #[error(transparent)]
    Nifti(#[from] NiftiError),
    /// The sidecar could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        #[source]
        source: std::io::Error,
    },
    /// The sidecar is not valid JSON or does not have the sidecar's fields.
    #[error("{path}: not a device-model sidecar: {source}")]
    Json {
        /// The file.
        path: PathBuf,
        /// The parser's error (with line and column).
        #[source]
        source: serde_json::Error,
    },
    /// The sidecar parses but its content is invalid (format tag, version, values).
    #[error("{path}: {reason}")]
    BadSidecar {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// The volume's values are not usable attenuations (negative or non-finite), or the BBs
    /// lie outside it.
    #[error("{path}: {reason}")]
    BadVolume {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
}

/// Linear attenuation coefficients of the device's materials (mm⁻¹); see the module docs for
/// the sources.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Materials {
    /// Stainless steel (tube, BBs).
    pub steel_per_mm: f64,
    /// PEEK (housing, clamp).
    pub peek_per_mm: f64,
}

impl Materials {
    /// Monochromatic 60 keV (the default): steel 0.94 mm⁻¹, PEEK 0.0242 mm⁻¹.
    #[must_use]
    pub fn at_60_kev() -> Self {
        Self {
            steel_per_mm: 0.94,
            peek_per_mm: 0.0242,
        }
    }

    /// Monochromatic 40 keV, consistent with xreg's water value used by
    /// [`crate::labels::HuToMu`]: steel 2.9 mm⁻¹, PEEK 0.0288 mm⁻¹.
    #[must_use]
    pub fn at_40_kev() -> Self {
        Self {
            steel_per_mm: 2.9,
            peek_per_mm: 0.0288,
        }
    }
}

impl Default for Materials {
    /// [`Materials::at_60_kev`].
    fn default() -> Self {
        Self::at_60_kev()
    }
}

/// An axis-aligned box in the device frame (mm), `lo ≤ hi` on every axis.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoxMm {
    /// Lower corner.
    pub lo: [f64; 3],
    /// Upper corner.
    pub hi: [f64; 3],
}

impl BoxMm {
    /// Volume (mm³).
    #[must_use]
    pub fn volume(&self) -> f64 {
        (0..3).map(|a| self.hi[a] - self.lo[a]).product()
    }

    fn is_valid(&self) -> bool {
        (0..3).all(|a| self.lo[a].is_finite() && self.hi[a].is_finite() && self.lo[a] < self.hi[a])
    }

    fn contains(&self, p: [f64; 3]) -> bool {
        (0..3).all(|a| p[a] >= self.lo[a] && p[a] <= self.hi[a])
    }

    fn inside_of(&self, outer: &BoxMm) -> bool {
        (0..3).all(|a| self.lo[a] >= outer.lo[a] && self.hi[a] <= outer.hi[a])
    }

    fn interiors_overlap(&self, other: &BoxMm) -> bool {
        (0..3).all(|a| self.lo[a] < other.hi[a] && other.lo[a] < self.hi[a])
    }

    fn prim(&self) -> Prim {
        Prim::Box {
            centre: core::array::from_fn(|a| 0.5 * (self.lo[a] + self.hi[a])),
            half: core::array::from_fn(|a| 0.5 * (self.hi[a] - self.lo[a])),
        }
    }
}

/// The steel guide tube: a hollow cylinder about the device z axis, centred at the origin.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GuideTube {
    /// Outer radius (mm).
    pub outer_radius_mm: f64,
    /// Inner (bore) radius (mm); 0 for a solid rod.
    pub inner_radius_mm: f64,
    /// Length (mm); the tube spans `z ∈ [−length/2, length/2]`.
    pub length_mm: f64,
}

/// The PEEK housing: a block with a step cut and a through hole, and a clamp around the tube.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Housing {
    /// The block.
    pub block: BoxMm,
    /// A box removed from the block (inside it, disjoint from the hole).
    pub step_cut: BoxMm,
    /// Centre `(x, z)` of the through hole, which runs along y through the whole block (mm).
    pub hole_centre_xz: [f64; 2],
    /// Radius of the through hole (mm); 0 for none.
    pub hole_radius_mm: f64,
    /// The clamp box: PEEK wherever it is outside the tube's outer cylinder. Its x–y rectangle
    /// must contain the tube's cross-section and its z range must lie within the tube's.
    pub clamp: BoxMm,
}

/// A parametric injection device (see the module docs for the frame and the default design).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct DeviceDesign {
    /// The steel guide tube (its centre is the frame's origin).
    pub tube: GuideTube,
    /// The PEEK housing and clamp.
    pub housing: Housing,
    /// BB centres (device frame, mm); at least 4 (a PnP needs them), at most 64.
    pub bb_centres: Vec<[f64; 3]>,
    /// BB radius (mm).
    pub bb_radius_mm: f64,
    /// Attenuation of the materials.
    pub materials: Materials,
}

impl Default for DeviceDesign {
    fn default() -> Self {
        Self {
            tube: GuideTube {
                outer_radius_mm: 3.0,
                inner_radius_mm: 1.5,
                length_mm: 80.0,
            },
            housing: Housing {
                block: BoxMm {
                    lo: [8.0, -14.0, -36.0],
                    hi: [38.0, 14.0, 28.0],
                },
                step_cut: BoxMm {
                    lo: [26.0, -14.0, 12.0],
                    hi: [38.0, 14.0, 28.0],
                },
                hole_centre_xz: [17.0, -18.0],
                hole_radius_mm: 4.0,
                clamp: BoxMm {
                    lo: [-6.0, -6.0, -30.0],
                    hi: [8.0, 6.0, -6.0],
                },
            },
            bb_centres: DEFAULT_BB_CENTRES.to_vec(),
            bb_radius_mm: 1.25,
            materials: Materials::default(),
        }
    }
}

/// How a design is turned into voxels.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct RasterSettings {
    /// Isotropic voxel size (mm). Must not exceed half the thinnest feature (for the default
    /// device the 1.5 mm tube wall, so at most 0.75 mm).
    pub voxel_mm: f64,
    /// Sub-samples per axis in a boundary voxel (1..=16); `s³` samples per voxel.
    pub supersample: usize,
}

impl Default for RasterSettings {
    /// 0.4 mm voxels, 4 × 4 × 4 sub-samples at boundaries.
    fn default() -> Self {
        Self {
            voxel_mm: 0.4,
            supersample: 4,
        }
    }
}

/// Where the needle runs: the line of the guide tube's bore, from the point where the needle
/// leaves the tube, in the insertion direction (device frame).
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct NeedleAxis {
    /// Where the needle leaves the guide tube (mm).
    pub entry: Point<Device>,
    /// Unit insertion direction.
    pub direction: Direction<Device>,
}

impl NeedleAxis {
    /// The point `depth_mm` beyond the entry along the direction.
    #[must_use]
    pub fn point_at(&self, depth_mm: f64) -> Point<Device> {
        self.entry + self.direction * depth_mm
    }

    /// The pose of a needle whose tip is `depth_mm` beyond the entry: `T^D_Tip`, with the
    /// tip frame's +z along [`NeedleAxis::direction`] (its roll about the axis is the
    /// shortest-arc rotation from the device z axis, a half turn about x when the direction
    /// is −z; the needle is axially symmetric).
    #[must_use]
    pub fn needle_pose(&self, depth_mm: f64) -> Pose<Device, NeedleTip> {
        let d = self.direction.u.into_inner();
        let q = UnitQuaternion::rotation_between(&Vector3::z(), &d)
            .unwrap_or_else(|| UnitQuaternion::from_axis_angle(&Vector3::x_axis(), core::f64::consts::PI));
        Pose::from_parts(self.point_at(depth_mm).coords.coords, q)
    }
}

/// A device model ready for registration and simulation.
#[derive(Clone, Debug, PartialEq)]
pub struct DeviceModel {
    /// Attenuation (mm⁻¹) in the device frame.
    pub volume: Volume<Device>,
    /// BB centres (mm), in design/file order.
    pub bb_centres: Vec<Point<Device>>,
    /// BB radius (mm).
    pub bb_radius_mm: f64,
    /// Where the needle runs.
    pub needle_axis: NeedleAxis,
    /// The point registration rotates the model about (for the parametric model the tube
    /// centre, i.e. the origin, as in the paper).
    pub rotation_centre: Point<Device>,
}

impl DeviceModel {
    /// The centroid of the BB centres (the origin when there are none).
    #[must_use]
    pub fn bb_centroid(&self) -> Point<Device> {
        if self.bb_centres.is_empty() {
            return Point::origin();
        }
        let sum = self
            .bb_centres
            .iter()
            .fold(Vector3::zeros(), |s, p| s + p.coords.coords);
        Point::from(nalgebra::Point3::from(sum / self.bb_centres.len() as f64))
    }

    /// `∫ μ dV` of the volume (mm², i.e. mm⁻¹ · mm³): the sum of the voxels times the voxel
    /// volume.
    #[must_use]
    pub fn attenuation_integral(&self) -> f64 {
        let dv: f64 = self.volume.spacing.iter().product();
        self.volume.data.iter().map(|&v| f64::from(v)).sum::<f64>() * dv
    }

    /// The sidecar describing this model (the volume itself goes to the NIfTI file).
    #[must_use]
    pub fn sidecar(&self) -> DeviceSidecar {
        DeviceSidecar {
            format: DeviceSidecar::FORMAT.to_owned(),
            version: DeviceSidecar::VERSION,
            coordinates: Coordinates::Lps,
            description: None,
            bb_radius_mm: self.bb_radius_mm,
            bb_centres_mm: self.bb_centres.iter().map(|p| p.to_array()).collect(),
            needle_axis: SidecarAxis {
                entry_mm: self.needle_axis.entry.to_array(),
                direction: self.needle_axis.direction.as_vector().to_array(),
            },
            rotation_centre_mm: self.rotation_centre.to_array(),
        }
    }

    /// Writes the model: the volume as NIfTI-1 float32 (`.nii` or `.nii.gz`, in the file
    /// frame of [`device_volume_from_file`]) and the sidecar as pretty-printed JSON.
    ///
    /// # Errors
    /// [`DeviceError::Nifti`] for the volume, [`DeviceError::Io`] for the sidecar.
    pub fn write(&self, nifti_path: impl AsRef<Path>, sidecar_path: impl AsRef<Path>) -> Result<(), DeviceError> {
        write_nifti(nifti_path, &file_volume_from_device(&self.volume))?;
        let path = sidecar_path.as_ref();
        let mut text = serde_json::to_string_pretty(&self.sidecar()).map_err(|source| DeviceError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        text.push('\n');
        fs::write(path, text).map_err(|source| DeviceError::Io {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Reads a device model from its NIfTI volume and its JSON sidecar, and checks it: μ finite
    /// and non-negative, at least 4 BBs with a positive radius, every BB inside the volume's
    /// grid, a non-zero needle direction, finite points.
    ///
    /// # Errors
    /// [`DeviceError::Nifti`] for the volume file, [`DeviceError::Io`] / [`DeviceError::Json`]
    /// / [`DeviceError::BadSidecar`] for the sidecar, [`DeviceError::BadVolume`] for values or
    /// BBs that do not fit the volume.
    pub fn read(nifti_path: impl AsRef<Path>, sidecar_path: impl AsRef<Path>) -> Result<Self, DeviceError> {
        let nifti_path = nifti_path.as_ref();
        let sidecar = DeviceSidecar::read(sidecar_path.as_ref())?;
        let volume = device_volume_from_file(read_nifti(nifti_path)?);
        let bad = |reason: String| DeviceError::BadVolume {
            path: nifti_path.to_path_buf(),
            reason,
        };
        if let Some(i) = volume.data.iter().position(|v| !v.is_finite() || *v < 0.0) {
            let [nx, ny, _] = volume.dims;
            return Err(bad(format!(
                "voxel {:?} holds {}, not an attenuation (finite, ≥ 0 mm⁻¹)",
                [i % nx, (i / nx) % ny, i / (nx * ny)],
                volume.data[i]
            )));
        }
        let model = sidecar.to_model(volume, sidecar_path.as_ref())?;
        let voxel_from_device = model.volume.frame_from_voxel.inverse();
        for (n, c) in model.bb_centres.iter().enumerate() {
            let q = voxel_from_device.transform_point(c).coords;
            let inside = (0..3).all(|a| {
                let idx = q[a] / model.volume.spacing[a];
                idx >= 0.0 && idx <= (model.volume.dims[a].saturating_sub(1)) as f64
            });
            if !inside {
                return Err(bad(format!(
                    "BB {n} at {:?} mm (sidecar) lies outside the volume's grid",
                    c.to_array()
                )));
            }
        }
        Ok(model)
    }
}

/// How a sidecar's points are expressed.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Coordinates {
    /// The device frame itself (the NIfTI world in LPS, as [`crate::nifti`] reads it).
    #[serde(rename = "LPS")]
    Lps,
    /// The NIfTI world in RAS (x and y negated with respect to the device frame).
    #[serde(rename = "RAS")]
    Ras,
}

/// The needle axis as stored in a sidecar.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SidecarAxis {
    /// [`NeedleAxis::entry`] (mm).
    pub entry_mm: [f64; 3],
    /// [`NeedleAxis::direction`] (any non-zero length; normalised on reading).
    pub direction: [f64; 3],
}

/// The JSON sidecar of a device model (`"format": "foramen-device-model"`, `"version": 1`).
///
/// ```json
/// {
///   "format": "foramen-device-model",
///   "version": 1,
///   "coordinates": "LPS",
///   "bb_radius_mm": 1.25,
///   "bb_centres_mm": [[12.0, 15.25, -30.0], [30.0, 15.25, -8.0], [20.0, 15.25, 20.0], [34.0, -15.25, -28.0]],
///   "needle_axis": { "entry_mm": [0.0, 0.0, 40.0], "direction": [0.0, 0.0, 1.0] },
///   "rotation_centre_mm": [0.0, 0.0, 0.0]
/// }
/// ```
///
/// `description` (text) is optional; other fields are rejected, so a misspelt name is an error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeviceSidecar {
    /// Always [`DeviceSidecar::FORMAT`].
    pub format: String,
    /// Always [`DeviceSidecar::VERSION`].
    pub version: u32,
    /// How the points below are expressed (default LPS = the device frame).
    #[serde(default = "lps")]
    pub coordinates: Coordinates,
    /// Free text.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub description: Option<String>,
    /// BB radius (mm).
    pub bb_radius_mm: f64,
    /// BB centres (mm).
    pub bb_centres_mm: Vec<[f64; 3]>,
    /// Where the needle runs.
    pub needle_axis: SidecarAxis,
    /// The registration rotation centre (mm).
    pub rotation_centre_mm: [f64; 3],
}

fn lps() -> Coordinates {
    Coordinates::Lps
}

impl DeviceSidecar {
    /// The `format` tag.
    pub const FORMAT: &'static str = "foramen-device-model";
    /// The schema version this code reads and writes.
    pub const VERSION: u32 = 1;
    /// The fewest BBs a sidecar may list (a PnP needs four).
    pub const MIN_BBS: usize = 4;

    /// Reads and parses a sidecar (no validation beyond the JSON schema; see
    /// [`DeviceModel::read`]).
    ///
    /// # Errors
    /// [`DeviceError::Io`] or [`DeviceError::Json`].
    pub fn read(path: &Path) -> Result<Self, DeviceError> {
        let text = fs::read_to_string(path).map_err(|source| DeviceError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        serde_json::from_str(&text).map_err(|source| DeviceError::Json {
            path: path.to_path_buf(),
            source,
        })
    }

    /// Validates the sidecar and pairs it with a volume (already in the device frame).
    /// `path` names the sidecar in errors.
    ///
    /// # Errors
    /// [`DeviceError::BadSidecar`] for a wrong format tag or version, fewer than
    /// [`DeviceSidecar::MIN_BBS`] BBs, a radius that is not positive, a non-finite value or a
    /// zero needle direction.
    pub fn to_model(&self, volume: Volume<Device>, path: &Path) -> Result<DeviceModel, DeviceError> {
        let bad = |reason: String| DeviceError::BadSidecar {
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
        if !(self.bb_radius_mm.is_finite() && self.bb_radius_mm > 0.0) {
            return Err(bad(format!(
                "bb_radius_mm is {}, must be finite and positive",
                self.bb_radius_mm
            )));
        }
        if self.bb_centres_mm.len() < Self::MIN_BBS {
            return Err(bad(format!(
                "{} BB centres, at least {} are needed for a PnP",
                self.bb_centres_mm.len(),
                Self::MIN_BBS
            )));
        }
        let finite = |a: &[f64; 3]| a.iter().all(|c| c.is_finite());
        if let Some(n) = self.bb_centres_mm.iter().position(|c| !finite(c)) {
            return Err(bad(format!("BB centre {n} is not finite: {:?}", self.bb_centres_mm[n])));
        }
        for (name, a) in [
            ("needle_axis.entry_mm", &self.needle_axis.entry_mm),
            ("needle_axis.direction", &self.needle_axis.direction),
            ("rotation_centre_mm", &self.rotation_centre_mm),
        ] {
            if !finite(a) {
                return Err(bad(format!("{name} is not finite: {a:?}")));
            }
        }
        let conv = |a: [f64; 3]| match self.coordinates {
            Coordinates::Lps => a,
            Coordinates::Ras => [-a[0], -a[1], a[2]],
        };
        let direction = Direction::try_new(Vector3::from(conv(self.needle_axis.direction)), 1e-9).ok_or_else(|| {
            bad(format!(
                "needle_axis.direction {:?} has zero length",
                self.needle_axis.direction
            ))
        })?;
        Ok(DeviceModel {
            volume,
            bb_centres: self.bb_centres_mm.iter().map(|&c| Point::from_array(conv(c))).collect(),
            bb_radius_mm: self.bb_radius_mm,
            needle_axis: NeedleAxis {
                entry: Point::from_array(conv(self.needle_axis.entry_mm)),
                direction,
            },
            rotation_centre: Point::from_array(conv(self.rotation_centre_mm)),
        })
    }
}

/// Reinterprets a volume read by [`crate::nifti::read_nifti`] (placed in the file's world
/// frame, LPS) as a device-model volume: the device frame is that frame, unchanged
/// (`x_D = x_LPS = −x_RAS`, `y_D = −y_RAS`, `z_D = z_RAS` of the NIfTI header). The values and
/// the grid are kept as they are.
#[must_use]
pub fn device_volume_from_file(volume: Volume<Ct>) -> Volume<Device> {
    recast(volume)
}

/// The inverse of [`device_volume_from_file`]: a device volume placed in the file frame, for
/// [`crate::nifti::write_nifti`].
#[must_use]
pub fn file_volume_from_device(volume: &Volume<Device>) -> Volume<Ct> {
    recast(volume.clone())
}

fn recast<A: Frame, B: Frame>(v: Volume<A>) -> Volume<B> {
    Volume {
        dims: v.dims,
        spacing: v.spacing,
        frame_from_voxel: Pose::from_isometry(*v.frame_from_voxel.isometry()),
        data: v.data,
    }
}

impl DeviceDesign {
    /// The attenuation integral `∫ μ dV` the design specifies (mm²), from the parts' exact
    /// volumes: steel `π(r_o² − r_i²)·L + n·(4/3)πr_bb³`, PEEK `block − step − π r_h²·(block
    /// y-length) + clamp − π r_o²·(clamp z-length)` (valid because [`DeviceDesign::validate`]
    /// guarantees that the parts do not overlap).
    #[must_use]
    pub fn attenuation_integral(&self) -> f64 {
        let t = &self.tube;
        let h = &self.housing;
        let pi = core::f64::consts::PI;
        let tube = pi * (t.outer_radius_mm.powi(2) - t.inner_radius_mm.powi(2)) * t.length_mm;
        let bbs = self.bb_centres.len() as f64 * 4.0 / 3.0 * pi * self.bb_radius_mm.powi(3);
        let hole = pi * h.hole_radius_mm.powi(2) * (h.block.hi[1] - h.block.lo[1]);
        let housing = h.block.volume() - h.step_cut.volume() - hole;
        let clamp = h.clamp.volume() - pi * t.outer_radius_mm.powi(2) * (h.clamp.hi[2] - h.clamp.lo[2]);
        self.materials.steel_per_mm * (tube + bbs) + self.materials.peek_per_mm * (housing + clamp)
    }

    /// The needle axis: from the tube's `+z` end along `+z`.
    #[must_use]
    pub fn needle_axis(&self) -> NeedleAxis {
        NeedleAxis {
            entry: Point::new(0.0, 0.0, self.tube.length_mm / 2.0),
            direction: Direction::from_unit(Vector3::z_axis()),
        }
    }

    /// The thinnest feature (mm): tube wall, bore, BB, hole and the housing's walls.
    #[must_use]
    pub fn thinnest_feature_mm(&self) -> f64 {
        let t = &self.tube;
        let h = &self.housing;
        let mut m = (t.outer_radius_mm - t.inner_radius_mm).min(2.0 * self.bb_radius_mm);
        if t.inner_radius_mm > 0.0 {
            m = m.min(2.0 * t.inner_radius_mm);
        }
        if h.hole_radius_mm > 0.0 {
            m = m.min(2.0 * h.hole_radius_mm);
        }
        for a in 0..3 {
            for b in [&h.block, &h.step_cut, &h.clamp] {
                m = m.min(b.hi[a] - b.lo[a]);
            }
            // Walls of the block left beside the step cut (zero where the cut reaches the face).
            for w in [h.step_cut.lo[a] - h.block.lo[a], h.block.hi[a] - h.step_cut.hi[a]] {
                if w > 0.0 {
                    m = m.min(w);
                }
            }
        }
        m
    }

    /// Checks the design: positive, finite sizes; the step cut inside the block; the hole
    /// inside the block and clear of the step cut; the clamp clear of the block and wrapping
    /// the tube within its length; 4..=64 BBs, each clear of every part and of the others.
    ///
    /// # Errors
    /// [`DeviceError::BadDesign`] saying what is wrong.
    pub fn validate(&self) -> Result<(), DeviceError> {
        let bad = |reason: String| Err(DeviceError::BadDesign { reason });
        let t = &self.tube;
        let h = &self.housing;
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(t.outer_radius_mm) && pos(t.length_mm) && t.inner_radius_mm.is_finite() && t.inner_radius_mm >= 0.0)
            || t.inner_radius_mm >= t.outer_radius_mm
        {
            return bad(format!(
                "tube {t:?}: need 0 ≤ inner < outer radius and a positive length"
            ));
        }
        if !(pos(self.materials.steel_per_mm) && pos(self.materials.peek_per_mm)) {
            return bad(format!("materials {:?} must be finite and positive", self.materials));
        }
        for (name, b) in [("block", &h.block), ("step_cut", &h.step_cut), ("clamp", &h.clamp)] {
            if !b.is_valid() {
                return bad(format!("{name} {b:?} is empty or not finite"));
            }
        }
        if !h.step_cut.inside_of(&h.block) {
            return bad("the step cut must lie inside the block".to_owned());
        }
        let [hx, hz] = h.hole_centre_xz;
        let rh = h.hole_radius_mm;
        if !(rh.is_finite() && rh >= 0.0 && hx.is_finite() && hz.is_finite()) {
            return bad(format!("hole centre {:?} / radius {rh} not valid", h.hole_centre_xz));
        }
        if rh > 0.0 {
            let b = &h.block;
            if hx - rh < b.lo[0] || hx + rh > b.hi[0] || hz - rh < b.lo[2] || hz + rh > b.hi[2] {
                return bad("the through hole must lie inside the block (in x and z)".to_owned());
            }
            // Distance from the hole axis to the step cut's x–z rectangle.
            let s = &h.step_cut;
            let dx = (s.lo[0] - hx).max(hx - s.hi[0]).max(0.0);
            let dz = (s.lo[2] - hz).max(hz - s.hi[2]).max(0.0);
            if (dx * dx + dz * dz).sqrt() < rh {
                return bad("the through hole must not meet the step cut".to_owned());
            }
        }
        if h.clamp.interiors_overlap(&h.block) {
            return bad("the clamp must not overlap the block".to_owned());
        }
        let ro = t.outer_radius_mm;
        let c = &h.clamp;
        if c.lo[0] > -ro || c.hi[0] < ro || c.lo[1] > -ro || c.hi[1] < ro {
            return bad("the clamp's x–y rectangle must contain the tube's cross-section".to_owned());
        }
        if c.lo[2] < -t.length_mm / 2.0 || c.hi[2] > t.length_mm / 2.0 {
            return bad("the clamp's z range must lie within the tube's".to_owned());
        }
        let n = self.bb_centres.len();
        if !(DeviceSidecar::MIN_BBS..=64).contains(&n) {
            return bad(format!("{n} BBs; between {} and 64 are needed", DeviceSidecar::MIN_BBS));
        }
        if !pos(self.bb_radius_mm) {
            return bad(format!("BB radius {} must be finite and positive", self.bb_radius_mm));
        }
        let r = self.bb_radius_mm;
        let tol = 1e-9;
        let parts = self.parts();
        for (i, c) in self.bb_centres.iter().enumerate() {
            if !c.iter().all(|v| v.is_finite()) {
                return bad(format!("BB {i} centre {c:?} is not finite"));
            }
            // A lower bound of the distance from the centre to each solid part.
            for (name, d) in [
                ("tube", parts.tube_distance(*c)),
                ("housing", parts.housing_distance(*c)),
                ("clamp", parts.clamp_distance(*c)),
            ] {
                if d < r - tol {
                    return bad(format!(
                        "BB {i} at {c:?} overlaps the {name} (distance {d:.3} < radius {r})"
                    ));
                }
            }
            for (j, o) in self.bb_centres.iter().enumerate().take(i) {
                let d = (0..3).map(|a| (c[a] - o[a]).powi(2)).sum::<f64>().sqrt();
                if d < 2.0 * r - tol {
                    return bad(format!("BBs {j} and {i} overlap"));
                }
            }
        }
        Ok(())
    }

    /// Rasterises the design into a [`DeviceModel`] (see the module docs). The rotation centre
    /// is the origin (the tube centre).
    ///
    /// # Errors
    /// [`DeviceError::BadDesign`] from [`DeviceDesign::validate`]; [`DeviceError::BadRaster`]
    /// for a voxel size that is not positive, above half the thinnest feature, or a
    /// supersampling outside 1..=16.
    pub fn build(&self, raster: &RasterSettings) -> Result<DeviceModel, DeviceError> {
        self.validate()?;
        check_raster(raster, self.thinnest_feature_mm())?;
        let parts = self.parts();
        let (lo, hi) = self.bounds();
        let grid = Grid::around(lo, hi, raster.voxel_mm);
        let data = grid.rasterise(raster.supersample, |p| parts.mu(p), |p| parts.boundary_distance(p));
        let volume = grid.volume(data);
        Ok(DeviceModel {
            volume,
            bb_centres: self.bb_centres.iter().map(|&c| Point::from_array(c)).collect(),
            bb_radius_mm: self.bb_radius_mm,
            needle_axis: self.needle_axis(),
            rotation_centre: Point::origin(),
        })
    }

    /// The bounding box of every part (mm).
    fn bounds(&self) -> ([f64; 3], [f64; 3]) {
        let t = &self.tube;
        let h = &self.housing;
        let mut lo = [-t.outer_radius_mm, -t.outer_radius_mm, -t.length_mm / 2.0];
        let mut hi = [t.outer_radius_mm, t.outer_radius_mm, t.length_mm / 2.0];
        for b in [&h.block, &h.clamp] {
            for a in 0..3 {
                lo[a] = lo[a].min(b.lo[a]);
                hi[a] = hi[a].max(b.hi[a]);
            }
        }
        for c in &self.bb_centres {
            for a in 0..3 {
                lo[a] = lo[a].min(c[a] - self.bb_radius_mm);
                hi[a] = hi[a].max(c[a] + self.bb_radius_mm);
            }
        }
        (lo, hi)
    }

    fn parts(&self) -> Parts {
        let t = &self.tube;
        let h = &self.housing;
        let half = t.length_mm / 2.0;
        let by = &h.block;
        Parts {
            steel: self.materials.steel_per_mm as f32,
            peek: self.materials.peek_per_mm as f32,
            bbs: self
                .bb_centres
                .iter()
                .map(|&c| Prim::Sphere {
                    centre: c,
                    radius: self.bb_radius_mm,
                })
                .collect(),
            tube_outer: Prim::Cylinder {
                axis: 2,
                centre: [0.0; 3],
                radius: t.outer_radius_mm,
                half,
            },
            tube_inner: (t.inner_radius_mm > 0.0).then_some(Prim::Cylinder {
                axis: 2,
                centre: [0.0; 3],
                radius: t.inner_radius_mm,
                half,
            }),
            block: h.block.prim(),
            step: h.step_cut.prim(),
            hole: (h.hole_radius_mm > 0.0).then_some(Prim::Cylinder {
                axis: 1,
                centre: [h.hole_centre_xz[0], 0.5 * (by.lo[1] + by.hi[1]), h.hole_centre_xz[1]],
                radius: h.hole_radius_mm,
                half: 0.5 * (by.hi[1] - by.lo[1]),
            }),
            clamp: h.clamp.prim(),
            clamp_box: h.clamp,
        }
    }
}

fn check_raster(raster: &RasterSettings, thinnest_mm: f64) -> Result<(), DeviceError> {
    let v = raster.voxel_mm;
    if !(v.is_finite() && v > 0.0) {
        return Err(DeviceError::BadRaster {
            reason: format!("voxel size {v} mm must be finite and positive"),
        });
    }
    if v > thinnest_mm / 2.0 {
        return Err(DeviceError::BadRaster {
            reason: format!("voxel size {v} mm is above half the thinnest feature ({thinnest_mm} mm)"),
        });
    }
    if !(1..=16).contains(&raster.supersample) {
        return Err(DeviceError::BadRaster {
            reason: format!("supersample {} must be in 1..=16", raster.supersample),
        });
    }
    Ok(())
}

/// Three deterministic uniform numbers in `[0, 1)` for sub-sample number `n` (splitmix64,
/// 21 bits each).
fn jitter(n: u64) -> [f64; 3] {
    let mut z = n.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    let scale = 1.0 / (1u64 << 21) as f64;
    [0, 21, 42].map(|shift| ((z >> shift) & ((1 << 21) - 1)) as f64 * scale)
}

/// A primitive solid with an exact signed distance (negative inside).
#[derive(Copy, Clone, Debug)]
enum Prim {
    Sphere {
        centre: [f64; 3],
        radius: f64,
    },
    /// A capped cylinder along `axis` (0, 1, 2), `half` its half length.
    Cylinder {
        axis: usize,
        centre: [f64; 3],
        radius: f64,
        half: f64,
    },
    Box {
        centre: [f64; 3],
        half: [f64; 3],
    },
    /// The infinite cone with its apex at the origin opening towards −z, `slope` = radius
    /// per unit of −z.
    Cone {
        slope: f64,
    },
}

impl Prim {
    fn sdf(&self, p: [f64; 3]) -> f64 {
        match *self {
            Prim::Sphere { centre, radius } => (0..3).map(|a| (p[a] - centre[a]).powi(2)).sum::<f64>().sqrt() - radius,
            Prim::Cylinder {
                axis,
                centre,
                radius,
                half,
            } => {
                let (u, v) = ((axis + 1) % 3, (axis + 2) % 3);
                let rho = ((p[u] - centre[u]).powi(2) + (p[v] - centre[v]).powi(2)).sqrt();
                let q = [rho - radius, (p[axis] - centre[axis]).abs() - half];
                q[0].max(q[1]).min(0.0) + (q[0].max(0.0).powi(2) + q[1].max(0.0).powi(2)).sqrt()
            }
            Prim::Box { centre, half } => {
                let q: [f64; 3] = core::array::from_fn(|a| (p[a] - centre[a]).abs() - half[a]);
                let outside = q.iter().map(|c| c.max(0.0).powi(2)).sum::<f64>().sqrt();
                outside + q[0].max(q[1]).max(q[2]).min(0.0)
            }
            Prim::Cone { slope } => {
                // Half-angle θ with tan θ = slope; w = distance along the axis (−z).
                let rho = (p[0] * p[0] + p[1] * p[1]).sqrt();
                let w = -p[2];
                let n = (1.0 + slope * slope).sqrt();
                let (c, s) = (1.0 / n, slope / n);
                if w * c + rho * s < 0.0 {
                    (rho * rho + w * w).sqrt()
                } else {
                    rho * c - w * s
                }
            }
        }
    }

    fn contains(&self, p: [f64; 3]) -> bool {
        self.sdf(p) <= 0.0
    }
}

/// The device's parts, in painting priority (steel over PEEK over air).
struct Parts {
    steel: f32,
    peek: f32,
    bbs: Vec<Prim>,
    tube_outer: Prim,
    tube_inner: Option<Prim>,
    block: Prim,
    step: Prim,
    hole: Option<Prim>,
    clamp: Prim,
    clamp_box: BoxMm,
}

impl Parts {
    fn in_tube(&self, p: [f64; 3]) -> bool {
        self.tube_outer.contains(p) && !self.tube_inner.is_some_and(|i| i.contains(p))
    }

    fn mu(&self, p: [f64; 3]) -> f32 {
        if self.bbs.iter().any(|b| b.contains(p)) || self.in_tube(p) {
            return self.steel;
        }
        if self.clamp_box.contains(p) && !self.tube_outer.contains(p) {
            return self.peek;
        }
        if self.block.contains(p) && !self.step.contains(p) && !self.hole.is_some_and(|h| h.contains(p)) {
            return self.peek;
        }
        0.0
    }

    /// The distance from `p` to the nearest boundary of any primitive (a lower bound of the
    /// distance to any material boundary).
    fn boundary_distance(&self, p: [f64; 3]) -> f64 {
        let mut d = self.bbs.iter().map(|b| b.sdf(p).abs()).fold(f64::INFINITY, f64::min);
        for prim in [
            Some(self.tube_outer),
            self.tube_inner,
            Some(self.block),
            Some(self.step),
            self.hole,
            Some(self.clamp),
        ]
        .into_iter()
        .flatten()
        {
            d = d.min(prim.sdf(p).abs());
        }
        d
    }

    /// Lower bounds of the distance from `p` to the solid parts (≤ 0 inside).
    fn tube_distance(&self, p: [f64; 3]) -> f64 {
        let inner = self.tube_inner.map_or(f64::NEG_INFINITY, |i| -i.sdf(p));
        self.tube_outer.sdf(p).max(inner)
    }

    fn housing_distance(&self, p: [f64; 3]) -> f64 {
        let hole = self.hole.map_or(f64::NEG_INFINITY, |h| -h.sdf(p));
        self.block.sdf(p).max(-self.step.sdf(p)).max(hole)
    }

    fn clamp_distance(&self, p: [f64; 3]) -> f64 {
        self.clamp.sdf(p).max(-self.tube_outer.sdf(p))
    }
}

/// An axis-aligned isotropic grid in a model frame (origin at voxel 0's centre).
struct Grid {
    lo: [f64; 3],
    dims: [usize; 3],
    h: f64,
}

impl Grid {
    /// The grid of spacing `h` centred on `[lo, hi]` with [`GRID_MARGIN_VOXELS`] empty voxels
    /// beyond it on every side.
    fn around(lo: [f64; 3], hi: [f64; 3], h: f64) -> Self {
        let mut glo = [0.0; 3];
        let mut dims = [0; 3];
        for a in 0..3 {
            let n = ((hi[a] - lo[a]) / h).ceil() as usize + 1 + 2 * GRID_MARGIN_VOXELS;
            glo[a] = 0.5 * (lo[a] + hi[a]) - 0.5 * (n - 1) as f64 * h;
            dims[a] = n;
        }
        Self { lo: glo, dims, h }
    }

    fn centre(&self, i: usize, j: usize, k: usize) -> [f64; 3] {
        [
            self.lo[0] + i as f64 * self.h,
            self.lo[1] + j as f64 * self.h,
            self.lo[2] + k as f64 * self.h,
        ]
    }

    /// Voxel means of `mu`, supersampled where `boundary` says a boundary may cross the voxel
    /// (stratified jittered samples, module docs).
    fn rasterise<M, B>(&self, s: usize, mu: M, boundary: B) -> Vec<f32>
    where
        M: Fn([f64; 3]) -> f32 + Sync,
        B: Fn([f64; 3]) -> f64 + Sync,
    {
        let [nx, ny, nz] = self.dims;
        let half_diag = 0.5 * self.h * 3f64.sqrt() * (1.0 + 1e-9);
        let s3 = (s * s * s) as u64;
        let inv = 1.0 / s3 as f64;
        let cell = self.h / s as f64;
        let mut data = vec![0.0f32; nx * ny * nz];
        data.par_chunks_mut(nx * ny).enumerate().for_each(|(k, slice)| {
            for j in 0..ny {
                for i in 0..nx {
                    let c = self.centre(i, j, k);
                    let voxel = ((k * ny + j) * nx + i) as u64;
                    slice[j * nx + i] = if boundary(c) > half_diag {
                        mu(c)
                    } else {
                        let corner = c.map(|x| x - 0.5 * self.h);
                        let mut sum = 0.0f64;
                        let mut n = voxel.wrapping_mul(s3);
                        for a in 0..s {
                            for b in 0..s {
                                for d in 0..s {
                                    let [jx, jy, jz] = jitter(n);
                                    n = n.wrapping_add(1);
                                    sum += f64::from(mu([
                                        corner[0] + (d as f64 + jx) * cell,
                                        corner[1] + (b as f64 + jy) * cell,
                                        corner[2] + (a as f64 + jz) * cell,
                                    ]));
                                }
                            }
                        }
                        (sum * inv) as f32
                    };
                }
            }
        });
        data
    }

    fn volume<F: Frame>(&self, data: Vec<f32>) -> Volume<F> {
        Volume {
            dims: self.dims,
            spacing: [self.h; 3],
            frame_from_voxel: Pose::<F, Voxel>::from_parts(Vector3::from(self.lo), UnitQuaternion::identity()),
            data,
        }
    }
}

/// A thin steel needle (a spinal needle with its stylet in, modelled solid) with a conical
/// (pencil-point) tip, in the [`NeedleTip`] frame: origin at the tip, +z along the needle
/// axis pointing forward, so the needle occupies `z ∈ [−length, 0]`.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct NeedleDesign {
    /// Outer diameter (mm); 22G is 0.7176 mm nominal (ISO 9626: 0.698–0.730).
    pub outer_diameter_mm: f64,
    /// Length from the hub to the tip (mm); 88.9 mm for a 3.5-inch spinal needle.
    pub length_mm: f64,
    /// Length of the conical tip (mm).
    pub tip_length_mm: f64,
    /// Attenuation of the steel (mm⁻¹), [`Materials::steel_per_mm`] by default.
    pub mu_per_mm: f64,
}

impl Default for NeedleDesign {
    /// A 22G, 3.5-inch spinal needle with a 1.5 mm conical tip, steel at 60 keV.
    fn default() -> Self {
        Self {
            outer_diameter_mm: 0.7176,
            length_mm: 88.9,
            tip_length_mm: 1.5,
            mu_per_mm: Materials::at_60_kev().steel_per_mm,
        }
    }
}

/// A rasterised needle.
#[derive(Clone, Debug, PartialEq)]
pub struct NeedleModel {
    /// Attenuation (mm⁻¹) in the tip frame.
    pub volume: Volume<NeedleTip>,
    /// What was rasterised.
    pub design: NeedleDesign,
}

impl NeedleDesign {
    /// Raster settings suited to the needle: 0.1 mm voxels, 4³ sub-samples at boundaries.
    #[must_use]
    pub fn default_raster() -> RasterSettings {
        RasterSettings {
            voxel_mm: 0.1,
            supersample: 4,
        }
    }

    /// `∫ μ dV` (mm²): `μ · π r² · (L − l_tip + l_tip/3)`.
    #[must_use]
    pub fn attenuation_integral(&self) -> f64 {
        let r = self.outer_diameter_mm / 2.0;
        self.mu_per_mm * core::f64::consts::PI * r * r * (self.length_mm - self.tip_length_mm * 2.0 / 3.0)
    }

    /// Rasterises the needle.
    ///
    /// # Errors
    /// [`DeviceError::BadDesign`] for sizes that are not positive or a tip longer than the
    /// needle; [`DeviceError::BadRaster`] for a voxel above half the diameter or a bad
    /// supersampling.
    pub fn build(&self, raster: &RasterSettings) -> Result<NeedleModel, DeviceError> {
        let pos = |v: f64| v.is_finite() && v > 0.0;
        if !(pos(self.outer_diameter_mm) && pos(self.length_mm) && pos(self.tip_length_mm) && pos(self.mu_per_mm))
            || self.tip_length_mm > self.length_mm
        {
            return Err(DeviceError::BadDesign {
                reason: format!("needle {self:?}: sizes and μ must be positive, the tip shorter than the needle"),
            });
        }
        check_raster(raster, self.outer_diameter_mm)?;
        let r = self.outer_diameter_mm / 2.0;
        let cyl = Prim::Cylinder {
            axis: 2,
            centre: [0.0, 0.0, -self.length_mm / 2.0],
            radius: r,
            half: self.length_mm / 2.0,
        };
        let cone = Prim::Cone {
            slope: r / self.tip_length_mm,
        };
        let mu = self.mu_per_mm as f32;
        let grid = Grid::around([-r, -r, -self.length_mm], [r, r, 0.0], raster.voxel_mm);
        let data = grid.rasterise(
            raster.supersample,
            |p| if cyl.contains(p) && cone.contains(p) { mu } else { 0.0 },
            |p| cyl.sdf(p).abs().min(cone.sdf(p).abs()),
        );
        Ok(NeedleModel {
            volume: grid.volume(data),
            design: *self,
        })
    }
}

impl NeedleModel {
    /// `∫ μ dV` of the volume (mm²).
    #[must_use]
    pub fn attenuation_integral(&self) -> f64 {
        let dv: f64 = self.volume.spacing.iter().product();
        self.volume.data.iter().map(|&v| f64::from(v)).sum::<f64>() * dv
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signed_distances_are_exact_on_simple_points() {
        let s = Prim::Sphere {
            centre: [1.0, 0.0, 0.0],
            radius: 2.0,
        };
        assert!((s.sdf([4.0, 0.0, 0.0]) - 1.0).abs() < 1e-12);
        let b = Prim::Box {
            centre: [0.0; 3],
            half: [1.0, 2.0, 3.0],
        };
        assert!((b.sdf([2.0, 3.0, 0.0]) - 2f64.sqrt()).abs() < 1e-12);
        assert!((b.sdf([0.5, 0.0, 0.0]) + 0.5).abs() < 1e-12);
        let c = Prim::Cylinder {
            axis: 1,
            centre: [0.0; 3],
            radius: 1.0,
            half: 2.0,
        };
        assert!((c.sdf([0.0, 3.0, 0.0]) - 1.0).abs() < 1e-12);
        assert!((c.sdf([3.0, 0.0, 0.0]) - 2.0).abs() < 1e-12);
        assert!((c.sdf([0.0, 0.0, 0.25]) + 0.75).abs() < 1e-12);
        let cone = Prim::Cone { slope: 1.0 };
        // On the axis 1 mm behind the apex: distance to the 45° surface is 1/√2.
        assert!((cone.sdf([0.0, 0.0, -1.0]) + 0.5f64.sqrt()).abs() < 1e-12);
        // In front of the apex: distance to the apex.
        assert!((cone.sdf([0.0, 0.0, 2.0]) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn the_default_design_is_valid_and_its_bbs_touch_the_housing() {
        let d = DeviceDesign::default();
        d.validate().unwrap();
        let parts = d.parts();
        for c in &d.bb_centres {
            let dist = parts.housing_distance(*c);
            assert!((dist - d.bb_radius_mm).abs() < 1e-9, "{c:?}: {dist}");
        }
    }
}
