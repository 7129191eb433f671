//! 3D scalar volumes on a regular grid, placed in a frame of their own (the CT frame for
//! anatomy, the device-model frame for the injection device).

use foramen_geometry::{Ct, Frame, Pose, Voxel};
use serde::{Deserialize, Serialize};

/// A regular 3D grid of `f32` values: voxel `(i, j, k)` is `data[(k * ny + j) * nx + i]`.
///
/// `frame_from_voxel` maps continuous voxel-index coordinates (voxel centres at integer
/// indices) to the volume's frame `S` (for a CT, [`Ct`]: LPS, mm). It is a rigid pose; the voxel
/// spacing is separate ([`Volume::spacing`]), so the full index→`S` map is
/// `frame_from_voxel * diag(spacing)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume<S: Frame = Ct> {
    /// Grid size `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k (mm).
    pub spacing: [f64; 3],
    /// Rigid placement of the (spacing-scaled) index frame in the volume's frame.
    pub frame_from_voxel: Pose<S, Voxel>,
    /// Values, x fastest.
    pub data: Vec<f32>,
}

/// The serialisable header of a volume (without its data).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct VolumeHeader {
    /// Grid size.
    pub dims: [usize; 3],
    /// Voxel spacing (mm).
    pub spacing: [f64; 3],
    /// Placement, as `[tx, ty, tz, qw, qx, qy, qz]`.
    pub frame_from_voxel: [f64; 7],
}

impl<S: Frame> Volume<S> {
    /// A volume; `None` if `data` does not hold `nx * ny * nz` values or a spacing is not
    /// positive and finite.
    #[must_use]
    pub fn new(dims: [usize; 3], spacing: [f64; 3], frame_from_voxel: Pose<S, Voxel>, data: Vec<f32>) -> Option<Self> {
        let n = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if data.len() != n || !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return None;
        }
        Some(Self {
            dims,
            spacing,
            frame_from_voxel,
            data,
        })
    }

    /// Value at integer voxel `(i, j, k)`; `None` outside.
    #[must_use]
    pub fn get(&self, i: usize, j: usize, k: usize) -> Option<f32> {
        let [nx, ny, nz] = self.dims;
        (i < nx && j < ny && k < nz).then(|| self.data[(k * ny + j) * nx + i])
    }

    /// Physical extent of the grid between the outermost voxel centres, along each axis (mm).
    #[must_use]
    pub fn extent_mm(&self) -> [f64; 3] {
        [0, 1, 2].map(|a| (self.dims[a].saturating_sub(1)) as f64 * self.spacing[a])
    }

    /// The header.
    #[must_use]
    pub fn header(&self) -> VolumeHeader {
        VolumeHeader {
            dims: self.dims,
            spacing: self.spacing,
            frame_from_voxel: self.frame_from_voxel.to_array(),
        }
    }
}
