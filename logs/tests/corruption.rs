//! No corruption of a procedure log goes unnoticed: a flipped bit anywhere, a truncation at any
//! length, and a non-canonical payload inside an otherwise valid file.
//!
//! The bit-flip test builds a simulated procedure's log (≈1.6 MB: the seven schema records carry
//! the full Rust-source schema, in the first chunk and again in the summary; then a chunk of
//! messages over 64 KiB and a last partial chunk) and flips one bit at
//!
//! - every byte of: both magics, the header, every record's opcode and length, the schema
//!   records' fields and the ends of their texts, chunk headers, the headers of the first and
//!   last messages of each chunk, the first and last bytes of each message index, metadata,
//!   data end, chunk/attachment/metadata indexes, statistics, summary offsets, footer;
//! - a stride (with a moving phase, so that every field is hit somewhere) through the rest:
//!   schema texts, message payloads and other message headers, message index entries, channel
//!   records, the configuration attachment's data;
//! - 300 pseudo-random positions anywhere.
//!
//! (≈8 000 flips; each is a full read of the 1.6 MB file.)
//!
//! A flip passes when `ProcedureLog::from_bytes` refuses the file, or when it accepts it but the
//! decoded content differs from the original *and* the hash chain breaks or the replay differs.
//! Anything else is an escape, reported with its offset and region.
//!
//! Every byte (one bit each), about half an hour on 2 cores:
//! `FORAMEN_CORRUPTION_EVERY_BYTE=1 cargo test -p foramen-logs --test corruption -- --nocapture`

mod common;

use std::collections::BTreeMap;
use std::io::Cursor;
use std::panic::{AssertUnwindSafe, catch_unwind};

use foramen_controller::config::ControllerConfig;
use foramen_controller::event::{Event, RobotMode, RobotState};
use foramen_controller::{Input, output::Command};
use foramen_logs::inspect::verify_chain;
use foramen_logs::schema::{
    self, ChainCheckpoint, Channel, CommandRecord, DecodeError, DigestRecord, InputRecord, MESSAGE_ENCODING, PROFILE,
    SCHEMA_ENCODING, SCHEMA_SOURCE,
};
use foramen_logs::writer::{CHUNK_SIZE, LIBRARY};
use foramen_logs::{ProcedureLog, ReadError, replay};
use mcap::records::MessageHeader;

use common::{enc, fingerprint, simulate};

/// Simulated time of the base log: a few hundred inputs, > 64 KiB of messages.
const BASE_SIM_NS: u64 = 1_500_000_000;

fn base_log() -> Vec<u8> {
    simulate(3, BASE_SIM_NS)
}

// ---------------------------------------------------------------------------------------------
// The file's layout.

/// A named byte range of the file, and how densely to flip in it.
#[derive(Clone, Debug)]
struct Region {
    start: usize,
    end: usize,
    name: String,
    /// 1: every byte; n: every n-th byte.
    stride: usize,
}

const SCHEMA_STRIDE: usize = 4093;
const PAYLOAD_STRIDE: usize = 97;
const ATTACHMENT_STRIDE: usize = 61;
/// Message record headers: every byte for the first and last few messages of each chunk, then
/// this stride (with a phase that moves from message to message, so every field is hit).
const MESSAGE_HEADER_STRIDE: usize = 31;
const MESSAGE_HEADERS_IN_FULL: usize = 4;
/// Message index entries (timestamp, offset) past the first and last bytes of each index.
const MESSAGE_INDEX_STRIDE: usize = 23;
/// Channel records (seven of the same shape, twice).
const CHANNEL_STRIDE: usize = 2;

fn u32_at(b: &[u8], at: usize) -> usize {
    u32::from_le_bytes(b[at..at + 4].try_into().unwrap()) as usize
}

fn u64_at(b: &[u8], at: usize) -> usize {
    u64::from_le_bytes(b[at..at + 8].try_into().unwrap()) as usize
}

