//! Export of a procedure log to a second, viewer-only MCAP file that Foxglove displays with its
//! well-known schemas (`notes/replay.md` §2.4: the evidence file stays minimal; the viewer file
//! is generated offline from it and may be regenerated at any time).
//!
//! What is written, every payload protobuf from `foxglove::messages` (schema encoding
//! `protobuf`, the crate's FileDescriptorSets), lengths converted from mm to metres:
//!
//! - [`TOPIC_TF`] `foxglove.FrameTransform`: from every [`Event::Tracker`] sample, tracker →
//!   device marker and tracker → patient reference (a marker that is not visible gives no
//!   transform).
//! - [`TOPIC_TF_STATIC`] `foxglove.FrameTransform`, once at the start: robot base → tracker,
//!   device marker → needle tip and device marker → device, from the logged calibration. They
//!   are on their own topic so that a viewer that seeks (and backfills only the latest message
//!   of each topic) still has them.
//! - [`TOPIC_SCENE`] `foxglove.SceneUpdate`: the needle (a cylinder in [`FRAME_NEEDLE_TIP`]);
//!   the configured approach zone; on every [`Event::Registration`], each target's planned
//!   line, target, label and safety zone (triangles and outline of the polytope) in
//!   [`FRAME_PATIENT_REF`], coloured by whether the controller verified that registration; on
//!   every [`Trace::InsertionComplete`], the estimated final tip.
//! - [`TOPIC_LOG`] `foxglove.Log`: every trace record (its `Debug` text); `WARNING` for guard
//!   decisions `Hold`, `SafeStop` and `Reject`, `INFO` otherwise.
//! - [`TOPIC_XRAY`] `foxglove.RawImage`: every logged X-ray (`mono16` or `32FC1`), at the time of
//!   the `ImageArrived` input that names it.
//!
//! Every message's `log_time` (and its `timestamp`) is the `log_time` of the evidence message it
//! comes from. The bytes are deterministic: uncompressed, pinned [`LIBRARY`] string, channels in
//! a fixed order, messages in evidence-file order, no hash-map iteration.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use foramen_controller::config::{Calibration, Plan};
use foramen_controller::event::{Event, Input, RegistrationResult};
use foramen_controller::output::{Decision, Trace};
use foramen_geometry::nalgebra::{Matrix3, Quaternion as NaQuaternion, UnitQuaternion, Vector3 as NaVector3};
use foramen_geometry::{ConvexZone, Frame, PatientRef, Point, Pose, RawPose};
use foxglove::Encode;
use foxglove::messages::{
    Color, CylinderPrimitive, FrameTransform, KeyValuePair, LinePrimitive, Log, Point3, Pose as FgPose, Quaternion,
    RawImage, SceneEntity, SceneEntityDeletion, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp,
    TriangleListPrimitive, Vector3, line_primitive, log, scene_entity_deletion,
};
use mcap::records::{MessageHeader, Metadata};
use mcap::{WriteOptions, Writer};

use crate::reader::ProcedureLog;
use crate::schema::{ImageRecord, PixelFormat};

/// The MCAP header `library` string of exported files: pinned, never the mcap crate's.
pub const LIBRARY: &str = concat!("foramen-foxglove/", env!("CARGO_PKG_VERSION"));
/// The MCAP header profile of exported files (none: Foxglove needs no profile).
pub const PROFILE: &str = "";

/// Topic of the tracked transforms.
pub const TOPIC_TF: &str = "/tf";
/// Topic of the calibration transforms (written once).
pub const TOPIC_TF_STATIC: &str = "/tf_static";
/// Topic of the 3D scene (plan, zones, needle).
pub const TOPIC_SCENE: &str = "/scene";
/// Topic of the trace records.
pub const TOPIC_LOG: &str = "/log";
/// Topic of the X-ray images.
pub const TOPIC_XRAY: &str = "/xray";

