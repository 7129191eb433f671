//! The DICOM Storage SCP the C-arm pushes its images to (std threads, `dicom-ul` sync).
//!
//! One listener thread accepts associations (at most [`ScpConfig::max_associations`] at a
//! time; more are closed at once); each association is served on its own thread:
//!
//! * negotiation: any calling/called AE title; every abstract syntax is accepted
//!   (promiscuous), so that an unsupported SOP class is refused per C-STORE with status
//!   0x0122 rather than by a rejected presentation context the C-arm may not report; transfer
//!   syntaxes Explicit and Implicit VR Little Endian;
//! * C-ECHO-RQ → C-ECHO-RSP (success);
//! * C-STORE-RQ + dataset → the dataset is read into a [`ReceivedImage`] and answered with
//!   C-STORE-RSP status 0x0000, or with the refusal status of its [`DicomError`]
//!   ([`StoreStatus`]: 0x0122 unsupported SOP class, 0xA700 too large, 0xA900 the dataset's
//!   UIDs differ from the command's, 0xC000 unreadable, 0xC001 not a usable X-ray) and an
//!   `ErrorComment`; either way an [`ScpEvent`] goes to the channel;
//! * a PDU that does not parse or is not expected, a command that does not decode, data
//!   before a command, a command while a dataset is arriving, an unknown DIMSE command →
//!   A-ABORT and an [`ScpEvent::AssociationFailed`] with its [`AssociationError`]; A-RELEASE-RQ
//!   → A-RELEASE-RP.
//!
//! Only the negotiation needs a socket (`dicom-ul`'s `establish` takes a `TcpStream`); the
//! rest of an association is [`serve_link`], generic over a [`PduLink`]: the negotiated
//! `dicom-ul` association, or a [`PduStream`] over any byte [`Transport`] (the transcript
//! tests feed it exact PDU bytes and check the exact bytes it answers).
//!
//! Every socket has a read timeout; [`StorageScp::shutdown`] (and `Drop`) closes the open
//! connections and joins every thread.

use std::io;
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::Sender;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::Duration;

use dicom_ul::association::Association;
use dicom_ul::pdu::{
    AbortRQServiceProviderReason, AbortRQSource, PDataValue, PDataValueType, PresentationContextResultReason,
};
use dicom_ul::{Pdu, ServerAssociation, ServerAssociationOptions};

use crate::transport::Transport;

use super::dimse::{self, CommandError, MAX_COMMAND_LEN, field};
use super::{
    DicomError, MAX_DATASET_LEN, ReceivedImage, STORAGE_SOP_CLASSES, StoreStatus, TRANSFER_SYNTAXES,
    VERIFICATION_SOP_CLASS, decode_dataset, is_supported_storage,
};

/// Default DICOM port for a Storage SCP (registered port 11112).
pub const DEFAULT_PORT: u16 = 11112;

/// How the SCP is set up.
#[derive(Clone, Debug)]
pub struct ScpConfig {
    /// Our AE title (reported in the A-ASSOCIATE-AC).
    pub ae_title: String,
    /// Read timeout of every association's socket; an association idle for longer is closed.
    pub read_timeout: Duration,
    /// Largest PDU we accept (bytes).
    pub max_pdu_length: u32,
    /// Most associations served at once.
    pub max_associations: usize,
}

impl Default for ScpConfig {
    fn default() -> Self {
        Self {
            ae_title: "FORAMEN".to_owned(),
            read_timeout: Duration::from_secs(30),
            max_pdu_length: 16_384,
            max_associations: 4,
        }
    }
}

/// What the SCP reports.
#[derive(Debug)]
pub enum ScpEvent {
    /// An image was stored (answered 0x0000).
    Stored {
        /// The image.
        image: Box<ReceivedImage>,
        /// The C-arm's AE title.
        calling_ae: String,
    },
    /// A C-STORE was refused (answered with the error's status).
    Refused {
        /// The SOP instance UID the command named.
        sop_instance_uid: String,
        /// Why.
        error: DicomError,
    },
    /// A C-ECHO was answered.
    Echo {
        /// The caller's AE title.
        calling_ae: String,
    },
    /// An association failed (negotiation refused, a malformed command, an abort, a broken
    /// connection mid-transfer); the image being received, if any, is lost.
    AssociationFailed {
        /// The peer's address (or the transport's name).
        peer: String,
        /// What happened.
        error: AssociationError,
        /// Whether a C-STORE's dataset was being received (its image is lost).
        image_lost: bool,
    },
}

