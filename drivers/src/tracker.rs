//! The optical tracker: marker frames with their measurement times and visibility.

use foramen_controller::event::TrackerSample;

use crate::{DeviceError, Nanos};

/// An optical tracker (an NDI Polaris through the Combined API).
///
/// Contract: a frame is stamped with the time it was *measured* (it arrives later, after the
/// tracker's latency), frames come in measurement order with increasing frame numbers, and a
/// marker the tracker cannot see (occluded, out of the volume, disabled tool) is `None` in the
/// frame, never a guessed pose.
pub trait Tracker {
    /// The driver's error.
    type Error: DeviceError;

    /// When the next frame arrives, if the driver knows (a simulated tracker does).
    fn next_due(&self) -> Option<Nanos>;

    /// The frame that has arrived by `now`, if any.
    ///
    /// # Errors
    /// The driver's error (the runtime treats the tracker's stream as stale).
    fn poll_frame(&mut self, now: Nanos) -> Result<Option<TrackerSample>, Self::Error>;
}
