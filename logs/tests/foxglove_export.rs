//! The Foxglove viewer export of a real (simulated) procedure log: channels, schemas, counts,
//! units, scene content, log levels, images and determinism.

use std::collections::BTreeMap;
use std::io::Cursor;
use std::sync::OnceLock;
use std::time::Instant;

use foramen_controller::Controller;
use foramen_controller::event::{Event, Input};
use foramen_controller::output::{Decision, Trace};
use foramen_logs::foxglove::{ExportSummary, export_foxglove};
use foramen_logs::schema::{ImageRecord, PixelFormat};
use foramen_logs::{LogMeta, LogWriter, ProcedureLog};
use foramen_sim::{Scenario, ScenarioConfig};
use foxglove::Decode;
use foxglove::messages::{FrameTransform, Log, RawImage, SceneUpdate, log};

/// A default simulated procedure, written with `LogWriter` the way the recorder pairs inputs
/// with their outputs (`replay` checks the same pairing), and read back.
fn procedure_log() -> &'static ProcedureLog {
    static LOG: OnceLock<ProcedureLog> = OnceLock::new();
    LOG.get_or_init(|| {
        let mut scenario = Scenario::new(ScenarioConfig::default());
        scenario.run();
        let mut controller = Controller::new(scenario.controller.config().clone());
        let mut w = LogWriter::new(Cursor::new(Vec::new()), controller.config(), &LogMeta::default()).unwrap();
        for (now, input) in &scenario.inputs {
            let idx = w.input(*now, input).unwrap();
            controller.handle(*now, input);
            while let Some(c) = controller.poll_command() {
                w.command(*now, idx, &c).unwrap();
            }
            while let Some(t) = controller.poll_trace() {
                w.trace(*now, idx, &t).unwrap();
            }
            w.digest(*now, idx, controller.state_digest()).unwrap();
        }
        let (_, cursor) = w.finish().unwrap();
        let log = ProcedureLog::from_bytes(&cursor.into_inner()).unwrap();
        assert!(
            foramen_logs::replay(&log).is_exact(),
            "the test log must be a faithful one"
        );
        log
    })
}

fn export(log: &ProcedureLog) -> (ExportSummary, Vec<u8>) {
    let mut cursor = Cursor::new(Vec::new());
    let summary = export_foxglove(log, &mut cursor).unwrap();
    (summary, cursor.into_inner())
}

/// The export of the default procedure, made once.
fn exported() -> &'static (ExportSummary, Vec<u8>) {
    static OUT: OnceLock<(ExportSummary, Vec<u8>)> = OnceLock::new();
    OUT.get_or_init(|| {
        let log = procedure_log();
        let start = Instant::now();
        let out = export(log);
        eprintln!(
            "export of {} inputs: {:?}, {} bytes, {:?}",
            log.inputs.len(),
            start.elapsed(),
            out.1.len(),
            out.0
        );
        out
    })
}

/// Every message, with its topic, schema name, schema encoding and message encoding.
struct Msg {
    topic: String,
    schema: String,
    schema_encoding: String,
    encoding: String,
    log_time: u64,
    data: Vec<u8>,
}

fn messages(bytes: &[u8]) -> Vec<Msg> {
    mcap::MessageStream::new(bytes)
        .unwrap()
        .map(|m| {
            let m = m.unwrap();
            let schema = m.channel.schema.as_ref().unwrap();
            Msg {
                topic: m.channel.topic.clone(),
                schema: schema.name.clone(),
                schema_encoding: schema.encoding.clone(),
                encoding: m.channel.message_encoding.clone(),
                log_time: m.log_time,
                data: m.data.into_owned(),
            }
        })
        .collect()
}

fn on<'a>(msgs: &'a [Msg], topic: &'a str) -> impl Iterator<Item = &'a Msg> + 'a {
    msgs.iter().filter(move |m| m.topic == topic)
}