/// Frame of the robot base (the root of the frame tree).
pub const FRAME_ROBOT_BASE: &str = "robot_base";
/// Frame of the optical tracker.
pub const FRAME_TRACKER: &str = "tracker";
/// Frame of the device marker (DF).
pub const FRAME_DEVICE_MARKER: &str = "device_marker";
/// Frame of the patient reference marker (SF).
pub const FRAME_PATIENT_REF: &str = "patient_ref";
/// Frame of the needle tip (+z along the needle).
pub const FRAME_NEEDLE_TIP: &str = "needle_tip";
/// Frame of the injection device model.
pub const FRAME_DEVICE: &str = "device";
/// Frame id given to X-ray images.
pub const FRAME_XRAY: &str = "xray";

/// Needle length drawn when the log holds no plan (mm).
pub const DEFAULT_NEEDLE_MM: f64 = 90.0;

/// Why an export failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The MCAP writer failed (I/O or format).
    #[error("MCAP write failed: {0}")]
    Mcap(#[from] mcap::McapError),
    /// Flushing the output failed.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// A message could not be protobuf-encoded.
    #[error("cannot encode {schema}: {detail}")]
    Encode {
        /// The schema name of the message.
        schema: String,
        /// The encoder's error.
        detail: String,
    },
    /// The foxglove crate has no schema for a message type this exporter uses.
    #[error("no Foxglove schema for {0}")]
    NoSchema(&'static str),
}

/// What an export wrote.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ExportSummary {
    /// Messages on [`TOPIC_TF`].
    pub transforms: u64,
    /// Messages on [`TOPIC_TF_STATIC`].
    pub static_transforms: u64,
    /// Messages on [`TOPIC_SCENE`].
    pub scene_updates: u64,
    /// Messages on [`TOPIC_LOG`].
    pub logs: u64,
    /// Messages on [`TOPIC_XRAY`].
    pub images: u64,
    /// Poses left out because they were not finite or had a zero quaternion.
    pub skipped_poses: u64,
    /// Images left out because their pixel buffer does not match their size.
    pub skipped_images: u64,
    /// `log_time` of the first message written (ns).
    pub start_ns: u64,
    /// `log_time` of the last message written (ns).
    pub end_ns: u64,
}

/// The exported channels, in the order their ids are assigned.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Topic {
    Tf,
    TfStatic,
    Scene,
    Log,
    Xray,
}

impl Topic {
    const ALL: [Topic; 5] = [Topic::Tf, Topic::TfStatic, Topic::Scene, Topic::Log, Topic::Xray];

    fn name(self) -> &'static str {
        match self {
            Topic::Tf => TOPIC_TF,
            Topic::TfStatic => TOPIC_TF_STATIC,
            Topic::Scene => TOPIC_SCENE,
            Topic::Log => TOPIC_LOG,
            Topic::Xray => TOPIC_XRAY,
        }
    }
}

/// The MCAP writer with one channel per [`Topic`] and the running counts.
struct Out<W: Write + Seek> {
    mcap: Writer<W>,
    ids: [u16; Topic::ALL.len()],
    sequences: [u32; Topic::ALL.len()],
    summary: ExportSummary,
    any: bool,
}

fn schema_of<T: Encode>(what: &'static str) -> Result<foxglove::Schema, ExportError> {
    T::get_schema().ok_or(ExportError::NoSchema(what))
}

impl<W: Write + Seek> Out<W> {
    fn new(w: W) -> Result<Self, ExportError> {
        let options = WriteOptions::new().profile(PROFILE).library(LIBRARY).compression(None);
        let mut mcap = options.create(w)?;
        let mut ids = [0u16; Topic::ALL.len()];
        for (slot, topic) in Topic::ALL.into_iter().enumerate() {
            let (schema, encoding) = match topic {
                Topic::Tf | Topic::TfStatic => (
                    schema_of::<FrameTransform>("FrameTransform")?,
                    FrameTransform::get_message_encoding(),
                ),
                Topic::Scene => (
                    schema_of::<SceneUpdate>("SceneUpdate")?,
                    SceneUpdate::get_message_encoding(),
                ),
                Topic::Log => (schema_of::<Log>("Log")?, Log::get_message_encoding()),
                Topic::Xray => (schema_of::<RawImage>("RawImage")?, RawImage::get_message_encoding()),
            };
            let schema_id = mcap.add_schema(&schema.name, &schema.encoding, &schema.data)?;
            ids[slot] = mcap.add_channel(schema_id, topic.name(), &encoding, &BTreeMap::new())?;
        }
        Ok(Self {
            mcap,
            ids,
            sequences: [0; Topic::ALL.len()],
            summary: ExportSummary::default(),
            any: false,
        })
    }