/// Why an association ended badly.
#[derive(Debug, thiserror::Error)]
pub enum AssociationError {
    /// Accepting, setting up or negotiating the association failed.
    #[error("association not established: {reason}")]
    NotEstablished {
        /// The cause (socket set-up, A-ASSOCIATE negotiation).
        reason: String,
    },
    /// Refused at once: [`ScpConfig::max_associations`] are already open.
    #[error("refused, {open} associations already open")]
    TooMany {
        /// How many were open.
        open: usize,
    },
    /// A DIMSE command set did not decode.
    #[error("malformed DIMSE command: {0}")]
    BadCommand(#[from] CommandError),
    /// A DIMSE command other than C-STORE-RQ (with a dataset) or C-ECHO-RQ.
    #[error("DIMSE command 0x{field:04X} is not served (C-STORE and C-ECHO only)")]
    UnsupportedCommand {
        /// Its `CommandField`.
        field: u16,
    },
    /// A P-DATA value out of order: data before its command, a command while a dataset is
    /// still arriving, a presentation context that was not accepted.
    #[error("out-of-order P-DATA: {what}")]
    OutOfOrder {
        /// What came when.
        what: String,
    },
    /// A PDU that does not parse, is too long, or is not expected inside an association.
    #[error("bad PDU: {reason}")]
    BadPdu {
        /// What is wrong with it.
        reason: String,
    },
    /// The connection closed or failed without an A-RELEASE.
    #[error("connection lost{}: {reason}", if *.mid_transfer { " mid-transfer" } else { "" })]
    Lost {
        /// Whether a C-STORE was being received (its image is lost).
        mid_transfer: bool,
        /// The transport's message.
        reason: String,
    },
    /// The peer sent an A-ABORT.
    #[error("aborted by the peer ({by})")]
    Aborted {
        /// The abort's source, as `dicom-ul` names it.
        by: String,
    },
    /// The peer released the association while a C-STORE's dataset was still arriving.
    #[error("released in the middle of a C-STORE; the image is lost")]
    ReleasedMidTransfer,
}

type Peers = Arc<Mutex<Vec<TcpStream>>>;

/// A running Storage SCP.
pub struct StorageScp {
    addr: SocketAddr,
    stop: Arc<AtomicBool>,
    peers: Peers,
    listener: Option<JoinHandle<()>>,
}

impl StorageScp {
    /// Binds `addr` (e.g. `0.0.0.0:11112`, or `127.0.0.1:0` in tests) and starts serving;
    /// events go to `events`.
    ///
    /// # Errors
    /// The bind fails.
    pub fn bind(addr: SocketAddr, config: ScpConfig, events: Sender<ScpEvent>) -> io::Result<Self> {
        let listener = TcpListener::bind(addr)?;
        let addr = listener.local_addr()?;
        listener.set_nonblocking(true)?;
        let stop = Arc::new(AtomicBool::new(false));
        let peers: Peers = Arc::new(Mutex::new(Vec::new()));
        let handle = {
            let (stop, peers) = (stop.clone(), peers.clone());
            std::thread::Builder::new()
                .name("dicom-scp".into())
                .spawn(move || accept_loop(&listener, &config, &events, &stop, &peers))?
        };
        Ok(Self {
            addr,
            stop,
            peers,
            listener: Some(handle),
        })
    }

    /// The address it listens on.
    #[must_use]
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Closes every connection and joins the threads.
    pub fn shutdown(mut self) {
        self.stop_and_join();
    }

