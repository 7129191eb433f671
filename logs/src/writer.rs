//! The synchronous log writer: deterministic MCAP bytes for a procedure.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::io::{Seek, Write};

use foramen_controller::config::ControllerConfig;
use foramen_controller::event::Input;
use foramen_controller::output::{Command, Trace};
use mcap::records::{MessageHeader, Metadata};
use mcap::{Attachment, WriteOptions, Writer};
use serde::Serialize;

use crate::chain::HashChain;
use crate::schema::{
    self, ChainCheckpoint, Channel, CommandRecord, DigestRecord, ImageRecord, InputRecord, LOG_VERSION,
    MESSAGE_ENCODING, PROFILE, SCHEMA_ENCODING, SCHEMA_SOURCE, TraceRecord,
};

/// Chunk size of evidence logs: small, so that a crash loses little (notes/replay.md §1.5).
pub const CHUNK_SIZE: u64 = 64 * 1024;

/// The MCAP header `library` string: pinned to our own version, never the mcap crate's.
pub const LIBRARY: &str = concat!("foramen/", env!("CARGO_PKG_VERSION"));

/// Why writing failed.
#[derive(Debug, thiserror::Error)]
pub enum LogError {
    /// The MCAP writer failed (I/O or format).
    #[error("MCAP write failed: {0}")]
    Mcap(#[from] mcap::McapError),
    /// An I/O error outside the MCAP writer.
    #[error("I/O error: {0}")]
    Io(#[from] std::io::Error),
    /// A JSON rendering of the configuration failed.
    #[error("configuration does not render as JSON: {0}")]
    Json(#[from] serde_json::Error),
    /// The recorder's queue is full: the runtime must stop motion (recording cannot keep up).
    #[error("recorder queue is full ({0} records)")]
    QueueFull(usize),
    /// The recorder's writer thread is gone (it failed earlier; its error was reported).
    #[error("recorder writer thread has stopped")]
    WriterGone,
}

/// Provenance written at the start of every log.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct LogMeta {
    /// Software version (the `foramen` crate version).
    pub software_version: String,
    /// Git commit of the build, or `"unknown"`.
    pub git_commit: String,
    /// Every RNG seed of the run, by name.
    pub seeds: BTreeMap<String, String>,
    /// Device identities (model, serial, firmware), by device.
    pub devices: BTreeMap<String, String>,
    /// Other provenance (CT and segmentation SHA-256, operator notes…).
    pub extra: BTreeMap<String, String>,
    /// Files attached as given (plan, configuration…): name, media type, bytes.
    pub attachments: Vec<(String, String, Vec<u8>)>,
}

/// What a finished log holds.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct LogSummary {
    /// Inputs recorded.
    pub inputs: u64,
    /// Commands recorded.
    pub commands: u64,
    /// Traces recorded.
    pub traces: u64,
    /// Final hash-chain head (hex).
    pub chain_head: String,
    /// Input records covered by the chain.
    pub chain_count: u64,
}

/// Writes one procedure log. Record order is call order; ids are assigned in [`Channel::ALL`]
/// order, so equal calls give byte-identical files.
pub struct LogWriter<W: Write + Seek> {
    mcap: Writer<W>,
    channel_ids: [u16; Channel::ALL.len()],
    sequences: [u32; Channel::ALL.len()],
    chain: HashChain,
    inputs: u64,
    commands: u64,
    traces: u64,
    last_time: u64,
}

fn slot(c: Channel) -> usize {
    c as usize
}

impl<W: Write + Seek> LogWriter<W> {
    /// Starts a log: header, schemas, channels, provenance, attachments, and the configuration
    /// as the first input.
    pub fn new(w: W, config: &ControllerConfig, meta: &LogMeta) -> Result<Self, LogError> {
        let options = WriteOptions::new()
            .profile(PROFILE)
            .library(LIBRARY)
            .compression(None)
            .chunk_size(Some(CHUNK_SIZE));
        let mut mcap = options.create(w)?;
        let fingerprint = schema::schema_fingerprint();
        let mut channel_ids = [0u16; Channel::ALL.len()];
        // One schema record describes every channel (the source defines all record types);
        // each channel names its record type in its metadata.
        let schema_id = mcap.add_schema(schema::SCHEMA_NAME, SCHEMA_ENCODING, SCHEMA_SOURCE.as_bytes())?;
        for c in Channel::ALL {
            let mut md = BTreeMap::new();
            md.insert("record_type".to_string(), c.schema_name().to_string());
            md.insert("schema_sha256".to_string(), fingerprint.clone());
            md.insert("log_version".to_string(), LOG_VERSION.to_string());
            channel_ids[slot(c)] = mcap.add_channel(schema_id, c.topic(), MESSAGE_ENCODING, &md)?;
        }
        let mut provenance = BTreeMap::new();
        provenance.insert("software_version".into(), meta.software_version.clone());
        provenance.insert("git_commit".into(), meta.git_commit.clone());
        provenance.insert("schema_sha256".into(), fingerprint);
        provenance.insert("log_version".into(), LOG_VERSION.to_string());
        for (k, v) in &meta.seeds {
            provenance.insert(format!("seed.{k}"), v.clone());
        }
        for (k, v) in &meta.devices {
            provenance.insert(format!("device.{k}"), v.clone());
        }
        for (k, v) in &meta.extra {
            provenance.insert(k.clone(), v.clone());
        }
        mcap.write_metadata(&Metadata {
            name: "foramen.provenance".into(),
            metadata: provenance,
        })?;
        let config_json = serde_json::to_vec_pretty(config)?;
        mcap.attach(&Attachment {
            log_time: 0,
            create_time: 0,
            name: "controller-config.json".into(),
            media_type: "application/json".into(),
            data: Cow::Owned(config_json),
        })?;
        for (name, media_type, data) in &meta.attachments {
            mcap.attach(&Attachment {
                log_time: 0,
                create_time: 0,
                name: name.clone(),
                media_type: media_type.clone(),
                data: Cow::Borrowed(data),
            })?;
        }
        let mut w = Self {
            mcap,
            channel_ids,
            sequences: [0; Channel::ALL.len()],
            chain: HashChain::new(),
            inputs: 0,
            commands: 0,
            traces: 0,
            last_time: 0,
        };
        let bytes = schema::encode(config);
        w.write(Channel::Config, 0, 0, &bytes)?;
        Ok(w)
    }