    fn write<T: Encode>(&mut self, topic: Topic, log_time: u64, message: &T) -> Result<(), ExportError> {
        let mut buf = Vec::with_capacity(message.encoded_len().unwrap_or(128));
        message.encode(&mut buf).map_err(|e| ExportError::Encode {
            schema: T::get_schema().map_or_else(|| "?".into(), |s| s.name),
            detail: e.to_string(),
        })?;
        let slot = topic as usize;
        let sequence = self.sequences[slot];
        self.sequences[slot] = sequence.wrapping_add(1);
        self.mcap.write_to_known_channel(
            &MessageHeader {
                channel_id: self.ids[slot],
                sequence,
                log_time,
                publish_time: log_time,
            },
            &buf,
        )?;
        let s = &mut self.summary;
        match topic {
            Topic::Tf => s.transforms += 1,
            Topic::TfStatic => s.static_transforms += 1,
            Topic::Scene => s.scene_updates += 1,
            Topic::Log => s.logs += 1,
            Topic::Xray => s.images += 1,
        }
        if !self.any {
            s.start_ns = log_time;
            self.any = true;
        }
        s.start_ns = s.start_ns.min(log_time);
        s.end_ns = s.end_ns.max(log_time);
        Ok(())
    }
}

/// `log_time` (ns) as a Foxglove timestamp (seconds saturate at `u32::MAX`).
fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    let nsec = (ns % 1_000_000_000) as u32;
    Timestamp::new(sec, nsec)
}

const MM: f64 = 1000.0;

fn vec_m(v: &NaVector3<f64>) -> Vector3 {
    Vector3 {
        x: v.x / MM,
        y: v.y / MM,
        z: v.z / MM,
    }
}

fn point_m(p: &NaVector3<f64>) -> Point3 {
    Point3 {
        x: p.x / MM,
        y: p.y / MM,
        z: p.z / MM,
    }
}

fn quat(q: &UnitQuaternion<f64>) -> Quaternion {
    Quaternion {
        x: q.i,
        y: q.j,
        z: q.k,
        w: q.w,
    }
}

/// A raw pose for display: finite, and its quaternion normalised (the controller's strict unit
/// check is not repeated; a viewer should show what arrived). `None` when it cannot be drawn.
fn lenient<A: Frame, B: Frame>(raw: &RawPose<A, B>) -> Option<Pose<A, B>> {
    let t = raw.translation;
    let q = raw.rotation_wxyz;
    if !t.iter().chain(q.iter()).all(|c| c.is_finite()) {
        return None;
    }
    let quat = NaQuaternion::new(q[0], q[1], q[2], q[3]);
    if quat.norm() < 1e-9 {
        return None;
    }
    Some(Pose::from_parts(
        NaVector3::new(t[0], t[1], t[2]),
        UnitQuaternion::new_normalize(quat),
    ))
}

fn frame_transform<A: Frame, B: Frame>(log_time: u64, parent: &str, child: &str, pose: &Pose<A, B>) -> FrameTransform {
    FrameTransform {
        timestamp: Some(timestamp(log_time)),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Some(vec_m(&pose.translation())),
        rotation: Some(quat(&pose.rotation())),
    }
}

const fn rgba(r: f64, g: f64, b: f64, a: f64) -> Color {
    Color { r, g, b, a }
}

const VERIFIED: Color = rgba(0.1, 0.85, 0.25, 1.0);
const UNVERIFIED: Color = rgba(1.0, 0.55, 0.0, 1.0);
const ZONE_FILL: Color = rgba(0.2, 0.5, 1.0, 0.25);
const ZONE_EDGE: Color = rgba(0.3, 0.6, 1.0, 0.9);
const APPROACH_FILL: Color = rgba(1.0, 0.2, 0.2, 0.12);
const APPROACH_EDGE: Color = rgba(1.0, 0.3, 0.3, 0.8);
const NEEDLE: Color = rgba(0.85, 0.85, 0.9, 1.0);
const TIP_IN_ZONE: Color = rgba(0.1, 0.9, 0.9, 1.0);
const TIP_OUT_OF_ZONE: Color = rgba(1.0, 0.1, 0.1, 1.0);