    fn stop_and_join(&mut self) {
        self.stop.store(true, Ordering::SeqCst);
        if let Some(h) = self.listener.take() {
            let _ = h.join();
        }
        for p in lock(&self.peers).drain(..) {
            let _ = p.shutdown(Shutdown::Both);
        }
    }
}

impl Drop for StorageScp {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

fn lock(p: &Peers) -> std::sync::MutexGuard<'_, Vec<TcpStream>> {
    p.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
}

fn accept_loop(
    listener: &TcpListener,
    config: &ScpConfig,
    events: &Sender<ScpEvent>,
    stop: &AtomicBool,
    peers: &Peers,
) {
    let mut workers: Vec<JoinHandle<()>> = Vec::new();
    while !stop.load(Ordering::SeqCst) {
        workers.retain(|w| !w.is_finished());
        match listener.accept() {
            Ok((stream, peer)) => {
                if workers.len() >= config.max_associations {
                    let _ = events.send(ScpEvent::AssociationFailed {
                        peer: peer.to_string(),
                        error: AssociationError::TooMany { open: workers.len() },
                        image_lost: false,
                    });
                    drop(stream);
                    continue;
                }
                let setup = stream
                    .set_nonblocking(false)
                    .and_then(|()| stream.set_read_timeout(Some(config.read_timeout)))
                    .and_then(|()| stream.set_write_timeout(Some(config.read_timeout)))
                    .and_then(|()| stream.try_clone());
                let clone = match setup {
                    Ok(c) => c,
                    Err(e) => {
                        let _ = events.send(ScpEvent::AssociationFailed {
                            peer: peer.to_string(),
                            error: AssociationError::NotEstablished {
                                reason: format!("socket set-up failed: {e}"),
                            },
                            image_lost: false,
                        });
                        continue;
                    }
                };
                {
                    let mut p = lock(peers);
                    p.retain(|s| s.peer_addr().is_ok());
                    p.push(clone);
                }
                let (worker_config, worker_events) = (config.clone(), events.clone());
                match std::thread::Builder::new()
                    .name("dicom-assoc".into())
                    .spawn(move || serve(stream, peer, &worker_config, &worker_events))
                {
                    Ok(h) => workers.push(h),
                    Err(e) => {
                        let _ = events.send(ScpEvent::AssociationFailed {
                            peer: peer.to_string(),
                            error: AssociationError::NotEstablished {
                                reason: format!("cannot start its thread: {e}"),
                            },
                            image_lost: false,
                        });
                    }
                }
            }
            Err(e) if e.kind() == io::ErrorKind::WouldBlock => std::thread::sleep(Duration::from_millis(5)),
            Err(_) => std::thread::sleep(Duration::from_millis(5)),
        }
    }
    for p in lock(peers).drain(..) {
        let _ = p.shutdown(Shutdown::Both);
    }
    for w in workers {
        let _ = w.join();
    }
}

/// The command and dataset being received on one presentation context.
struct Transfer {
    pc_id: u8,
    command: dimse::Command,
    data: Vec<u8>,
    overflow: bool,
}

fn serve(stream: TcpStream, peer: SocketAddr, config: &ScpConfig, events: &Sender<ScpEvent>) {
    // The listener keeps a clone of every socket (to close it on shutdown), so dropping the
    // association does not close the connection: shut it down when the association ends.
    let closer = stream.try_clone();
    serve_association(stream, peer, config, events);
    if let Ok(c) = closer {
        let _ = c.shutdown(Shutdown::Both);
    }
}

fn serve_association(stream: TcpStream, peer: SocketAddr, config: &ScpConfig, events: &Sender<ScpEvent>) {
    let mut options = ServerAssociationOptions::new()
        .accept_any()
        .ae_title(config.ae_title.clone())
        .promiscuous(true)
        .strict(false)
        .max_pdu_length(config.max_pdu_length)
        .read_timeout(config.read_timeout)
        .write_timeout(config.read_timeout)
        .with_abstract_syntax(VERIFICATION_SOP_CLASS);
    for (uid, _) in STORAGE_SOP_CLASSES {
        options = options.with_abstract_syntax(*uid);
    }
    for ts in TRANSFER_SYNTAXES {
        options = options.with_transfer_syntax(*ts);
    }
    let mut assoc = match options.establish(stream) {
        Ok(a) => a,
        Err(e) => {
            let _ = events.send(ScpEvent::AssociationFailed {
                peer: peer.to_string(),
                error: AssociationError::NotEstablished { reason: e.to_string() },
                image_lost: false,
            });
            return;
        }
    };
    let calling_ae = assoc.peer_ae_title().trim().to_owned();
    let contexts: Vec<(u8, String)> = assoc
        .presentation_contexts()
        .iter()
        .filter(|pc| pc.reason == PresentationContextResultReason::Acceptance)
        .map(|pc| (pc.id, pc.transfer_syntax.clone()))
        .collect();
    serve_link(&mut assoc, &peer.to_string(), &calling_ae, &contexts, events);
}

/// What the association loop reads PDUs from and writes them to once the association is
/// negotiated: `dicom-ul`'s [`ServerAssociation`] on a socket, or a [`PduStream`] over any
/// byte transport (a [`Transcript`](crate::transport::Transcript) in tests).
pub trait PduLink {
    /// Reads the next PDU.
    ///
    /// # Errors
    /// [`AssociationError::Lost`] when the transport failed or closed,
    /// [`AssociationError::BadPdu`] when the bytes are not a PDU.
    fn receive_pdu(&mut self) -> Result<Pdu, AssociationError>;
    /// Writes one PDU.
    ///
    /// # Errors
    /// The transport failed.
    fn send_pdu(&mut self, pdu: &Pdu) -> Result<(), String>;
    /// Sends an A-ABORT (service provider) and closes the transport, as far as it can.
    fn abort_link(&mut self);
}

/// An error and its sources, `: `-separated (`dicom-ul`'s outer messages name no cause).
fn chain(e: &dyn std::error::Error) -> String {
    let mut out = e.to_string();
    let mut source = e.source();
    while let Some(s) = source {
        out.push_str(": ");
        out.push_str(&s.to_string());
        source = s.source();
    }
    out
}

fn provider_abort() -> Pdu {
    Pdu::AbortRQ {
        source: AbortRQSource::ServiceProvider(AbortRQServiceProviderReason::ReasonNotSpecified),
    }
}

impl PduLink for ServerAssociation<TcpStream> {
    fn receive_pdu(&mut self) -> Result<Pdu, AssociationError> {
        self.receive().map_err(|e| AssociationError::Lost {
            mid_transfer: false,
            reason: chain(&e),
        })
    }

