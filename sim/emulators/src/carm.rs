//! The C-arm emulator: a DICOM Storage SCU that takes images with a simulated C-arm and pushes
//! them, as X-Ray Angiographic (XA) objects with their geometry tags, by C-STORE to a Storage
//! SCP (ours, [`foramen_drivers::dicom::scp::StorageScp`], in the tests) — what a CIOS Fusion
//! does when it sends each saved image to the navigation workstation.
//!
//! * **Source**: any [`Carm`]: the simulated OR's C-arm (`foramen_sim`'s `SimDevices` in a
//!   pipeline scenario, which renders DRRs of the CT) or [`SimCarm`], a light stand-in that
//!   uses the simulated C-arm's detector and views ([`CarmSettings`]) and the X-ray exposure
//!   model of `foramen-imaging` on an analytic phantom (a bone cylinder, plus the injector as a
//!   sphere in device images), so that tests need no CT.
//! * **Object**: XA Image Storage, in the transfer syntax the SCP chose (Explicit or Implicit
//!   VR Little Endian, both proposed, Explicit first), 16-bit unsigned `MONOCHROME2`
//!   pixels (as they are when they are integers in 0..=65535, else linearly rescaled with
//!   `RescaleSlope`/`RescaleIntercept`), `DistanceSourceToDetector` = the SDD,
//!   `DistanceSourceToPatient` = the source–isocentre distance, `ImagerPixelSpacing` = the
//!   detector pitch, `PositionerPrimaryAngle` = the view's orbital angle,
//!   `PositionerSecondaryAngle` = 0, `PositionerType` `CARM`. The principal point is not
//!   representable in DICOM: the receiver takes the image centre.
//! * **Association**: A-ASSOCIATE-RQ proposing XA (and Verification) in Explicit and Implicit
//!   VR Little Endian; the command (C-STORE-RQ) then the dataset in P-DATA fragments of the
//!   SCP's maximum PDU length; the C-STORE-RSP's status is returned; A-RELEASE.
//! * **Fault switches** ([`CarmFaults`]): drop the association in the middle of the dataset
//!   (the TCP connection is closed, no A-ABORT), delay before pushing, corrupt a geometry tag
//!   (`DistanceSourceToDetector` sent as `1O20`, a letter O for a zero: not a number).

use std::net::{Shutdown, SocketAddr};
use std::time::Duration;

use dicom_core::smallvec::SmallVec;
use dicom_core::value::PrimitiveValue;
use dicom_core::{DataElement, Tag, VR};
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::entries;
use dicom_ul::ClientAssociationOptions;
use dicom_ul::pdu::{PDataValue, PDataValueType, PresentationContextResultReason};
use dicom_ul::{ClientAssociation, Pdu};
use foramen_controller::event::ImageKind;
use foramen_drivers::dicom::dimse::{self, field};
use foramen_drivers::dicom::{EXPLICIT_VR_LE, IMPLICIT_VR_LE, VERIFICATION_SOP_CLASS, XA_IMAGE_STORAGE};
use foramen_drivers::{Carm, DeviceError, ErrorKind, ImageRequest, Nanos, XrayImage};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::image::Image;
use foramen_imaging::xray::{XrayOutput, XraySettings, expose};
use foramen_sim::carm::CarmSettings;

/// The emulator's fault switches (all off by default).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct CarmFaults {
    /// Close the TCP connection after the command and half of the dataset (no A-ABORT).
    pub drop_association: bool,
    /// Wait this long before associating.
    pub delay: Option<Duration>,
    /// Send `DistanceSourceToDetector` as `1O20` (not a number).
    pub corrupt_geometry: bool,
}