/// Needle diameter drawn (mm; about 20 G, a little thicker than a spinal needle to be seen).
const NEEDLE_DIAMETER_MM: f64 = 1.0;

fn identity_pose() -> FgPose {
    FgPose {
        position: Some(Vector3 { x: 0.0, y: 0.0, z: 0.0 }),
        orientation: Some(Quaternion {
            x: 0.0,
            y: 0.0,
            z: 0.0,
            w: 1.0,
        }),
    }
}

fn pose_at(p: &NaVector3<f64>) -> FgPose {
    FgPose {
        position: Some(vec_m(p)),
        ..identity_pose()
    }
}

fn sphere(at: &NaVector3<f64>, diameter_mm: f64, color: Color) -> SpherePrimitive {
    let d = diameter_mm / MM;
    SpherePrimitive {
        pose: Some(pose_at(at)),
        size: Some(Vector3 { x: d, y: d, z: d }),
        color: Some(color),
    }
}

fn kv(key: &str, value: impl ToString) -> KeyValuePair {
    KeyValuePair {
        key: key.into(),
        value: value.to_string(),
    }
}

fn entity(log_time: u64, frame_id: &str, id: String) -> SceneEntity {
    SceneEntity {
        timestamp: Some(timestamp(log_time)),
        frame_id: frame_id.into(),
        id,
        frame_locked: true,
        ..SceneEntity::default()
    }
}

/// The faces of a bounded convex zone as polygons (vertices in mm, counter-clockwise seen from
/// outside). Vertices are the intersections of plane triples that lie inside every half-space;
/// an unbounded or empty zone gives no polygon.
fn zone_polygons<F: Frame>(zone: &ConvexZone<F>) -> Vec<Vec<NaVector3<f64>>> {
    const INSIDE: f64 = 1e-6;
    const ON_FACE: f64 = 1e-5;
    const SAME: f64 = 1e-6;
    let faces: Vec<(NaVector3<f64>, f64)> = zone
        .faces()
        .iter()
        .map(|f| (NaVector3::from(f.normal), f.offset))
        .collect();
    if faces
        .iter()
        .any(|(n, d)| !d.is_finite() || !n.iter().all(|c| c.is_finite()))
    {
        return Vec::new();
    }
    let mut vertices: Vec<NaVector3<f64>> = Vec::new();
    for i in 0..faces.len() {
        for j in i + 1..faces.len() {
            for k in j + 1..faces.len() {
                let (a, b, c) = (&faces[i], &faces[j], &faces[k]);
                let m = Matrix3::from_rows(&[a.0.transpose(), b.0.transpose(), c.0.transpose()]);
                if m.determinant().abs() < 1e-9 {
                    continue;
                }
                let Some(inv) = m.try_inverse() else { continue };
                let p = inv * NaVector3::new(a.1, b.1, c.1);
                if !p.iter().all(|c| c.is_finite()) {
                    continue;
                }
                if faces.iter().all(|(n, d)| n.dot(&p) - d <= INSIDE) && !vertices.iter().any(|v| (v - p).norm() < SAME)
                {
                    vertices.push(p);
                }
            }
        }
    }
    if vertices.len() < 4 {
        return Vec::new();
    }
    let mut polygons = Vec::new();
    for (n, d) in &faces {
        let on: Vec<NaVector3<f64>> = vertices
            .iter()
            .filter(|v| (n.dot(v) - d).abs() <= ON_FACE)
            .copied()
            .collect();
        if on.len() < 3 {
            continue;
        }
        let centre = on.iter().fold(NaVector3::zeros(), |acc, v| acc + v) / on.len() as f64;
        // A basis (u, v) of the face plane with u × v = n, so that increasing angle is
        // counter-clockwise seen from outside.
        let helper = if n.x.abs() < 0.9 {
            NaVector3::x()
        } else {
            NaVector3::y()
        };
        let u = n.cross(&helper).normalize();
        let v = n.cross(&u);
        let mut ordered: Vec<(f64, NaVector3<f64>)> = on
            .into_iter()
            .map(|p| {
                let r = p - centre;
                (r.dot(&v).atan2(r.dot(&u)), p)
            })
            .collect();
        ordered.sort_by(|x, y| x.0.total_cmp(&y.0));
        polygons.push(ordered.into_iter().map(|(_, p)| p).collect());
    }
    polygons
}