    fn send_pdu(&mut self, pdu: &Pdu) -> Result<(), String> {
        self.send(pdu).map_err(|e| chain(&e))
    }

    fn abort_link(&mut self) {
        let _ = self.send(&provider_abort());
        let _ = self.inner_stream().shutdown(Shutdown::Both);
    }
}

/// PDUs over any byte transport (the association already negotiated): each PDU is read whole
/// (6-byte header: type, reserved, `u32` big-endian length; at most `max_pdu_length` bytes of
/// body) and parsed by `dicom-ul`'s `read_pdu`.
#[derive(Debug)]
pub struct PduStream<T: Transport> {
    transport: T,
    buf: Vec<u8>,
    max_pdu_length: u32,
}

impl<T: Transport> PduStream<T> {
    /// PDUs over `transport`, refusing any longer than `max_pdu_length` (clamped to what
    /// `dicom-ul` allows, 1024..=131072 bytes).
    #[must_use]
    pub fn new(transport: T, max_pdu_length: u32) -> Self {
        Self {
            transport,
            buf: Vec::new(),
            max_pdu_length: max_pdu_length.clamp(1024, 131_072),
        }
    }

    /// The transport (e.g. to check that a transcript has been played to its end).
    pub fn transport(&self) -> &T {
        &self.transport
    }
}

impl<T: Transport> PduLink for PduStream<T> {
    fn receive_pdu(&mut self) -> Result<Pdu, AssociationError> {
        let bad = |reason: String| AssociationError::BadPdu { reason };
        let lost = |reason: String| AssociationError::Lost {
            mid_transfer: false,
            reason,
        };
        loop {
            if self.buf.len() >= 6 {
                let len = u32::from_be_bytes([self.buf[2], self.buf[3], self.buf[4], self.buf[5]]);
                if len > self.max_pdu_length {
                    return Err(bad(format!(
                        "PDU of type 0x{:02X} claims {len} bytes, more than the {}-byte maximum",
                        self.buf[0], self.max_pdu_length
                    )));
                }
                let total = 6 + len as usize;
                if self.buf.len() >= total {
                    let pdu_type = self.buf[0];
                    let parsed = dicom_ul::read_pdu(&self.buf[..total], self.max_pdu_length, true);
                    self.buf.drain(..total);
                    return match parsed {
                        Ok(Some(pdu)) => Ok(pdu),
                        Ok(None) => Err(bad(format!("PDU of type 0x{pdu_type:02X} ended early"))),
                        Err(e) => Err(bad(chain(&e))),
                    };
                }
            }
            let mut chunk = [0u8; 4096];
            match self.transport.read(&mut chunk) {
                Ok(0) => {
                    return Err(lost(if self.buf.is_empty() {
                        "connection closed".to_owned()
                    } else {
                        format!("connection closed inside a PDU ({} bytes of it read)", self.buf.len())
                    }));
                }
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(e) => return Err(lost(format!("read failed: {e}"))),
            }
        }
    }

    fn send_pdu(&mut self, pdu: &Pdu) -> Result<(), String> {
        let mut out = Vec::new();
        dicom_ul::write_pdu(&mut out, pdu).map_err(|e| format!("cannot encode the PDU: {e}"))?;
        self.transport
            .write_all(&out)
            .and_then(|()| self.transport.flush())
            .map_err(|e| format!("write failed: {e}"))
    }

