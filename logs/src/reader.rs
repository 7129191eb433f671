//! Reading a procedure log safely.
//!
//! Every chunk's CRC is validated before any of its messages is used, and so are the data- and
//! summary-section CRCs; every payload must be canonical postcard of the schema compiled into
//! this binary. Any problem is a [`ReadError`] naming the byte offset and, where known, the
//! channel; nothing panics.

use std::collections::BTreeMap;
use std::path::Path;

use foramen_controller::config::ControllerConfig;
use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};

use crate::schema::{
    self, ChainCheckpoint, Channel, CommandRecord, DecodeError, DigestRecord, ImageRecord, InputRecord, PROFILE,
    TraceRecord,
};

/// Why a log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum ReadError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The MCAP structure is damaged (bad magic, CRC mismatch, truncation…).
    #[error("corrupt MCAP near byte offset {offset} (last channel seen: {channel}): {detail}")]
    Corrupt {
        /// Bytes consumed when the problem was found.
        offset: u64,
        /// The channel of the last message read, or `-`.
        channel: String,
        /// What the MCAP reader reported.
        detail: String,
    },
    /// A payload does not decode as its channel's record type, or is not canonical.
    #[error("bad payload on {channel} (sequence {sequence}) near byte offset {offset}: {source}")]
    Payload {
        /// The channel.
        channel: String,
        /// The message's sequence number.
        sequence: u32,
        /// Bytes consumed when the problem was found.
        offset: u64,
        /// The decoding error.
        source: DecodeError,
    },
    /// The file is MCAP but not a Foramen procedure log, or of another schema.
    #[error("not a compatible Foramen procedure log: {0}")]
    Incompatible(String),
    /// The file has no configuration record.
    #[error("the log has no controller configuration record")]
    NoConfig,
}

/// A message with its MCAP header fields and raw payload (kept for bit-exact comparison and
/// the hash chain).
#[derive(Clone, Debug, PartialEq)]
pub struct RawMessage {
    /// Channel id in the file.
    pub channel_id: u16,
    /// Per-channel sequence.
    pub sequence: u32,
    /// Log time (ns).
    pub log_time: u64,
    /// Payload bytes.
    pub payload: Vec<u8>,
}

/// A decoded procedure log.
#[derive(Clone, Debug)]
pub struct ProcedureLog {
    /// Header `library` string.
    pub library: String,
    /// Metadata records by name.
    pub metadata: BTreeMap<String, BTreeMap<String, String>>,
    /// Attachments: name, media type, bytes.
    pub attachments: Vec<(String, String, Vec<u8>)>,
    /// Channel of each channel id.
    pub channels: BTreeMap<u16, Channel>,
    /// The controller configuration.
    pub config: ControllerConfig,
    /// Inputs in file order, with their raw messages.
    pub inputs: Vec<(RawMessage, InputRecord)>,
    /// Commands in file order.
    pub commands: Vec<(RawMessage, CommandRecord)>,
    /// Traces in file order.
    pub traces: Vec<(RawMessage, TraceRecord)>,
    /// Digests in file order.
    pub digests: Vec<DigestRecord>,
    /// Images in file order.
    pub images: Vec<ImageRecord>,
    /// Chain checkpoints in file order.
    pub checkpoints: Vec<ChainCheckpoint>,
    /// Every input-channel message (config, inputs, images) in file order, for the chain.
    pub chain_messages: Vec<RawMessage>,
    /// Messages per channel.
    pub counts: BTreeMap<Channel, u64>,
}

