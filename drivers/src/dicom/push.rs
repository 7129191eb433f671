//! The push C-arm: a [`Carm`] whose images arrive by DICOM C-STORE (or from the folder
//! watcher) rather than in answer to a call.
//!
//! A C-arm that pushes cannot be triggered over DICOM: the operator (or the C-arm's own
//! footswitch) takes the image. So [`Carm::position`] and [`Carm::request_image`] send a
//! [`CarmPrompt`] to whoever tells the operator (the console; the emulator in tests) and
//! remember the request; the images come in on the SCP's channel ([`ScpEvent`]).
//!
//! **Matching rule.** Requests are answered in order: each stored image answers the oldest
//! open request (first in, first out) and carries that request's id, view and kind (the
//! C-arm's positioner angles stay in the pixels' metadata, they do not pick the view). A
//! request stays open for [`PushCarm::request_ttl_ns`] after it was made (default 60 s, longer
//! than the controller's image timeout), then it is dropped so that a late image cannot answer
//! a newer request under an old id. An image that arrives with no open request is unsolicited
//! (the operator took an extra shot): it answers nothing, is counted
//! ([`PushCarm::unsolicited`]) and kept as [`PushCarm::latest`] (for display, e.g. Slicer). A
//! refused C-STORE (bad SOP class, missing geometry…) counts as the oldest open request's
//! image, lost: that request is closed and `poll_image` returns the error (kind
//! [`ErrorKind::Protocol`]), so the controller's image timeout is not needed to see it; an
//! association that breaks in the middle of a dataset likewise loses the oldest open request
//! (error kind [`ErrorKind::Disconnected`]).

use std::collections::VecDeque;
use std::sync::mpsc::{Receiver, Sender, TryRecvError};

use foramen_controller::event::ImageArrived;

use super::ReceivedImage;
use super::scp::ScpEvent;
use crate::{Carm, DeviceError, ErrorKind, ImageRequest, Nanos, XrayImage};

/// What the push C-arm asks the operator (or the emulated C-arm) to do.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum CarmPrompt {
    /// Move the C-arm to view `view`.
    Position {
        /// The view.
        view: u8,
    },
    /// Take an image for this request.
    Acquire(ImageRequest),
}

/// A push C-arm's failure.
#[derive(Debug, thiserror::Error)]
pub enum PushCarmError {
    /// The SCP (or watcher) feeding this driver has stopped.
    #[error("push C-arm: the image source (DICOM SCP or folder watcher) has stopped")]
    SourceClosed,
    /// Nobody receives the prompts any more (the operator console has gone).
    #[error("push C-arm: the operator prompt channel is closed")]
    PromptClosed,
    /// The connection broke while an image was being received; the oldest open request
    /// (`request_id`) is taken as lost.
    #[error("push C-arm: the transfer for request {request_id:?} was cut off: {reason}")]
    TransferLost {
        /// The request it was matched to (none if no request was open).
        request_id: Option<u32>,
        /// The SCP's account of the broken association.
        reason: String,
    },
    /// A pushed image was refused; the request it answered (`request_id`) is lost.
    #[error("push C-arm: the image for request {request_id:?} was refused: {source}")]
    Refused {
        /// The request it was matched to (none if no request was open).
        request_id: Option<u32>,
        /// Why it was refused.
        #[source]
        source: super::DicomError,
    },
}

impl DeviceError for PushCarmError {
    /// A stopped source or prompt channel, or a transfer cut off, is a disconnection; a refused
    /// image a protocol error. Both make the runtime treat the C-arm stream as stale.
    fn kind(&self) -> ErrorKind {
        match self {
            PushCarmError::SourceClosed | PushCarmError::PromptClosed | PushCarmError::TransferLost { .. } => {
                ErrorKind::Disconnected
            }
            PushCarmError::Refused { .. } => ErrorKind::Protocol,
        }
    }
}