/// How the emulated C-arm identifies itself and describes its views.
#[derive(Clone, Debug, PartialEq)]
pub struct CarmEmulatorConfig {
    /// Its AE title (the SCU's calling AE).
    pub calling_ae: String,
    /// The SCP's AE title it calls.
    pub called_ae: String,
    /// Source–isocentre distance, sent as `DistanceSourceToPatient` (mm).
    pub source_to_iso_mm: f64,
    /// Orbital angle of each view (deg), sent as `PositionerPrimaryAngle`.
    pub view_angles_deg: Vec<f64>,
    /// Root of the SOP instance UIDs (`<root>.<n>`).
    pub uid_root: String,
    /// Read/write timeout of the association's socket.
    pub timeout: Duration,
}

impl CarmEmulatorConfig {
    /// The configuration matching the simulated C-arm `settings`: its source–isocentre
    /// distance and its views 0, +a, −a.
    #[must_use]
    pub fn for_settings(settings: &CarmSettings) -> Self {
        Self {
            calling_ae: "CIOS_FUSION".to_owned(),
            called_ae: "FORAMEN".to_owned(),
            source_to_iso_mm: settings.source_to_iso_mm,
            view_angles_deg: vec![0.0, settings.side_view_deg, -settings.side_view_deg],
            uid_root: "2.25.4242".to_owned(),
            timeout: Duration::from_secs(10),
        }
    }
}

impl Default for CarmEmulatorConfig {
    fn default() -> Self {
        Self::for_settings(&CarmSettings::default())
    }
}

/// Why a push failed.
#[derive(Debug, thiserror::Error)]
pub enum CarmEmulatorError {
    /// The simulated C-arm failed or gave no pixels or geometry.
    #[error("simulated C-arm: {0}")]
    Source(String),
    /// The image cannot be put in an XA object (e.g. larger than 65535 pixels per side,
    /// non-finite pixels).
    #[error("cannot encode the image as XA: {0}")]
    Encode(String),
    /// The association was not established, or the SCP accepted no presentation context for
    /// the SOP class.
    #[error("association with {addr} failed: {reason}")]
    Associate {
        /// The SCP.
        addr: SocketAddr,
        /// Why.
        reason: String,
    },
    /// Sending or receiving a PDU failed.
    #[error("DICOM exchange with {addr} failed: {reason}")]
    Exchange {
        /// The SCP.
        addr: SocketAddr,
        /// Why.
        reason: String,
    },
    /// The SCP answered with something other than the response to our request.
    #[error("unexpected answer from {addr}: {reason}")]
    BadResponse {
        /// The SCP.
        addr: SocketAddr,
        /// What came.
        reason: String,
    },
    /// The association was dropped on purpose ([`CarmFaults::drop_association`]).
    #[error("association dropped mid-transfer (fault switch)")]
    Dropped,
}

/// What one push did.
#[derive(Clone, Debug, PartialEq)]
pub struct PushReport {
    /// The SOP instance UID sent.
    pub sop_instance_uid: String,
    /// The C-STORE-RSP status.
    pub status: u16,
    /// Its `ErrorComment`, if any.
    pub error_comment: Option<String>,
    /// The pixels as the receiver should read them (after the 16-bit quantisation and the
    /// rescale), row-major.
    pub sent_pixels: Vec<f32>,
    /// The geometry sent.
    pub geometry: CarmGeometry,
    /// The positioner angles sent (primary, secondary; deg).
    pub angles_deg: (f64, f64),
}

/// The C-arm emulator (module docs).
pub struct CarmEmulator<C: Carm> {
    source: C,
    /// The configuration.
    pub config: CarmEmulatorConfig,
    /// The fault switches, read at each push.
    pub faults: CarmFaults,
    view: u8,
    message_id: u16,
    instances: u64,
}

impl<C: Carm> CarmEmulator<C> {
    /// An emulator taking its images from `source`.
    #[must_use]
    pub fn new(source: C, config: CarmEmulatorConfig) -> Self {
        Self {
            source,
            config,
            faults: CarmFaults::default(),
            view: 0,
            message_id: 0,
            instances: 0,
        }
    }

    /// The simulated C-arm.
    pub fn source(&mut self) -> &mut C {
        &mut self.source
    }

