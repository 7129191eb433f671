//! The live recorder: never blocks the controller step.
//!
//! The runtime hands each record to [`Recorder`] with a non-blocking `try_send` into a bounded
//! queue; a writer thread owns the file and the [`LogWriter`]. Flush policy: the writer thread
//! closes the open MCAP chunk and flushes it to the file every `flush_every_ns` of procedure
//! time (default 100 ms) and whenever a chunk fills ([`crate::writer::CHUNK_SIZE`]); with
//! [`FsyncPolicy::EveryFlush`] (the default) each flush is followed by `fsync` (`sync_data`),
//! so a crash of the process loses at most the open chunk, and a power loss at most the
//! records since the last flush. If the queue is full the call returns
//! [`LogError::QueueFull`]: recording cannot keep up, and the runtime must stop motion rather
//! than continue unrecorded.

use std::fs::File;
use std::io::{self, BufWriter, Seek, SeekFrom, Write};
use std::path::Path;
use std::sync::mpsc::{Receiver, SyncSender, TrySendError, sync_channel};
use std::thread::JoinHandle;

use foramen_controller::config::ControllerConfig;
use foramen_controller::event::Input;
use foramen_controller::output::{Command, Trace};

use crate::schema::{self, ImageRecord, InputRecord};
use crate::writer::{LogError, LogMeta, LogSummary, LogWriter};

/// When the writer thread calls `fsync`.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum FsyncPolicy {
    /// After every flush.
    EveryFlush,
    /// Never (the OS decides; a process crash still loses at most the open chunk).
    Never,
}

/// Recorder settings.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub struct RecorderOptions {
    /// Records the queue holds before `record_*` fails.
    pub queue_capacity: usize,
    /// Flush interval in procedure time (ns).
    pub flush_every_ns: u64,
    /// fsync policy.
    pub fsync: FsyncPolicy,
    /// What a full queue does.
    pub backpressure: Backpressure,
}

/// What a full queue does.
#[derive(Copy, Clone, Debug, PartialEq, Eq)]
pub enum Backpressure {
    /// Fail with [`LogError::QueueFull`] (the live path: the runtime stops motion).
    Fail,
    /// Wait for the writer (offline simulation only, where no hardware is waiting).
    Block,
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 1 << 16,
            flush_every_ns: 100_000_000,
            fsync: FsyncPolicy::EveryFlush,
            backpressure: Backpressure::Fail,
        }
    }
}

/// A queued record. Large payloads are boxed so that the preallocated queue stays small
/// (a slot is a few words, not the size of the largest event).
enum Msg {
    Input(u64, Box<InputRecord>),
    Image(u64, Box<ImageRecord>),
    Command(u64, u64, Box<Command>),
    Trace(u64, u64, Box<Trace>),
    Digest(u64, u64, u64),
}

/// A file whose `flush` optionally reaches the disk.
struct DurableFile {
    file: File,
    fsync: FsyncPolicy,
}

impl Write for DurableFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.file.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.file.flush()?;
        if self.fsync == FsyncPolicy::EveryFlush {
            self.file.sync_data()?;
        }
        Ok(())
    }
}

impl Seek for DurableFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.file.seek(pos)
    }
}

/// Records a procedure on the live path.
pub struct Recorder {
    tx: Option<SyncSender<Msg>>,
    thread: Option<JoinHandle<Result<LogSummary, LogError>>>,
    capacity: usize,
    backpressure: Backpressure,
    next_input: u64,
}

impl Recorder {
    /// Creates the file and starts the writer thread. The header, provenance and configuration
    /// are written (and flushed) before this returns.
    pub fn create(
        path: &Path,
        config: &ControllerConfig,
        meta: &LogMeta,
        options: RecorderOptions,
    ) -> Result<Self, LogError> {
        let file = File::create(path)?;
        let out = BufWriter::with_capacity(
            64 * 1024,
            DurableFile {
                file,
                fsync: options.fsync,
            },
        );
        let mut writer = LogWriter::new(out, config, meta)?;
        writer.flush()?;
        let (tx, rx) = sync_channel(options.queue_capacity);
        let thread = std::thread::Builder::new()
            .name("foramen-recorder".into())
            .spawn(move || writer_loop(writer, rx, options))?;
        Ok(Self {
            tx: Some(tx),
            thread: Some(thread),
            capacity: options.queue_capacity,
            backpressure: options.backpressure,
            next_input: 0,
        })
    }