#[test]
fn channels_schemas_and_counts() {
    let log = procedure_log();
    let (summary, bytes) = exported();
    let msgs = messages(bytes);
    let mut seen: BTreeMap<&str, (&str, &str, &str, u64)> = BTreeMap::new();
    for m in &msgs {
        let e = seen.entry(m.topic.as_str()).or_insert((
            m.schema.as_str(),
            m.schema_encoding.as_str(),
            m.encoding.as_str(),
            0,
        ));
        assert_eq!(
            (e.0, e.1, e.2),
            (m.schema.as_str(), m.schema_encoding.as_str(), m.encoding.as_str())
        );
        e.3 += 1;
    }
    for (topic, schema) in [
        ("/tf", "foxglove.FrameTransform"),
        ("/tf_static", "foxglove.FrameTransform"),
        ("/scene", "foxglove.SceneUpdate"),
        ("/log", "foxglove.Log"),
    ] {
        let e = seen.get(topic).unwrap_or_else(|| panic!("{topic} missing: {seen:?}"));
        assert_eq!((e.0, e.1, e.2), (schema, "protobuf", "protobuf"), "{topic}");
    }

    // Header: pinned library string, not the mcap crate's.
    let mut header_library = None;
    for r in mcap::read::LinearReader::new(bytes).unwrap() {
        if let mcap::records::Record::Header(h) = r.unwrap() {
            header_library = Some(h.library);
        }
    }
    assert_eq!(header_library.as_deref(), Some(foramen_logs::foxglove::LIBRARY));

    let samples: Vec<_> = log
        .inputs
        .iter()
        .filter_map(|(_, r)| match &r.input {
            Input::Event(Event::Tracker(s)) => Some(s),
            _ => None,
        })
        .collect();
    let visible = samples
        .iter()
        .map(|s| u64::from(s.device_marker.is_some()) + u64::from(s.patient_marker.is_some()))
        .sum::<u64>();
    assert!(samples.len() > 1000, "a whole procedure has many tracker frames");
    let tf = seen["/tf"].3;
    assert_eq!(tf, visible, "one transform per visible marker");
    assert!(tf as f64 >= 1.9 * samples.len() as f64 && tf <= 2 * samples.len() as u64);
    assert_eq!(seen["/tf_static"].3, 3);
    assert_eq!(seen["/log"].3, log.traces.len() as u64);
    assert!(
        seen["/scene"].3 >= 2,
        "needle at the start and the plan after registration"
    );

    assert_eq!(summary.transforms, tf);
    assert_eq!(summary.static_transforms, 3);
    assert_eq!(summary.logs, seen["/log"].3);
    assert_eq!(summary.scene_updates, seen["/scene"].3);
    assert_eq!(summary.images, 0, "the simulated log holds no pixels");
    assert_eq!(summary.skipped_poses, 0);
    let times: Vec<u64> = msgs.iter().map(|m| m.log_time).collect();
    assert!(times.windows(2).all(|w| w[0] <= w[1]), "messages in time order");
    assert_eq!(summary.start_ns, times[0]);
    assert_eq!(summary.end_ns, *times.last().unwrap());
}