/// Triangles (a fan per face) and edges (a line list) of a zone.
fn zone_primitives<F: Frame>(zone: &ConvexZone<F>, fill: Color, edge: Color) -> (TriangleListPrimitive, LinePrimitive) {
    let mut triangles = Vec::new();
    let mut edges = Vec::new();
    for poly in zone_polygons(zone) {
        for k in 1..poly.len() - 1 {
            triangles.push(point_m(&poly[0]));
            triangles.push(point_m(&poly[k]));
            triangles.push(point_m(&poly[k + 1]));
        }
        for k in 0..poly.len() {
            edges.push(point_m(&poly[k]));
            edges.push(point_m(&poly[(k + 1) % poly.len()]));
        }
    }
    let tri = TriangleListPrimitive {
        pose: Some(identity_pose()),
        points: triangles,
        color: Some(fill),
        ..TriangleListPrimitive::default()
    };
    let lines = LinePrimitive {
        r#type: line_primitive::Type::LineList as i32,
        pose: Some(identity_pose()),
        thickness: 1.0,
        scale_invariant: true,
        points: edges,
        color: Some(edge),
        ..LinePrimitive::default()
    };
    (tri, lines)
}

/// The needle: a cylinder from the tip (origin) back along −z, and a small sphere at the tip.
fn needle_entity(log_time: u64, length_mm: f64) -> SceneEntity {
    let l = length_mm / MM;
    let d = NEEDLE_DIAMETER_MM / MM;
    let mut e = entity(log_time, FRAME_NEEDLE_TIP, "needle".into());
    e.metadata.push(kv("length_mm", length_mm));
    e.cylinders.push(CylinderPrimitive {
        pose: Some(FgPose {
            position: Some(Vector3 {
                x: 0.0,
                y: 0.0,
                z: -l / 2.0,
            }),
            ..identity_pose()
        }),
        size: Some(Vector3 { x: d, y: d, z: l }),
        bottom_scale: 1.0,
        top_scale: 1.0,
        color: Some(NEEDLE),
    });
    e.spheres
        .push(sphere(&NaVector3::zeros(), 1.5 * NEEDLE_DIAMETER_MM, TIP_IN_ZONE));
    e
}

fn approach_zone_entity(log_time: u64, zone: &ConvexZone<PatientRef>) -> SceneEntity {
    let mut e = entity(log_time, FRAME_PATIENT_REF, "approach_zone".into());
    let (tri, lines) = zone_primitives(zone, APPROACH_FILL, APPROACH_EDGE);
    e.triangles.push(tri);
    e.lines.push(lines);
    e
}

/// How the controller answered a registration result (from the traces of the same input).
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
enum Verdict {
    Verified,
    Rejected,
    Unanswered,
}

impl Verdict {
    fn name(self) -> &'static str {
        match self {
            Verdict::Verified => "verified",
            Verdict::Rejected => "rejected",
            Verdict::Unanswered => "not verified",
        }
    }
}