    /// Moves the simulated C-arm to view `view`.
    ///
    /// # Errors
    /// [`CarmEmulatorError::Source`].
    pub fn position(&mut self, now: Nanos, view: u8) -> Result<(), CarmEmulatorError> {
        self.source
            .position(now, view)
            .map_err(|e| CarmEmulatorError::Source(e.to_string()))?;
        self.view = view;
        Ok(())
    }

    /// Takes an image for `request` with the simulated C-arm (in the view it was positioned
    /// in) and pushes it to the SCP at `scp`.
    ///
    /// # Errors
    /// [`CarmEmulatorError`].
    pub fn acquire_and_push(
        &mut self,
        now: Nanos,
        request: &ImageRequest,
        scp: SocketAddr,
    ) -> Result<PushReport, CarmEmulatorError> {
        let src = |e: String| CarmEmulatorError::Source(e);
        self.source
            .request_image(now, request)
            .map_err(|e| src(e.to_string()))?;
        let mut t = now;
        let image = loop {
            if let Some(img) = self.source.poll_image(t).map_err(|e| src(e.to_string()))? {
                break img;
            }
            match self.source.next_due() {
                Some(due) if due > t => t = due,
                _ => return Err(src("the image never arrived".to_owned())),
            }
        };
        let XrayImage {
            pixels: Some(pixels),
            geometry: Some(geometry),
            ..
        } = image
        else {
            return Err(src("the image has no pixels or no geometry".to_owned()));
        };
        let primary = self
            .config
            .view_angles_deg
            .get(usize::from(self.view))
            .copied()
            .unwrap_or(0.0);
        self.push(&pixels, &geometry, (primary, 0.0), scp)
    }

    /// Pushes one image with its geometry and positioner angles (deg) to the SCP at `scp`.
    ///
    /// # Errors
    /// [`CarmEmulatorError`].
    pub fn push(
        &mut self,
        pixels: &Image,
        geometry: &CarmGeometry,
        angles_deg: (f64, f64),
        scp: SocketAddr,
    ) -> Result<PushReport, CarmEmulatorError> {
        self.instances += 1;
        let uid = format!("{}.{}", self.config.uid_root, self.instances);
        let (obj, sent_pixels) = xa_object(
            pixels,
            geometry,
            angles_deg,
            self.config.source_to_iso_mm,
            &uid,
            self.faults.corrupt_geometry,
        )?;
        if let Some(d) = self.faults.delay {
            std::thread::sleep(d);
        }
        let mut assoc = self.associate(scp, XA_IMAGE_STORAGE)?;
        let pc = accepted_context(&assoc, XA_IMAGE_STORAGE).ok_or_else(|| CarmEmulatorError::Associate {
            addr: scp,
            reason: "the SCP accepted no presentation context for XA Image Storage".to_owned(),
        })?;
        // The dataset in the transfer syntax the SCP chose of the two proposed.
        let ts = match pc.1.as_str() {
            EXPLICIT_VR_LE => entries::EXPLICIT_VR_LITTLE_ENDIAN.erased(),
            IMPLICIT_VR_LE => entries::IMPLICIT_VR_LITTLE_ENDIAN.erased(),
            other => {
                return Err(CarmEmulatorError::Associate {
                    addr: scp,
                    reason: format!("the SCP chose transfer syntax {other}, which was not proposed"),
                });
            }
        };
        let mut dataset = Vec::new();
        obj.write_dataset_with_ts(&mut dataset, &ts)
            .map_err(|e| CarmEmulatorError::Encode(e.to_string()))?;
        self.message_id = self.message_id.wrapping_add(1);
        let ex = |e: dicom_ul::association::Error| CarmEmulatorError::Exchange {
            addr: scp,
            reason: e.to_string(),
        };
        assoc
            .send(&pdata(
                pc.0,
                PDataValueType::Command,
                true,
                dimse::encode_store_rq(self.message_id, XA_IMAGE_STORAGE, &uid),
            ))
            .map_err(ex)?;
        let chunk = (assoc.acceptor_max_pdu_length() as usize).saturating_sub(12).max(256);
        let cut = if self.faults.drop_association {
            dataset.len() / 2
        } else {
            dataset.len()
        };
        let mut at = 0;
        while at < cut {
            let end = (at + chunk).min(cut);
            let last = end == dataset.len();
            assoc
                .send(&pdata(pc.0, PDataValueType::Data, last, dataset[at..end].to_vec()))
                .map_err(ex)?;
            at = end;
        }
        if self.faults.drop_association {
            let _ = assoc.inner_stream().shutdown(Shutdown::Both);
            return Err(CarmEmulatorError::Dropped);
        }
        let rsp = receive_command(&mut assoc, scp)?;
        if rsp.field != field::C_STORE_RSP || rsp.responded_to != Some(self.message_id) {
            return Err(CarmEmulatorError::BadResponse {
                addr: scp,
                reason: format!(
                    "command 0x{:04X} answering message {:?}, expected C-STORE-RSP to {}",
                    rsp.field, rsp.responded_to, self.message_id
                ),
            });
        }
        let _ = assoc.release();
        Ok(PushReport {
            sop_instance_uid: uid,
            status: rsp.status.unwrap_or(0xFFFF),
            error_comment: rsp.error_comment,
            sent_pixels,
            geometry: *geometry,
            angles_deg,
        })
    }