fn opcode_name(op: u8) -> &'static str {
    match op {
        0x01 => "Header",
        0x02 => "Footer",
        0x03 => "Schema",
        0x04 => "Channel",
        0x05 => "Message",
        0x06 => "Chunk",
        0x07 => "MessageIndex",
        0x08 => "ChunkIndex",
        0x09 => "Attachment",
        0x0a => "AttachmentIndex",
        0x0b => "Statistics",
        0x0c => "Metadata",
        0x0d => "MetadataIndex",
        0x0e => "SummaryOffset",
        0x0f => "DataEnd",
        _ => "?",
    }
}

/// Regions of one schema record body at `body` (`len` bytes): the fields before the text every
/// byte, the text by stride, its last bytes every byte.
fn schema_regions(out: &mut Vec<Region>, b: &[u8], body: usize, len: usize, name: &str) {
    let name_len = u32_at(b, body + 2);
    let enc_at = body + 6 + name_len;
    let data_at = enc_at + 4 + u32_at(b, enc_at) + 4;
    let end = body + len;
    out.push(Region {
        start: body,
        end: data_at + 16,
        name: format!("{name} fields"),
        stride: 1,
    });
    out.push(Region {
        start: data_at + 16,
        end: end - 16,
        name: format!("{name} text"),
        stride: SCHEMA_STRIDE,
    });
    out.push(Region {
        start: end - 16,
        end,
        name: format!("{name} text end"),
        stride: 1,
    });
}

/// Walks the MCAP records (top level and inside uncompressed chunks).
fn layout(b: &[u8]) -> Vec<Region> {
    let mut out = vec![Region {
        start: 0,
        end: 8,
        name: "start magic".into(),
        stride: 1,
    }];
    let mut pos = 8;
    let mut n = 0usize;
    let mut in_summary = false;
    while pos + 9 <= b.len() - 8 {
        let op = b[pos];
        let len = u64_at(b, pos + 1);
        let body = pos + 9;
        let section = if in_summary { "summary" } else { "data" };
        let name = format!("{section} #{n} {} @{pos}", opcode_name(op));
        out.push(Region {
            start: pos,
            end: body,
            name: format!("{name} opcode+length"),
            stride: 1,
        });
        match op {
            0x03 => schema_regions(&mut out, b, body, len, &name),
            0x06 => {
                // start, end, uncompressed size, crc, compression "", compressed size.
                let header = 8 + 8 + 8 + 4 + 4 + u32_at(b, body + 28) + 8;
                out.push(Region {
                    start: body,
                    end: body + header,
                    name: format!("{name} chunk header"),
                    stride: 1,
                });
                let mut p = body + header;
                let mut k = 0usize;
                let mut messages = Vec::new();
                let mut q = p;
                while q < body + len {
                    if b[q] == 0x05 {
                        messages.push(q);
                    }
                    q += 9 + u64_at(b, q + 1);
                }
                let in_full = |at: usize| {
                    let i = messages.iter().position(|&m| m == at).unwrap_or(0);
                    i < MESSAGE_HEADERS_IN_FULL || i + MESSAGE_HEADERS_IN_FULL >= messages.len()
                };
                while p < body + len {
                    let iop = b[p];
                    let ilen = u64_at(b, p + 1);
                    let ibody = p + 9;
                    let iname = format!("{name} / #{k} {} @{p}", opcode_name(iop));
                    match iop {
                        0x03 => {
                            out.push(Region {
                                start: p,
                                end: ibody,
                                name: format!("{iname} opcode+length"),
                                stride: 1,
                            });
                            schema_regions(&mut out, b, ibody, ilen, &iname);
                        }
                        0x05 => {
                            // opcode, length, channel, sequence, log and publish time.
                            out.push(Region {
                                start: p,
                                end: ibody + 22,
                                name: format!("{iname} header"),
                                stride: if in_full(p) { 1 } else { MESSAGE_HEADER_STRIDE },
                            });
                            out.push(Region {
                                start: ibody + 22,
                                end: ibody + ilen,
                                name: format!("{iname} payload"),
                                stride: PAYLOAD_STRIDE,
                            });
                        }
                        _ => out.push(Region {
                            start: p,
                            end: ibody + ilen,
                            name: iname,
                            stride: if iop == 0x04 { CHANNEL_STRIDE } else { 1 },
                        }),
                    }
                    p = ibody + ilen;
                    k += 1;
                }
                assert_eq!(p, body + len, "chunk records fill the chunk");
            }
            0x09 => {
                out.push(Region {
                    start: body,
                    end: body + 96,
                    name: format!("{name} fields"),
                    stride: 1,
                });
                out.push(Region {
                    start: body + 96,
                    end: body + len - 16,
                    name: format!("{name} data"),
                    stride: ATTACHMENT_STRIDE,
                });
                out.push(Region {
                    start: body + len - 16,
                    end: body + len,
                    name: format!("{name} data end + crc"),
                    stride: 1,
                });
            }
            0x07 if len > 128 => {
                out.push(Region {
                    start: body,
                    end: body + 64,
                    name: format!("{name} fields"),
                    stride: 1,
                });
                out.push(Region {
                    start: body + 64,
                    end: body + len - 32,
                    name: format!("{name} entries"),
                    stride: MESSAGE_INDEX_STRIDE,
                });
                out.push(Region {
                    start: body + len - 32,
                    end: body + len,
                    name: format!("{name} last entries"),
                    stride: 1,
                });
            }
            _ => out.push(Region {
                start: body,
                end: body + len,
                name: format!("{name} body"),
                stride: if op == 0x04 { CHANNEL_STRIDE } else { 1 },
            }),
        }
        if op == 0x0f {
            in_summary = true;
        }
        pos = body + len;
        n += 1;
    }
    assert_eq!(pos, b.len() - 8, "records end at the end magic");
    out.push(Region {
        start: pos,
        end: b.len(),
        name: "end magic".into(),
        stride: 1,
    });
    out
}