/// Entities for every target of `plan` through `result`; returns them and the skipped count.
fn target_entities(
    log_time: u64,
    plan: &Plan,
    result: &RegistrationResult,
    verdict: Verdict,
) -> (Vec<SceneEntity>, u64) {
    let mut entities = Vec::new();
    let mut skipped = 0;
    let color = if verdict == Verdict::Verified {
        VERIFIED
    } else {
        UNVERIFIED
    };
    for (i, t) in plan.targets.iter().enumerate() {
        let Some(object) = result.objects.iter().find(|o| o.vertebra == t.vertebra) else {
            continue;
        };
        let Some(sf_from_ct) = lenient(&object.sf_from_ct) else {
            skipped += 1;
            continue;
        };
        let entry: Point<PatientRef> = sf_from_ct * t.line.entry;
        let target: Point<PatientRef> = sf_from_ct * t.line.target;
        let (entry, target) = (entry.coords.coords, target.coords.coords);
        let mut line = entity(log_time, FRAME_PATIENT_REF, format!("target/{i}/line"));
        line.metadata = vec![
            kv("label", t.label.as_str()),
            kv("vertebra", t.vertebra),
            kv("registration", verdict.name()),
            kv("request_id", result.request_id),
            kv("depth_mm", format!("{:.3}", (target - entry).norm())),
        ];
        line.lines.push(LinePrimitive {
            r#type: line_primitive::Type::LineStrip as i32,
            pose: Some(identity_pose()),
            thickness: 2.0,
            scale_invariant: true,
            points: vec![point_m(&entry), point_m(&target)],
            color: Some(color),
            ..LinePrimitive::default()
        });
        line.spheres.push(sphere(&target, 2.0, color));
        line.spheres.push(sphere(&entry, 1.5, color));
        line.texts.push(TextPrimitive {
            pose: Some(pose_at(&entry)),
            billboard: true,
            font_size: 12.0,
            scale_invariant: true,
            color: Some(color),
            text: format!("{} ({})", t.label.as_str(), verdict.name()),
        });
        entities.push(line);
        let mut zone = entity(log_time, FRAME_PATIENT_REF, format!("target/{i}/zone"));
        zone.metadata = vec![kv("label", t.label.as_str()), kv("faces", t.zone.faces().len())];
        let (tri, lines) = zone_primitives(&t.zone.transformed(&sf_from_ct), ZONE_FILL, ZONE_EDGE);
        zone.triangles.push(tri);
        zone.lines.push(lines);
        entities.push(zone);
    }
    (entities, skipped)
}

fn is_warning(trace: &Trace) -> bool {
    matches!(
        trace,
        Trace::Guard { record, .. } if matches!(record.decision, Decision::Hold | Decision::SafeStop | Decision::Reject)
    )
}

fn log_message(log_time: u64, trace: &Trace) -> Log {
    let level = if is_warning(trace) {
        log::Level::Warning
    } else {
        log::Level::Info
    };
    Log {
        timestamp: Some(timestamp(log_time)),
        level: level as i32,
        message: format!("{trace:?}"),
        name: "controller".into(),
        ..Log::default()
    }
}

/// The RawImage of a logged X-ray, or `None` when its pixels do not match its size.
fn raw_image(log_time: u64, image: &ImageRecord) -> Option<RawImage> {
    let (encoding, bytes_per_pixel) = match image.format {
        PixelFormat::U16Le => ("mono16", 2u64),
        PixelFormat::F32Le => ("32FC1", 4u64),
    };
    let step = u64::from(image.width) * bytes_per_pixel;
    if step * u64::from(image.height) != image.pixels.len() as u64 {
        return None;
    }
    Some(RawImage {
        timestamp: Some(timestamp(log_time)),
        frame_id: FRAME_XRAY.into(),
        width: image.width,
        height: image.height,
        encoding: encoding.into(),
        step: u32::try_from(step).ok()?,
        data: foxglove::bytes::Bytes::copy_from_slice(&image.pixels),
    })
}

fn write_static<W: Write + Seek, A: Frame, B: Frame>(
    out: &mut Out<W>,
    t0: u64,
    parent: &str,
    child: &str,
    raw: &RawPose<A, B>,
) -> Result<(), ExportError> {
    match lenient(raw) {
        Some(p) => out.write(Topic::TfStatic, t0, &frame_transform(t0, parent, child, &p)),
        None => {
            out.summary.skipped_poses += 1;
            Ok(())
        }
    }
}

fn write_statics<W: Write + Seek>(out: &mut Out<W>, t0: u64, cal: &Calibration) -> Result<(), ExportError> {
    write_static(out, t0, FRAME_ROBOT_BASE, FRAME_TRACKER, &cal.rb_from_tracker)?;
    write_static(out, t0, FRAME_DEVICE_MARKER, FRAME_NEEDLE_TIP, &cal.marker_from_tip)?;
    write_static(out, t0, FRAME_DEVICE_MARKER, FRAME_DEVICE, &cal.marker_from_device)
}

