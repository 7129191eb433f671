//! Registration verification and the permit that motion toward the patient requires (H1).
//!
//! [`VerifiedRegistration`] can only be built by [`verify`] in this module (its fields are
//! private and it has no public constructor), in the manner of Tock's capabilities and
//! nalgebra's `Unit::try_new`. The approach and insertion motion laws take a
//! `&VerifiedRegistration`, so code that has not passed verification cannot call them.

use foramen_geometry::{ConvexZone, Ct, Device, DeviceMarker, Line, PatientRef, Pose};
use heapless::Vec;

use crate::config::{MAX_CONFIGS, MAX_TARGETS, Plan, RegistrationChecks};
use crate::event::RegistrationResult;
use crate::output::RegistrationCheck;

/// A registration that passed every check of [`verify`]: the permission to move toward the
/// patient along the lines it defines.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct VerifiedRegistration {
    request_id: u32,
    verified_at_ns: u64,
    objects: Vec<(u8, Pose<PatientRef, Ct>), MAX_TARGETS>,
}

/// A failed check: which, where, the value and the limit.
#[derive(Copy, Clone, Debug, PartialEq)]
pub struct Rejection {
    /// Which check.
    pub check: RegistrationCheck,
    /// View, config or target index.
    pub index: u8,
    /// Value found.
    pub value: f64,
    /// Limit.
    pub threshold: f64,
}

fn reject(check: RegistrationCheck, index: usize, value: f64, threshold: f64) -> Rejection {
    Rejection {
        check,
        index: index as u8,
        value,
        threshold,
    }
}

/// The planned line and safety zone of one target, expressed in the patient reference frame
/// through a verified registration.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct TargetGeometry {
    /// Entry → target line (`SF`).
    pub line: Line<PatientRef>,
    /// Safety zone (`SF`).
    pub zone: ConvexZone<PatientRef>,
}

impl VerifiedRegistration {
    /// The request the verified result answered.
    #[must_use]
    pub fn request_id(&self) -> u32 {
        self.request_id
    }

    /// When it was verified (ns).
    #[must_use]
    pub fn verified_at_ns(&self) -> u64 {
        self.verified_at_ns
    }

    /// `T^SF_CT` of a registered vertebra.
    #[must_use]
    pub fn sf_from_ct(&self, vertebra: u8) -> Option<Pose<PatientRef, Ct>> {
        self.objects.iter().find(|(v, _)| *v == vertebra).map(|(_, p)| *p)
    }

    /// The line and zone of plan target `target` in `SF`.
    #[must_use]
    pub fn target_geometry(&self, plan: &Plan, target: u8) -> Option<TargetGeometry> {
        let t = plan.targets.get(usize::from(target))?;
        let pose = self.sf_from_ct(t.vertebra)?;
        let line = Line {
            entry: pose * t.line.entry,
            target: pose * t.line.target,
        };
        Some(TargetGeometry {
            line,
            zone: t.zone.transformed(&pose),
        })
    }
}

/// Everything [`verify`] compares the result with.
pub struct VerifyInputs<'a> {
    /// The open request.
    pub request_id: u32,
    /// Arrival time of the result (ns).
    pub now_ns: u64,
    /// The plan.
    pub plan: &'a Plan,
    /// The thresholds.
    pub checks: &'a RegistrationChecks,
    /// Number of C-arm views acquired.
    pub views: usize,
    /// The device marker pose in `SF` measured at each taught configuration.
    pub marker_in_sf: &'a [Pose<PatientRef, DeviceMarker>],
    /// Calibration `T^DF_D`.
    pub marker_from_device: Pose<DeviceMarker, Device>,
}