    fn abort_link(&mut self) {
        let _ = self.send_pdu(&provider_abort());
    }
}

/// Serves one negotiated association until it is released, aborted or broken: C-ECHO and
/// C-STORE on the accepted presentation contexts `contexts` (id, transfer syntax), every
/// outcome sent to `events`. `peer` names the connection in the events' messages.
pub fn serve_link<L: PduLink>(
    link: &mut L,
    peer: &str,
    calling_ae: &str,
    contexts: &[(u8, String)],
    events: &Sender<ScpEvent>,
) {
    let failed = |error: AssociationError, image_lost: bool| {
        let _ = events.send(ScpEvent::AssociationFailed {
            peer: peer.to_owned(),
            error,
            image_lost,
        });
    };
    let mut command_bytes: Vec<u8> = Vec::new();
    let mut transfer: Option<Transfer> = None;
    loop {
        let pdu = match link.receive_pdu() {
            Ok(p) => p,
            Err(AssociationError::Lost { reason, .. }) => {
                failed(
                    AssociationError::Lost {
                        mid_transfer: transfer.is_some(),
                        reason,
                    },
                    transfer.is_some(),
                );
                return;
            }
            Err(e) => {
                failed(e, transfer.is_some());
                link.abort_link();
                return;
            }
        };
        match pdu {
            Pdu::PData { data } => {
                for pdv in data {
                    let reply = match on_pdv(pdv, &mut command_bytes, &mut transfer, contexts, calling_ae, events) {
                        Ok(reply) => reply,
                        Err(reason) => {
                            failed(reason, transfer.is_some());
                            link.abort_link();
                            return;
                        }
                    };
                    if let Some((pc_id, bytes)) = reply {
                        let rsp = Pdu::PData {
                            data: vec![PDataValue {
                                presentation_context_id: pc_id,
                                value_type: PDataValueType::Command,
                                is_last: true,
                                data: bytes,
                            }],
                        };
                        if let Err(e) = link.send_pdu(&rsp) {
                            return failed(
                                AssociationError::Lost {
                                    mid_transfer: false,
                                    reason: format!("cannot send the response: {e}"),
                                },
                                false,
                            );
                        }
                    }
                }
            }
            Pdu::ReleaseRQ => {
                if transfer.is_some() {
                    failed(AssociationError::ReleasedMidTransfer, true);
                }
                let _ = link.send_pdu(&Pdu::ReleaseRP);
                return;
            }
            Pdu::AbortRQ { source } => {
                return failed(
                    AssociationError::Aborted {
                        by: format!("{source:?}"),
                    },
                    transfer.is_some(),
                );
            }
            other => {
                failed(
                    AssociationError::BadPdu {
                        reason: format!("unexpected {}", other.short_description()),
                    },
                    transfer.is_some(),
                );
                link.abort_link();
                return;
            }
        }
    }
}

/// Handles one P-DATA value; returns the response to send, if any, or why to abort.
fn on_pdv(
    pdv: PDataValue,
    command_bytes: &mut Vec<u8>,
    transfer: &mut Option<Transfer>,
    contexts: &[(u8, String)],
    calling_ae: &str,
    events: &Sender<ScpEvent>,
) -> Result<Option<(u8, Vec<u8>)>, AssociationError> {
    match pdv.value_type {
        PDataValueType::Command => {
            if let Some(t) = transfer.as_ref() {
                return Err(AssociationError::OutOfOrder {
                    what: format!(
                        "a command arrived while the dataset of the C-STORE of {} was still coming",
                        t.command.sop_instance_uid.as_deref().unwrap_or("?")
                    ),
                });
            }
            if !contexts.iter().any(|(id, _)| *id == pdv.presentation_context_id) {
                return Err(AssociationError::OutOfOrder {
                    what: format!(
                        "a command on presentation context {}, which was not accepted",
                        pdv.presentation_context_id
                    ),
                });
            }
            if command_bytes.len() + pdv.data.len() > MAX_COMMAND_LEN {
                return Err(CommandError::TooLong {
                    len: command_bytes.len() + pdv.data.len(),
                }
                .into());
            }
            command_bytes.extend_from_slice(&pdv.data);
            if !pdv.is_last {
                return Ok(None);
            }
            let cmd = dimse::decode_command(command_bytes)?;
            command_bytes.clear();
            match cmd.field {
                field::C_ECHO_RQ => {
                    let _ = events.send(ScpEvent::Echo {
                        calling_ae: calling_ae.to_owned(),
                    });
                    Ok(Some((
                        pdv.presentation_context_id,
                        dimse::encode_echo_rsp(cmd.message_id.unwrap_or(0)),
                    )))
                }
                field::C_STORE_RQ if cmd.has_dataset() => {
                    *transfer = Some(Transfer {
                        pc_id: pdv.presentation_context_id,
                        command: cmd,
                        data: Vec::new(),
                        overflow: false,
                    });
                    Ok(None)
                }
                f => Err(AssociationError::UnsupportedCommand { field: f }),
            }
        }
        PDataValueType::Data => {
            let Some(t) = transfer.as_mut() else {
                return Err(AssociationError::OutOfOrder {
                    what: "a dataset fragment arrived before any C-STORE-RQ".to_owned(),
                });
            };
            if t.pc_id != pdv.presentation_context_id {
                return Err(AssociationError::OutOfOrder {
                    what: format!(
                        "dataset fragment on presentation context {} during a C-STORE on {}",
                        pdv.presentation_context_id, t.pc_id
                    ),
                });
            }
            if t.data.len() + pdv.data.len() > MAX_DATASET_LEN {
                t.overflow = true;
                t.data = Vec::new();
            } else if !t.overflow {
                t.data.extend_from_slice(&pdv.data);
            }
            if !pdv.is_last {
                return Ok(None);
            }
            let Some(t) = transfer.take() else {
                return Err(AssociationError::OutOfOrder {
                    what: "a dataset fragment arrived before any C-STORE-RQ".to_owned(),
                });
            };
            let class = t.command.sop_class_uid.clone().unwrap_or_default();
            let instance = t.command.sop_instance_uid.clone().unwrap_or_default();
            let origin = format!("c-store from {calling_ae}, SOP instance {instance}");
            let ts = contexts
                .iter()
                .find(|(id, _)| *id == t.pc_id)
                .map(|(_, ts)| ts.clone())
                .unwrap_or_default();
            let result = if !is_supported_storage(&class) {
                Err(DicomError::UnsupportedSopClass {
                    origin: origin.clone(),
                    uid: class.clone(),
                })
            } else if t.overflow {
                Err(DicomError::TooLarge {
                    origin: origin.clone(),
                    len: MAX_DATASET_LEN + 1,
                })
            } else {
                decode_dataset(&t.data, &ts, &origin, Some((&class, &instance)))
            };
            let message_id = t.command.message_id.unwrap_or(0);
            let (status, comment, event) = match result {
                Ok(image) => (
                    StoreStatus::Success,
                    None,
                    ScpEvent::Stored {
                        image: Box::new(image),
                        calling_ae: calling_ae.to_owned(),
                    },
                ),
                Err(error) => (
                    error.status(),
                    Some(error.comment()),
                    ScpEvent::Refused {
                        sop_instance_uid: instance.clone(),
                        error,
                    },
                ),
            };
            let rsp = dimse::encode_store_rsp(message_id, &class, &instance, status.code(), comment.as_deref());
            let _ = events.send(event);
            Ok(Some((t.pc_id, rsp)))
        }
    }
}

#[cfg(test)]
mod tests {
    use std::io::{Read, Write};
    use std::net::TcpStream;
    use std::sync::mpsc::{Receiver, channel};
    use std::time::Duration;

