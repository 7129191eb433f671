//! Shared harness of the procedure-log tests (`roundtrip.rs`, `corruption.rs`,
//! `fuzz_reader.rs`): proptest generators of every controller input, command and trace (with
//! arbitrary numbers: NaN of any payload, ±inf, -0.0, subnormals, huge), a writer of such
//! sequences through [`LogWriter`], a [`StepSink`] that records a simulated procedure into
//! memory, a rebuilder that rewrites a decoded log record by record (optionally altered), and a
//! byte-exact fingerprint of everything a [`ProcedureLog`] decoded.
#![allow(dead_code)]

use std::cell::RefCell;
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::io::Cursor;
use std::rc::Rc;

use foramen_controller::config::{ControllerConfig, Plan, PlanTarget};
use foramen_controller::event::{
    Event, ImageArrived, InjectorState, Operator, RegisteredObject, RegistrationMetrics, RegistrationResult,
    RobotState, TrackerSample,
};
use foramen_controller::output::{Command, GuardRecord, TipSetpoint, Trace};
use foramen_controller::{Controller, Input};
use foramen_geometry::{ConvexZone, Ct, Frame, Line, Point, RawPose};
use foramen_logs::reader::ProcedureLog;
use foramen_logs::schema::{self, CommandRecord, DigestRecord, ImageRecord, PixelFormat, TraceRecord};
use foramen_logs::{LogMeta, LogSummary, LogWriter};
use foramen_sim::{Scenario, ScenarioConfig, StepSink};
use proptest::prelude::*;
use serde::Serialize;
use serde::de::DeserializeOwned;

pub const MS: u64 = 1_000_000;
pub const S: u64 = 1_000_000_000;

/// postcard bytes of a value (the log's payload encoding).
pub fn enc<T: Serialize>(v: &T) -> Vec<u8> {
    schema::encode(v)
}

// ---------------------------------------------------------------------------------------------
// Numbers.

/// Every interesting f64: any value, any bit pattern (NaN payloads, signalling NaN,
/// subnormals), and the edge values explicitly.
pub fn num() -> BoxedStrategy<f64> {
    prop_oneof![
        3 => any::<f64>(),
        2 => any::<u64>().prop_map(f64::from_bits),
        2 => prop::sample::select(vec![
            f64::NAN,
            -f64::NAN,
            f64::from_bits(0x7ff0_0000_0000_0001), // signalling NaN
            f64::from_bits(0xfff8_dead_beef_cafe), // negative NaN with payload
            f64::INFINITY,
            f64::NEG_INFINITY,
            0.0,
            -0.0,
            f64::MAX,
            f64::MIN,
            f64::MIN_POSITIVE,
            f64::from_bits(1), // smallest subnormal
            -f64::from_bits(1),
            f64::EPSILON,
            1.0,
            -1.0,
            1e300,
            -1e-300,
        ]),
        1 => -1e3..1e3f64,
    ]
    .boxed()
}

/// u64 with varint edge cases (every varint length boundary) and huge values.
pub fn u64_any() -> BoxedStrategy<u64> {
    prop_oneof![
        2 => any::<u64>(),
        1 => prop::sample::select(vec![
            0,
            1,
            127,
            128,
            16_383,
            16_384,
            (1 << 35) - 1,
            1 << 35,
            (1 << 63) - 1,
            1 << 63,
            u64::MAX - 1,
            u64::MAX,
        ]),
        2 => 0..1_000_000 * S,
    ]
    .boxed()
}

/// u32 with varint edge cases.
pub fn u32_any() -> BoxedStrategy<u32> {
    prop_oneof![
        2 => any::<u32>(),
        1 => prop::sample::select(vec![0, 1, 127, 128, 16_383, 16_384, u32::MAX - 1, u32::MAX]),
    ]
    .boxed()
}

// ---------------------------------------------------------------------------------------------
// Small enums: every variant, found by decoding every one- and two-byte postcard string, so that
// a variant added later is generated without touching this file.

