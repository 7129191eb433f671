//! The UR Dashboard Server client (TCP 29999): text lines ending in `\n`, one reply line per
//! request, after a greeting line on connect.

use std::io;

use thiserror::Error;

use crate::transport::Transport;
use crate::{DeviceError, ErrorKind};

/// The longest reply line accepted (bytes).
pub const MAX_LINE: usize = 4096;

/// A Dashboard error.
#[derive(Debug, Error)]
pub enum DashboardError {
    /// The transport failed.
    #[error("UR dashboard: {op}: {source}")]
    Io {
        /// What was being done.
        op: &'static str,
        /// The transport's error.
        source: io::Error,
    },
    /// The server closed the connection.
    #[error("UR dashboard: the server closed the connection while {op}")]
    Closed {
        /// What was being done.
        op: &'static str,
    },
    /// A reply line is longer than [`MAX_LINE`].
    #[error("UR dashboard: a reply line exceeds {MAX_LINE} bytes")]
    LineTooLong,
    /// A reply line is not UTF-8.
    #[error("UR dashboard: a reply line is not UTF-8")]
    NotUtf8,
    /// The server answered a request with something other than its success reply.
    #[error("UR dashboard: {request:?} answered {reply:?}")]
    Refused {
        /// The request line.
        request: String,
        /// The reply line.
        reply: String,
    },
    /// A mode reply names no known mode.
    #[error("UR dashboard: {request:?} answered {reply:?}, which names no known mode")]
    UnknownMode {
        /// The request line.
        request: String,
        /// The reply line.
        reply: String,
    },
    /// A request line holds a line break.
    #[error("UR dashboard: the request {0:?} holds a line break")]
    BadRequest(String),
}

impl DeviceError for DashboardError {
    fn kind(&self) -> ErrorKind {
        match self {
            Self::Io { source, .. } => super::driver::io_kind(source),
            Self::Closed { .. } => ErrorKind::Disconnected,
            Self::LineTooLong | Self::NotUtf8 | Self::UnknownMode { .. } => ErrorKind::Protocol,
            Self::Refused { .. } | Self::BadRequest(_) => ErrorKind::Refused,
        }
    }
}

/// A Dashboard Server client over any byte transport.
#[derive(Debug)]
pub struct Dashboard<T> {
    io: T,
    buf: Vec<u8>,
    greeting: String,
}

impl<T: Transport> Dashboard<T> {
    /// Takes the server's greeting line (`Connected: Universal Robots Dashboard Server`).
    ///
    /// # Errors
    /// The transport's error, or a malformed line.
    pub fn new(io: T) -> Result<Self, DashboardError> {
        let mut d = Self {
            io,
            buf: Vec::new(),
            greeting: String::new(),
        };
        d.greeting = d.read_line("reading the greeting")?;
        Ok(d)
    }

    /// The greeting line.
    #[must_use]
    pub fn greeting(&self) -> &str {
        &self.greeting
    }

    /// The transport.
    pub fn transport_mut(&mut self) -> &mut T {
        &mut self.io
    }

    fn read_line(&mut self, op: &'static str) -> Result<String, DashboardError> {
        loop {
            if let Some(i) = self.buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buf.drain(..=i).collect();
                let line = String::from_utf8(line).map_err(|_| DashboardError::NotUtf8)?;
                return Ok(line.trim_end_matches(['\n', '\r']).to_string());
            }
            if self.buf.len() > MAX_LINE {
                return Err(DashboardError::LineTooLong);
            }
            let mut chunk = [0u8; 512];
            match self.io.read(&mut chunk) {
                Ok(0) => return Err(DashboardError::Closed { op }),
                Ok(n) => self.buf.extend_from_slice(&chunk[..n]),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
                Err(source) => return Err(DashboardError::Io { op, source }),
            }
        }
    }

    /// Sends one request line and returns the reply line.
    ///
    /// # Errors
    /// The transport's error, or a malformed reply.
    pub fn request(&mut self, line: &str) -> Result<String, DashboardError> {
        if line.contains(['\n', '\r']) {
            return Err(DashboardError::BadRequest(line.to_string()));
        }
        let mut out = Vec::with_capacity(line.len() + 1);
        out.extend_from_slice(line.as_bytes());
        out.push(b'\n');
        self.io
            .write_all(&out)
            .and_then(|()| self.io.flush())
            .map_err(|source| DashboardError::Io {
                op: "sending a request",
                source,
            })?;
        self.read_line("waiting for a reply")
    }

    fn expect(&mut self, line: &str, ok_prefix: &str) -> Result<String, DashboardError> {
        let reply = self.request(line)?;
        if reply.starts_with(ok_prefix) {
            Ok(reply)
        } else {
            Err(DashboardError::Refused {
                request: line.to_string(),
                reply,
            })
        }
    }

    /// `power on` (→ `Powering on`).
    ///
    /// # Errors
    /// [`DashboardError::Refused`] for any other reply, or a transport error.
    pub fn power_on(&mut self) -> Result<(), DashboardError> {
        self.expect("power on", "Powering on").map(drop)
    }

    /// `power off` (→ `Powering off`).
    ///
    /// # Errors
    /// As [`Dashboard::power_on`].
    pub fn power_off(&mut self) -> Result<(), DashboardError> {
        self.expect("power off", "Powering off").map(drop)
    }

    /// `brake release` (→ `Brake releasing`).
    ///
    /// # Errors
    /// As [`Dashboard::power_on`].
    pub fn brake_release(&mut self) -> Result<(), DashboardError> {
        self.expect("brake release", "Brake releasing").map(drop)
    }

    /// `play` (→ `Starting program`).
    ///
    /// # Errors
    /// As [`Dashboard::power_on`].
    pub fn play(&mut self) -> Result<(), DashboardError> {
        self.expect("play", "Starting program").map(drop)
    }

    /// `stop` (→ `Stopped`).
    ///
    /// # Errors
    /// As [`Dashboard::power_on`].
    pub fn stop(&mut self) -> Result<(), DashboardError> {
        self.expect("stop", "Stopped").map(drop)
    }

    /// `unlock protective stop` (→ `Protective stop releasing`).
    ///
    /// # Errors
    /// As [`Dashboard::power_on`].
    pub fn unlock_protective_stop(&mut self) -> Result<(), DashboardError> {
        self.expect("unlock protective stop", "Protective stop releasing")
            .map(drop)
    }

    /// `robotmode` (→ `Robotmode: RUNNING`): the RTDE `robot_mode` value.
    ///
    /// # Errors
    /// [`DashboardError::UnknownMode`] for a reply naming no mode, or a transport error.
    pub fn robot_mode(&mut self) -> Result<i32, DashboardError> {
        let reply = self.request("robotmode")?;
        reply
            .strip_prefix("Robotmode: ")
            .and_then(|m| super::robot_mode_from_name(m.trim()))
            .ok_or(DashboardError::UnknownMode {
                request: "robotmode".into(),
                reply,
            })
    }

    /// `safetymode` (→ `Safetymode: NORMAL`): the RTDE `safety_mode` value.
    ///
    /// # Errors
    /// As [`Dashboard::robot_mode`].
    pub fn safety_mode(&mut self) -> Result<i32, DashboardError> {
        let reply = self.request("safetymode")?;
        reply
            .strip_prefix("Safetymode: ")
            .and_then(|m| super::safety_mode_from_name(m.trim()))
            .ok_or(DashboardError::UnknownMode {
                request: "safetymode".into(),
                reply,
            })
    }
}