    use proptest::prelude::*;

    use super::{AssociationError, PduStream, ScpConfig, ScpEvent, StorageScp, serve_link};
    use crate::dicom::dimse::{encode_echo_rq, encode_echo_rsp, encode_store_rq, encode_store_rsp};
    use crate::dicom::test_data::{dataset_bytes, xa_object};
    use crate::dicom::{DicomError, EXPLICIT_VR_LE, XA_IMAGE_STORAGE};
    use crate::transport::{Step, Transcript};

    /// A P-DATA-TF PDU with one value: type 04, reserved, `u32` BE length; the item: `u32` BE
    /// length (2 + data), presentation context id, control header (bit 0 command, bit 1 last).
    fn pdata(pc: u8, command: bool, last: bool, data: &[u8]) -> Vec<u8> {
        let item_len = 2 + data.len() as u32;
        let mut b = vec![0x04, 0];
        b.extend_from_slice(&(4 + item_len).to_be_bytes());
        b.extend_from_slice(&item_len.to_be_bytes());
        b.push(pc);
        b.push(u8::from(command) | (u8::from(last) << 1));
        b.extend_from_slice(data);
        b
    }

    const RELEASE_RQ: [u8; 10] = [0x05, 0, 0, 0, 0, 4, 0, 0, 0, 0];
    const RELEASE_RP: [u8; 10] = [0x06, 0, 0, 0, 0, 4, 0, 0, 0, 0];
    /// A-ABORT, source 2 (service provider), reason 0 (not specified).
    const PROVIDER_ABORT: [u8; 10] = [0x07, 0, 0, 0, 0, 4, 0, 0, 2, 0];

    fn play(steps: Vec<Step>) -> (Vec<ScpEvent>, Transcript) {
        let (tx, rx) = channel();
        let mut link = PduStream::new(Transcript::new(steps), 16_384);
        serve_link(&mut link, "transcript", "CARM", &[(1, EXPLICIT_VR_LE.to_owned())], &tx);
        drop(tx);
        (rx.iter().collect(), link.transport().clone())
    }

