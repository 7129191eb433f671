//! Byte transports: what every protocol driver is generic over.
//!
//! A driver owns a transport `T: Read + Write` (a `TcpStream`, a serial port, or a
//! [`Transcript`] in tests) and a sans-I/O codec; it never opens sockets itself, so the same
//! driver code runs against a device, an emulator on loopback, or a recorded byte transcript.
//!
//! [`Transcript`] is the transcript-test transport: a script of the exact bytes the driver must
//! write and the bytes the device answers, in order. A write that differs from the script fails
//! with an error naming the step and the first differing byte; a read with no answer due yet
//! reports `WouldBlock` (as a non-blocking socket with nothing to read does).

use std::collections::VecDeque;
use std::io::{self, Read, Write};

/// A byte transport a driver talks through.
pub trait Transport: Read + Write {}

impl<T: Read + Write> Transport for T {}

/// One step of a [`Transcript`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Step {
    /// Bytes the driver must write next (they may arrive over several `write` calls).
    Expect(Vec<u8>),
    /// Bytes the device sends once every earlier [`Step::Expect`] has been written.
    Reply(Vec<u8>),
}

/// A scripted transport for transcript tests (bytes out, bytes in).
#[derive(Clone, Debug, Default)]
pub struct Transcript {
    steps: VecDeque<Step>,
    /// Index of the front step in the original script (for error messages).
    index: usize,
    /// How much of the front step has been consumed.
    offset: usize,
}

impl Transcript {
    /// A transcript from its steps, in order.
    #[must_use]
    pub fn new(steps: impl IntoIterator<Item = Step>) -> Self {
        Self {
            steps: steps.into_iter().collect(),
            index: 0,
            offset: 0,
        }
    }

    /// Whether every step has been played (call it at the end of a test).
    #[must_use]
    pub fn is_done(&self) -> bool {
        self.steps.is_empty()
    }

    /// The steps not yet played.
    #[must_use]
    pub fn remaining(&self) -> Vec<Step> {
        self.steps.iter().cloned().collect()
    }

    fn advance(&mut self) {
        self.offset = 0;
        self.index += 1;
        self.steps.pop_front();
    }
}

impl Write for Transcript {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        let mut written = 0;
        while written < buf.len() {
            let index = self.index;
            let offset = self.offset;
            let Some(Step::Expect(expected)) = self.steps.front() else {
                let what = match self.steps.front() {
                    Some(Step::Reply(_)) => "the device's reply is due first",
                    _ => "the transcript has ended",
                };
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!(
                        "transcript step {index}: the driver wrote {} unexpected byte(s): {what}",
                        buf.len() - written
                    ),
                ));
            };
            let rest = &expected[offset..];
            let n = rest.len().min(buf.len() - written);
            if let Some(at) = (0..n).find(|&i| rest[i] != buf[written + i]) {
                return Err(io::Error::new(
                    io::ErrorKind::InvalidData,
                    format!(
                        "transcript step {index}: byte {} is {:#04x}, the script expects {:#04x}",
                        offset + at,
                        buf[written + at],
                        rest[at]
                    ),
                ));
            }
            written += n;
            if n == rest.len() {
                self.advance();
            } else {
                self.offset += n;
            }
        }
        Ok(written)
    }

    fn flush(&mut self) -> io::Result<()> {
        Ok(())
    }
}

impl Read for Transcript {
    fn read(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.steps.front() {
            Some(Step::Reply(reply)) => {
                let rest = &reply[self.offset..];
                let n = rest.len().min(buf.len());
                buf[..n].copy_from_slice(&rest[..n]);
                if n == rest.len() {
                    self.advance();
                } else {
                    self.offset += n;
                }
                Ok(n)
            }
            Some(Step::Expect(_)) => Err(io::Error::new(
                io::ErrorKind::WouldBlock,
                "the device is waiting for the driver",
            )),
            None => Ok(0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plays_a_script_in_order_and_names_a_wrong_byte() {
        let mut t = Transcript::new([
            Step::Expect(b"INIT:E3A5\r".to_vec()),
            Step::Reply(b"OKAYA896\r".to_vec()),
        ]);
        let mut buf = [0u8; 4];
        assert_eq!(t.read(&mut buf).unwrap_err().kind(), io::ErrorKind::WouldBlock);
        t.write_all(b"INIT:").unwrap();
        t.write_all(b"E3A5\r").unwrap();
        let mut got = Vec::new();
        t.read_to_end(&mut got).unwrap();
        assert_eq!(got, b"OKAYA896\r");
        assert!(t.is_done());

        let mut t = Transcript::new([Step::Expect(b"INIT:E3A5\r".to_vec())]);
        let err = t.write_all(b"INIT:E3A6\r").unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::InvalidData);
        assert!(
            err.to_string()
                .contains("step 0: byte 8 is 0x36, the script expects 0x35"),
            "{err}"
        );
        assert!(!t.is_done());

        let mut t = Transcript::new([Step::Reply(b"x".to_vec())]);
        assert!(
            t.write_all(b"y")
                .unwrap_err()
                .to_string()
                .contains("reply is due first")
        );
    }
}
