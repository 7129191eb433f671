//! Salvaging a truncated log (e.g. after the recorder was killed) into a valid, indexed one.

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use mcap::records::{MessageHeader, Metadata, Record};
use mcap::{Attachment, WriteOptions};
use sha2::{Digest, Sha256};

use crate::reader::{ReadError, scan};
use crate::schema::{self, PROFILE};
use crate::writer::{CHUNK_SIZE, LIBRARY, LogError};

/// What recovery kept and lost.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RecoverReport {
    /// Messages copied, by topic.
    pub messages: BTreeMap<String, u64>,
    /// Log time of the last message kept (ns).
    pub last_log_time: u64,
    /// Bytes of the source after the last intact record (lost).
    pub lost_bytes: u64,
    /// Size of the source.
    pub source_bytes: u64,
    /// What stopped the scan, if the source was damaged.
    pub stopped_by: Option<String>,
}

/// Why recovery failed.
#[derive(Debug, thiserror::Error)]
pub enum RecoverError {
    /// Writing the output failed.
    #[error(transparent)]
    Write(#[from] LogError),
    /// The source is not even a readable MCAP prefix.
    #[error("nothing recoverable: {0}")]
    Unreadable(String),
}

impl From<mcap::McapError> for RecoverError {
    fn from(e: mcap::McapError) -> Self {
        RecoverError::Write(LogError::Mcap(e))
    }
}

/// Copies every intact record of `source` (schemas, channels, metadata, attachments, messages)
/// into a new log written to `out`, and records what happened in a `foramen.recovered`
/// metadata record. Messages keep their channel ids, sequences and times, so the hash chain of
/// the kept inputs still verifies against the kept checkpoints.
pub fn recover<W: Write + Seek>(source: &[u8], out: W) -> Result<RecoverReport, RecoverError> {
    let mut writer = WriteOptions::new()
        .profile(PROFILE)
        .library(LIBRARY)
        .compression(None)
        .chunk_size(Some(CHUNK_SIZE))
        .create(out)?;
    let mut report = RecoverReport {
        messages: BTreeMap::new(),
        last_log_time: 0,
        lost_bytes: 0,
        source_bytes: source.len() as u64,
        stopped_by: None,
    };
    let mut topics: BTreeMap<u16, String> = BTreeMap::new();
    let mut schema_map: BTreeMap<u16, u16> = BTreeMap::new();
    let mut channel_map: BTreeMap<u16, u16> = BTreeMap::new();
    let mut error: Option<RecoverError> = None;
    let mut saw_header = false;
    let result = scan(source, true, |record, _| {
        if error.is_some() {
            return;
        }
        let r: Result<(), RecoverError> = (|| {
            match record {
                Record::Header(_) => saw_header = true,
                Record::Schema { header, data } => {
                    let id = writer.add_schema(&header.name, &header.encoding, &data)?;
                    schema_map.insert(header.id, id);
                }
                Record::Channel(ch) => {
                    let schema_id = schema_map.get(&ch.schema_id).copied().unwrap_or(0);
                    let id = writer.add_channel(schema_id, &ch.topic, &ch.message_encoding, &ch.metadata)?;
                    channel_map.insert(ch.id, id);
                    topics.insert(ch.id, ch.topic.clone());
                }
                Record::Message { header, data } => {
                    if let Some(&id) = channel_map.get(&header.channel_id) {
                        writer.write_to_known_channel(
                            &MessageHeader {
                                channel_id: id,
                                ..header
                            },
                            &data,
                        )?;
                        *report.messages.entry(topics[&header.channel_id].clone()).or_default() += 1;
                        report.last_log_time = report.last_log_time.max(header.log_time);
                    }
                }
                Record::Metadata(md) => writer.write_metadata(&md)?,
                Record::Attachment { header, data, .. } => writer.attach(&Attachment {
                    log_time: header.log_time,
                    create_time: header.create_time,
                    name: header.name,
                    media_type: header.media_type,
                    data,
                })?,
                _ => {}
            }
            Ok(())
        })();
        if let Err(e) = r {
            error = Some(e);
        }
    });
    if let Some(e) = error {
        return Err(e);
    }
    match result {
        Ok(end) => report.lost_bytes = report.source_bytes - end.min(report.source_bytes),
        Err((e, last_good)) => {
            report.lost_bytes = report.source_bytes - last_good.min(report.source_bytes);
            report.stopped_by = Some(e.to_string());
            if !saw_header {
                return Err(RecoverError::Unreadable(match e {
                    ReadError::Corrupt { detail, .. } => detail,
                    other => other.to_string(),
                }));
            }
        }
    }
    let mut md = BTreeMap::new();
    md.insert("source_sha256".to_string(), schema::hex(&Sha256::digest(source)));
    md.insert("source_bytes".to_string(), report.source_bytes.to_string());
    md.insert("lost_bytes".to_string(), report.lost_bytes.to_string());
    md.insert(
        "stopped_by".to_string(),
        report.stopped_by.clone().unwrap_or_else(|| "-".into()),
    );
    writer.write_metadata(&Metadata {
        name: "foramen.recovered".into(),
        metadata: md,
    })?;
    writer.finish()?;
    Ok(report)
}