/// Every value of `T` whose canonical postcard encoding is one or two bytes (variant index below
/// 64, then at most one byte of payload), grouped by variant index.
pub fn small_values<T: Serialize + DeserializeOwned>() -> Vec<Vec<T>> {
    let mut groups: BTreeMap<u8, BTreeMap<Vec<u8>, T>> = BTreeMap::new();
    for i in 0u8..64 {
        for j in 0u8..=255 {
            let bytes = [i, j];
            if let Ok(v) = postcard::from_bytes::<T>(&bytes) {
                let e = enc(&v);
                if bytes.starts_with(&e) {
                    groups.entry(i).or_default().insert(e, v);
                }
            }
        }
    }
    groups.into_values().map(|g| g.into_values().collect()).collect()
}

/// Number of variants [`small_values`] finds for `T`.
pub fn variant_count<T: Serialize + DeserializeOwned>() -> usize {
    small_values::<T>().len()
}

/// A strategy picking a variant uniformly, then a value of it.
pub fn small_enum<T: Serialize + DeserializeOwned + Clone + Debug + 'static>() -> BoxedStrategy<T> {
    let groups = small_values::<T>();
    assert!(!groups.is_empty(), "no values of {}", std::any::type_name::<T>());
    prop::sample::select(groups).prop_flat_map(prop::sample::select).boxed()
}

// ---------------------------------------------------------------------------------------------
// Geometry.

pub fn raw_pose<A: Frame, B: Frame>() -> BoxedStrategy<RawPose<A, B>> {
    (prop::array::uniform3(num()), prop::array::uniform4(num()))
        .prop_map(|(t, q)| RawPose::new(t, q))
        .boxed()
}

pub fn point<F: Frame>() -> BoxedStrategy<Point<F>> {
    prop::array::uniform3(num()).prop_map(Point::from_array).boxed()
}

/// Any zone, degenerate ones included (NaN normals, no faces): built by decoding the postcard
/// bytes of its faces, since `ConvexZone::new` (rightly) refuses them.
pub fn zone<F: Frame>() -> BoxedStrategy<ConvexZone<F>> {
    prop::collection::vec((prop::array::uniform3(num()), num()), 0..=16)
        .prop_map(|faces: Vec<([f64; 3], f64)>| {
            schema::decode_canonical::<ConvexZone<F>>(&enc(&faces)).expect("zone mirror encodes like the zone")
        })
        .boxed()
}

// ---------------------------------------------------------------------------------------------
// Inputs.

pub fn plan_target() -> BoxedStrategy<PlanTarget> {
    (
        "[a-zA-Z0-9 /é☃]{0,6}",
        small_enum(),
        any::<u8>(),
        (point::<Ct>(), point::<Ct>()),
        zone::<Ct>(),
        num(),
        num(),
        (num(), num(), num()),
    )
        .prop_map(
            |(label, side, vertebra, (entry, target), zone, clearance, length, (ox, oy, oz))| {
                let mut t = PlanTarget {
                    label: Default::default(),
                    side,
                    vertebra,
                    line: Line { entry, target },
                    zone,
                    bone_clearance_mm: clearance,
                    needle_length_mm: length,
                    tip_offset_mm: [ox, oy, oz],
                };
                t.label.push_str(&label).expect("label fits in 24 bytes");
                t
            },
        )
        .boxed()
}

pub fn plan() -> BoxedStrategy<Plan> {
    (prop::collection::vec(plan_target(), 0..=3), raw_pose())
        .prop_map(|(targets, nominal)| Plan {
            targets: targets.into_iter().collect(),
            nominal_rb_from_ct: nominal,
        })
        .boxed()
}

pub fn registration() -> BoxedStrategy<RegistrationResult> {
    let object = (any::<u8>(), raw_pose(), num(), num()).prop_map(|(vertebra, sf_from_ct, mm, rad)| RegisteredObject {
        vertebra,
        sf_from_ct,
        intervertebral_mm: mm,
        intervertebral_rad: rad,
    });
    let metrics = (prop::collection::vec(num(), 0..=4), any::<bool>(), num(), num()).prop_map(
        |(view_cost, converged, spread_mm, spread_rad)| RegistrationMetrics {
            view_cost: view_cost.into_iter().collect(),
            converged,
            spread_mm,
            spread_rad,
        },
    );
    (
        u32_any(),
        prop::collection::vec(object, 0..=8),
        prop::collection::vec(raw_pose(), 0..=8),
        metrics,
    )
        .prop_map(|(request_id, objects, device, metrics)| RegistrationResult {
            request_id,
            objects: objects.into_iter().collect(),
            device_in_sf: device.into_iter().collect(),
            metrics,
        })
        .boxed()
}

