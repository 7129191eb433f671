//! The navigation display: what the procedure shows in 3D Slicer over OpenIGTLink while it
//! runs (issue 8, item 4): the plan, the needle as the controller measures it, and the X-rays
//! placed where the registration put them, all in the pre-operative CT that Slicer has loaded.
//!
//! The display is output only. Nothing it does or fails to do reaches the controller: its
//! errors are kept apart from the device errors ([`crate::Scenario::display_errors`]), so a
//! display that is not connected, lags or drops its connection cannot change one input of the
//! procedure, and the log and the replay are the same with it or without it (a test compares
//! them input for input).
//!
//! What is sent, and when:
//! * the plan (POINT `plan`: `Entry_N`, `Target_N`), once when the procedure starts and again
//!   whenever a new Slicer connects;
//! * the needle (TRANSFORM `needle`, `T^CT_Tip`): at most every [`NEEDLE_PERIOD_NS`] of
//!   procedure time, once a registration has been verified and while a target is being worked
//!   on: the tracker's sample (device marker and reference marker) through the controller's
//!   calibration and the predicted bend it aims around, into the CT through *that target's
//!   vertebra's* registered pose, the frame the plan is drawn in;
//! * the X-rays (IMAGE `xray`): when a registration computed from them is verified, each
//!   view's spine image, placed by the registration's own recovered view and rigid spine
//!   (`T^CT_{Ck} = T_{C0←CT}⁻¹ · T_{Ck←C0}⁻¹`), so that Slicer overlays it on the CT: the
//!   investigator sees at a glance whether the registration holds.

use foramen_drivers::Nanos;
use foramen_drivers::igtl::{Content, IgtlError, Message, SlicerLink, SlicerServer, Timestamp, link::xray_image};
use foramen_geometry::{Carm, Ct, Line, NeedleTip, Pose};
use foramen_imaging::camera::CarmGeometry;
use foramen_imaging::image::Image;
use std::net::{SocketAddr, TcpStream, ToSocketAddrs};

use super::LinkError;

/// Shortest interval between two needle poses sent (ns of procedure time): 20 Hz, a display's
/// rate, a third of the tracker's.
pub const NEEDLE_PERIOD_NS: u64 = 50_000_000;

/// A navigation display the procedure streams to (see the module docs). Its errors never
/// reach the controller.
pub trait DisplayLink: Send {
    /// One line for the report: the protocol, the address and what was sent.
    fn describe(&self) -> String;

    /// The planned lines, CT frame (LPS mm), at `now`.
    ///
    /// # Errors
    /// The display's.
    fn plan(&mut self, now: Nanos, lines: &[Line<Ct>]) -> Result<(), LinkError>;

    /// The needle tip pose in the CT, `T^CT_Tip`, at `now`.
    ///
    /// # Errors
    /// The display's.
    fn needle(&mut self, now: Nanos, ct_from_tip: &Pose<Ct, NeedleTip>) -> Result<(), LinkError>;

    /// An X-ray with its detector geometry, its source frame placed at `ct_from_carm`.
    ///
    /// # Errors
    /// The display's.
    fn xray(
        &mut self,
        now: Nanos,
        image: &Image,
        geometry: &CarmGeometry,
        ct_from_carm: &Pose<Ct, Carm>,
    ) -> Result<(), LinkError>;

    /// The procedure is over: sends what still waits, closes, and says in one line what was
    /// sent (and, for an emulated Slicer, what it received).
    ///
    /// # Errors
    /// What waits cannot be sent; the other end failed.
    fn finish(&mut self) -> Result<String, LinkError> {
        Ok(self.describe())
    }
}

/// What a display was sent (counters for the report and the tests).
#[derive(Copy, Clone, Debug, Default, PartialEq, Eq)]
pub struct DisplayCounts {
    /// Plans (POINT messages).
    pub plans: u64,
    /// Needle poses (TRANSFORM messages).
    pub needle_poses: u64,
    /// X-rays (IMAGE messages).
    pub xrays: u64,
    /// Connections from Slicer accepted.
    pub connections: u64,
}

fn igtl(e: &IgtlError) -> LinkError {
    use foramen_drivers::DeviceError as _;
    LinkError {
        device: "slicer",
        kind: e.kind(),
        message: e.to_string(),
    }
}

/// 3D Slicer over OpenIGTLink: a server Slicer's OpenIGTLinkIF connector (client mode)
/// connects to, whenever it likes. Until it has, and after it left, the sends are dropped
/// (nothing waits for a display); a connection is accepted at the next send, and gets the plan
/// first.
#[derive(Debug)]
pub struct SlicerDisplay {
    server: SlicerServer,
    addr: SocketAddr,
    link: Option<SlicerLink<TcpStream>>,
    plan: Option<(Nanos, Vec<Line<Ct>>)>,
    /// What was sent.
    pub counts: DisplayCounts,
}