/// The push C-arm driver (module docs for the matching rule).
pub struct PushCarm {
    events: Receiver<ScpEvent>,
    prompts: Sender<CarmPrompt>,
    open: VecDeque<(Nanos, ImageRequest)>,
    /// How long a request stays open (ns).
    pub request_ttl_ns: Nanos,
    next_image_id: u32,
    unsolicited: u64,
    expired: u64,
    latest: Option<ReceivedImage>,
}

impl PushCarm {
    /// A driver reading images from `events` (a [`StorageScp`](super::scp::StorageScp)'s or a
    /// watcher's channel) and prompting through `prompts`.
    #[must_use]
    pub fn new(events: Receiver<ScpEvent>, prompts: Sender<CarmPrompt>) -> Self {
        Self {
            events,
            prompts,
            open: VecDeque::new(),
            request_ttl_ns: 60_000_000_000,
            next_image_id: 0,
            unsolicited: 0,
            expired: 0,
            latest: None,
        }
    }

    /// Images that arrived with no open request.
    #[must_use]
    pub fn unsolicited(&self) -> u64 {
        self.unsolicited
    }

    /// Requests dropped unanswered after [`PushCarm::request_ttl_ns`].
    #[must_use]
    pub fn expired(&self) -> u64 {
        self.expired
    }

    /// The requests still open, oldest first.
    #[must_use]
    pub fn open_requests(&self) -> Vec<ImageRequest> {
        self.open.iter().map(|(_, r)| *r).collect()
    }

    /// The latest image received, answered or not.
    #[must_use]
    pub fn latest(&self) -> Option<&ReceivedImage> {
        self.latest.as_ref()
    }

    fn expire(&mut self, now: Nanos) {
        while let Some((at, _)) = self.open.front() {
            if now.saturating_sub(*at) > self.request_ttl_ns {
                self.open.pop_front();
                self.expired += 1;
            } else {
                break;
            }
        }
    }
}

impl Carm for PushCarm {
    type Error = PushCarmError;