fn region_of(regions: &[Region], pos: usize) -> &str {
    regions
        .iter()
        .find(|r| r.start <= pos && pos < r.end)
        .map_or("?", |r| r.name.as_str())
}

/// SplitMix64: reproducible positions without a dependency.
fn splitmix(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9e37_79b9_7f4a_7c15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

// ---------------------------------------------------------------------------------------------
// Bit flips.

/// What one flip did, when it was not a clean refusal.
#[derive(Debug)]
#[allow(dead_code)] // the fields are read through Debug, in the failure report
enum Outcome {
    Refused,
    Noticed,
    Escaped {
        content_differs: bool,
        chain: String,
        replay_exact: bool,
    },
    Panicked(String),
}

struct Base {
    bytes: Vec<u8>,
    fingerprint: Vec<u8>,
    chain: Result<(u64, String), foramen_logs::inspect::ChainBreak>,
    replay: foramen_logs::ReplayReport,
}

fn flip(base: &Base, pos: usize, bit: u8) -> Outcome {
    let mut b = base.bytes.clone();
    b[pos] ^= 1 << bit;
    let r = catch_unwind(AssertUnwindSafe(|| match ProcedureLog::from_bytes(&b) {
        Err(_) => Outcome::Refused,
        Ok(log) => {
            let content_differs = fingerprint(&log) != base.fingerprint;
            let chain = verify_chain(&log);
            let report = replay(&log);
            let chain_breaks = chain.is_err() || chain != base.chain;
            let replay_differs = report != base.replay;
            if content_differs && (chain_breaks || replay_differs) {
                Outcome::Noticed
            } else {
                Outcome::Escaped {
                    content_differs,
                    chain: format!("{chain:?}"),
                    replay_exact: report.is_exact(),
                }
            }
        }
    }));
    r.unwrap_or_else(|p| {
        Outcome::Panicked(
            p.downcast_ref::<String>()
                .cloned()
                .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_default(),
        )
    })
}

/// Positions and bits to flip: the layout's strides, plus random ones.
fn flip_targets(len: usize, regions: &[Region]) -> Vec<(usize, u8)> {
    let every = std::env::var("FORAMEN_CORRUPTION_EVERY_BYTE").is_ok_and(|v| v == "1");
    let mut t: Vec<(usize, u8)> = Vec::new();
    if every {
        t.extend((0..len).map(|p| (p, (p % 8) as u8)));
        return t;
    }
    for (k, r) in regions.iter().enumerate() {
        let mut p = r.start + (k * 7) % r.stride;
        while p < r.end {
            // Rotate the bit so that every bit of every multi-byte field is hit somewhere.
            t.push((p, ((p * 3) % 8) as u8));
            p += r.stride;
        }
    }
    let mut s = 0x5eed_u64;
    for _ in 0..300 {
        let r = splitmix(&mut s);
        t.push(((r % len as u64) as usize, (r >> 61) as u8));
    }
    t.sort_unstable();
    t.dedup();
    t
}

/// One bit flipped anywhere is refused or, if accepted, visibly changes the content and breaks
/// the chain or the replay.
#[test]
fn every_bit_flip_is_detected() {
    let bytes = base_log();
    let regions = layout(&bytes);
    let chunks = regions.iter().filter(|r| r.name.ends_with("chunk header")).count();
    assert!(chunks >= 2, "the base log must span several chunks");
    assert!(bytes.len() > 2 * CHUNK_SIZE as usize);
    let log = ProcedureLog::from_bytes(&bytes).expect("base log reads");
    assert!(log.inputs.len() >= 200, "{} inputs", log.inputs.len());
    let base = Base {
        fingerprint: fingerprint(&log),
        chain: verify_chain(&log),
        replay: replay(&log),
        bytes,
    };
    assert!(base.chain.is_ok() && base.replay.is_exact());

    let targets = flip_targets(base.bytes.len(), &regions);
    let threads = std::thread::available_parallelism().map_or(2, |n| n.get()).clamp(1, 4);
    let start = std::time::Instant::now();
    let results: Vec<(usize, u8, Outcome)> = std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|k| {
                let base = &base;
                let targets = &targets;
                s.spawn(move || {
                    targets
                        .iter()
                        .skip(k)
                        .step_by(threads)
                        .map(|&(p, bit)| (p, bit, flip(base, p, bit)))
                        .collect::<Vec<_>>()
                })
            })
            .collect();
        handles.into_iter().flat_map(|h| h.join().unwrap()).collect()
    });
    if std::env::var("FORAMEN_CORRUPTION_TALLY").is_ok() {
        let mut by_kind: BTreeMap<String, usize> = BTreeMap::new();
        for (p, _) in &targets {
            let name = region_of(&regions, *p);
            let kind: String = name
                .split_whitespace()
                .filter(|w| !w.starts_with('#') && !w.starts_with('@'))
                .collect::<Vec<_>>()
                .join(" ");
            *by_kind.entry(kind).or_default() += 1;
        }
        eprintln!("{by_kind:#?}");
    }
    let mut tally: BTreeMap<&str, usize> = BTreeMap::new();
    let mut bad = Vec::new();
    for (p, bit, o) in &results {
        let k = match o {
            Outcome::Refused => "refused",
            Outcome::Noticed => "accepted but noticed",
            Outcome::Escaped { .. } => "ESCAPED",
            Outcome::Panicked(_) => "PANICKED",
        };
        *tally.entry(k).or_default() += 1;
        if matches!(o, Outcome::Escaped { .. } | Outcome::Panicked(_)) {
            bad.push(format!("offset {p} bit {bit} ({}): {o:?}", region_of(&regions, *p)));
        }
    }
    eprintln!(
        "{} flips over {} bytes in {:.1?} on {threads} threads: {tally:?}",
        results.len(),
        base.bytes.len(),
        start.elapsed()
    );
    assert!(bad.is_empty(), "{} undetected flips:\n{}", bad.len(), bad.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Truncation.

/// A log cut at any length is refused (never accepted, never a panic); recovery of a cut log
/// keeps a prefix of its inputs and never panics.
#[test]
fn truncation_is_refused() {
    let bytes = base_log();
    let regions = layout(&bytes);
    let full = ProcedureLog::from_bytes(&bytes).unwrap();
    let n = bytes.len();
    let mut lens: Vec<usize> = (0..600).chain(n - 600..n).collect();
    for r in &regions {
        for d in 0..3 {
            lens.push(r.start.saturating_sub(d));
            lens.push((r.start + d).min(n - 1));
        }
    }
    lens.extend((0..n).step_by(4999));
    let mut s = 77u64;
    lens.extend((0..200).map(|_| (splitmix(&mut s) % n as u64) as usize));
    lens.sort_unstable();
    lens.dedup();
    let mut bad = Vec::new();
    for (k, &len) in lens.iter().enumerate() {
        let cut = &bytes[..len];
        match catch_unwind(|| ProcedureLog::from_bytes(cut).map(|_| ())) {
            Ok(Err(_)) => {}
            Ok(Ok(())) => bad.push(format!("length {len}: accepted")),
            Err(_) => bad.push(format!("length {len}: panicked")),
        }
        if k % 40 == 0 {
            match catch_unwind(|| foramen_logs::recover::recover(cut, Cursor::new(Vec::new()))) {
                Err(_) => bad.push(format!("length {len}: recover panicked")),
                Ok(Err(_)) => {}
                Ok(Ok(_)) => {}
            }
        }
    }
    // Recovery of a cut in the last chunk keeps exactly a prefix of the inputs.
    let cut = &bytes[..regions.iter().rfind(|r| r.name.ends_with("chunk header")).unwrap().end + 40];
    let mut out = Cursor::new(Vec::new());
    let report = foramen_logs::recover::recover(cut, &mut out).expect("recover");
    let rec = ProcedureLog::from_bytes(out.get_ref()).expect("recovered log reads");
    assert!(report.stopped_by.is_some());
    assert!(rec.inputs.len() < full.inputs.len());
    for ((a, _), (b, _)) in rec.inputs.iter().zip(&full.inputs) {
        assert_eq!(a, b);
    }
    assert!(bad.is_empty(), "{}", bad.join("\n"));
}

// ---------------------------------------------------------------------------------------------
// Non-canonical payloads inside a valid file.

/// Writes a log like `LogWriter` does but with the given raw payloads (valid CRCs throughout).
fn raw_log(messages: &[(Channel, Vec<u8>)]) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .profile(PROFILE)
        .library(LIBRARY)
        .compression(None)
        .chunk_size(Some(CHUNK_SIZE))
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let mut ids = BTreeMap::new();
    for c in Channel::ALL {
        let sid = w
            .add_schema(c.schema_name(), SCHEMA_ENCODING, SCHEMA_SOURCE.as_bytes())
            .unwrap();
        let mut md = BTreeMap::new();
        md.insert("schema_sha256".to_string(), schema::schema_fingerprint());
        md.insert("log_version".to_string(), schema::LOG_VERSION.to_string());
        ids.insert(c, w.add_channel(sid, c.topic(), MESSAGE_ENCODING, &md).unwrap());
    }
    let mut seq: BTreeMap<Channel, u32> = BTreeMap::new();
    for (k, (c, payload)) in messages.iter().enumerate() {
        let s = seq.entry(*c).or_default();
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: ids[c],
                sequence: *s,
                log_time: k as u64,
                publish_time: k as u64,
            },
            payload,
        )
        .unwrap();
        *s += 1;
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn config_payload() -> Vec<u8> {
    enc(&ControllerConfig::ur10())
}