    /// Sends a C-ECHO to the SCP at `scp`; returns its status.
    ///
    /// # Errors
    /// [`CarmEmulatorError`].
    pub fn echo(&mut self, scp: SocketAddr) -> Result<u16, CarmEmulatorError> {
        let mut assoc = self.associate(scp, VERIFICATION_SOP_CLASS)?;
        let pc = accepted_context(&assoc, VERIFICATION_SOP_CLASS).ok_or_else(|| CarmEmulatorError::Associate {
            addr: scp,
            reason: "the SCP accepted no presentation context for Verification".to_owned(),
        })?;
        self.message_id = self.message_id.wrapping_add(1);
        assoc
            .send(&pdata(
                pc.0,
                PDataValueType::Command,
                true,
                dimse::encode_echo_rq(self.message_id),
            ))
            .map_err(|e| CarmEmulatorError::Exchange {
                addr: scp,
                reason: e.to_string(),
            })?;
        let rsp = receive_command(&mut assoc, scp)?;
        if rsp.field != field::C_ECHO_RSP {
            return Err(CarmEmulatorError::BadResponse {
                addr: scp,
                reason: format!("command 0x{:04X}, expected C-ECHO-RSP", rsp.field),
            });
        }
        let _ = assoc.release();
        Ok(rsp.status.unwrap_or(0xFFFF))
    }

    fn associate(
        &self,
        scp: SocketAddr,
        abstract_syntax: &str,
    ) -> Result<ClientAssociation<std::net::TcpStream>, CarmEmulatorError> {
        ClientAssociationOptions::new()
            .calling_ae_title(self.config.calling_ae.clone())
            .called_ae_title(self.config.called_ae.clone())
            .with_presentation_context(
                abstract_syntax.to_owned(),
                vec![EXPLICIT_VR_LE.to_owned(), IMPLICIT_VR_LE.to_owned()],
            )
            .read_timeout(self.config.timeout)
            .write_timeout(self.config.timeout)
            .connection_timeout(self.config.timeout)
            .establish(scp)
            .map_err(|e| CarmEmulatorError::Associate {
                addr: scp,
                reason: e.to_string(),
            })
    }
}

fn accepted_context(assoc: &ClientAssociation<std::net::TcpStream>, abstract_syntax: &str) -> Option<(u8, String)> {
    assoc
        .presentation_contexts()
        .iter()
        .find(|pc| pc.reason == PresentationContextResultReason::Acceptance && pc.abstract_syntax == abstract_syntax)
        .map(|pc| (pc.id, pc.transfer_syntax.trim_end_matches('\0').to_owned()))
}