    fn send(&self, msg: Msg) -> Result<(), LogError> {
        let tx = self.tx.as_ref().ok_or(LogError::WriterGone)?;
        if self.backpressure == Backpressure::Block {
            return tx.send(msg).map_err(|_| LogError::WriterGone);
        }
        match tx.try_send(msg) {
            Ok(()) => Ok(()),
            Err(TrySendError::Full(_)) => Err(LogError::QueueFull(self.capacity)),
            Err(TrySendError::Disconnected(_)) => Err(LogError::WriterGone),
        }
    }

    /// Records an input (call before handing it to the controller); returns its index.
    pub fn record_input(&mut self, now: u64, input: &Input) -> Result<u64, LogError> {
        let index = self.next_input;
        self.send(Msg::Input(
            now,
            Box::new(InputRecord {
                index,
                input: schema::logged_input(input),
            }),
        ))?;
        self.next_input += 1;
        Ok(index)
    }

    /// Records an image's pixels.
    pub fn record_image(&mut self, now: u64, image: ImageRecord) -> Result<(), LogError> {
        self.send(Msg::Image(now, Box::new(image)))
    }

    /// Records a command of input `input_index`.
    pub fn record_command(&mut self, now: u64, input_index: u64, command: &Command) -> Result<(), LogError> {
        self.send(Msg::Command(now, input_index, Box::new(command.clone())))
    }

    /// Records a trace of input `input_index`.
    pub fn record_trace(&mut self, now: u64, input_index: u64, trace: &Trace) -> Result<(), LogError> {
        self.send(Msg::Trace(now, input_index, Box::new(trace.clone())))
    }

    /// Records the state digest after input `input_index`.
    pub fn record_digest(&mut self, now: u64, input_index: u64, digest: u64) -> Result<(), LogError> {
        self.send(Msg::Digest(now, input_index, digest))
    }

    /// Drains the queue, writes the summary and footer, and returns what was recorded.
    pub fn finish(mut self) -> Result<LogSummary, LogError> {
        drop(self.tx.take());
        match self.thread.take().map(JoinHandle::join) {
            Some(Ok(result)) => result,
            Some(Err(_)) | None => Err(LogError::WriterGone),
        }
    }
}

impl Drop for Recorder {
    fn drop(&mut self) {
        drop(self.tx.take());
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

fn writer_loop<W: Write + Seek>(
    mut w: LogWriter<W>,
    rx: Receiver<Msg>,
    options: RecorderOptions,
) -> Result<LogSummary, LogError> {
    let mut last_flush = 0u64;
    let mut dirty = false;
    loop {
        // A quiet queue still gets its open chunk onto the disk: flush after 100 ms of wall
        // time without records (the recorder's own clock; nothing replayed depends on it).
        let msg = match rx.recv_timeout(std::time::Duration::from_millis(100)) {
            Ok(m) => m,
            Err(std::sync::mpsc::RecvTimeoutError::Timeout) => {
                if dirty {
                    w.flush()?;
                    dirty = false;
                }
                continue;
            }
            Err(std::sync::mpsc::RecvTimeoutError::Disconnected) => break,
        };
        // Chunks end on whole steps: the periodic flush happens *before* an input, never
        // between an input and its outputs.
        if let Msg::Input(now, _) = &msg
            && now.saturating_sub(last_flush) >= options.flush_every_ns
        {
            w.flush()?;
            last_flush = *now;
        }
        match msg {
            Msg::Input(now, rec) => w.input_record(now, &rec)?,
            Msg::Image(now, img) => w.image(now, &img)?,
            Msg::Command(now, i, c) => w.command(now, i, &c)?,
            Msg::Trace(now, i, t) => w.trace(now, i, &t)?,
            Msg::Digest(now, i, d) => w.digest(now, i, d)?,
        }
        dirty = true;
    }
    let (summary, mut out) = w.finish()?;
    out.flush()?;
    Ok(summary)
}
