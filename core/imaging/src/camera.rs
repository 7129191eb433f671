//! The C-arm as a pinhole camera.
//!
//! Frame convention (the `Carm` frame of `foramen-geometry`): the X-ray source is the origin;
//! +z points from the source through the detector centre (the principal ray); the detector
//! plane is `z = sdd_mm`; +x runs along increasing image columns `u` and +y along increasing
//! rows `v`. Pixel `(u, v)` (integer = pixel centre, `(0, 0)` top-left) lies at
//! `x = (u − cu) · pixel_mm`, `y = (v − cv) · pixel_mm` on the detector, with principal point
//! `(cu, cv)` in pixels. So a point `p` in `Carm` projects to
//! `u = cu + sdd · p.x / (p.z · pixel_mm)`, `v = cv + sdd · p.y / (p.z · pixel_mm)`.

use foramen_geometry::{Carm, Direction, Point};
use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

/// Intrinsic geometry of a C-arm image.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CarmGeometry {
    /// Image columns.
    pub width: usize,
    /// Image rows.
    pub height: usize,
    /// Detector pixel pitch (mm), isotropic.
    pub pixel_mm: f64,
    /// Source-to-detector distance (mm).
    pub sdd_mm: f64,
    /// Principal point, column (pixels).
    pub cu: f64,
    /// Principal point, row (pixels).
    pub cv: f64,
}

impl CarmGeometry {
    /// Siemens CIOS Fusion as in the paper: 1536 × 1536, 0.194 mm, SDD 1020 mm, principal
    /// point at the image centre.
    #[must_use]
    pub fn cios_fusion() -> Self {
        Self::centred(1536, 1536, 0.194, 1020.0)
    }

    /// A geometry with the principal point at the image centre.
    #[must_use]
    pub fn centred(width: usize, height: usize, pixel_mm: f64, sdd_mm: f64) -> Self {
        Self {
            width,
            height,
            pixel_mm,
            sdd_mm,
            cu: (width as f64 - 1.0) / 2.0,
            cv: (height as f64 - 1.0) / 2.0,
        }
    }

    /// The same detector downsampled by `factor` (e.g. 0.25 for the paper's 4×): fewer, larger
    /// pixels covering the same field.
    #[must_use]
    pub fn downsampled(&self, factor: f64) -> Self {
        let width = ((self.width as f64) * factor).round().max(1.0) as usize;
        let height = ((self.height as f64) * factor).round().max(1.0) as usize;
        let pixel_mm = self.pixel_mm * self.width as f64 / width as f64;
        // Keep the principal point at the same physical detector position.
        let cu = (self.cu + 0.5) * width as f64 / self.width as f64 - 0.5;
        let cv = (self.cv + 0.5) * height as f64 / self.height as f64 - 0.5;
        Self {
            width,
            height,
            pixel_mm,
            sdd_mm: self.sdd_mm,
            cu,
            cv,
        }
    }

    /// Projects a point (pixels); `None` when it is not in front of the source.
    #[must_use]
    pub fn project(&self, p: &Point<Carm>) -> Option<[f64; 2]> {
        let c = p.coords;
        if c.z.is_nan() || c.z <= 0.0 {
            return None;
        }
        let f = self.sdd_mm / (c.z * self.pixel_mm);
        Some([self.cu + f * c.x, self.cv + f * c.y])
    }

    /// The detector point of pixel `(u, v)` in `Carm` (mm).
    #[must_use]
    pub fn detector_point(&self, u: f64, v: f64) -> Point<Carm> {
        Point::new(
            (u - self.cu) * self.pixel_mm,
            (v - self.cv) * self.pixel_mm,
            self.sdd_mm,
        )
    }

    /// The unit direction from the source through pixel `(u, v)`.
    #[must_use]
    pub fn ray(&self, u: f64, v: f64) -> Direction<Carm> {
        let d = self.detector_point(u, v).coords.coords;
        Direction::try_new(d, 1e-12).unwrap_or_else(|| Direction::from_unit(Vector3::z_axis()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_principal_ray_hits_the_principal_point() {
        let g = CarmGeometry::cios_fusion();
        let p = g.project(&Point::new(0.0, 0.0, 500.0)).unwrap();
        assert!((p[0] - 767.5).abs() < 1e-12 && (p[1] - 767.5).abs() < 1e-12);
    }

    #[test]
    fn projection_inverts_the_ray() {
        let g = CarmGeometry::cios_fusion().downsampled(0.25);
        for (u, v) in [(0.0, 0.0), (100.5, 17.25), (383.0, 383.0)] {
            let d = g.ray(u, v);
            let p = Point::<Carm>::from(nalgebra::Point3::from(d.u.into_inner() * 700.0));
            let q = g.project(&p).unwrap();
            assert!(
                (q[0] - u).abs() < 1e-9 && (q[1] - v).abs() < 1e-9,
                "{q:?} vs ({u}, {v})"
            );
        }
    }

    #[test]
    fn downsampling_keeps_the_field_of_view() {
        let g = CarmGeometry::cios_fusion();
        let d = g.downsampled(0.25);
        assert_eq!((d.width, d.height), (384, 384));
        assert!((d.width as f64 * d.pixel_mm - g.width as f64 * g.pixel_mm).abs() < 1e-9);
        // The image corners map to the same detector positions (pixel edges).
        let a = g.detector_point(-0.5, -0.5);
        let b = d.detector_point(-0.5, -0.5);
        assert!(a.distance(&b) < 1e-9);
    }
}
