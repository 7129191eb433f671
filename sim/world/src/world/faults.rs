//! Fault injection over the device traits: [`Faulty`] wraps any devices that implement
//! [`Robot`], [`Tracker`], [`Injector`] and [`Carm`] and alters what they report or do while an
//! injected fault is active. The scenario arms each fault once, when its trigger is met (a depth
//! into the first insertion, measured against ground truth, or the n-th image request), and the
//! wrapper records when it began and ended ([`FaultRecord`]).

use foramen_controller::event::{InjectorState, RobotMode, RobotState, TrackerSample};
use foramen_drivers::{Carm, ImageRequest, Injector, Nanos, Robot, Tracker, XrayImage};

use super::Fault;

/// What happened to one injected fault.
#[derive(Clone, Debug, PartialEq)]
pub struct FaultRecord {
    /// The fault (as configured).
    pub fault: Fault,
    /// When it began (ns).
    pub started_ns: u64,
    /// When its effect ended (ns; `None` for an instantaneous one).
    pub ended_ns: Option<u64>,
    /// What was injected, in words.
    pub what: String,
}

/// The state of every configured fault: which fired when.
#[derive(Clone, Debug, Default)]
pub struct FaultState {
    faults: Vec<Fault>,
    fired: Vec<Option<u64>>,
    image_requests: u32,
    lost_request: Option<u32>,
    last_good_robot: Option<RobotState>,
    /// What fired, in order.
    pub records: Vec<FaultRecord>,
}

impl FaultState {
    /// The state of `faults`, none fired yet.
    #[must_use]
    pub fn new(faults: &[Fault]) -> Self {
        Self {
            faults: faults.to_vec(),
            fired: vec![None; faults.len()],
            ..Self::default()
        }
    }

    /// The faults that a depth of `depth_mm` into an insertion triggers now (those not fired
    /// yet whose depth is reached); marks them fired at `now` and returns them.
    pub fn arm_at_depth(&mut self, now: u64, depth_mm: f64) -> Vec<Fault> {
        let mut armed = Vec::new();
        for (f, fired) in self.faults.iter().zip(self.fired.iter_mut()) {
            let Some(at) = f.at_depth_mm() else { continue };
            if fired.is_none() && depth_mm >= at {
                *fired = Some(now);
                armed.push(*f);
                self.records.push(FaultRecord {
                    fault: *f,
                    started_ns: now,
                    ended_ns: f.duration_ns().map(|d| now + d),
                    what: f.describe(),
                });
            }
        }
        armed
    }

    fn active(&self, now: u64, which: impl Fn(&Fault) -> bool) -> bool {
        self.faults.iter().zip(&self.fired).any(|(f, fired)| {
            which(f) && fired.is_some_and(|t0| now >= t0 && f.duration_ns().is_some_and(|d| now < t0 + d))
        })
    }

    /// True when every fired fault's effect ended at least `margin_ns` before `now` (the
    /// scripted operator waits for this before resuming).
    #[must_use]
    pub fn clear_since(&self, now: u64, margin_ns: u64) -> bool {
        self.faults
            .iter()
            .zip(&self.fired)
            .all(|(f, fired)| match (fired, f.duration_ns()) {
                (Some(t0), Some(d)) => now > t0 + d + margin_ns,
                _ => true,
            })
    }

    fn robot_mode(&self, now: u64) -> Option<RobotMode> {
        if self.active(now, |f| matches!(f, Fault::EStop { .. })) {
            Some(RobotMode::EmergencyStop)
        } else if self.active(now, |f| matches!(f, Fault::ProtectiveStop { .. })) {
            Some(RobotMode::ProtectiveStop)
        } else {
            None
        }
    }
}

/// Devices `D` with the configured faults injected (a view over the devices and the fault
/// state, made for each call; `D` is itself a view, e.g. a [`super::DeviceSet`]).
pub struct Faulty<'a, D> {
    /// The devices.
    pub inner: D,
    /// The faults.
    pub state: &'a mut FaultState,
}

