//! The simulated C-arm: where it stands relative to the robot base (nominally and truly), its
//! views (AP and two orbital side views) and its detector.
//!
//! # Frames
//!
//! `Carm` is the reference (AP, view 0) source frame: origin at the X-ray source, +z along the
//! central ray towards the detector (the patient lies prone, so the source is under the table
//! and the detector above the patient's back), image columns along +x, rows along +y (the
//! geometry of [`foramen_imaging::camera::CarmGeometry`]). `CarmView` is view `k`'s source
//! frame; `T_{Ck←C0}` is the view's pose relative to the reference.
//!
//! # Error sources (what is true and what is nominal)
//!
//! * **Set-up**: the operator centres the C-arm on the planned vertebrae. Nominally the
//!   isocentre lies [`CarmSettings::iso_above_spine_mm`] above the plan's spine centre (between
//!   the spine and the injection device, so that both stay in the field of every view), in the
//!   AP orientation of the nominal CT placement. The true reference pose differs from it by a
//!   rigid error about the isocentre, uniform in ±[`CarmSettings::setup_mm`] per axis and
//!   ±[`CarmSettings::setup_deg`] per axis.
//! * **Repeatability**: each view is an orbital rotation about the isocentre by its nominal
//!   angle (0, +a, −a); the true view differs from the nominal one by a further rigid error about
//!   the isocentre, uniform in ±[`CarmSettings::repeat_mm`] and ±[`CarmSettings::repeat_deg`]
//!   per axis (the C-arm's mechanical repeatability and the operator's angle read-out).
//!
//! The registration never sees the true poses: it gets the images and the nominal set-up only
//! (as an initial estimate), and recovers the views from the injection device.

use foramen_geometry::{Carm, CarmView, Point, Pose, RobotBase};
use foramen_imaging::camera::CarmGeometry;
use nalgebra::{UnitQuaternion, Vector3};
use rand::Rng;
use rand::rngs::StdRng;

const DEG: f64 = core::f64::consts::PI / 180.0;

/// How the simulated C-arm is set up and how far its poses are off.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmSettings {
    /// Detector resolution relative to the CIOS Fusion's 1536² (0.25: a 4×4-binned 384² image).
    pub detector_scale: f64,
    /// Source to isocentre (mm).
    pub source_to_iso_mm: f64,
    /// Nominal height of the isocentre above the spine centre, towards the detector (mm).
    pub iso_above_spine_mm: f64,
    /// Nominal orbital angle of the two side views (deg; +a and −a; the paper's simulation
    /// 20–25°, its cadaver study 40–50°).
    pub side_view_deg: f64,
    /// Set-up error of the reference pose: translation uniform in ±this per axis (mm).
    pub setup_mm: f64,
    /// …rotation uniform in ±this per axis (deg).
    pub setup_deg: f64,
    /// Per-view repeatability error: translation uniform in ±this per axis (mm).
    pub repeat_mm: f64,
    /// …rotation uniform in ±this per axis (deg).
    pub repeat_deg: f64,
    /// Photons per pixel at full resolution (a binned pixel collects `1/scale²` as many).
    pub photons_per_pixel: f64,
}

impl Default for CarmSettings {
    /// 384² images, 700 mm source–isocentre, isocentre 100 mm above the spine, side views
    /// ±22.5°, set-up error ±5 mm / ±2°, repeatability ±0.5 mm / ±0.3°, 2000 photons per
    /// full-resolution pixel (the study's exposure).
    fn default() -> Self {
        Self {
            detector_scale: 0.25,
            source_to_iso_mm: 700.0,
            iso_above_spine_mm: 100.0,
            side_view_deg: 22.5,
            setup_mm: 5.0,
            setup_deg: 2.0,
            repeat_mm: 0.5,
            repeat_deg: 0.3,
            photons_per_pixel: 2000.0,
        }
    }
}

impl CarmSettings {
    /// The cadaver study's wider side views (±45°).
    #[must_use]
    pub fn wide() -> Self {
        Self {
            side_view_deg: 45.0,
            ..Self::default()
        }
    }

