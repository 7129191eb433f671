//! The device pose from BB observations: the step between a BB detector
//! ([`crate::detect`], or manual annotation) and the hand-eye and needle calibrations.
//!
//! A detector reports [`BbObservation`]s: a centre in pixels, which model BB it is (when it
//! knows), and a confidence. [`device_pose_from_bbs`] keeps the labelled observations at or
//! above [`BbPnpSettings::min_confidence`], checks the labels, and runs the existing PnP of
//! `foramen_registration::pnp` on them ([`pnp::solve_pnp`], or [`pnp::solve_pnp_ransac`] when
//! [`BbPnpSettings::ransac_seed`] is set, for detections that may contain mislabels).
//! Unlabelled observations (`bb_index: None`) are counted but not used: matching them to the
//! model is the detector's job.

use foramen_geometry::{Device, Point};
use foramen_imaging::CarmGeometry;
use foramen_registration::pnp::{self, PnpError, PnpResult, RansacSettings, RefineSettings};
use serde::{Deserialize, Serialize};

/// One detected BB centre in an image.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BbObservation {
    /// The centre (pixels `(u, v)`).
    pub centre_px: [f64; 2],
    /// Index of the model BB (into the device model's `bb_centres`), when known.
    pub bb_index: Option<usize>,
    /// Detector confidence in `[0, 1]` (1 for manual annotation).
    pub confidence: f64,
}

/// Settings of [`device_pose_from_bbs`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct BbPnpSettings {
    /// Observations below this confidence are ignored (in `[0, 1]`).
    pub min_confidence: f64,
    /// `Some(seed)`: seeded RANSAC ([`RansacSettings::with_seed`]); `None`: plain PnP.
    pub ransac_seed: Option<u64>,
    /// The PnP refinement.
    pub refine: RefineSettings,
}

impl Default for BbPnpSettings {
    /// Confidence ≥ 0.5, plain PnP, default refinement.
    fn default() -> Self {
        Self {
            min_confidence: 0.5,
            ransac_seed: None,
            refine: RefineSettings::default(),
        }
    }
}

/// Why BB observations gave no device pose.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum BbError {
    /// An observation names a BB the model does not have.
    #[error("observation {observation} names BB {bb_index}, but the model has {model_bbs} BBs")]
    UnknownBb {
        /// The observation.
        observation: usize,
        /// The BB it names.
        bb_index: usize,
        /// BBs in the model.
        model_bbs: usize,
    },
    /// Two used observations name the same BB.
    #[error("observations {first} and {second} both name BB {bb_index}")]
    DuplicateBb {
        /// The first observation.
        first: usize,
        /// The second.
        second: usize,
        /// The BB.
        bb_index: usize,
    },
    /// An observation's centre or confidence is NaN or infinite, or the confidence is outside
    /// `[0, 1]`.
    #[error("observation {observation}: centre or confidence is not finite, or confidence outside [0, 1]")]
    BadObservation {
        /// The observation.
        observation: usize,
    },
    /// A settings value is out of range; the text names it.
    #[error("invalid BB PnP settings: {0}")]
    InvalidSettings(&'static str),
    /// The PnP failed (too few usable observations, degenerate, …).
    #[error(
        "PnP on {used} labelled BBs ({unlabelled} unlabelled, {low_confidence} below the confidence threshold): {source}"
    )]
    Pnp {
        /// Observations used.
        used: usize,
        /// Unlabelled observations skipped.
        unlabelled: usize,
        /// Low-confidence observations skipped.
        low_confidence: usize,
        /// The PnP error.
        #[source]
        source: PnpError,
    },
}

