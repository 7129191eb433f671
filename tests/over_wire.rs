//! `foramen simulate --over-wire` (issue 8): the procedure's robot reached through our RTDE
//! driver on loopback TCP, the UR emulator running our uploaded URScript program and
//! integrating the simulated OR's joints; and its tracker through our NDI Combined API driver
//! polling BX from the NDI emulator serving the simulated tracker's frames.
//!
//! Over RTDE the controller must receive exactly what it receives in-process (RTDE carries
//! IEEE-754 doubles as they are, and the loop keeps the clock), for the default procedure, the
//! 500 Hz UR10e and every fault scenario. Over BX the frames keep their times and numbers and
//! their poses are rounded to f32, and the procedure comes out the same to a micrometre. A link
//! that fails mid-run leaves its stream stale and the controller holding, with the error
//! recorded, until the link reconnects and the procedure completes.

use foramen_controller::PhaseKind;
use foramen_controller::event::{Event, Input};
use foramen_controller::kinematics::RobotModel;
use foramen_controller::output::Hazard;
use foramen_emulators::wire::{WireCarm, WireRobot, WireSlicer, WireTracker};
use foramen_sim::carm::CarmSettings;
use foramen_sim::{FaultScenario, RunOutcome, Scenario, ScenarioConfig};

/// Runs `cfg` with the robot and the tracker over the wire (the tracker's link optionally
/// dropped after a frame).
fn run_both(cfg: &ScenarioConfig, drop_tracker_at: Option<u64>) -> (Scenario, RunOutcome) {
    let mut sc = Scenario::new(cfg.clone());
    sc.robot_link = Some(Box::new(
        WireRobot::start(sc.period()).expect("the robot's link starts"),
    ));
    let mut t = WireTracker::start(cfg).expect("the tracker's link starts");
    if let Some(n) = drop_tracker_at {
        t = t.dropping_connection_at_frame(n);
    }
    sc.tracker_link = Some(Box::new(t));
    let o = sc.run();
    (sc, o)
}

/// Runs `cfg` in-process, or with the robot over the wire (optionally dropping the link at a
/// cycle); returns the scenario after the run, the outcome, and the link's cycle count.
fn run(cfg: &ScenarioConfig, wire: bool, drop_at: Option<u64>) -> (Scenario, RunOutcome, u64) {
    let mut sc = Scenario::new(cfg.clone());
    if wire {
        let mut link = WireRobot::start(sc.period()).expect("the link starts");
        if let Some(n) = drop_at {
            link = link.dropping_connections_at_cycle(n);
        }
        sc.robot_link = Some(Box::new(link));
    }
    let outcome = sc.run();
    let cycles = sc.robot_link.as_ref().map_or(0, |l| l.cycles());
    (sc, outcome, cycles)
}

fn bytes<T: serde::Serialize>(v: &T) -> Vec<u8> {
    postcard::to_stdvec(v).expect("serialise")
}

/// The in-process and the over-the-wire run of `cfg` give the controller the same inputs, bit
/// for bit, and so the same commands, traces and outcome.
fn same_over_the_wire(cfg: &ScenarioConfig, what: &str) {
    let (a, oa, _) = run(cfg, false, None);
    let (b, ob, cycles) = run(cfg, true, None);
    assert!(
        b.device_errors.is_empty(),
        "{what}: device errors {:?}",
        b.device_errors
    );
    let robot_inputs = b
        .inputs
        .iter()
        .filter(|(_, i)| matches!(i, Input::Event(Event::Robot(_))))
        .count() as u64;
    assert!(robot_inputs > 10_000, "{what}: {robot_inputs} robot states");
    assert_eq!(cycles, robot_inputs, "{what}: one emulator cycle per robot state");
    assert_eq!(a.inputs.len(), b.inputs.len(), "{what}: input counts");
    for (k, (x, y)) in a.inputs.iter().zip(&b.inputs).enumerate() {
        assert!(bytes(x) == bytes(y), "{what}: input {k} differs: {x:?} vs {y:?}");
    }
    assert!(bytes(&a.commands) == bytes(&b.commands), "{what}: commands");
    assert!(bytes(&a.traces) == bytes(&b.traces), "{what}: traces");
    assert_eq!(oa.final_phase, ob.final_phase, "{what}");
    assert_eq!(ob.final_phase, cfg.expected_end().phase, "{what}: the documented end");
    assert_eq!(oa.end_time_ns, ob.end_time_ns, "{what}");
    assert_eq!(
        oa.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
        ob.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
        "{what}: tip errors"
    );
}

