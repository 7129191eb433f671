//! The Foramen procedure log: every controller input, output and trace in one MCAP file, so
//! that a replay reproduces the procedure bit for bit.
//!
//! Users are the safety reviewer who signs off certification evidence and the investigator who
//! replays a procedure after an incident; both must be able to trust that the log *is* the
//! procedure. Hence: every input is recorded before it is handled; payloads are canonical
//! postcard with their schema in the file; the bytes are deterministic (uncompressed, pinned
//! library string, ids by order of creation, no hash-map iteration); every chunk carries a
//! CRC that is validated before any of its messages is used; a SHA-256 chain over the inputs
//! gives tamper evidence; and a killed recorder loses at most its open chunk.
//!
//! This crate must never let recording block the controller step (the live [`Recorder`] hands
//! records to a writer thread through a bounded queue) and must never panic on a bad file.
#![forbid(unsafe_code)]

pub mod chain;
pub mod compare;
pub mod foxglove;
pub mod inspect;
pub mod reader;
pub mod recorder;
pub mod recover;
pub mod replay;
pub mod schema;
pub mod stream;
pub mod writer;

pub use reader::{ProcedureLog, ReadError};
pub use recorder::{Backpressure, FsyncPolicy, Recorder, RecorderOptions};
pub use replay::{ReplayReport, replay};
pub use stream::{StreamVerdict, replay_stream};
pub use writer::{LogError, LogMeta, LogSummary, LogWriter};