    #[test]
    fn transcript_echo_then_release() {
        let (events, t) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_echo_rq(1))),
            Step::Expect(pdata(1, true, true, &encode_echo_rsp(1))),
            Step::Reply(RELEASE_RQ.to_vec()),
            Step::Expect(RELEASE_RP.to_vec()),
        ]);
        assert!(t.is_done(), "{:?}", t.remaining());
        assert!(
            matches!(&events[..], [ScpEvent::Echo { calling_ae }] if calling_ae == "CARM"),
            "{events:?}"
        );
    }

    #[test]
    fn transcript_store_in_fragments_gives_the_image_and_a_success_status() {
        let ds = dataset_bytes(&xa_object(XA_IMAGE_STORAGE, "2.25.77"));
        let (a, b) = ds.split_at(ds.len() / 2);
        let (events, t) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_store_rq(3, XA_IMAGE_STORAGE, "2.25.77"))),
            Step::Reply(pdata(1, false, false, a)),
            Step::Reply(pdata(1, false, true, b)),
            Step::Expect(pdata(
                1,
                true,
                true,
                &encode_store_rsp(3, XA_IMAGE_STORAGE, "2.25.77", 0, None),
            )),
            Step::Reply(RELEASE_RQ.to_vec()),
            Step::Expect(RELEASE_RP.to_vec()),
        ]);
        assert!(t.is_done(), "{:?}", t.remaining());
        let [ScpEvent::Stored { image, .. }] = &events[..] else {
            panic!("{events:?}")
        };
        assert_eq!(image.sop_instance_uid, "2.25.77");
        assert_eq!(image.xray.geometry.sdd_mm, 1020.0);
        assert_eq!(image.xray.image.pixels[6 + 2], 102.0);
    }

    #[test]
    fn transcript_a_bad_object_is_refused_with_a_status_naming_the_tag() {
        let mut obj = xa_object(XA_IMAGE_STORAGE, "2.25.78");
        obj.remove_element(dicom_dictionary_std::tags::IMAGER_PIXEL_SPACING);
        let ds = dataset_bytes(&obj);
        let (events, _) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_store_rq(4, XA_IMAGE_STORAGE, "2.25.78"))),
            Step::Reply(pdata(1, false, true, &ds)),
        ]);
        let [ScpEvent::Refused { error, .. }, ScpEvent::AssociationFailed { .. }] = &events[..] else {
            panic!("{events:?}")
        };
        assert!(matches!(error, DicomError::Image(_)), "{error}");
        assert!(error.to_string().contains("ImagerPixelSpacing (0018,1164)"), "{error}");
    }

    #[test]
    fn transcript_the_refusal_status_and_comment_are_on_the_wire() {
        let mut obj = xa_object(XA_IMAGE_STORAGE, "2.25.79");
        obj.remove_element(dicom_dictionary_std::tags::DISTANCE_SOURCE_TO_DETECTOR);
        let ds = dataset_bytes(&obj);
        let origin = "c-store from CARM, SOP instance 2.25.79";
        let e = crate::dicom::decode_dataset(&ds, EXPLICIT_VR_LE, origin, None).expect_err("no SID");
        let rsp = encode_store_rsp(5, XA_IMAGE_STORAGE, "2.25.79", 0xC001, Some(&e.comment()));
        let (events, t) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_store_rq(5, XA_IMAGE_STORAGE, "2.25.79"))),
            Step::Reply(pdata(1, false, true, &ds)),
            Step::Expect(pdata(1, true, true, &rsp)),
            Step::Reply(RELEASE_RQ.to_vec()),
            Step::Expect(RELEASE_RP.to_vec()),
        ]);
        assert!(t.is_done(), "{:?}", t.remaining());
        assert!(matches!(&events[..], [ScpEvent::Refused { .. }]), "{events:?}");
    }

    fn one_failure(events: &[ScpEvent]) -> &AssociationError {
        match events {
            [ScpEvent::AssociationFailed { error, .. }] => error,
            _ => panic!("{events:?}"),
        }
    }

    #[test]
    fn transcript_malformed_and_out_of_order_pdus_abort_with_typed_errors() {
        // Data before any command.
        let (events, t) = play(vec![
            Step::Reply(pdata(1, false, true, &[0; 8])),
            Step::Expect(PROVIDER_ABORT.to_vec()),
        ]);
        assert!(t.is_done());
        assert!(matches!(one_failure(&events), AssociationError::OutOfOrder { .. }));
        // A command while a dataset is still coming.
        let (events, t) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_store_rq(1, XA_IMAGE_STORAGE, "2.25.1"))),
            Step::Reply(pdata(1, false, false, &[0; 8])),
            Step::Reply(pdata(1, true, true, &encode_echo_rq(2))),
            Step::Expect(PROVIDER_ABORT.to_vec()),
        ]);
        assert!(t.is_done());
        assert!(matches!(one_failure(&events), AssociationError::OutOfOrder { .. }));
        // A command on a presentation context that was not accepted.
        let (events, _) = play(vec![
            Step::Reply(pdata(3, true, true, &encode_echo_rq(1))),
            Step::Expect(PROVIDER_ABORT.to_vec()),
        ]);
        assert!(matches!(one_failure(&events), AssociationError::OutOfOrder { .. }));
        // A command set that does not decode (CommandGroupLength wrong).
        let mut cmd = encode_echo_rq(1);
        cmd[8] ^= 1;
        let (events, _) = play(vec![
            Step::Reply(pdata(1, true, true, &cmd)),
            Step::Expect(PROVIDER_ABORT.to_vec()),
        ]);
        assert!(
            matches!(one_failure(&events), AssociationError::BadCommand(_)),
            "{events:?}"
        );
        // An unknown PDU type.
        let (events, _) = play(vec![
            Step::Reply(vec![0x09, 0, 0, 0, 0, 2, 0, 0]),
            Step::Expect(PROVIDER_ABORT.to_vec()),
        ]);
        assert!(
            matches!(one_failure(&events), AssociationError::BadPdu { .. }),
            "{events:?}"
        );
        // A PDU longer than the maximum.
        let (events, _) = play(vec![Step::Reply(vec![0x04, 0, 0x7F, 0xFF, 0xFF, 0xFF])]);
        assert!(
            matches!(one_failure(&events), AssociationError::BadPdu { .. }),
            "{events:?}"
        );
        // Truncated: the connection closes inside a PDU, in the middle of a C-STORE.
        let mut cut = pdata(1, false, true, &[0; 40]);
        cut.truncate(20);
        let (events, _) = play(vec![
            Step::Reply(pdata(1, true, true, &encode_store_rq(1, XA_IMAGE_STORAGE, "2.25.1"))),
            Step::Reply(cut),
        ]);
        assert!(
            matches!(one_failure(&events), AssociationError::Lost { mid_transfer: true, .. }),
            "{events:?}"
        );
    }

    fn next_event(rx: &Receiver<ScpEvent>) -> ScpEvent {
        rx.recv_timeout(Duration::from_secs(10)).expect("an event")
    }

    #[test]
    fn a_socket_that_sends_junk_instead_of_an_association_request_is_refused() {
        let (tx, rx) = channel();
        let scp = StorageScp::bind(
            "127.0.0.1:0".parse().expect("addr"),
            ScpConfig {
                read_timeout: Duration::from_secs(5),
                ..ScpConfig::default()
            },
            tx,
        )
        .expect("bind");
        let mut s = TcpStream::connect(scp.local_addr()).expect("connect");
        s.set_read_timeout(Some(Duration::from_secs(10))).expect("timeout");
        s.write_all(&[0x04, 0, 0, 0, 0, 6, 0, 0, 0, 2, 1, 3]).expect("write");
        let mut answer = Vec::new();
        let _ = s.read_to_end(&mut answer);
        match next_event(&rx) {
            ScpEvent::AssociationFailed {
                error: AssociationError::NotEstablished { .. },
                ..
            } => {}
            other => panic!("{other:?}"),
        }
        assert!(
            answer.first().is_some_and(|t| *t == 0x07 || *t == 0x03),
            "answered with an A-ABORT or A-ASSOCIATE-RJ: {answer:?}"
        );
        scp.shutdown();
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 1000, ..ProptestConfig::default() })]
        #[test]
        fn fuzz_scp_pdu_stream_never_panics(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
            let _ = play(vec![Step::Reply(bytes)]);
        }

        #[test]
        fn fuzz_scp_store_mutated_never_panics(at in 0usize..10_000, v in any::<u8>(), cut in 0usize..300) {
            let mut b = pdata(1, true, true, &encode_store_rq(3, XA_IMAGE_STORAGE, "2.25.7"));
            b.extend(pdata(1, false, true, &dataset_bytes(&xa_object(XA_IMAGE_STORAGE, "2.25.7"))));
            let n = b.len();
            b[at % n] = v;
            b.truncate(n - cut % n);
            let _ = play(vec![Step::Reply(b)]);
        }
    }
}