/// Reads a whole file and validates it. With `lenient_end` a missing footer/end magic is
/// accepted (used by recovery); the visitor sees every record in file order until the first
/// error, which is returned together with the offset of the end of the last good record.
pub fn scan(bytes: &[u8], lenient_end: bool, mut visit: impl FnMut(Record<'_>, u64)) -> Result<u64, (ReadError, u64)> {
    let options = LinearReaderOptions::default()
        .with_prevalidate_chunk_crcs(true)
        .with_validate_chunk_crcs(true)
        .with_validate_data_section_crc(!lenient_end)
        .with_validate_summary_section_crc(!lenient_end)
        .with_skip_end_magic(lenient_end)
        .with_record_length_limit(256 * 1024 * 1024);
    let mut reader = LinearReader::new_with_options(options);
    let mut fed = 0usize;
    let mut last_good = 0u64;
    // The channel of the last message seen, named in errors (formatted only then).
    let mut last_channel: Option<u16> = None;
    let channel_name = |c: Option<u16>| c.map_or_else(|| String::from("-"), |id| format!("channel {id}"));
    while let Some(event) = reader.next_event() {
        match event {
            Ok(LinearReadEvent::ReadRequest(n)) => {
                let n = n.min(bytes.len() - fed);
                if n == 0 {
                    // The reader wants more and there is none: truncated.
                    let detail = if last_good == fed as u64 {
                        "file ends after a complete record, before its summary and footer (truncated)"
                    } else {
                        "file ends in the middle of a record (truncated)"
                    };
                    let err = ReadError::Corrupt {
                        offset: fed as u64,
                        channel: channel_name(last_channel),
                        detail: detail.into(),
                    };
                    return Err((err, last_good));
                }
                reader.insert(n).copy_from_slice(&bytes[fed..fed + n]);
                reader.notify_read(n);
                fed += n;
            }
            Ok(LinearReadEvent::Record { data, opcode }) => match mcap::parse_record(opcode, data) {
                Ok(record) => {
                    if let Record::Message { header, .. } = &record {
                        last_channel = Some(header.channel_id);
                    }
                    visit(record, fed as u64);
                    last_good = fed as u64;
                }
                Err(e) => {
                    let err = ReadError::Corrupt {
                        offset: fed as u64,
                        channel: channel_name(last_channel),
                        detail: e.to_string(),
                    };
                    return Err((err, last_good));
                }
            },
            Err(e) => {
                let err = ReadError::Corrupt {
                    offset: fed as u64,
                    channel: channel_name(last_channel),
                    detail: e.to_string(),
                };
                return Err((err, last_good));
            }
        }
    }
    if !lenient_end && fed < bytes.len() {
        let err = ReadError::Corrupt {
            offset: fed as u64,
            channel: channel_name(last_channel),
            detail: format!("{} bytes follow the end magic", bytes.len() - fed),
        };
        return Err((err, fed as u64));
    }
    Ok(fed as u64)
}

impl ProcedureLog {
    /// Reads and validates a log file.
    pub fn open(path: &Path) -> Result<Self, ReadError> {
        let bytes = std::fs::read(path).map_err(|source| ReadError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_bytes(&bytes)
    }

    /// Reads and validates a log held in memory.
    pub fn from_bytes(bytes: &[u8]) -> Result<Self, ReadError> {
        let mut b = Builder::default();
        let mut failure: Option<ReadError> = None;
        let result = scan(bytes, false, |record, offset| {
            if failure.is_none()
                && let Err(e) = b.add(record, offset)
            {
                failure = Some(e);
            }
        });
        if let Some(e) = failure {
            return Err(e);
        }
        result.map_err(|(e, _)| e)?;
        b.finish()
    }
}

/// Accumulates records into a [`ProcedureLog`].
#[derive(Default)]
pub(crate) struct Builder {
    library: Option<String>,
    metadata: BTreeMap<String, BTreeMap<String, String>>,
    attachments: Vec<(String, String, Vec<u8>)>,
    channels: BTreeMap<u16, Channel>,
    config: Option<ControllerConfig>,
    inputs: Vec<(RawMessage, InputRecord)>,
    commands: Vec<(RawMessage, CommandRecord)>,
    traces: Vec<(RawMessage, TraceRecord)>,
    digests: Vec<DigestRecord>,
    images: Vec<ImageRecord>,
    checkpoints: Vec<ChainCheckpoint>,
    chain_messages: Vec<RawMessage>,
    counts: BTreeMap<Channel, u64>,
}

fn payload<T: serde::Serialize + for<'de> serde::Deserialize<'de>>(
    c: Channel,
    m: &RawMessage,
    offset: u64,
) -> Result<T, ReadError> {
    schema::decode_canonical(&m.payload).map_err(|source| ReadError::Payload {
        channel: c.topic().to_string(),
        sequence: m.sequence,
        offset,
        source,
    })
}

impl Builder {
    pub(crate) fn add(&mut self, record: Record<'_>, offset: u64) -> Result<(), ReadError> {
        match record {
            Record::Header(h) => {
                if h.profile != PROFILE {
                    return Err(ReadError::Incompatible(format!(
                        "profile {:?}, expected {PROFILE:?}",
                        h.profile
                    )));
                }
                self.library = Some(h.library);
            }
            Record::Schema { header, data } if data.as_ref() != schema::SCHEMA_SOURCE.as_bytes() => {
                return Err(ReadError::Incompatible(format!(
                    "schema {} differs from this build's (this binary cannot decode that log exactly)",
                    header.name
                )));
            }
            Record::Channel(ch) => {
                let c = Channel::from_topic(&ch.topic)
                    .ok_or_else(|| ReadError::Incompatible(format!("unknown channel {:?}", ch.topic)))?;
                self.channels.insert(ch.id, c);
            }
            Record::Message { header, data } => {
                let c = *self
                    .channels
                    .get(&header.channel_id)
                    .ok_or_else(|| ReadError::Corrupt {
                        offset,
                        channel: format!("channel {}", header.channel_id),
                        detail: "message on an undeclared channel".into(),
                    })?;
                let m = RawMessage {
                    channel_id: header.channel_id,
                    sequence: header.sequence,
                    log_time: header.log_time,
                    payload: data.into_owned(),
                };
                *self.counts.entry(c).or_default() += 1;
                if c.is_input() {
                    self.chain_messages.push(m.clone());
                }
                match c {
                    Channel::Config => self.config = Some(payload(c, &m, offset)?),
                    Channel::Input => {
                        let r = payload(c, &m, offset)?;
                        self.inputs.push((m, r));
                    }
                    Channel::Image => self.images.push(payload(c, &m, offset)?),
                    Channel::Command => {
                        let r = payload(c, &m, offset)?;
                        self.commands.push((m, r));
                    }
                    Channel::Trace => {
                        let r = payload(c, &m, offset)?;
                        self.traces.push((m, r));
                    }
                    Channel::Digest => self.digests.push(payload(c, &m, offset)?),
                    Channel::Chain => self.checkpoints.push(payload(c, &m, offset)?),
                }
            }
            Record::Metadata(md) => {
                self.metadata.insert(md.name, md.metadata);
            }
            Record::Attachment { header, data, .. } => {
                self.attachments
                    .push((header.name, header.media_type, data.into_owned()));
            }
            _ => {}
        }
        Ok(())
    }

    pub(crate) fn finish(self) -> Result<ProcedureLog, ReadError> {
        Ok(ProcedureLog {
            library: self.library.unwrap_or_default(),
            metadata: self.metadata,
            attachments: self.attachments,
            channels: self.channels,
            config: self.config.ok_or(ReadError::NoConfig)?,
            inputs: self.inputs,
            commands: self.commands,
            traces: self.traces,
            digests: self.digests,
            images: self.images,
            checkpoints: self.checkpoints,
            chain_messages: self.chain_messages,
            counts: self.counts,
        })
    }
}