fn pdata(pc: u8, value_type: PDataValueType, is_last: bool, data: Vec<u8>) -> Pdu {
    Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: pc,
            value_type,
            is_last,
            data,
        }],
    }
}

fn receive_command(
    assoc: &mut ClientAssociation<std::net::TcpStream>,
    addr: SocketAddr,
) -> Result<dimse::Command, CarmEmulatorError> {
    let mut bytes = Vec::new();
    loop {
        let pdu = assoc.receive().map_err(|e| CarmEmulatorError::Exchange {
            addr,
            reason: e.to_string(),
        })?;
        let Pdu::PData { data } = pdu else {
            return Err(CarmEmulatorError::BadResponse {
                addr,
                reason: format!("{} instead of the response", pdu.short_description()),
            });
        };
        for v in data {
            if v.value_type != PDataValueType::Command {
                return Err(CarmEmulatorError::BadResponse {
                    addr,
                    reason: "a dataset instead of the response".to_owned(),
                });
            }
            bytes.extend_from_slice(&v.data);
            if v.is_last {
                return dimse::decode_command(&bytes).map_err(|e| CarmEmulatorError::BadResponse {
                    addr,
                    reason: e.to_string(),
                });
            }
        }
    }
}

/// A decimal string (DS) of at most 16 characters.
fn ds(v: f64) -> String {
    let plain = format!("{v}");
    if plain.len() <= 16 {
        return plain;
    }
    (0..=15)
        .rev()
        .map(|p| format!("{v:.p$e}"))
        .find(|t| t.len() <= 16)
        .unwrap_or_else(|| format!("{v:.0e}"))
}