/// Every [`Event`] variant.
pub fn event() -> BoxedStrategy<Event> {
    prop_oneof![
        1 => plan().prop_map(Event::LoadPlan),
        3 => (u64_any(), u32_any(), prop::option::of(raw_pose()), prop::option::of(raw_pose())).prop_map(
            |(time_ns, frame, device_marker, patient_marker)| Event::Tracker(TrackerSample {
                time_ns,
                frame,
                device_marker,
                patient_marker,
            })
        ),
        3 => (u64_any(), prop::array::uniform6(num()), prop::array::uniform6(num()), small_enum()).prop_map(
            |(time_ns, q, qd, mode)| Event::Robot(RobotState { time_ns, q, qd, mode })
        ),
        2 => (u64_any(), num(), any::<bool>()).prop_map(|(time_ns, force_n, needle_attached)| {
            Event::Injector(InjectorState {
                time_ns,
                force_n,
                needle_attached,
            })
        }),
        1 => (u32_any(), u32_any(), any::<u8>(), small_enum()).prop_map(|(request_id, image_id, view, kind)| {
            Event::Image(ImageArrived {
                request_id,
                image_id,
                view,
                kind,
            })
        }),
        1 => registration().prop_map(Event::Registration),
        2 => small_enum::<Operator>().prop_map(Event::Operator),
    ]
    .boxed()
}

/// Every [`Input`]: events and timeouts.
pub fn input() -> BoxedStrategy<Input> {
    prop_oneof![5 => event().prop_map(Input::Event), 1 => Just(Input::Timeout)].boxed()
}

// ---------------------------------------------------------------------------------------------
// Outputs.

/// Every [`Command`] variant.
pub fn command() -> BoxedStrategy<Command> {
    let setpoint = (any::<u8>(), point(), num()).prop_map(|(target, position, depth_mm)| TipSetpoint {
        target,
        position,
        depth_mm,
    });
    prop_oneof![
        3 => (prop::array::uniform6(num()), prop::option::of(setpoint))
            .prop_map(|(qd, setpoint)| Command::JointVelocity { qd, setpoint }),
        1 => small_enum().prop_map(|cause| Command::Stop { cause }),
        1 => any::<u8>().prop_map(|view| Command::PositionCarm { view }),
        1 => (u32_any(), any::<u8>(), small_enum())
            .prop_map(|(request_id, view, kind)| Command::AcquireImage { request_id, view, kind }),
        1 => (
            u32_any(),
            prop::collection::vec(u32_any(), 0..=36),
            prop::collection::vec(raw_pose(), 0..=8)
        )
            .prop_map(|(request_id, images, marker)| Command::RequestRegistration {
                request_id,
                images: images.into_iter().collect(),
                marker_in_sf: marker.into_iter().collect(),
            }),
        1 => Just(Command::DetachNeedle),
        1 => (small_enum(), any::<bool>()).prop_map(|(hazard, warning)| Command::Alarm { hazard, warning }),
    ]
    .boxed()
}