    /// The detector (intrinsics) of the images.
    #[must_use]
    pub fn detector(&self) -> CarmGeometry {
        let full = CarmGeometry::cios_fusion();
        let w = (full.width as f64 * self.detector_scale).round() as usize;
        CarmGeometry::centred(w, w, full.pixel_mm * full.width as f64 / w as f64, full.sdd_mm)
    }

    /// Checks the settings.
    ///
    /// # Errors
    /// A message naming the setting and its value.
    pub fn validate(&self) -> Result<(), String> {
        if !(self.detector_scale.is_finite() && (0.0625..=1.0).contains(&self.detector_scale)) {
            return Err(format!(
                "C-arm detector_scale = {}: must lie in [0.0625, 1]",
                self.detector_scale
            ));
        }
        for (what, v) in [
            ("source_to_iso_mm", self.source_to_iso_mm),
            ("photons_per_pixel", self.photons_per_pixel),
        ] {
            if !(v.is_finite() && v > 0.0) {
                return Err(format!("C-arm {what} = {v}: must be positive"));
            }
        }
        for (what, v) in [
            ("iso_above_spine_mm", self.iso_above_spine_mm),
            ("side_view_deg", self.side_view_deg),
            ("setup_mm", self.setup_mm),
            ("setup_deg", self.setup_deg),
            ("repeat_mm", self.repeat_mm),
            ("repeat_deg", self.repeat_deg),
        ] {
            if !(v.is_finite() && v >= 0.0) {
                return Err(format!("C-arm {what} = {v}: must be finite and non-negative"));
            }
        }
        if self.side_view_deg >= 90.0 {
            return Err(format!(
                "C-arm side_view_deg = {}: must be below 90",
                self.side_view_deg
            ));
        }
        Ok(())
    }
}

/// The C-arm's poses: the nominal set-up the registration may start from, and the truth.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmPoses {
    /// Nominal `T_{C0←RB}`.
    pub nominal_carm_from_rb: Pose<Carm, RobotBase>,
    /// Nominal views `T_{Ck←C0}` (view 0 identity).
    pub nominal_views: Vec<Pose<CarmView, Carm>>,
    /// True `T_{C0←RB}`.
    pub true_carm_from_rb: Pose<Carm, RobotBase>,
    /// True views `T_{Ck←C0}` (view 0 identity: the reference is the true view 0).
    pub true_views: Vec<Pose<CarmView, Carm>>,
}

/// A rigid error about `centre`: rotation uniform in ±`deg` per axis (`Rz·Ry·Rx`), translation
/// uniform in ±`mm` per axis.
fn error_about<F: foramen_geometry::Frame>(rng: &mut StdRng, centre: &Point<F>, mm: f64, deg: f64) -> Pose<F, F> {
    let mut a = [0.0; 3];
    for v in &mut a {
        *v = (2.0 * rng.random::<f64>() - 1.0) * deg * DEG;
    }
    let mut t = [0.0; 3];
    for v in &mut t {
        *v = (2.0 * rng.random::<f64>() - 1.0) * mm;
    }
    let r = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a[2])
        * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), a[1])
        * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), a[0]);
    let c = centre.coords.coords;
    Pose::from_parts(c - r * c + Vector3::from(t), r)
}

/// The orbital view `T_{Ck←C0}` by `angle` about the axis through `iso` along the reference
/// camera's y axis (the patient's long axis in the AP view).
#[must_use]
pub fn orbital_view(iso: &Point<Carm>, angle: f64) -> Pose<CarmView, Carm> {
    let r = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), angle);
    let c = iso.coords.coords;
    let c0_from_ck: Pose<Carm, CarmView> = Pose::from_parts(c - r * c, r);
    c0_from_ck.inverse()
}