/// The XA object for one image (module docs) and its pixels as the receiver reads them.
///
/// # Errors
/// [`CarmEmulatorError::Encode`] for a size above 65535 or non-finite pixels.
pub fn xa_object(
    pixels: &Image,
    geometry: &CarmGeometry,
    angles_deg: (f64, f64),
    source_to_iso_mm: f64,
    sop_instance_uid: &str,
    corrupt_geometry: bool,
) -> Result<(InMemDicomObject, Vec<f32>), CarmEmulatorError> {
    let enc = |m: String| CarmEmulatorError::Encode(m);
    let (Ok(rows), Ok(cols)) = (u16::try_from(pixels.height), u16::try_from(pixels.width)) else {
        return Err(enc(format!(
            "{}x{} is larger than 65535 per side",
            pixels.width, pixels.height
        )));
    };
    if pixels.pixels.len() != pixels.width * pixels.height {
        return Err(enc(format!(
            "{} pixels for {}x{}",
            pixels.pixels.len(),
            pixels.width,
            pixels.height
        )));
    }
    if let Some(i) = pixels.pixels.iter().position(|v| !v.is_finite()) {
        return Err(enc(format!("pixel {i} is {}", pixels.pixels[i])));
    }
    let integral = pixels
        .pixels
        .iter()
        .all(|v| v.fract() == 0.0 && (0.0..=65535.0).contains(v));
    let (lo, hi) = pixels
        .pixels
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
            (lo.min(f64::from(*v)), hi.max(f64::from(*v)))
        });
    let (intercept_text, slope_text) = if integral {
        ("0".to_owned(), "1".to_owned())
    } else {
        let slope = if hi > lo { (hi - lo) / 65535.0 } else { 1.0 };
        (ds(lo), ds(slope))
    };
    let intercept: f64 = intercept_text.parse().unwrap_or(0.0);
    let slope: f64 = slope_text.parse().unwrap_or(1.0);
    let words: Vec<u16> = pixels
        .pixels
        .iter()
        .map(|v| ((f64::from(*v) - intercept) / slope).round().clamp(0.0, 65535.0) as u16)
        .collect();
    let sent: Vec<f32> = words
        .iter()
        .map(|w| (slope * f64::from(*w) + intercept) as f32)
        .collect();
    let s = |t: Tag, vr: VR, v: &str| DataElement::new(t, vr, PrimitiveValue::from(v));
    let empty = |t: Tag, vr: VR| DataElement::new(t, vr, PrimitiveValue::Empty);
    let us = |t: Tag, v: u16| DataElement::new(t, VR::US, PrimitiveValue::U16(SmallVec::from_elem(v, 1)));
    let sid = if corrupt_geometry {
        "1O20".to_owned()
    } else {
        ds(geometry.sdd_mm)
    };
    let obj = InMemDicomObject::from_element_iter([
        s(tags::SOP_CLASS_UID, VR::UI, XA_IMAGE_STORAGE),
        s(tags::SOP_INSTANCE_UID, VR::UI, sop_instance_uid),
        empty(tags::STUDY_DATE, VR::DA),
        empty(tags::STUDY_TIME, VR::TM),
        empty(tags::ACCESSION_NUMBER, VR::SH),
        s(tags::MODALITY, VR::CS, "XA"),
        s(tags::MANUFACTURER, VR::LO, "Foramen emulator"),
        empty(tags::REFERRING_PHYSICIAN_NAME, VR::PN),
        empty(tags::PATIENT_NAME, VR::PN),
        empty(tags::PATIENT_ID, VR::LO),
        empty(tags::PATIENT_BIRTH_DATE, VR::DA),
        empty(tags::PATIENT_SEX, VR::CS),
        s(tags::DISTANCE_SOURCE_TO_DETECTOR, VR::DS, &sid),
        s(tags::DISTANCE_SOURCE_TO_PATIENT, VR::DS, &ds(source_to_iso_mm)),
        DataElement::new(
            tags::IMAGER_PIXEL_SPACING,
            VR::DS,
            PrimitiveValue::Strs(SmallVec::from_vec(vec![ds(geometry.pixel_mm), ds(geometry.pixel_mm)])),
        ),
        s(tags::POSITIONER_PRIMARY_ANGLE, VR::DS, &ds(angles_deg.0)),
        s(tags::POSITIONER_SECONDARY_ANGLE, VR::DS, &ds(angles_deg.1)),
        s(tags::POSITIONER_TYPE, VR::CS, "CARM"),
        s(tags::STUDY_INSTANCE_UID, VR::UI, &format!("{sop_instance_uid}.1")),
        s(tags::SERIES_INSTANCE_UID, VR::UI, &format!("{sop_instance_uid}.2")),
        empty(tags::STUDY_ID, VR::SH),
        s(tags::SERIES_NUMBER, VR::IS, "1"),
        s(tags::INSTANCE_NUMBER, VR::IS, "1"),
        empty(tags::PATIENT_ORIENTATION, VR::CS),
        us(tags::SAMPLES_PER_PIXEL, 1),
        s(tags::PHOTOMETRIC_INTERPRETATION, VR::CS, "MONOCHROME2"),
        us(tags::ROWS, rows),
        us(tags::COLUMNS, cols),
        us(tags::BITS_ALLOCATED, 16),
        us(tags::BITS_STORED, 16),
        us(tags::HIGH_BIT, 15),
        us(tags::PIXEL_REPRESENTATION, 0),
        s(tags::RESCALE_INTERCEPT, VR::DS, &intercept_text),
        s(tags::RESCALE_SLOPE, VR::DS, &slope_text),
        DataElement::new(tags::PIXEL_DATA, VR::OW, PrimitiveValue::U16(SmallVec::from_vec(words))),
    ]);
    Ok((obj, sent))
}

/// A failure of [`SimCarm`].
#[derive(Debug, thiserror::Error)]
pub enum SimCarmError {
    /// The exposure model refused its settings.
    #[error("simulated C-arm: exposure failed: {0}")]
    Exposure(String),
}

impl DeviceError for SimCarmError {
    fn kind(&self) -> ErrorKind {
        ErrorKind::Other
    }
}