/// Every [`Trace`] variant.
pub fn trace() -> BoxedStrategy<Trace> {
    let guard = (small_enum(), small_enum(), any::<u8>(), num(), num(), small_enum()).prop_map(
        |(hazard, quantity, index, value, threshold, decision)| GuardRecord {
            hazard,
            quantity,
            index,
            value,
            threshold,
            decision,
        },
    );
    prop_oneof![
        (u64_any(), small_enum(), small_enum(), small_enum()).prop_map(|(time_ns, from, to, cause)| {
            Trace::Transition {
                time_ns,
                from,
                to,
                cause,
            }
        }),
        (u64_any(), guard).prop_map(|(time_ns, record)| Trace::Guard { time_ns, record }),
        (u64_any(), any::<u8>(), small_enum(), num(), num()).prop_map(|(time_ns, target, check, value, threshold)| {
            Trace::PlanRejected {
                time_ns,
                target,
                check,
                value,
                threshold,
            }
        }),
        (u64_any(), any::<u8>()).prop_map(|(time_ns, targets)| Trace::PlanAccepted { time_ns, targets }),
        (u64_any(), small_enum(), any::<u8>(), num(), num()).prop_map(|(time_ns, check, index, value, threshold)| {
            Trace::RegistrationRejected {
                time_ns,
                check,
                index,
                value,
                threshold,
            }
        }),
        (u64_any(), u32_any()).prop_map(|(time_ns, request_id)| Trace::RegistrationVerified { time_ns, request_id }),
        (u64_any(), small_enum()).prop_map(|(time_ns, fault)| Trace::InputRejected { time_ns, fault }),
        (u64_any(), any::<u8>(), any::<u8>(), num(), num()).prop_map(|(time_ns, view, config, mm, rad)| {
            Trace::ConfigNotRepeated {
                time_ns,
                view,
                config,
                mm,
                rad,
            }
        }),
        (u64_any(), any::<u8>(), point(), num(), any::<bool>()).prop_map(
            |(time_ns, target, tip, error_mm, in_zone)| Trace::InsertionComplete {
                time_ns,
                target,
                tip,
                error_mm,
                in_zone
            }
        ),
        u32_any().prop_map(|count| Trace::Dropped { count }),
    ]
    .boxed()
}

pub fn image() -> BoxedStrategy<ImageRecord> {
    (
        u32_any(),
        u32_any(),
        u32_any(),
        small_enum::<PixelFormat>(),
        "\\PC{0,12}",
        prop::collection::vec(any::<u8>(), 0..64),
    )
        .prop_map(|(image_id, width, height, format, geometry_json, pixels)| ImageRecord {
            image_id,
            width,
            height,
            format,
            geometry_json,
            pixels,
        })
        .boxed()
}

/// Compile-time reminder: a new variant of these enums must get a generator above.
pub fn exhaustive(e: &Event, c: &Command, t: &Trace, i: &Input) {
    match e {
        Event::LoadPlan(_)
        | Event::Tracker(_)
        | Event::Robot(_)
        | Event::Injector(_)
        | Event::Image(_)
        | Event::Registration(_)
        | Event::Operator(_) => {}
    }
    match c {
        Command::JointVelocity { .. }
        | Command::Stop { .. }
        | Command::PositionCarm { .. }
        | Command::AcquireImage { .. }
        | Command::RequestRegistration { .. }
        | Command::DetachNeedle
        | Command::Alarm { .. } => {}
    }
    match t {
        Trace::Transition { .. }
        | Trace::Guard { .. }
        | Trace::PlanRejected { .. }
        | Trace::PlanAccepted { .. }
        | Trace::RegistrationRejected { .. }
        | Trace::RegistrationVerified { .. }
        | Trace::InputRejected { .. }
        | Trace::ConfigNotRepeated { .. }
        | Trace::InsertionComplete { .. }
        | Trace::Dropped { .. } => {}
    }
    match i {
        Input::Event(_) | Input::Timeout => {}
    }
}

// ---------------------------------------------------------------------------------------------
// Writing.

/// One controller step as a log records it: an optional image's pixels, the input, then the
/// step's commands, traces and (optionally) the state digest, all at `now`.
#[derive(Clone, Debug)]
pub struct Step {
    pub now: u64,
    pub image: Option<ImageRecord>,
    pub input: Input,
    pub commands: Vec<Command>,
    pub traces: Vec<Trace>,
    pub digest: Option<u64>,
}

pub fn step() -> BoxedStrategy<Step> {
    (
        u64_any(),
        prop::option::weighted(0.1, image()),
        input(),
        prop::collection::vec(command(), 0..3),
        prop::collection::vec(trace(), 0..3),
        prop::option::of(any::<u64>()),
    )
        .prop_map(|(now, image, input, commands, traces, digest)| Step {
            now,
            image,
            input,
            commands,
            traces,
            digest,
        })
        .boxed()
}