/// The error of a raw log whose messages are the config and then `m`.
fn read_raw(c: Channel, payload: Vec<u8>) -> Result<ProcedureLog, ReadError> {
    ProcedureLog::from_bytes(&raw_log(&[(Channel::Config, config_payload()), (c, payload)]))
}

fn assert_not_canonical(c: Channel, payload: Vec<u8>, original: usize, reencoded: usize) {
    match read_raw(c, payload.clone()) {
        Err(ReadError::Payload {
            channel,
            sequence,
            source: DecodeError::NotCanonical {
                original: o,
                reencoded: r,
            },
            ..
        }) => {
            assert_eq!(channel, c.topic());
            assert_eq!(sequence, if c == Channel::Config { 1 } else { 0 });
            assert_eq!((o, r), (original, reencoded), "{payload:02x?}");
        }
        other => panic!("{c:?} {payload:02x?}: expected NotCanonical, got {other:?}"),
    }
}

/// Replaces the canonical varint `from` at `at` in `bytes` with `to` (an over-long form).
fn splice(bytes: &[u8], at: usize, from: &[u8], to: &[u8]) -> Vec<u8> {
    assert_eq!(&bytes[at..at + from.len()], from, "canonical bytes where expected");
    let mut out = bytes[..at].to_vec();
    out.extend_from_slice(to);
    out.extend_from_slice(&bytes[at + from.len()..]);
    out
}