/// A light simulated C-arm (module docs): the detector and views of [`CarmSettings`], an
/// analytic phantom, photon counts from `foramen-imaging`'s exposure model; each image
/// arrives [`SimCarm::latency_ns`] after its request.
#[derive(Clone, Debug)]
pub struct SimCarm {
    settings: CarmSettings,
    /// Request-to-image latency (ns).
    pub latency_ns: Nanos,
    /// Photons per pixel without attenuation (`N0` of the exposure).
    pub photons_per_pixel: f64,
    view: u8,
    image_id: u32,
    pending: Vec<(Nanos, XrayImage)>,
}

impl SimCarm {
    /// A simulated C-arm with `settings` (e.g. a small `detector_scale` for tests).
    #[must_use]
    pub fn new(settings: CarmSettings) -> Self {
        Self {
            settings,
            latency_ns: 300_000_000,
            photons_per_pixel: 20_000.0,
            view: 0,
            image_id: 0,
            pending: Vec::new(),
        }
    }

    /// Its settings.
    #[must_use]
    pub fn settings(&self) -> &CarmSettings {
        &self.settings
    }

    /// The line integrals of the phantom in the current view: a bone cylinder (radius 15 mm,
    /// μ 0.04 /mm) along the image rows through the isocentre, offset by the orbit; for a
    /// device image also a steel-like sphere (radius 6 mm, μ 0.1 /mm) 25 mm beside it.
    fn line_integrals(&self, g: &CarmGeometry, device: bool) -> Image {
        let angle = match self.view {
            1 => self.settings.side_view_deg,
            2 => -self.settings.side_view_deg,
            _ => 0.0,
        }
        .to_radians();
        let mag = self.settings.source_to_iso_mm / g.sdd_mm;
        let mut pixels = Vec::with_capacity(g.width * g.height);
        for v in 0..g.height {
            for u in 0..g.width {
                let x = (u as f64 - g.cu) * g.pixel_mm * mag;
                let y = (v as f64 - g.cv) * g.pixel_mm * mag;
                let xc = x - 10.0 * angle.sin();
                let mut li = if xc.abs() < 15.0 {
                    0.04 * 2.0 * (15.0f64 * 15.0 - xc * xc).sqrt()
                } else {
                    0.0
                };
                if device {
                    let (dx, dy) = (x - 25.0 * angle.cos(), y);
                    let r2 = dx * dx + dy * dy;
                    if r2 < 36.0 {
                        li += 0.1 * 2.0 * (36.0 - r2).sqrt();
                    }
                }
                pixels.push(li as f32);
            }
        }
        Image {
            width: g.width,
            height: g.height,
            pixels,
        }
    }
}

impl Carm for SimCarm {
    type Error = SimCarmError;

    fn position(&mut self, _now: Nanos, view: u8) -> Result<(), SimCarmError> {
        self.view = view;
        Ok(())
    }

    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), SimCarmError> {
        self.image_id += 1;
        let g = self.settings.detector();
        let li = self.line_integrals(&g, matches!(request.kind, ImageKind::Device { .. }));
        let xs = XraySettings {
            photons_per_pixel: self.photons_per_pixel,
            seed: u64::from(self.image_id),
            noise: true,
            blur_sigma_px: None,
            output: XrayOutput::Counts,
        };
        let img = expose(&li, &xs).map_err(|e| SimCarmError::Exposure(e.to_string()))?;
        self.pending.push((
            now + self.latency_ns,
            XrayImage {
                arrived: foramen_controller::event::ImageArrived {
                    request_id: request.request_id,
                    image_id: self.image_id,
                    view: self.view,
                    kind: request.kind,
                },
                pixels: Some(img),
                geometry: Some(g),
            },
        ));
        Ok(())
    }

    fn next_due(&self) -> Option<Nanos> {
        self.pending.iter().map(|(t, _)| *t).min()
    }

    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, SimCarmError> {
        let first = self
            .pending
            .iter()
            .enumerate()
            .filter(|(_, (t, _))| *t <= now)
            .min_by_key(|(i, (t, _))| (*t, *i))
            .map(|(i, _)| i);
        Ok(first.map(|i| self.pending.remove(i).1))
    }
}