/// Verifies a registration result; on success returns the permit.
///
/// Checks, in order: the request id; every pose is a valid rigid transform; convergence; one
/// cost per view and each below the limit; the final population spread; the registered device
/// pose at every taught configuration against tracker × calibration (an independent check of the
/// C-arm geometry the registration recovered); every target's vertebra registered; plausible
/// motion between neighbouring vertebrae; and each target inside its zone after transformation.
/// Reachability of the registered lines is checked by the controller, which owns the robot
/// model.
pub fn verify(result: &RegistrationResult, inputs: &VerifyInputs<'_>) -> Result<VerifiedRegistration, Rejection> {
    use RegistrationCheck as C;
    let c = inputs.checks;
    if result.request_id != inputs.request_id {
        return Err(reject(
            C::UnknownRequest,
            0,
            f64::from(result.request_id),
            f64::from(inputs.request_id),
        ));
    }
    let mut objects: Vec<(u8, Pose<PatientRef, Ct>), MAX_TARGETS> = Vec::new();
    for (i, o) in result.objects.iter().enumerate() {
        let pose = o
            .sf_from_ct
            .validate()
            .map_err(|_| reject(C::InvalidPose, i, 0.0, 0.0))?;
        if !(o.intervertebral_mm.is_finite() && o.intervertebral_rad.is_finite()) {
            return Err(reject(C::InvalidPose, i, 0.0, 0.0));
        }
        // Capacity equals the result's own capacity, so this cannot fail.
        let _ = objects.push((o.vertebra, pose));
    }
    let mut device: Vec<Pose<PatientRef, Device>, MAX_CONFIGS> = Vec::new();
    for (j, d) in result.device_in_sf.iter().enumerate() {
        let _ = device.push(d.validate().map_err(|_| reject(C::InvalidPose, j, 0.0, 0.0))?);
    }
    let m = &result.metrics;
    if !m.converged {
        return Err(reject(C::NotConverged, 0, 0.0, 1.0));
    }
    if m.view_cost.len() != inputs.views {
        return Err(reject(C::ViewCount, 0, m.view_cost.len() as f64, inputs.views as f64));
    }
    for (k, &cost) in m.view_cost.iter().enumerate() {
        if !(cost.is_finite() && cost <= c.max_view_cost) {
            return Err(reject(C::ViewCost, k, cost, c.max_view_cost));
        }
    }
    if !(m.spread_mm.is_finite() && m.spread_mm <= c.max_spread_mm) {
        return Err(reject(C::SpreadMm, 0, m.spread_mm, c.max_spread_mm));
    }
    if !(m.spread_rad.is_finite() && m.spread_rad <= c.max_spread_rad) {
        return Err(reject(C::SpreadRad, 0, m.spread_rad, c.max_spread_rad));
    }
    if device.len() != inputs.marker_in_sf.len() || device.is_empty() {
        return Err(reject(
            C::DeviceCount,
            0,
            device.len() as f64,
            inputs.marker_in_sf.len() as f64,
        ));
    }
    for (j, (reg, marker)) in device.iter().zip(inputs.marker_in_sf).enumerate() {
        let tracked = *marker * inputs.marker_from_device;
        let (mm, rad) = tracked.difference(reg);
        if !(mm <= c.max_tracker_disagreement_mm) {
            return Err(reject(C::TrackerMm, j, mm, c.max_tracker_disagreement_mm));
        }
        if !(rad <= c.max_tracker_disagreement_rad) {
            return Err(reject(C::TrackerRad, j, rad, c.max_tracker_disagreement_rad));
        }
    }
    for (i, o) in result.objects.iter().enumerate() {
        if o.intervertebral_mm > c.max_intervertebral_mm {
            return Err(reject(
                C::IntervertebralMm,
                i,
                o.intervertebral_mm,
                c.max_intervertebral_mm,
            ));
        }
        if o.intervertebral_rad > c.max_intervertebral_rad {
            return Err(reject(
                C::IntervertebralRad,
                i,
                o.intervertebral_rad,
                c.max_intervertebral_rad,
            ));
        }
    }
    let permit = VerifiedRegistration {
        request_id: result.request_id,
        verified_at_ns: inputs.now_ns,
        objects,
    };
    for (i, _) in inputs.plan.targets.iter().enumerate() {
        let Some(g) = permit.target_geometry(inputs.plan, i as u8) else {
            return Err(reject(C::MissingVertebra, i, 0.0, 0.0));
        };
        let depth = g.zone.signed_depth(&g.line.target);
        if !(depth <= 0.0) {
            return Err(reject(C::TargetOutsideZone, i, depth, 0.0));
        }
    }
    Ok(permit)
}

/// With the H1 guard switched off (the `guard-switches` test feature only): a permit minted
/// from whatever poses parse, without any check. Used to show the property suite catches a
/// missing H1 guard.
#[cfg(feature = "guard-switches")]
pub(crate) fn verify_unchecked_for_tests(result: &RegistrationResult, now_ns: u64) -> Option<VerifiedRegistration> {
    let mut objects = Vec::new();
    for o in &result.objects {
        let _ = objects.push((o.vertebra, o.sf_from_ct.validate().ok()?));
    }
    Some(VerifiedRegistration {
        request_id: result.request_id,
        verified_at_ns: now_ns,
        objects,
    })
}

/// Without the `guard-switches` feature H1 cannot be disabled, so this never mints a permit.
#[cfg(not(feature = "guard-switches"))]
pub(crate) fn verify_unchecked_for_tests(_result: &RegistrationResult, _now_ns: u64) -> Option<VerifiedRegistration> {
    None
}