pub type MemWriter = LogWriter<Cursor<Vec<u8>>>;

pub fn new_writer(config: &ControllerConfig) -> MemWriter {
    LogWriter::new(Cursor::new(Vec::new()), config, &LogMeta::default()).expect("writer starts")
}

pub fn finish(w: MemWriter) -> (Vec<u8>, LogSummary) {
    let (summary, cursor) = w.finish().expect("log finishes");
    (cursor.into_inner(), summary)
}

/// Writes `steps` with the UR10 default configuration; returns the file and its summary.
pub fn write_steps(steps: &[Step]) -> (Vec<u8>, LogSummary) {
    let mut w = new_writer(&ControllerConfig::ur10());
    for s in steps {
        if let Some(img) = &s.image {
            w.image(s.now, img).expect("image");
        }
        let i = w.input(s.now, &s.input).expect("input");
        for c in &s.commands {
            w.command(s.now, i, c).expect("command");
        }
        for t in &s.traces {
            w.trace(s.now, i, t).expect("trace");
        }
        if let Some(d) = s.digest {
            w.digest(s.now, i, d).expect("digest");
        }
    }
    finish(w)
}

// ---------------------------------------------------------------------------------------------
// Simulated procedures.

/// Records every step of a simulated procedure into an in-memory log: the input before it is
/// handled, then its commands, traces and the controller's state digest.
pub struct MemSink {
    pub writer: Rc<RefCell<Option<MemWriter>>>,
    index: u64,
}

impl StepSink for MemSink {
    fn input(&mut self, now: u64, input: &Input) {
        let mut w = self.writer.borrow_mut();
        self.index = w.as_mut().expect("writer open").input(now, input).expect("input");
    }

    fn outputs(&mut self, now: u64, commands: &[Command], traces: &[Trace], controller: &Controller) {
        let mut g = self.writer.borrow_mut();
        let w = g.as_mut().expect("writer open");
        for c in commands {
            w.command(now, self.index, c).expect("command");
        }
        for t in traces {
            w.trace(now, self.index, t).expect("trace");
        }
        w.digest(now, self.index, controller.state_digest()).expect("digest");
    }
}

/// Runs a simulated procedure for `seed` up to `max_time_ns` and returns its log.
pub fn simulate(seed: u64, max_time_ns: u64) -> Vec<u8> {
    simulate_with(ScenarioConfig {
        seed,
        max_time_ns,
        ..Default::default()
    })
    .0
}

/// Runs the simulated procedure `cfg` and returns its log and outcome.
pub fn simulate_with(cfg: ScenarioConfig) -> (Vec<u8>, foramen_sim::RunOutcome) {
    let mut scenario = Scenario::new(cfg);
    let writer = Rc::new(RefCell::new(Some(new_writer(scenario.controller.config()))));
    scenario.sink = Some(Box::new(MemSink {
        writer: Rc::clone(&writer),
        index: 0,
    }));
    let outcome = scenario.run();
    scenario.sink = None;
    let w = writer.borrow_mut().take().expect("writer still open");
    (finish(w).0, outcome)
}

// ---------------------------------------------------------------------------------------------
// Rebuilding and comparing.

/// Edits [`rebuild`] applies, by position in each output stream.
#[derive(Default)]
pub struct Edits<'a> {
    pub command: Edit<'a, CommandRecord>,
    pub trace: Edit<'a, TraceRecord>,
    pub digest: Edit<'a, DigestRecord>,
}

/// An edit of the record at one position of a stream.
pub type Edit<'a, T> = Option<(usize, &'a dyn Fn(&mut T))>;

fn apply<T>(edit: &Edit<'_, T>, position: usize, record: &mut T) {
    if let Some((at, f)) = edit
        && *at == position
    {
        f(record);
    }
}