#[test]
fn transforms_are_the_tracker_poses_in_metres() {
    let log = procedure_log();
    let (_, bytes) = exported();
    let msgs = messages(bytes);
    let mut tfs = on(&msgs, "/tf").map(|m| (m.log_time, FrameTransform::decode(m.data.as_slice()).unwrap()));
    let mut checked = 0;
    for (msg, rec) in &log.inputs {
        let Input::Event(Event::Tracker(s)) = &rec.input else {
            continue;
        };
        let expected = [
            s.device_marker
                .map(|p| ("device_marker", p.translation, p.rotation_wxyz)),
            s.patient_marker
                .map(|p| ("patient_ref", p.translation, p.rotation_wxyz)),
        ];
        for (child, t, q) in expected.into_iter().flatten() {
            let (time, tf) = tfs.next().expect("a transform per visible marker");
            assert_eq!(time, msg.log_time);
            let ts = tf.timestamp.unwrap();
            assert_eq!(ts.total_nanos(), msg.log_time);
            assert_eq!(tf.parent_frame_id, "tracker");
            assert_eq!(tf.child_frame_id, child);
            let tr = tf.translation.unwrap();
            for (got, mm) in [tr.x, tr.y, tr.z].into_iter().zip(t) {
                assert!((got - mm / 1000.0).abs() < 1e-12, "{got} m vs {mm} mm");
            }
            let r = tf.rotation.unwrap();
            let n = (q.iter().map(|c| c * c).sum::<f64>()).sqrt();
            for (got, want) in [r.w, r.x, r.y, r.z].into_iter().zip(q) {
                assert!((got - want / n).abs() < 1e-12);
            }
            checked += 1;
        }
    }
    assert!(tfs.next().is_none());
    assert!(checked > 1000);

    // The calibration frames.
    let statics: Vec<FrameTransform> = on(&msgs, "/tf_static")
        .map(|m| FrameTransform::decode(m.data.as_slice()).unwrap())
        .collect();
    let cal = &log.config.calibration;
    let rb = statics
        .iter()
        .find(|t| t.child_frame_id == "tracker")
        .expect("robot_base -> tracker");
    assert_eq!(rb.parent_frame_id, "robot_base");
    assert!((rb.translation.unwrap().x - cal.rb_from_tracker.translation[0] / 1000.0).abs() < 1e-12);
    let tip = statics
        .iter()
        .find(|t| t.child_frame_id == "needle_tip")
        .expect("device_marker -> needle_tip");
    assert_eq!(tip.parent_frame_id, "device_marker");
    assert!((tip.translation.unwrap().z - cal.marker_from_tip.translation[2] / 1000.0).abs() < 1e-12);
}

#[test]
fn scene_draws_needle_plan_and_zones() {
    let log = procedure_log();
    let (_, bytes) = exported();
    let msgs = messages(bytes);
    let updates: Vec<SceneUpdate> = on(&msgs, "/scene")
        .map(|m| SceneUpdate::decode(m.data.as_slice()).unwrap())
        .collect();
    let entities: Vec<_> = updates.iter().flat_map(|u| u.entities.iter()).collect();

    let needle = entities.iter().find(|e| e.id == "needle").expect("needle");
    assert_eq!(needle.frame_id, "needle_tip");
    let cyl = needle.cylinders[0];
    let len = cyl.size.unwrap().z;
    assert!(len > 0.01 && len < 0.5, "needle length in metres: {len}");
    assert!(
        (cyl.pose.unwrap().position.unwrap().z + len / 2.0).abs() < 1e-12,
        "behind the tip"
    );

    let plan = log
        .inputs
        .iter()
        .find_map(|(_, r)| match &r.input {
            Input::Event(Event::LoadPlan(p)) => Some(p),
            _ => None,
        })
        .expect("the procedure loads a plan");
    let registration = log
        .inputs
        .iter()
        .find_map(|(_, r)| match &r.input {
            Input::Event(Event::Registration(res)) => Some(res),
            _ => None,
        })
        .expect("the procedure registers");
    for (i, t) in plan.targets.iter().enumerate() {
        let line = entities
            .iter()
            .find(|e| e.id == format!("target/{i}/line"))
            .unwrap_or_else(|| panic!("target {i} line"));
        assert_eq!(line.frame_id, "patient_ref");
        assert!(
            line.metadata
                .iter()
                .any(|kv| kv.key == "registration" && kv.value == "verified")
        );
        let pts = &line.lines[0].points;
        assert_eq!(pts.len(), 2);
        let obj = registration.objects.iter().find(|o| o.vertebra == t.vertebra).unwrap();
        let pose = obj.sf_from_ct.validate().unwrap();
        let target = (pose * t.line.target).coords;
        assert!((pts[1].x - target.x / 1000.0).abs() < 1e-9);
        assert!((pts[1].y - target.y / 1000.0).abs() < 1e-9);
        assert!((pts[1].z - target.z / 1000.0).abs() < 1e-9);

        let zone = entities
            .iter()
            .find(|e| e.id == format!("target/{i}/zone"))
            .unwrap_or_else(|| panic!("target {i} zone"));
        let tri = &zone.triangles[0].points;
        assert!(
            tri.len() >= 12 && tri.len() % 3 == 0,
            "a closed polytope: {} points",
            tri.len()
        );
        // Every vertex lies on the zone (within a micrometre), in metres.
        let sf_zone = t.zone.transformed(&pose);
        for p in tri {
            let mm = foramen_geometry::Point::new(p.x * 1000.0, p.y * 1000.0, p.z * 1000.0);
            assert!(sf_zone.signed_depth(&mm).abs() < 1e-3, "vertex off the zone boundary");
        }
    }
    // Completed insertions are marked.
    let completed = log
        .traces
        .iter()
        .filter(|(_, t)| matches!(t.trace, Trace::InsertionComplete { .. }))
        .count();
    let results = entities.iter().filter(|e| e.id.ends_with("/result")).count();
    assert_eq!(results, completed);
}