/// The device model's pose in the C-arm from BB observations (see the module docs).
///
/// # Errors
///
/// [`BbError`]: an unknown or repeated BB label, a bad observation, invalid settings, or the
/// PnP's own error (with the counts of what was used and skipped).
pub fn device_pose_from_bbs(
    camera: &CarmGeometry,
    model_bbs: &[Point<Device>],
    observations: &[BbObservation],
    settings: &BbPnpSettings,
) -> Result<PnpResult<Device>, BbError> {
    if !(settings.min_confidence >= 0.0 && settings.min_confidence <= 1.0) {
        return Err(BbError::InvalidSettings("min_confidence must be in [0, 1]"));
    }
    let mut used_by: Vec<Option<usize>> = vec![None; model_bbs.len()];
    let (mut points, mut pixels) = (Vec::new(), Vec::new());
    let (mut unlabelled, mut low_confidence) = (0, 0);
    for (i, o) in observations.iter().enumerate() {
        let finite = o.centre_px.iter().all(|v| v.is_finite());
        if !(finite && o.confidence >= 0.0 && o.confidence <= 1.0) {
            return Err(BbError::BadObservation { observation: i });
        }
        let Some(k) = o.bb_index else {
            unlabelled += 1;
            continue;
        };
        if k >= model_bbs.len() {
            return Err(BbError::UnknownBb {
                observation: i,
                bb_index: k,
                model_bbs: model_bbs.len(),
            });
        }
        if o.confidence < settings.min_confidence {
            low_confidence += 1;
            continue;
        }
        if let Some(first) = used_by[k] {
            return Err(BbError::DuplicateBb {
                first,
                second: i,
                bb_index: k,
            });
        }
        used_by[k] = Some(i);
        points.push(model_bbs[k]);
        pixels.push(o.centre_px);
    }
    let result = match settings.ransac_seed {
        None => pnp::solve_pnp(camera, &points, &pixels, &settings.refine),
        Some(seed) => {
            let r = RansacSettings {
                refine: settings.refine.clone(),
                ..RansacSettings::with_seed(seed)
            };
            pnp::solve_pnp_ransac(camera, &points, &pixels, &r)
        }
    };
    result.map_err(|source| BbError::Pnp {
        used: points.len(),
        unlabelled,
        low_confidence,
        source,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::{Carm, Pose};
    use foramen_imaging::device::DEFAULT_BB_CENTRES;
    use nalgebra::{UnitQuaternion, Vector3};

    fn scene() -> (CarmGeometry, Vec<Point<Device>>, Pose<Carm, Device>, Vec<BbObservation>) {
        let camera = CarmGeometry::cios_fusion();
        let bbs: Vec<Point<Device>> = DEFAULT_BB_CENTRES.iter().map(|c| Point::from_array(*c)).collect();
        let rot = UnitQuaternion::from_scaled_axis(Vector3::new(1.5, 0.2, -0.1));
        let pose: Pose<Carm, Device> = Pose::from_parts(Vector3::new(5.0, -10.0, 700.0), rot);
        let obs = bbs
            .iter()
            .enumerate()
            .map(|(k, b)| BbObservation {
                centre_px: camera.project(&pose.transform_point(b)).unwrap(),
                bb_index: Some(k),
                confidence: 1.0,
            })
            .collect();
        (camera, bbs, pose, obs)
    }

    #[test]
    fn labelled_observations_give_the_pose() {
        let (camera, bbs, pose, mut obs) = scene();
        // An unlabelled and a low-confidence detection are skipped.
        obs.push(BbObservation {
            centre_px: [10.0, 10.0],
            bb_index: None,
            confidence: 0.9,
        });
        obs[3].confidence = 0.1;
        let r = device_pose_from_bbs(&camera, &bbs, &obs, &BbPnpSettings::default()).unwrap();
        assert_eq!(r.num_inliers, 8);
        let (t, a) = pose.difference(&r.pose);
        assert!(t < 1e-9 && a < 1e-12, "{t} {a}");
        let ransac = BbPnpSettings {
            ransac_seed: Some(3),
            ..BbPnpSettings::default()
        };
        let r = device_pose_from_bbs(&camera, &bbs, &obs, &ransac).unwrap();
        assert_eq!(r.seed, Some(3));
    }

    #[test]
    fn bad_labels_are_named() {
        let (camera, bbs, _, mut obs) = scene();
        obs[5].bb_index = Some(2);
        assert_eq!(
            device_pose_from_bbs(&camera, &bbs, &obs, &BbPnpSettings::default()).unwrap_err(),
            BbError::DuplicateBb {
                first: 2,
                second: 5,
                bb_index: 2
            }
        );
        obs[5].bb_index = Some(42);
        assert!(matches!(
            device_pose_from_bbs(&camera, &bbs, &obs, &BbPnpSettings::default()).unwrap_err(),
            BbError::UnknownBb {
                observation: 5,
                bb_index: 42,
                ..
            }
        ));
        obs[5].bb_index = Some(5);
        obs[6].centre_px[0] = f64::NAN;
        assert_eq!(
            device_pose_from_bbs(&camera, &bbs, &obs, &BbPnpSettings::default()).unwrap_err(),
            BbError::BadObservation { observation: 6 }
        );
        let few: Vec<BbObservation> = obs[..3].to_vec();
        assert!(matches!(
            device_pose_from_bbs(&camera, &bbs, &few, &BbPnpSettings::default()).unwrap_err(),
            BbError::Pnp { used: 3, .. }
        ));
    }
}