    fn position(&mut self, _now: Nanos, view: u8) -> Result<(), PushCarmError> {
        self.prompts
            .send(CarmPrompt::Position { view })
            .map_err(|_| PushCarmError::PromptClosed)
    }

    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), PushCarmError> {
        self.prompts
            .send(CarmPrompt::Acquire(*request))
            .map_err(|_| PushCarmError::PromptClosed)?;
        self.open.push_back((now, *request));
        Ok(())
    }

    fn next_due(&self) -> Option<Nanos> {
        None
    }

    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, PushCarmError> {
        self.expire(now);
        loop {
            let event = match self.events.try_recv() {
                Ok(e) => e,
                Err(TryRecvError::Empty) => return Ok(None),
                Err(TryRecvError::Disconnected) => return Err(PushCarmError::SourceClosed),
            };
            match event {
                ScpEvent::Stored { image, .. } => {
                    let image = *image;
                    self.latest = Some(image.clone());
                    let Some((_, request)) = self.open.pop_front() else {
                        self.unsolicited += 1;
                        continue;
                    };
                    self.next_image_id += 1;
                    return Ok(Some(XrayImage {
                        arrived: ImageArrived {
                            request_id: request.request_id,
                            image_id: self.next_image_id,
                            view: request.view,
                            kind: request.kind,
                        },
                        pixels: Some(image.xray.image),
                        geometry: Some(image.xray.geometry),
                    }));
                }
                ScpEvent::Refused { error, .. } => {
                    let request_id = self.open.pop_front().map(|(_, r)| r.request_id);
                    return Err(PushCarmError::Refused {
                        request_id,
                        source: error,
                    });
                }
                ScpEvent::AssociationFailed {
                    peer,
                    error,
                    image_lost: true,
                } => {
                    let request_id = self.open.pop_front().map(|(_, r)| r.request_id);
                    return Err(PushCarmError::TransferLost {
                        request_id,
                        reason: format!("{peer}: {error}"),
                    });
                }
                ScpEvent::Echo { .. } | ScpEvent::AssociationFailed { .. } => {}
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use std::sync::mpsc::channel;

    use foramen_controller::event::ImageKind;

    use super::{CarmPrompt, PushCarm, PushCarmError};
    use crate::dicom::scp::ScpEvent;
    use crate::dicom::test_data::{dataset_bytes, xa_object};
    use crate::dicom::{DicomError, EXPLICIT_VR_LE, XA_IMAGE_STORAGE, decode_dataset};
    use crate::{Carm, DeviceError, ErrorKind, ImageRequest};

    fn stored(instance: &str) -> ScpEvent {
        let b = dataset_bytes(&xa_object(XA_IMAGE_STORAGE, instance));
        ScpEvent::Stored {
            image: Box::new(decode_dataset(&b, EXPLICIT_VR_LE, "t", None).expect("decodes")),
            calling_ae: "CARM".into(),
        }
    }

    fn req(id: u32, view: u8) -> ImageRequest {
        ImageRequest {
            request_id: id,
            view,
            kind: ImageKind::Spine,
        }
    }

    #[test]
    fn images_answer_open_requests_first_in_first_out() {
        let (tx, rx) = channel();
        let (ptx, prx) = channel();
        let mut c = PushCarm::new(rx, ptx);
        tx.send(stored("2.25.1")).expect("send");
        assert!(
            c.poll_image(0).expect("ok").is_none(),
            "unsolicited image answers nothing"
        );
        assert_eq!(c.unsolicited(), 1);
        c.position(0, 1).expect("prompt");
        c.request_image(10, &req(5, 1)).expect("prompt");
        c.request_image(20, &req(6, 2)).expect("prompt");
        assert_eq!(prx.try_recv().expect("p"), CarmPrompt::Position { view: 1 });
        assert_eq!(prx.try_recv().expect("p"), CarmPrompt::Acquire(req(5, 1)));
        assert!(c.poll_image(30).expect("ok").is_none(), "nothing pushed yet");
        tx.send(stored("2.25.2")).expect("send");
        tx.send(stored("2.25.3")).expect("send");
        let a = c.poll_image(40).expect("ok").expect("image");
        assert_eq!((a.arrived.request_id, a.arrived.view, a.arrived.image_id), (5, 1, 1));
        assert_eq!(a.geometry.expect("geometry").sdd_mm, 1020.0);
        assert_eq!(a.pixels.expect("pixels").pixels[7], 101.0);
        let b = c.poll_image(40).expect("ok").expect("image");
        assert_eq!((b.arrived.request_id, b.arrived.view, b.arrived.image_id), (6, 2, 2));
    }

    #[test]
    fn a_refused_store_loses_the_oldest_request_and_old_requests_expire() {
        let (tx, rx) = channel();
        let (ptx, _prx) = channel();
        let mut c = PushCarm::new(rx, ptx);
        c.request_ttl_ns = 1_000;
        c.request_image(0, &req(1, 1)).expect("prompt");
        c.request_image(5_000, &req(2, 1)).expect("prompt");
        tx.send(ScpEvent::Refused {
            sop_instance_uid: "2.25.9".into(),
            error: DicomError::UnsupportedSopClass {
                origin: "t".into(),
                uid: "1.2.3".into(),
            },
        })
        .expect("send");
        let e = c.poll_image(5_500).expect_err("refused");
        assert_eq!(e.kind(), ErrorKind::Protocol);
        assert!(
            matches!(
                e,
                PushCarmError::Refused {
                    request_id: Some(2),
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(c.expired(), 1, "request 1 timed out first");
        assert!(c.open_requests().is_empty());
        drop(tx);
        assert_eq!(c.poll_image(6_000).expect_err("closed").kind(), ErrorKind::Disconnected);
    }
}