impl<D: Robot> Robot for Faulty<'_, D> {
    type Error = D::Error;

    fn period_ns(&self) -> Nanos {
        self.inner.period_ns()
    }

    fn next_due(&self) -> Option<Nanos> {
        self.inner.next_due()
    }

    /// An e-stop or protective stop reports its mode (the robot is braked: it was stopped when
    /// the fault began); a stale state repeats the last good report, timestamp and all, while
    /// the robot itself goes on executing its last command until its hold time ends.
    fn poll_state(&mut self, now: Nanos) -> Result<Option<RobotState>, D::Error> {
        let Some(mut s) = self.inner.poll_state(now)? else {
            return Ok(None);
        };
        if let Some(mode) = self.state.robot_mode(now) {
            self.inner.stop(now)?;
            s.mode = mode;
            s.qd = [0.0; 6];
        }
        if self.state.active(now, |f| matches!(f, Fault::StaleRobot { .. })) {
            if let Some(last) = self.state.last_good_robot.clone() {
                return Ok(Some(last));
            }
        } else {
            self.state.last_good_robot = Some(s.clone());
        }
        Ok(Some(s))
    }

    /// Refused (the robot stays stopped) during an e-stop or a protective stop.
    fn command_joint_velocity(&mut self, now: Nanos, qd: &[f64; 6], hold_ns: Nanos) -> Result<(), D::Error> {
        if self.state.robot_mode(now).is_some() {
            return self.inner.stop(now);
        }
        self.inner.command_joint_velocity(now, qd, hold_ns)
    }

    fn stop(&mut self, now: Nanos) -> Result<(), D::Error> {
        self.inner.stop(now)
    }
}

impl<D: Tracker> Tracker for Faulty<'_, D> {
    type Error = D::Error;

    fn next_due(&self) -> Option<Nanos> {
        self.inner.next_due()
    }

    /// A dropout hides the device marker from the frames delivered once it began that were
    /// measured before it ends.
    fn poll_frame(&mut self, now: Nanos) -> Result<Option<TrackerSample>, D::Error> {
        let Some(mut s) = self.inner.poll_frame(now)? else {
            return Ok(None);
        };
        let hidden = self
            .state
            .faults
            .iter()
            .zip(&self.state.fired)
            .any(|(f, fired)| match (f, fired) {
                (Fault::TrackerDropout { duration_ns, .. }, Some(t0)) => now >= *t0 && s.time_ns < t0 + duration_ns,
                _ => false,
            });
        if hidden {
            s.device_marker = None;
        }
        Ok(Some(s))
    }
}

impl<D: Injector> Injector for Faulty<'_, D> {
    type Error = D::Error;

    fn next_due(&self) -> Option<Nanos> {
        self.inner.next_due()
    }

    /// A force spike replaces the load cell's reading while it lasts.
    fn poll_state(&mut self, now: Nanos) -> Result<Option<InjectorState>, D::Error> {
        let Some(mut s) = self.inner.poll_state(now)? else {
            return Ok(None);
        };
        for (f, fired) in self.state.faults.iter().zip(&self.state.fired) {
            if let (
                Fault::ForceSpike {
                    force_n, duration_ns, ..
                },
                Some(t0),
            ) = (f, fired)
                && s.time_ns >= *t0
                && s.time_ns < t0 + duration_ns
            {
                s.force_n = *force_n;
            }
        }
        Ok(Some(s))
    }

    fn release_needle(&mut self, now: Nanos) -> Result<(), D::Error> {
        self.inner.release_needle(now)
    }
}

impl<D: Carm> Carm for Faulty<'_, D> {
    type Error = D::Error;

    fn position(&mut self, now: Nanos, view: u8) -> Result<(), D::Error> {
        self.inner.position(now, view)
    }

    /// The n-th request (0-based) of a lost-image fault is taken but its image never arrives.
    fn request_image(&mut self, now: Nanos, request: &ImageRequest) -> Result<(), D::Error> {
        let n = self.state.image_requests;
        self.state.image_requests += 1;
        for (f, fired) in self.state.faults.iter().zip(self.state.fired.iter_mut()) {
            if let Fault::LostImage { nth_request } = f
                && *nth_request == n
                && fired.is_none()
            {
                *fired = Some(now);
                self.state.lost_request = Some(request.request_id);
                self.state.records.push(FaultRecord {
                    fault: *f,
                    started_ns: now,
                    ended_ns: None,
                    what: format!(
                        "{} (request {}, view {}, {:?})",
                        f.describe(),
                        request.request_id,
                        request.view,
                        request.kind
                    ),
                });
            }
        }
        self.inner.request_image(now, request)
    }

    fn next_due(&self) -> Option<Nanos> {
        self.inner.next_due()
    }

    fn poll_image(&mut self, now: Nanos) -> Result<Option<XrayImage>, D::Error> {
        loop {
            match self.inner.poll_image(now)? {
                Some(img) if self.state.lost_request == Some(img.arrived.request_id) => {
                    self.state.lost_request = None;
                }
                other => return Ok(other),
            }
        }
    }
}