impl CarmPoses {
    /// Sets the C-arm up: the nominal reference `nominal_carm_from_rb` (from the plan's nominal
    /// patient placement), `views` views (view 0 AP, then +a, −a, +a, …), and the true poses
    /// drawn from `rng` as the module docs say.
    #[must_use]
    pub fn draw(
        settings: &CarmSettings,
        nominal_carm_from_rb: Pose<Carm, RobotBase>,
        views: usize,
        rng: &mut StdRng,
    ) -> Self {
        let iso = Point::<Carm>::new(0.0, 0.0, settings.source_to_iso_mm);
        let a = settings.side_view_deg * DEG;
        let nominal_views: Vec<Pose<CarmView, Carm>> = (0..views.max(1))
            .map(|k| match k {
                0 => Pose::identity_between(),
                k if k % 2 == 1 => orbital_view(&iso, a),
                _ => orbital_view(&iso, -a),
            })
            .collect();
        let setup = error_about(rng, &iso, settings.setup_mm, settings.setup_deg);
        let true_carm_from_rb = setup * nominal_carm_from_rb;
        let true_views = nominal_views
            .iter()
            .enumerate()
            .map(|(k, v)| {
                if k == 0 {
                    *v
                } else {
                    let e = error_about(
                        rng,
                        &Point::<CarmView>::new(0.0, 0.0, settings.source_to_iso_mm),
                        settings.repeat_mm,
                        settings.repeat_deg,
                    );
                    e * *v
                }
            })
            .collect();
        Self {
            nominal_carm_from_rb,
            nominal_views,
            true_carm_from_rb,
            true_views,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn the_true_views_are_off_the_nominal_by_about_the_documented_error() {
        let s = CarmSettings::default();
        let mut rng = StdRng::seed_from_u64(3);
        let p = CarmPoses::draw(&s, Pose::identity_between(), 3, &mut rng);
        assert_eq!(p.nominal_views.len(), 3);
        assert_eq!(p.true_views[0], p.nominal_views[0]);
        let iso = Point::<Carm>::new(0.0, 0.0, s.source_to_iso_mm);
        for k in 1..3 {
            let (mm, rad) = p.true_views[k].difference(&p.nominal_views[k]);
            // Each axis within ±0.3°: the rotation within √3·0.3°; the isocentre moves by the
            // translation error only (≤ √3·0.5 mm), points elsewhere also by the rotation.
            assert!(rad <= 3f64.sqrt() * 0.3 * DEG + 1e-12, "view {k}: {rad} rad");
            assert!(rad > 0.0, "view {k}: no repeatability error drawn");
            let d = p.true_views[k].transform_point(&iso).coords.coords
                - p.nominal_views[k].transform_point(&iso).coords.coords;
            assert!(
                d.norm() <= 3f64.sqrt() * 0.5 + 1e-9,
                "view {k}: isocentre off by {} mm ({mm})",
                d.norm()
            );
        }
        // The side views orbit about the isocentre by ±22.5° nominally.
        let (_, r1) = p.nominal_views[1].difference(&Pose::identity_between());
        assert!((r1 - 22.5 * DEG).abs() < 1e-12);
        assert!(
            p.nominal_views[1]
                .transform_point(&iso)
                .coords
                .coords
                .metric_distance(&iso.coords.coords)
                < 1e-9
        );
        let (mm, _) = p.true_carm_from_rb.difference(&p.nominal_carm_from_rb);
        assert!(mm > 0.0 && mm < 5.0 * 3f64.sqrt() + 700.0 * 2.0 * 3f64.sqrt() * DEG);
    }

    #[test]
    fn bad_settings_are_named() {
        let s = CarmSettings {
            side_view_deg: 95.0,
            ..CarmSettings::default()
        };
        assert!(s.validate().unwrap_err().contains("side_view_deg"));
        let s = CarmSettings {
            photons_per_pixel: f64::NAN,
            ..CarmSettings::default()
        };
        assert!(s.validate().unwrap_err().contains("photons_per_pixel"));
        assert!(CarmSettings::wide().validate().is_ok());
    }
}