#[test]
fn the_default_procedure_over_the_wire_is_bit_identical_to_the_in_process_one() {
    let cfg = ScenarioConfig::default();
    same_over_the_wire(&cfg, "UR10 (CB3, 125 Hz), seed 1");
    same_over_the_wire(
        &ScenarioConfig {
            seed: 7,
            ..ScenarioConfig::default()
        },
        "UR10 seed 7",
    );
}

#[test]
fn a_ur10e_at_500_hz_over_the_wire_is_bit_identical() {
    let cfg = ScenarioConfig {
        robot: RobotModel::Ur10e,
        ..ScenarioConfig::default()
    };
    same_over_the_wire(&cfg, "UR10e (e-Series, 500 Hz)");
}

#[test]
fn every_fault_scenario_over_the_wire_is_bit_identical() {
    for f in FaultScenario::ALL {
        let mut cfg = ScenarioConfig::default();
        f.apply(&mut cfg);
        same_over_the_wire(&cfg, f.name());
    }
}

#[test]
fn a_link_dropped_mid_run_holds_the_controller_then_reconnects_and_the_procedure_completes() {
    let cfg = ScenarioConfig::default();
    let (sc, o, _) = run(&cfg, true, Some(5_000));
    let first = sc.device_errors.first().expect("the link's failure is recorded");
    assert_eq!(first.1, "robot");
    assert!(
        first.2.contains("robot over the wire") && first.2.contains("Disconnected"),
        "{:?}",
        sc.device_errors
    );
    let t_drop = first.0;
    assert_eq!(
        t_drop,
        4_999 * sc.period(),
        "the command of cycle 5000 (at 4999 periods) is refused"
    );
    let link = sc.robot_link.as_ref().expect("linked");
    let d = link.describe();
    assert!(
        d.contains("1 link failures, 1 reconnections") && d.contains("2 program uploads"),
        "{d}"
    );
    // No robot state for the second the link is down, then the stream is back.
    let robot_times: Vec<u64> = sc
        .inputs
        .iter()
        .filter_map(|(t, i)| matches!(i, Input::Event(Event::Robot(_))).then_some(*t))
        .collect();
    let gap = robot_times.windows(2).map(|w| w[1] - w[0]).max().expect("states");
    assert!(
        (125 * sc.period()..=127 * sc.period()).contains(&gap),
        "the stream's gap is the reconnection's: {gap} ns"
    );
    assert!(
        o.guard_events
            .iter()
            .any(|(t, h, ..)| *h == Hazard::H5Stale && *t > t_drop),
        "the stale robot stream is a hold: {:?}",
        o.guard_events
    );
    assert_eq!(
        o.final_phase,
        PhaseKind::Done,
        "the operator resumes once the robot is back"
    );
    assert_eq!(o.targets.len(), sc.plan().targets.len());
    assert!(o.targets.iter().all(|t| t.in_zone), "{:?}", o.targets);
    assert!(!o.moved_while_stale, "the robot did not move while its state was stale");
}