impl SlicerDisplay {
    /// Listens on `addr` (`127.0.0.1:18944` for a Slicer on this machine, port 0 for any).
    ///
    /// # Errors
    /// The address does not bind.
    pub fn bind(addr: impl ToSocketAddrs) -> Result<Self, LinkError> {
        let server = SlicerServer::bind(addr).map_err(|e| igtl(&e))?;
        let addr = server.local_addr().map_err(|e| igtl(&e))?;
        Ok(Self {
            server,
            addr,
            link: None,
            plan: None,
            counts: DisplayCounts::default(),
        })
    }

    /// The address it listens on.
    #[must_use]
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// Whether a Slicer is connected now.
    #[must_use]
    pub fn connected(&self) -> bool {
        self.link.is_some()
    }

    /// Waits for Slicer to connect (tests and the emulated Slicer; a real procedure never
    /// waits, [`SlicerDisplay::plan`] and the rest accept a waiting connection on their own).
    ///
    /// # Errors
    /// The accept fails.
    pub fn accept(&mut self) -> Result<(), LinkError> {
        let link = self.server.accept().map_err(|e| igtl(&e))?;
        self.attach(link)
    }

    /// Sends what still waits in the socket's backlog, up to `tries` times 1 ms apart; `true`
    /// when nothing is left (or nothing is connected).
    ///
    /// # Errors
    /// The write fails (the connection is then dropped).
    pub fn drain(&mut self, tries: u32) -> Result<bool, LinkError> {
        for _ in 0..tries {
            let Some(link) = self.link.as_mut() else {
                return Ok(true);
            };
            match link.flush() {
                Ok(true) => return Ok(true),
                Ok(false) => std::thread::sleep(std::time::Duration::from_millis(1)),
                Err(e) => {
                    self.link = None;
                    return Err(igtl(&e));
                }
            }
        }
        Ok(false)
    }

    /// Closes the connection (Slicer sees the server go).
    pub fn close(&mut self) {
        self.link = None;
    }

    fn attach(&mut self, link: SlicerLink<TcpStream>) -> Result<(), LinkError> {
        self.link = Some(link);
        self.counts.connections += 1;
        if let Some((now, lines)) = self.plan.clone() {
            self.send(|l| l.send_plan(now, &lines))?;
            self.counts.plans += 1;
        }
        Ok(())
    }

    /// A connection, accepting one that waits; `None` when no Slicer is there.
    fn connection(&mut self) -> Result<bool, LinkError> {
        if self.link.is_none() {
            match self.server.try_accept() {
                Ok(Some(link)) => self.attach(link)?,
                Ok(None) => {}
                Err(e) => return Err(igtl(&e)),
            }
        }
        Ok(self.link.is_some())
    }

    /// Sends through the connection; a failure drops it (the next send accepts a new one).
    fn send(&mut self, f: impl FnOnce(&mut SlicerLink<TcpStream>) -> Result<(), IgtlError>) -> Result<(), LinkError> {
        let Some(link) = self.link.as_mut() else {
            return Ok(());
        };
        f(link).map_err(|e| {
            self.link = None;
            igtl(&e)
        })
    }
}

impl DisplayLink for SlicerDisplay {
    fn finish(&mut self) -> Result<String, LinkError> {
        let drained = self.drain(1000);
        self.close();
        drained?;
        Ok(self.describe())
    }

    fn describe(&self) -> String {
        let c = self.counts;
        format!(
            "OpenIGTLink server {} ({} connection(s) from 3D Slicer): sent {} plan(s), {} needle pose(s), {} X-ray(s)",
            self.addr, c.connections, c.plans, c.needle_poses, c.xrays
        )
    }

    fn plan(&mut self, now: Nanos, lines: &[Line<Ct>]) -> Result<(), LinkError> {
        self.plan = Some((now, lines.to_vec()));
        if self.link.is_none() {
            // A connection accepted now gets the plan as it attaches.
            return self.connection().map(|_| ());
        }
        self.send(|l| l.send_plan(now, lines))?;
        self.counts.plans += 1;
        Ok(())
    }

    fn needle(&mut self, now: Nanos, ct_from_tip: &Pose<Ct, NeedleTip>) -> Result<(), LinkError> {
        if !self.connection()? {
            return Ok(());
        }
        self.send(|l| l.send_needle_pose(now, ct_from_tip))?;
        self.counts.needle_poses += 1;
        Ok(())
    }

    fn xray(
        &mut self,
        now: Nanos,
        image: &Image,
        geometry: &CarmGeometry,
        ct_from_carm: &Pose<Ct, Carm>,
    ) -> Result<(), LinkError> {
        if !self.connection()? {
            return Ok(());
        }
        let body = xray_image(image, geometry, ct_from_carm).map_err(|e| igtl(&IgtlError::Encode(e)))?;
        self.send(|l| {
            l.send(&Message {
                device_name: foramen_drivers::igtl::link::XRAY_DEVICE.to_owned(),
                timestamp: Timestamp::from_nanos(now),
                extended: None,
                content: Content::Image(body),
            })
        })?;
        self.counts.xrays += 1;
        Ok(())
    }
}
