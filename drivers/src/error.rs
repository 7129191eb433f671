//! Device errors: each driver keeps its own detailed error type and classifies it with
//! [`DeviceError::kind`] (the embedded-hal convention), so that the runtime can react to any
//! driver's failure the same way.

/// What kind of failure a device error is, for generic handling by the runtime.
#[derive(Copy, Clone, Debug, PartialEq, Eq, Hash)]
#[non_exhaustive]
pub enum ErrorKind {
    /// The connection to the device is lost (or was never made).
    Disconnected,
    /// The device did not answer in time.
    Timeout,
    /// The device sent bytes that do not parse (bad checksum, truncated, out of order).
    Protocol,
    /// The device refused the request (wrong mode, not ready, out of range).
    Refused,
    /// Anything else.
    Other,
}

impl ErrorKind {
    /// Whether the stream this error interrupts should be treated as stale (every kind is: a
    /// failed read is never a reading), as opposed to a refused command the device survived.
    #[must_use]
    pub fn is_stale_stream(self) -> bool {
        !matches!(self, ErrorKind::Refused)
    }
}

/// A driver's error type: any error with a [`kind`](DeviceError::kind).
pub trait DeviceError: std::error::Error + Send + Sync + 'static {
    /// The failure's kind.
    fn kind(&self) -> ErrorKind;
}

/// The error of a simulated device, which never fails on its own (its faults are injected
/// explicitly and show up as readings, e.g. a missing marker or a protective stop).
#[derive(Debug, thiserror::Error, Clone, PartialEq, Eq)]
pub enum SimError {
    /// The simulated device was asked for something it does not model.
    #[error("simulated {device}: {what} is not modelled")]
    Unsupported {
        /// Which device.
        device: &'static str,
        /// What was asked.
        what: &'static str,
    },
}

impl DeviceError for SimError {
    fn kind(&self) -> ErrorKind {
        match self {
            SimError::Unsupported { .. } => ErrorKind::Refused,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{DeviceError, ErrorKind, SimError};

    #[test]
    fn a_simulated_error_names_the_device_and_is_a_refusal() {
        let e = SimError::Unsupported {
            device: "C-arm",
            what: "a fourth view",
        };
        assert_eq!(e.to_string(), "simulated C-arm: a fourth view is not modelled");
        assert_eq!(e.kind(), ErrorKind::Refused);
        assert!(!e.kind().is_stale_stream());
        assert!(ErrorKind::Timeout.is_stale_stream());
        assert!(ErrorKind::Protocol.is_stale_stream());
    }
}