#[test]
fn foramen_simulate_over_the_wire_reports_the_link_and_its_log_replays_bit_exactly() {
    let dir = std::env::temp_dir().join(format!("foramen-over-wire-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("temp dir");
    let log = dir.join("wire.mcap");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_foramen"))
        .args([
            "simulate",
            "--registration",
            "perfect",
            "--over-wire",
            "--no-report",
            "--log",
        ])
        .arg(&log)
        .output()
        .expect("foramen runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let line = stdout
        .lines()
        .find(|l| l.starts_with("robot over the wire: UR RTDE over loopback TCP"))
        .unwrap_or_else(|| panic!("no link line in\n{stdout}"));
    assert!(line.contains("0 link failures"), "{line}");
    let carm = stdout
        .lines()
        .find(|l| l.starts_with("C-arm over the wire: DICOM C-STORE over loopback TCP"))
        .unwrap_or_else(|| panic!("no C-arm link line in\n{stdout}"));
    assert!(carm.contains("12 images"), "{carm}");
    let line = stdout
        .lines()
        .find(|l| l.starts_with("tracker over the wire: NDI Combined API over loopback TCP"))
        .unwrap_or_else(|| panic!("no tracker link line in\n{stdout}"));
    assert!(line.contains("0 link failures"), "{line}");
    assert!(stdout.contains("replay: BIT-EXACT"), "{stdout}");
    let _ = std::fs::remove_dir_all(&dir);
}

fn tracker_samples(sc: &Scenario) -> Vec<(u64, foramen_controller::event::TrackerSample)> {
    sc.inputs
        .iter()
        .filter_map(|(t, i)| match i {
            Input::Event(Event::Tracker(s)) => Some((*t, s.clone())),
            _ => None,
        })
        .collect()
}

#[test]
fn the_tracker_over_the_wire_delivers_the_simulated_frames_rounded_to_f32() {
    let cfg = ScenarioConfig::default();
    let (a, oa, _) = run(&cfg, false, None);
    let (b, ob) = run_both(&cfg, None);
    assert!(b.device_errors.is_empty(), "{:?}", b.device_errors);
    let (ta, tb) = (tracker_samples(&a), tracker_samples(&b));
    assert!(ta.len() > 10_000, "{} frames", ta.len());
    assert_eq!(ta.len(), tb.len(), "one BX frame per simulated frame");
    assert_eq!(b.tracker_link.as_ref().map(|l| l.frames()), Some(tb.len() as u64));
    let mut worst = 0.0f64;
    for ((na, sa), (nb, sb)) in ta.iter().zip(&tb) {
        assert_eq!(
            (na, sa.time_ns, sa.frame),
            (nb, sb.time_ns, sb.frame),
            "arrival, stamp, frame"
        );
        for (pa, pb) in [
            (
                sa.device_marker.as_ref().map(|p| p.translation),
                sb.device_marker.as_ref().map(|p| p.translation),
            ),
            (
                sa.patient_marker.as_ref().map(|p| p.translation),
                sb.patient_marker.as_ref().map(|p| p.translation),
            ),
        ] {
            let (Some(pa), Some(pb)) = (pa, pb) else {
                assert_eq!(pa.is_some(), pb.is_some(), "visibility at frame {}", sa.frame);
                continue;
            };
            for k in 0..3 {
                let d = (pa[k] - pb[k]).abs();
                // f32 has 24 bits: 2^-13 mm at 1–2 m, plus the closed loop's echo of it.
                assert!(d < 1e-3, "frame {}: {pa:?} vs {pb:?}", sa.frame);
                worst = worst.max(d);
            }
        }
    }
    assert!(worst > 0.0, "BX's f32 rounding shows");
    assert_eq!(oa.final_phase, ob.final_phase);
    assert_eq!(oa.targets.len(), ob.targets.len());
    for (x, y) in oa.targets.iter().zip(&ob.targets) {
        assert!((x.tip_error_mm - y.tip_error_mm).abs() < 1e-3, "{x:?} vs {y:?}");
        assert_eq!(x.in_zone, y.in_zone);
    }
}

#[test]
fn a_tracker_link_dropped_mid_run_holds_the_controller_then_reconnects() {
    let cfg = ScenarioConfig::default();
    let (sc, o) = run_both(&cfg, Some(3_000));
    let errs: Vec<_> = sc.device_errors.iter().filter(|e| e.1 == "tracker").collect();
    assert!(!errs.is_empty(), "the link's failure is recorded");
    assert!(
        errs.iter()
            .all(|e| e.2.contains("tracker over the wire") && e.2.contains("Disconnected")),
        "{errs:?}"
    );
    assert_eq!(
        errs.len(),
        60,
        "one refused frame per frame until the reconnection: {errs:?}"
    );
    let d = sc.tracker_link.as_ref().expect("linked").describe();
    assert!(d.contains("1 link failures, 1 reconnections"), "{d}");
    let t_drop = errs[0].0;
    assert!(
        o.guard_events
            .iter()
            .any(|(t, h, ..)| *h == Hazard::H5Stale && *t >= t_drop),
        "the stale tracker stream is a hold: {:?}",
        o.guard_events
    );
    // The frame numbers go on across the reconnection.
    let frames: Vec<u32> = tracker_samples(&sc).iter().map(|(_, s)| s.frame).collect();
    assert!(frames.windows(2).all(|w| w[1] > w[0]), "increasing frame numbers");
    assert_eq!(
        o.final_phase,
        PhaseKind::Done,
        "the operator resumes once the tracker is back: {:?} {:?} {:?}",
        o.guard_events,
        o.transitions,
        o.operator
    );
    assert_eq!(o.targets.len(), sc.plan().targets.len());
    assert!(o.targets.iter().all(|t| t.in_zone), "{:?}", o.targets);
    assert!(
        !o.moved_while_stale,
        "the robot did not move while the tracker was stale"
    );
}

/// Runs `cfg` with the C-arm over DICOM (its phantom pushed for the perfect registration's
/// unrendered images), optionally corrupting one push's geometry.
fn run_carm(cfg: &ScenarioConfig, corrupt_push: Option<u64>) -> (Scenario, RunOutcome) {
    let mut sc = Scenario::new(cfg.clone());
    let mut c = WireCarm::start(&CarmSettings {
        detector_scale: 0.0625,
        ..CarmSettings::default()
    })
    .expect("the C-arm's link starts");
    if let Some(n) = corrupt_push {
        c = c.corrupting_geometry_of_push(n);
    }
    sc.carm_link = Some(Box::new(c));
    let o = sc.run();
    (sc, o)
}

fn images(sc: &Scenario) -> Vec<(u64, foramen_controller::event::ImageArrived)> {
    sc.inputs
        .iter()
        .filter_map(|(t, i)| match i {
            Input::Event(Event::Image(a)) => Some((*t, a.clone())),
            _ => None,
        })
        .collect()
}

#[test]
fn the_carm_over_dicom_answers_every_request_in_order_with_the_receivers_ids() {
    for f in [None, Some(FaultScenario::LostImage)] {
        let mut cfg = ScenarioConfig::default();
        if let Some(f) = f {
            f.apply(&mut cfg);
        }
        let (a, oa, _) = run(&cfg, false, None);
        let (b, ob) = run_carm(&cfg, None);
        assert!(b.device_errors.is_empty(), "{f:?}: {:?}", b.device_errors);
        let (ia, ib) = (images(&a), images(&b));
        assert!(ia.len() >= 12, "{f:?}: {} images", ia.len());
        assert_eq!(ia.len(), ib.len(), "{f:?}");
        for (k, ((ta, x), (tb, y))) in ia.iter().zip(&ib).enumerate() {
            assert_eq!(
                (ta, x.request_id, x.view, x.kind),
                (tb, y.request_id, y.view, y.kind),
                "{f:?}: image {k}"
            );
        }
        // The receiver numbers the images it received itself, from 1 (a lost one included:
        // it was pushed, and answered the request the fault then drops).
        let ids: Vec<u32> = ib.iter().map(|(_, y)| y.image_id).collect();
        assert!(ids.windows(2).all(|w| w[1] > w[0]) && ids[0] >= 1, "{f:?}: {ids:?}");
        let link = b.carm_link.as_ref().expect("linked");
        assert!(link.images() >= ib.len() as u64, "{f:?}");
        assert_eq!(oa.final_phase, ob.final_phase, "{f:?}");
        assert_eq!(ob.final_phase, cfg.expected_end().phase, "{f:?}");
        assert_eq!(
            oa.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
            ob.targets.iter().map(|t| t.tip_error_mm.to_bits()).collect::<Vec<_>>(),
            "{f:?}: the images' ids change nothing downstream"
        );
    }
}

#[test]
fn a_pushed_image_with_a_corrupt_geometry_tag_is_refused_lost_and_re_requested() {
    let cfg = ScenarioConfig::default();
    let (sc, o) = run_carm(&cfg, Some(3));
    let errs: Vec<_> = sc.device_errors.iter().filter(|e| e.1 == "C-arm").collect();
    assert_eq!(errs.len(), 1, "{:?}", sc.device_errors);
    assert!(
        errs[0].2.contains("C-arm over the wire")
            && errs[0].2.contains("DistanceSourceToDetector")
            && errs[0].2.contains("Protocol"),
        "{errs:?}"
    );
    assert!(
        o.guard_events
            .iter()
            .any(|(t, h, ..)| *h == Hazard::H5Stale && *t > errs[0].0),
        "the missing image times out: {:?}",
        o.guard_events
    );
    assert_eq!(o.final_phase, PhaseKind::Done, "{:?}", o.transitions);
    assert!(o.targets.iter().all(|t| t.in_zone), "{:?}", o.targets);
}

#[test]
fn the_procedure_streams_to_slicer_and_the_display_changes_no_input() {
    // The default procedure with the navigation display (3D Slicer over OpenIGTLink, the
    // stand-in on a loopback port): the stand-in receives the plan, in RAS, and the needle at
    // 20 Hz once a registration is verified, as many as were sent; the controller's inputs
    // are the run's without a display, bit for bit (the display is output only).
    let cfg = ScenarioConfig::default();
    let (plain, plain_outcome, _) = run(&cfg, false, None);
    let mut sc = Scenario::new(cfg);
    let slicer = WireSlicer::start().expect("the display starts");
    let received = slicer.received();
    sc.display_link = Some(Box::new(slicer));
    let o = sc.run();
    let line = sc
        .display_link
        .as_mut()
        .expect("the display")
        .finish()
        .expect("the display finishes");
    assert!(sc.display_errors.is_empty(), "{:?}", sc.display_errors);
    let view = received.lock().expect("the view").clone().expect("the stand-in's view");
    assert_eq!(o.final_phase, PhaseKind::Done);
    assert_eq!(plain.inputs.len(), sc.inputs.len());
    for (k, (x, y)) in plain.inputs.iter().zip(&sc.inputs).enumerate() {
        assert!(
            bytes(x) == bytes(y),
            "input {k} differs with the display: {x:?} vs {y:?}"
        );
    }
    assert!(bytes(&plain.commands) == bytes(&sc.commands), "commands");
    assert_eq!(plain_outcome.targets.len(), o.targets.len());

    // The plan: Entry_N and Target_N per line, LPS → RAS (x and y negated), f32.
    assert_eq!(view.plans, 1, "{line}");
    assert_eq!(view.plan_points.len(), 2 * sc.plan().targets.len());
    for (i, t) in sc.plan().targets.iter().enumerate() {
        for (k, (name, p)) in [("Entry", t.line.entry), ("Target", t.line.target)]
            .into_iter()
            .enumerate()
        {
            let (got_name, got) = &view.plan_points[2 * i + k];
            assert_eq!(got_name, &format!("{name}_{}", i + 1));
            let lps = p.to_array();
            let want = [-lps[0] as f32, -lps[1] as f32, lps[2] as f32];
            assert_eq!(got, &want, "{name}_{}", i + 1);
        }
    }
    // The needle: every pose sent arrived; 20 Hz over the time a target was worked on.
    let sent = o
        .transitions
        .iter()
        .find(|(_, from, _)| *from == PhaseKind::Register)
        .map(|(t, _, _)| *t)
        .expect("a registration");
    let worked_s = (o.end_time_ns - sent) as f64 * 1e-9;
    assert!(
        view.needle_poses as f64 > 0.9 * worked_s * 20.0 && view.needle_poses as f64 <= worked_s * 20.0 + 1.0,
        "{} needle poses over {worked_s:.1} s",
        view.needle_poses
    );
    assert!(
        line.contains(&format!("{} needle pose(s)", view.needle_poses)),
        "{line}"
    );
    // The last pose: a rigid transform, its tip near the last target's line (it was being
    // retracted along it).
    let last = view.last_needle.expect("a needle pose");
    let r = nalgebra::Matrix3::from_fn(|i, j| f64::from(last.rows[i][j]));
    assert!((r.transpose() * r - nalgebra::Matrix3::identity()).norm() < 1e-5, "{r}");
    let tip_ras = [
        f64::from(last.rows[0][3]),
        f64::from(last.rows[1][3]),
        f64::from(last.rows[2][3]),
    ];
    let tip = nalgebra::Point3::new(-tip_ras[0], -tip_ras[1], tip_ras[2]);
    let l = sc.plan().targets.last().expect("a target").line;
    let (e, g) = (l.entry.to_array(), l.target.to_array());
    let (e, g) = (
        nalgebra::Point3::new(e[0], e[1], e[2]),
        nalgebra::Point3::new(g[0], g[1], g[2]),
    );
    let u = (g - e).normalize();
    let off_line = ((tip - e) - u * (tip - e).dot(&u)).norm();
    assert!(
        off_line < 2.0,
        "the last needle pose is {off_line:.2} mm off the last line"
    );
    assert!(view.xray_sizes.is_empty(), "the perfect registration renders no X-ray");
}