/// Writes the Foxglove viewer file for `log` to `out` (see the module docs for what it holds).
///
/// Deterministic: equal logs give byte-identical files. Poses that cannot be drawn and images
/// whose pixels do not match their size are left out and counted in the summary; only a write
/// or encoding failure is an error.
pub fn export_foxglove<W: Write + Seek>(log: &ProcedureLog, out: W) -> Result<ExportSummary, ExportError> {
    let mut out = Out::new(out)?;

    // Provenance: the source log's metadata, under `source.<name>`, and our own.
    for (name, md) in &log.metadata {
        out.mcap.write_metadata(&Metadata {
            name: format!("source.{name}"),
            metadata: md.clone(),
        })?;
    }
    let mut md = BTreeMap::new();
    md.insert("exporter".to_string(), LIBRARY.to_string());
    md.insert("source_library".to_string(), log.library.clone());
    md.insert("source_inputs".to_string(), log.inputs.len().to_string());
    out.mcap.write_metadata(&Metadata {
        name: "foramen.foxglove_export".into(),
        metadata: md,
    })?;

    let t0 = log.inputs.first().map_or(0, |(m, _)| m.log_time);
    let first_plan = log.inputs.iter().find_map(|(_, r)| match &r.input {
        Input::Event(Event::LoadPlan(p)) => Some(&**p),
        _ => None,
    });
    let needle_mm = first_plan
        .and_then(|p| p.targets.first())
        .map(|t| t.needle_length_mm)
        .filter(|l| l.is_finite() && *l > 0.0)
        .unwrap_or(DEFAULT_NEEDLE_MM);

    write_statics(&mut out, t0, &log.config.calibration)?;
    let mut initial = SceneUpdate::default();
    initial.entities.push(needle_entity(t0, needle_mm));
    if let Some(zone) = &log.config.approach_zone {
        initial.entities.push(approach_zone_entity(t0, zone));
    }
    out.write(Topic::Scene, t0, &initial)?;

    let images: BTreeMap<u32, &ImageRecord> = log.images.iter().rev().map(|im| (im.image_id, im)).collect();
    let mut shown_images: Vec<u32> = Vec::new();
    let mut plan: Option<&Plan> = None;
    let mut drawn: Vec<String> = Vec::new();
    let mut ti = 0usize;
    let mut last_time = t0;

    for (msg, rec) in &log.inputs {
        let now = msg.log_time;
        last_time = now;
        // The traces this input produced (and any orphan before it).
        let start = ti;
        while ti < log.traces.len() && log.traces[ti].1.input_index <= rec.index {
            ti += 1;
        }
        let traces = &log.traces[start..ti];
        let Input::Event(event) = &rec.input else {
            for (m, t) in traces {
                out.write(Topic::Log, m.log_time, &log_message(m.log_time, &t.trace))?;
            }
            continue;
        };
        match event {
            Event::Tracker(sample) => {
                if let Some(raw) = &sample.device_marker {
                    match lenient(raw) {
                        Some(p) => out.write(
                            Topic::Tf,
                            now,
                            &frame_transform(now, FRAME_TRACKER, FRAME_DEVICE_MARKER, &p),
                        )?,
                        None => out.summary.skipped_poses += 1,
                    }
                }
                if let Some(raw) = &sample.patient_marker {
                    match lenient(raw) {
                        Some(p) => out.write(
                            Topic::Tf,
                            now,
                            &frame_transform(now, FRAME_TRACKER, FRAME_PATIENT_REF, &p),
                        )?,
                        None => out.summary.skipped_poses += 1,
                    }
                }
            }
            Event::LoadPlan(p) => {
                let rejected = traces
                    .iter()
                    .any(|(_, t)| matches!(t.trace, Trace::PlanRejected { .. }));
                if !rejected {
                    plan = Some(p);
                    if !drawn.is_empty() {
                        let update = SceneUpdate {
                            deletions: drawn
                                .drain(..)
                                .map(|id| SceneEntityDeletion {
                                    timestamp: Some(timestamp(now)),
                                    r#type: scene_entity_deletion::Type::MatchingId as i32,
                                    id,
                                })
                                .collect(),
                            entities: Vec::new(),
                        };
                        out.write(Topic::Scene, now, &update)?;
                    }
                }
            }
            Event::Registration(result) => {
                if let Some(p) = plan {
                    let verdict = if traces
                        .iter()
                        .any(|(_, t)| matches!(t.trace, Trace::RegistrationVerified { .. }))
                    {
                        Verdict::Verified
                    } else if traces
                        .iter()
                        .any(|(_, t)| matches!(t.trace, Trace::RegistrationRejected { .. }))
                    {
                        Verdict::Rejected
                    } else {
                        Verdict::Unanswered
                    };
                    let (entities, skipped) = target_entities(now, p, result, verdict);
                    out.summary.skipped_poses += skipped;
                    if !entities.is_empty() {
                        for e in &entities {
                            if !drawn.contains(&e.id) {
                                drawn.push(e.id.clone());
                            }
                        }
                        out.write(
                            Topic::Scene,
                            now,
                            &SceneUpdate {
                                deletions: Vec::new(),
                                entities,
                            },
                        )?;
                    }
                }
            }
            Event::Image(arrived) => {
                if let Some(image) = images.get(&arrived.image_id) {
                    shown_images.push(arrived.image_id);
                    match raw_image(now, image) {
                        Some(im) => out.write(Topic::Xray, now, &im)?,
                        None => out.summary.skipped_images += 1,
                    }
                }
            }
            Event::Robot(_) | Event::Injector(_) | Event::Operator(_) => {}
        }
        for (m, t) in traces {
            if let Trace::InsertionComplete {
                target,
                tip,
                error_mm,
                in_zone,
                ..
            } = &t.trace
            {
                let p = tip.coords.coords;
                if p.iter().all(|c| c.is_finite()) {
                    let id = format!("target/{target}/result");
                    let mut e = entity(m.log_time, FRAME_PATIENT_REF, id.clone());
                    e.metadata = vec![kv("error_mm", format!("{error_mm:.3}")), kv("in_zone", in_zone)];
                    e.spheres
                        .push(sphere(&p, 1.5, if *in_zone { TIP_IN_ZONE } else { TIP_OUT_OF_ZONE }));
                    if !drawn.contains(&id) {
                        drawn.push(id);
                    }
                    out.write(
                        Topic::Scene,
                        m.log_time,
                        &SceneUpdate {
                            deletions: Vec::new(),
                            entities: vec![e],
                        },
                    )?;
                }
            }
            out.write(Topic::Log, m.log_time, &log_message(m.log_time, &t.trace))?;
        }
    }
    for (m, t) in &log.traces[ti..] {
        out.write(Topic::Log, m.log_time, &log_message(m.log_time, &t.trace))?;
    }
    // Images no input announced: shown at the end, in file order.
    for image in &log.images {
        if !shown_images.contains(&image.image_id) {
            shown_images.push(image.image_id);
            match raw_image(last_time, image) {
                Some(im) => out.write(Topic::Xray, last_time, &im)?,
                None => out.summary.skipped_images += 1,
            }
        }
    }

    out.mcap.finish()?;
    // `finish` writes the footer but does not flush the stream; do it here so that a buffered
    // writer's error is reported rather than lost when it is dropped.
    let summary = out.summary;
    out.mcap.into_inner().flush()?;
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;
    use foramen_geometry::Ct;

    #[test]
    fn box_zone_has_six_quads() {
        let zone: ConvexZone<Ct> = ConvexZone::axis_box(Point::new(0.0, 0.0, 0.0), Point::new(1.0, 2.0, 3.0));
        let polys = zone_polygons(&zone);
        assert_eq!(polys.len(), 6);
        assert!(polys.iter().all(|p| p.len() == 4));
        // Counter-clockwise seen from outside: the fan's normal points along the face normal.
        for (poly, face) in polys.iter().zip(zone.faces()) {
            let n = (poly[1] - poly[0]).cross(&(poly[2] - poly[0]));
            assert!(n.dot(&NaVector3::from(face.normal)) > 0.0);
        }
    }

    #[test]
    fn timestamps_split_seconds() {
        let t = timestamp(3_000_000_007);
        assert_eq!((t.sec(), t.nsec()), (3, 7));
    }
}