/// Rewrites a decoded log through [`LogWriter`] in the recorder's order (per input: the input,
/// its commands, its traces, its digest), applying `edits`. Images are not supported (the
/// simulated logs have none).
pub fn rebuild(log: &ProcedureLog, edits: &Edits<'_>) -> Vec<u8> {
    assert!(log.images.is_empty(), "rebuild does not place images");
    let mut w = new_writer(&log.config);
    let (mut ci, mut ti, mut di) = (0, 0, 0);
    for (m, rec) in &log.inputs {
        let i = w.input(m.log_time, &rec.input).expect("input");
        assert_eq!(i, rec.index, "inputs are indexed in order");
        while let Some((cm, c)) = log.commands.get(ci)
            && c.input_index == i
        {
            let mut c = c.clone();
            apply(&edits.command, ci, &mut c);
            w.command(cm.log_time, c.input_index, &c.command).expect("command");
            ci += 1;
        }
        while let Some((tm, t)) = log.traces.get(ti)
            && t.input_index == i
        {
            let mut t = t.clone();
            apply(&edits.trace, ti, &mut t);
            w.trace(tm.log_time, t.input_index, &t.trace).expect("trace");
            ti += 1;
        }
        while let Some(d) = log.digests.get(di)
            && d.input_index == i
        {
            let mut d = d.clone();
            apply(&edits.digest, di, &mut d);
            w.digest(m.log_time, d.input_index, d.digest).expect("digest");
            di += 1;
        }
    }
    assert_eq!(
        (ci, ti, di),
        (log.commands.len(), log.traces.len(), log.digests.len()),
        "every output follows its input"
    );
    finish(w).0
}

/// Everything a [`ProcedureLog`] decoded, as bytes (so that NaNs compare by bit pattern).
pub fn fingerprint(log: &ProcedureLog) -> Vec<u8> {
    fn raw(out: &mut Vec<u8>, m: &foramen_logs::reader::RawMessage) {
        out.extend(m.channel_id.to_le_bytes());
        out.extend(m.sequence.to_le_bytes());
        out.extend(m.log_time.to_le_bytes());
        out.extend((m.payload.len() as u64).to_le_bytes());
        out.extend(&m.payload);
    }
    let mut out = Vec::new();
    out.extend(enc(&log.library));
    out.extend(enc(&log.metadata));
    out.extend(enc(&log.attachments));
    out.extend(enc(&log
        .channels
        .iter()
        .map(|(k, v)| (*k, v.topic()))
        .collect::<Vec<_>>()));
    out.extend(enc(&log.config));
    for (m, r) in &log.inputs {
        raw(&mut out, m);
        out.extend(enc(r));
    }
    for (m, r) in &log.commands {
        raw(&mut out, m);
        out.extend(enc(r));
    }
    for (m, r) in &log.traces {
        raw(&mut out, m);
        out.extend(enc(r));
    }
    out.extend(enc(&log.digests));
    out.extend(enc(&log.images));
    out.extend(enc(&log.checkpoints));
    for m in &log.chain_messages {
        raw(&mut out, m);
    }
    out.extend(enc(&log
        .counts
        .iter()
        .map(|(k, v)| (k.topic(), *v))
        .collect::<Vec<_>>()));
    out
}

/// Type-checks that a record type round-trips through the canonical decoder.
pub fn canonical_roundtrip<T: Serialize + DeserializeOwned>(v: &T) -> bool {
    let bytes = enc(v);
    schema::decode_canonical::<T>(&bytes).is_ok_and(|back| enc(&back) == bytes)
}

/// Offsets of every MCAP record of an uncompressed file (top level and inside chunks).
pub fn record_starts(b: &[u8]) -> Vec<usize> {
    let mut out = vec![0];
    let mut pos = 8;
    while pos + 9 <= b.len().saturating_sub(8) {
        out.push(pos);
        let len = u64::from_le_bytes(b[pos + 1..pos + 9].try_into().unwrap()) as usize;
        if b[pos] == 0x06 {
            let body = pos + 9;
            let header = 40 + u32::from_le_bytes(b[body + 28..body + 32].try_into().unwrap()) as usize;
            let mut p = body + header;
            while p + 9 <= body + len {
                out.push(p);
                p += 9 + u64::from_le_bytes(b[p + 1..p + 9].try_into().unwrap()) as usize;
            }
        }
        pos += 9 + len;
    }
    out.push(b.len().saturating_sub(8));
    out
}