    fn write(&mut self, c: Channel, log_time: u64, publish_time: u64, payload: &[u8]) -> Result<(), LogError> {
        let s = slot(c);
        let sequence = self.sequences[s];
        self.sequences[s] = sequence.wrapping_add(1);
        let channel_id = self.channel_ids[s];
        self.last_time = self.last_time.max(log_time);
        self.mcap.write_to_known_channel(
            &MessageHeader {
                channel_id,
                sequence,
                log_time,
                publish_time,
            },
            payload,
        )?;
        if c.is_input() {
            self.chain.push(channel_id, sequence, log_time, payload);
            if self.chain.checkpoint_due() {
                let cp = ChainCheckpoint {
                    count: self.chain.count(),
                    head: self.chain.head(),
                };
                let bytes = schema::encode(&cp);
                self.write(Channel::Chain, log_time, log_time, &bytes)?;
            }
        }
        Ok(())
    }

    /// Records one controller input (before it is handled); returns its index. The plan or
    /// registration result may be inline or boxed ([`schema::LoggedInput`]): the bytes are the
    /// same.
    pub fn input<P: Serialize, R: Serialize>(&mut self, now: u64, input: &Input<P, R>) -> Result<u64, LogError> {
        let index = self.inputs;
        // The bytes of an `InputRecord` (fields in order), without cloning the input.
        let bytes = schema::encode(&(index, input));
        self.write(Channel::Input, now, now, &bytes)?;
        self.inputs += 1;
        Ok(index)
    }

    /// Records an already-built input record (used by the recorder thread and recovery).
    pub fn input_record(&mut self, now: u64, record: &InputRecord) -> Result<(), LogError> {
        let bytes = schema::encode(record);
        self.write(Channel::Input, now, now, &bytes)?;
        self.inputs += 1;
        Ok(())
    }

    /// Records an image's pixels.
    pub fn image(&mut self, now: u64, image: &ImageRecord) -> Result<(), LogError> {
        let bytes = schema::encode(image);
        self.write(Channel::Image, now, now, &bytes)
    }

    /// Records a command produced by input `input_index`.
    pub fn command(&mut self, now: u64, input_index: u64, command: &Command) -> Result<(), LogError> {
        let bytes = schema::encode(&CommandRecord {
            input_index,
            command: command.clone(),
        });
        self.commands += 1;
        self.write(Channel::Command, now, now, &bytes)
    }

    /// Records a trace produced by input `input_index`.
    pub fn trace(&mut self, now: u64, input_index: u64, trace: &Trace) -> Result<(), LogError> {
        let bytes = schema::encode(&TraceRecord {
            input_index,
            trace: trace.clone(),
        });
        self.traces += 1;
        self.write(Channel::Trace, now, now, &bytes)
    }

    /// Records the controller's state digest after input `input_index`.
    pub fn digest(&mut self, now: u64, input_index: u64, digest: u64) -> Result<(), LogError> {
        let bytes = schema::encode(&DigestRecord { input_index, digest });
        self.write(Channel::Digest, now, now, &bytes)
    }

    /// Closes the open chunk and flushes the underlying writer (see [`crate::FsyncPolicy`]).
    pub fn flush(&mut self) -> Result<(), LogError> {
        self.mcap.flush()?;
        Ok(())
    }

    /// Writes the chain head, the summary and the footer.
    pub fn finish(mut self) -> Result<(LogSummary, W), LogError> {
        let head = schema::hex(&self.chain.head());
        let mut md = BTreeMap::new();
        md.insert("head".to_string(), head.clone());
        md.insert("count".to_string(), self.chain.count().to_string());
        md.insert("algorithm".to_string(), "sha256-chain/1".to_string());
        self.mcap.write_metadata(&Metadata {
            name: "foramen.chain".into(),
            metadata: md,
        })?;
        self.mcap.finish()?;
        let summary = LogSummary {
            inputs: self.inputs,
            commands: self.commands,
            traces: self.traces,
            chain_head: head,
            chain_count: self.chain.count(),
        };
        Ok((summary, self.mcap.into_inner()))
    }

    /// Inputs recorded so far.
    #[must_use]
    pub fn inputs(&self) -> u64 {
        self.inputs
    }
}
