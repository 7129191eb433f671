//! The routing table's safety-relevant rows.

use foramen_controller::{EventKind, PhaseKind, Route, route};

const PHASES: [PhaseKind; 11] = [
    PhaseKind::Idle,
    PhaseKind::Acquire,
    PhaseKind::Register,
    PhaseKind::Approach,
    PhaseKind::Insert,
    PhaseKind::Detach,
    PhaseKind::Retract,
    PhaseKind::Hold,
    PhaseKind::SafeStop,
    PhaseKind::Done,
    PhaseKind::Fault,
];

#[test]
fn device_data_reaches_the_guards_in_every_live_phase() {
    for p in PHASES.into_iter().filter(|p| *p != PhaseKind::Fault) {
        for e in [EventKind::Tracker, EventKind::Robot, EventKind::Injector] {
            assert_eq!(route(p, e), Route::Handle, "{p:?} {e:?}");
        }
    }
}

#[test]
fn abort_and_estop_are_handled_in_every_live_phase() {
    for p in PHASES.into_iter().filter(|p| *p != PhaseKind::Fault) {
        assert_eq!(route(p, EventKind::EStop), Route::Handle, "{p:?}");
        assert_eq!(route(p, EventKind::Abort), Route::Handle, "{p:?}");
    }
}

#[test]
fn a_plan_is_loaded_only_in_idle_and_results_only_where_awaited() {
    for p in PHASES {
        assert_eq!(
            route(p, EventKind::LoadPlan) == Route::Handle,
            p == PhaseKind::Idle,
            "{p:?}"
        );
        assert_eq!(
            route(p, EventKind::Registration) == Route::Handle,
            p == PhaseKind::Register,
            "{p:?}"
        );
        assert_eq!(
            route(p, EventKind::Image) == Route::Handle,
            p == PhaseKind::Acquire,
            "{p:?}"
        );
        let resumable = route(p, EventKind::Resume) == Route::Handle;
        assert_eq!(resumable, p == PhaseKind::Hold, "{p:?}");
    }
}

#[test]
fn nothing_is_handled_after_a_fault() {
    for e in [
        EventKind::LoadPlan,
        EventKind::Tracker,
        EventKind::Robot,
        EventKind::Injector,
        EventKind::Image,
        EventKind::Registration,
        EventKind::ConfirmView,
        EventKind::Pause,
        EventKind::Resume,
        EventKind::Retract,
        EventKind::Abort,
        EventKind::EStop,
    ] {
        assert_ne!(route(PhaseKind::Fault, e), Route::Handle, "{e:?}");
    }
}
