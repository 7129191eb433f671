//! 3D scalar volumes on a regular grid, placed in the CT frame.

use foramen_geometry::{Ct, Pose, Voxel};
use serde::{Deserialize, Serialize};

/// A regular 3D grid of `f32` values: voxel `(i, j, k)` is `data[(k * ny + j) * nx + i]`.
///
/// `ct_from_voxel` maps continuous voxel-index coordinates (voxel centres at integer indices)
/// to the CT frame (LPS, mm). It is a rigid pose; the voxel spacing is separate
/// ([`Volume::spacing`]), so the full index→LPS map is `ct_from_voxel * diag(spacing)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Volume {
    /// Grid size `[nx, ny, nz]`.
    pub dims: [usize; 3],
    /// Voxel spacing along i, j, k (mm).
    pub spacing: [f64; 3],
    /// Rigid placement of the (spacing-scaled) index frame in the CT frame.
    pub ct_from_voxel: Pose<Ct, Voxel>,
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
    pub ct_from_voxel: [f64; 7],
}

impl Volume {
    /// A volume; `None` if `data` does not hold `nx * ny * nz` values or a spacing is not
    /// positive and finite.
    #[must_use]
    pub fn new(dims: [usize; 3], spacing: [f64; 3], ct_from_voxel: Pose<Ct, Voxel>, data: Vec<f32>) -> Option<Self> {
        let n = dims[0].checked_mul(dims[1])?.checked_mul(dims[2])?;
        if data.len() != n || !spacing.iter().all(|s| s.is_finite() && *s > 0.0) {
            return None;
        }
        Some(Self {
            dims,
            spacing,
            ct_from_voxel,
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
        let t = self.ct_from_voxel.translation();
        let q = self.ct_from_voxel.rotation();
        VolumeHeader {
            dims: self.dims,
            spacing: self.spacing,
            ct_from_voxel: [t.x, t.y, t.z, q.w, q.i, q.j, q.k],
        }
    }
}
