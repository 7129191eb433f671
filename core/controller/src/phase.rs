//! The procedure phases.

use serde::{Deserialize, Serialize};

use crate::output::Hazard;

/// Where the acquisition workflow (paper Fig. 4) stands within one C-arm view.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum AcquireStep {
    /// Waiting for the operator to confirm the C-arm is at this view.
    AwaitView,
    /// The spine image of this view was requested.
    SpineImage {
        /// The open request.
        request_id: u32,
    },
    /// Moving the robot to taught configuration `config` (joint space, free-space speed).
    MoveToConfig {
        /// Configuration index.
        config: u8,
    },
    /// Settled at `config`: averaging `samples` tracker frames of the device marker.
    Measure {
        /// Configuration index.
        config: u8,
        /// Frames averaged so far.
        samples: u8,
    },
    /// The device image at `config` was requested.
    DeviceImage {
        /// Configuration index.
        config: u8,
        /// The open request.
        request_id: u32,
    },
}

/// A motion phase that a Hold interrupted, with what is needed to continue it.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Interrupted {
    /// Acquisition (resumes by re-doing the current step).
    Acquire {
        /// View.
        view: u8,
        /// Step.
        step: AcquireStep,
    },
    /// Approach to target.
    Approach {
        /// Target.
        target: u8,
    },
    /// Insertion.
    Insert {
        /// Target.
        target: u8,
    },
    /// Detach.
    Detach {
        /// Target.
        target: u8,
    },
    /// Retraction.
    Retract {
        /// Target.
        target: u8,
        /// Whether the procedure ends after it.
        abort: bool,
    },
    /// Nothing was moving (Idle, Register, Done).
    None,
}

/// The phase of the procedure.
///
/// ```text
///            LoadPlan ok                 all views × configs imaged
///   Idle ───────────────▶ Acquire ─────────────────────────────▶ Register
///    ▲ │ rejected: stay     ▲  (view k: confirm → spine image        │ result verified
///    └─┘                    │   → J × (move to config → image))      │ (permit minted)
///                           │                                        ▼
///                           │ registration stale          ┌──────▶ Approach ──▶ Insert ──▶ Detach
///                           │ or patient moved            │ next      (start pose    (line to     │ needle
///                           └─────────────────────────────┤ target     reached)       target)     │ released
///                                                         │                                      ▼
///                                           Done ◀────────┴──────────────────────────────── Retract
///                                      (no targets left)                    (back to start pose)
///
///   any motion phase ──guard stop──▶ Hold ──Resume──▶ the interrupted phase (when allowed)
///                                     │  ──Retract─▶ Retract
///   any phase ──EStop/Abort/robot e-stop──▶ SafeStop ──Retract (robot ready)──▶ Retract(abort) ──▶ Done
///   any phase ──internal error──▶ Fault (terminal)
/// ```
///
/// Resume rules: after H2 (deviation) or H3 (overshoot) only Retract is allowed; after H6
/// (patient motion) Resume re-acquires when the needle is outside the patient, otherwise only
/// Retract; after H1 (registration rejected) Resume re-acquires; otherwise Resume continues the
/// interrupted phase and its guards are evaluated again on the next cycle.
#[derive(Copy, Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Phase {
    /// Waiting for a valid plan.
    Idle,
    /// Acquiring the registration images.
    Acquire {
        /// Current C-arm view.
        view: u8,
        /// Step within the view.
        step: AcquireStep,
    },
    /// Waiting for the registration result.
    Register {
        /// The open request.
        request_id: u32,
    },
    /// Moving to the start pose above the skin entry.
    Approach {
        /// Target index.
        target: u8,
        /// Consecutive cycles within the arrival tolerance.
        settled: u16,
    },
    /// Inserting along the line.
    Insert {
        /// Target index.
        target: u8,
        /// Setpoint depth from the skin entry (mm).
        depth: f64,
        /// Consecutive cycles within the target tolerance.
        settled: u16,
    },
    /// Releasing the needle.
    Detach {
        /// Target index.
        target: u8,
    },
    /// Retracting along the line to the start pose.
    Retract {
        /// Target index.
        target: u8,
        /// Setpoint depth (mm).
        depth: f64,
        /// Consecutive cycles within the arrival tolerance.
        settled: u16,
        /// The procedure ends after this retraction (it follows a SafeStop).
        abort: bool,
    },
    /// Stopped by a guard; resumable.
    Hold {
        /// The hazard whose guard stopped.
        reason: Hazard,
        /// What was interrupted.
        interrupted: Interrupted,
    },
    /// Aborted: zero velocity; only a safe retract is allowed.
    SafeStop {
        /// The target whose line a retract would follow, if one was active.
        target: Option<u8>,
    },
    /// All targets done (or the procedure was aborted and retracted).
    Done {
        /// True when the procedure ended by abort.
        aborted: bool,
    },
    /// Unrecoverable error; zero velocity forever.
    Fault,
}

/// The phase without its data, for traces and reports.
#[derive(Copy, Clone, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, Deserialize)]
pub enum PhaseKind {
    /// [`Phase::Idle`].
    Idle,
    /// [`Phase::Acquire`].
    Acquire,
    /// [`Phase::Register`].
    Register,
    /// [`Phase::Approach`].
    Approach,
    /// [`Phase::Insert`].
    Insert,
    /// [`Phase::Detach`].
    Detach,
    /// [`Phase::Retract`].
    Retract,
    /// [`Phase::Hold`].
    Hold,
    /// [`Phase::SafeStop`].
    SafeStop,
    /// [`Phase::Done`].
    Done,
    /// [`Phase::Fault`].
    Fault,
}

impl Phase {
    /// The phase's kind.
    #[must_use]
    pub fn kind(&self) -> PhaseKind {
        match self {
            Phase::Idle => PhaseKind::Idle,
            Phase::Acquire { .. } => PhaseKind::Acquire,
            Phase::Register { .. } => PhaseKind::Register,
            Phase::Approach { .. } => PhaseKind::Approach,
            Phase::Insert { .. } => PhaseKind::Insert,
            Phase::Detach { .. } => PhaseKind::Detach,
            Phase::Retract { .. } => PhaseKind::Retract,
            Phase::Hold { .. } => PhaseKind::Hold,
            Phase::SafeStop { .. } => PhaseKind::SafeStop,
            Phase::Done { .. } => PhaseKind::Done,
            Phase::Fault => PhaseKind::Fault,
        }
    }

    /// True in phases where the controller commands robot motion every cycle.
    #[must_use]
    pub fn is_motion(&self) -> bool {
        matches!(
            self,
            Phase::Acquire {
                step: AcquireStep::MoveToConfig { .. },
                ..
            } | Phase::Approach { .. }
                | Phase::Insert { .. }
                | Phase::Retract { .. }
        )
    }
}