/// Over-long varints, an over-long enum tag and trailing bytes, each in an otherwise valid file,
/// are `ReadError::Payload` with `DecodeError::NotCanonical`; the canonical bytes are accepted.
#[test]
fn non_canonical_payloads_are_refused() {
    // Control: the raw writer with canonical payloads gives a readable log.
    let timeout = enc(&InputRecord {
        index: 5,
        input: Input::Timeout,
    });
    assert_eq!(timeout, [0x05, 0x01]);
    let log = read_raw(Channel::Input, timeout.clone()).expect("canonical raw log reads");
    assert_eq!(log.inputs.len(), 1);
    assert_eq!(log.inputs[0].1.index, 5);

    // InputRecord.index (u64) over-long: 5 as two and as ten bytes.
    assert_not_canonical(Channel::Input, vec![0x85, 0x00, 0x01], 3, 2);
    let mut ten = vec![0x85];
    ten.extend([0x80; 8]);
    ten.extend([0x00, 0x01]);
    assert_not_canonical(Channel::Input, ten, 11, 2);
    // The Input enum tag over-long (Timeout = 1 as 0x81 0x00).
    assert_not_canonical(Channel::Input, vec![0x05, 0x81, 0x00], 3, 2);
    // A trailing byte after a complete record.
    assert_not_canonical(Channel::Input, vec![0x05, 0x01, 0x00], 3, 2);

    // A u64 nested inside an event: RobotState.time_ns = 1, as 0x81 0x00.
    let robot = enc(&InputRecord {
        index: 0,
        input: Input::Event(Event::Robot(RobotState {
            time_ns: 1,
            q: [0.5; 6],
            qd: [-0.0; 6],
            mode: RobotMode::Normal,
        })),
    });
    // index 0, Input::Event 0, Event::Robot 2, time_ns 1.
    let n = robot.len();
    assert_not_canonical(Channel::Input, splice(&robot, 3, &[0x01], &[0x81, 0x00]), n + 1, n);

    // A command's input_index (300 = 0xac 0x02) with a redundant continuation.
    let cmd = enc(&CommandRecord {
        input_index: 300,
        command: Command::DetachNeedle,
    });
    let n = cmd.len();
    assert_not_canonical(
        Channel::Command,
        splice(&cmd, 0, &[0xac, 0x02], &[0xac, 0x82, 0x00]),
        n + 1,
        n,
    );

    // A digest value.
    let dig = enc(&DigestRecord {
        input_index: 0,
        digest: 1 << 20,
    });
    let n = dig.len();
    let canonical = dig[1..].to_vec();
    let mut long = canonical.clone();
    *long.last_mut().unwrap() |= 0x80;
    long.push(0x00);
    assert_not_canonical(Channel::Digest, splice(&dig, 1, &canonical, &long), n + 1, n);

    // A chain checkpoint count.
    let cp = enc(&ChainCheckpoint {
        count: 7,
        head: [9; 32],
    });
    let n = cp.len();
    assert_not_canonical(Channel::Chain, splice(&cp, 0, &[0x07], &[0x87, 0x80, 0x00]), n + 2, n);

    // The configuration itself: its first field (the robot model tag, 0) over-long. The config
    // channel's first message (sequence 0) is the canonical one; this is sequence 1.
    let cfg = config_payload();
    let n = cfg.len();
    assert_not_canonical(Channel::Config, splice(&cfg, 0, &[0x00], &[0x80, 0x00]), n + 1, n);

    // Not decodable at all (a varint longer than a u64 allows; a bool of 2) is `Postcard`.
    let mut eleven = vec![0xff; 10];
    eleven.extend([0x01, 0x01]);
    // InputRecord 0, Event, Injector, time_ns 0, force 1.0, needle_attached = 2.
    let mut bool2 = vec![0x00, 0x00, 0x03, 0x00];
    bool2.extend(1.0f64.to_le_bytes());
    bool2.push(0x02);
    for bad in [eleven, bool2] {
        match read_raw(Channel::Input, bad.clone()) {
            Err(ReadError::Payload {
                source: DecodeError::Postcard(_),
                ..
            }) => {}
            other => panic!("{bad:02x?}: expected a postcard error, got {other:?}"),
        }
    }
}