#[test]
fn log_levels_follow_guard_decisions() {
    let log = procedure_log();
    let (_, bytes) = exported();
    let msgs = messages(bytes);
    let logs: Vec<Log> = on(&msgs, "/log")
        .map(|m| Log::decode(m.data.as_slice()).unwrap())
        .collect();
    assert_eq!(logs.len(), log.traces.len());
    for (l, (m, t)) in logs.iter().zip(&log.traces) {
        let warn = matches!(
            &t.trace,
            Trace::Guard { record, .. }
                if matches!(record.decision, Decision::Hold | Decision::SafeStop | Decision::Reject)
        );
        let want = if warn { log::Level::Warning } else { log::Level::Info };
        assert_eq!(l.level, want as i32);
        assert_eq!(l.message, format!("{:?}", t.trace));
        assert_eq!(l.timestamp.unwrap().total_nanos(), m.log_time);
    }
}

#[test]
fn images_become_raw_images() {
    let mut log = procedure_log().clone();
    let (now, arrived) = log
        .inputs
        .iter()
        .find_map(|(m, r)| match &r.input {
            Input::Event(Event::Image(a)) => Some((m.log_time, a.image_id)),
            _ => None,
        })
        .expect("the procedure takes images");
    let u16_pixels: Vec<u8> = (0u16..12).flat_map(|v| (v * 1000).to_le_bytes()).collect();
    log.images.push(ImageRecord {
        image_id: arrived,
        width: 4,
        height: 3,
        format: PixelFormat::U16Le,
        geometry_json: "{}".into(),
        pixels: u16_pixels.clone(),
    });
    log.images.push(ImageRecord {
        image_id: 999_999,
        width: 2,
        height: 2,
        format: PixelFormat::F32Le,
        geometry_json: "{}".into(),
        pixels: [0.0f32, 0.25, 0.5, 1.0].iter().flat_map(|v| v.to_le_bytes()).collect(),
    });
    log.images.push(ImageRecord {
        image_id: 1_000_000,
        width: 5,
        height: 5,
        format: PixelFormat::U16Le,
        geometry_json: "{}".into(),
        pixels: vec![0; 7],
    });
    let (summary, bytes) = export(&log);
    assert_eq!((summary.images, summary.skipped_images), (2, 1));
    let msgs = messages(&bytes);
    let images: Vec<(u64, RawImage)> = on(&msgs, "/xray")
        .map(|m| {
            assert_eq!(m.schema, "foxglove.RawImage");
            (m.log_time, RawImage::decode(m.data.as_slice()).unwrap())
        })
        .collect();
    assert_eq!(images.len(), 2);
    let (t, mono) = &images[0];
    assert_eq!(*t, now, "shown when the controller learnt of it");
    assert_eq!((mono.width, mono.height, mono.step), (4, 3, 8));
    assert_eq!(mono.encoding, "mono16");
    assert_eq!(mono.data.as_ref(), u16_pixels.as_slice());
    let (_, float) = &images[1];
    assert_eq!((float.encoding.as_str(), float.step), ("32FC1", 8));
}

#[test]
fn export_is_deterministic() {
    let (summary, bytes) = exported();
    let (summary2, bytes2) = export(procedure_log());
    assert_eq!(summary, &summary2);
    assert!(bytes == &bytes2, "two exports differ");
    // Different from the evidence file: not a procedure log.
    assert!(ProcedureLog::from_bytes(bytes).is_err());
}
