//! The coordinate frames of the procedure (paper Fig. 3a).
//!
//! Each frame is a zero-sized marker type. Frames that exist once per view or per vertebra
//! ([`CarmView`], [`Vertebra`]) are one type each; which view or level a value belongs to is
//! carried at run time next to the value, because registration handles lists of them.

/// A coordinate frame marker. Implemented only by the zero-sized types of this module.
pub trait Frame: Copy + Clone + core::fmt::Debug + PartialEq + 'static {
    /// Short name used in diagnostics and logs (`"Carm"`, `"DF"`, …).
    const NAME: &'static str;
}

macro_rules! frames {
    ($($(#[$doc:meta])* $name:ident => $short:literal;)*) => {
        $(
            $(#[$doc])*
            #[derive(Copy, Clone, Debug, PartialEq, Eq, Default)]
            pub struct $name;
            impl Frame for $name {
                const NAME: &'static str = $short;
            }
        )*
    };
}

frames! {
    /// The X-ray source of the reference C-arm view (view 0): the pinhole camera frame.
    Carm => "Carm0";
    /// The X-ray source of a non-reference C-arm view `k` (the index travels with the value).
    CarmView => "CarmK";
    /// The injection-device model frame `D` / `ID` (centre of the injector tube).
    Device => "D";
    /// The optical marker body rigidly attached to the injector (`DF`).
    DeviceMarker => "DF";
    /// The static (patient) reference marker fixed to the bed or patient (`SF`).
    PatientRef => "SF";
    /// The optical tracker's own measurement frame (the camera of the Polaris).
    Tracker => "Tracker";
    /// The robot base (`RB`), where the UR-10's forward kinematics start.
    RobotBase => "RB";
    /// The robot's tool flange (end of the UR-10 kinematic chain).
    Flange => "Flange";
    /// The needle tip: origin at the tip, +z along the needle axis pointing forward (insertion
    /// direction).
    NeedleTip => "Tip";
    /// The pre-operative CT in LPS millimetres (DICOM patient coordinates).
    Ct => "CT";
    /// One vertebra's reference frame, at its centroid (the level travels with the value).
    Vertebra => "V";
    /// Continuous voxel-index coordinates of a volume (`(i, j, k)`, voxel centres at integers).
    Voxel => "Voxel";
}
