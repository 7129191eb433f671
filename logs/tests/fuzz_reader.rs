//! Fuzz harness of the log reader (proptest as an `arbitrary`-style fuzzer): whatever the bytes,
//! reading never panics and ends in `Ok` or a typed error.
//!
//! Inputs:
//! - a valid simulated log with 1–8 mutations (bit flips, byte insertions, deletions,
//!   overwrites, truncation), positions biased to record boundaries;
//! - random garbage, bare or framed by the MCAP magic;
//! - files with valid MCAP structure and CRCs but hostile payloads (generated records with
//!   mutated bytes, random bytes, any log times), so that decoding, the hash chain, replay
//!   (the controller fed a mutated configuration and inputs) and `describe` are reached;
//! - `decode_canonical` of every record type on random and mutated bytes: it never panics, and
//!   when it accepts, the bytes are exactly the canonical encoding of what it returned.
//!
//! Every accepted file also goes through `verify_chain`, `replay` and `describe`; every file
//! through `scan` (lenient) and `recover`.
//!
//! Short run (CI): `cargo test -p foramen-logs --test fuzz_reader`
//! Long run:       `FORAMEN_FUZZ_CASES=20000 cargo test -p foramen-logs --test fuzz_reader --release`

mod common;

use std::collections::BTreeMap;
use std::io::Cursor;
use std::sync::OnceLock;

use foramen_controller::config::ControllerConfig;
use foramen_logs::inspect::{describe, verify_chain};
use foramen_logs::reader::scan;
use foramen_logs::recover::recover;
use foramen_logs::schema::{
    self, ChainCheckpoint, Channel, CommandRecord, ConfigRecord, DigestRecord, ImageRecord, InputRecord,
    MESSAGE_ENCODING, PROFILE, SCHEMA_ENCODING, SCHEMA_SOURCE, TraceRecord, decode_canonical,
};
use foramen_logs::writer::{CHUNK_SIZE, LIBRARY};
use foramen_logs::{ProcedureLog, replay};
use mcap::records::MessageHeader;
use proptest::prelude::*;
use proptest::test_runner::FileFailurePersistence;
use serde::Serialize;
use serde::de::DeserializeOwned;

use common::{enc, record_starts};

/// `FORAMEN_FUZZ_CASES`, default 256.
fn cases() -> u32 {
    std::env::var("FORAMEN_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(256)
}

/// `inspect::describe` once panicked when input log times went backwards (fixed; see
/// `describe_accepts_time_going_backwards` in roundtrip.rs); the harness calls it on every log.
const DESCRIBE_BACKWARDS_TIME_FIXED: bool = true;

struct Base {
    bytes: Vec<u8>,
    starts: Vec<usize>,
}

fn base() -> &'static Base {
    static BASE: OnceLock<Base> = OnceLock::new();
    BASE.get_or_init(|| {
        let bytes = common::simulate(5, 1_500_000_000);
        let starts = record_starts(&bytes);
        Base { bytes, starts }
    })
}

/// Everything a reader of the log may do, on any bytes.
fn exercise(bytes: &[u8]) -> Result<(), TestCaseError> {
    let _ = scan(bytes, true, |_, _| {});
    let _ = recover(bytes, Cursor::new(Vec::new()));
    if let Ok(log) = ProcedureLog::from_bytes(bytes) {
        let _ = verify_chain(&log);
        let _ = replay(&log);
        let backwards = log.inputs.windows(2).any(|w| w[1].0.log_time < w[0].0.log_time)
            || log
                .inputs
                .first()
                .zip(log.inputs.last())
                .is_some_and(|(f, l)| l.0.log_time < f.0.log_time);
        if DESCRIBE_BACKWARDS_TIME_FIXED || !backwards {
            let _ = describe(&log);
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Mutations of a valid file.

#[derive(Clone, Debug)]
enum Mutation {
    Flip { at: u64, bit: u8 },
    Insert { at: u64, bytes: Vec<u8> },
    Delete { at: u64, len: u16 },
    Overwrite { at: u64, bytes: Vec<u8> },
    Truncate { at: u64 },
}

/// A position: half the time near a record boundary, else uniform.
fn resolve(at: u64, len: usize, starts: &[usize]) -> usize {
    if len == 0 {
        return 0;
    }
    let p = if at & 1 == 0 {
        starts[(at >> 1) as usize % starts.len()] + ((at >> 40) % 48) as usize
    } else {
        ((at >> 1) % len as u64) as usize
    };
    p.min(len - 1)
}

fn mutate(bytes: &mut Vec<u8>, m: &Mutation, starts: &[usize]) {
    let len = bytes.len();
    match m {
        Mutation::Flip { at, bit } => {
            if len > 0 {
                let p = resolve(*at, len, starts);
                bytes[p] ^= 1 << (bit % 8);
            }
        }
        Mutation::Insert { at, bytes: ins } => {
            let p = resolve(*at, len, starts);
            bytes.splice(p..p, ins.iter().copied());
        }
        Mutation::Delete { at, len: n } => {
            let p = resolve(*at, len, starts);
            let e = (p + usize::from(*n)).min(len);
            bytes.drain(p..e);
        }
        Mutation::Overwrite { at, bytes: w } => {
            let p = resolve(*at, len, starts);
            for (i, b) in w.iter().enumerate() {
                if let Some(x) = bytes.get_mut(p + i) {
                    *x = *b;
                }
            }
        }
        Mutation::Truncate { at } => {
            let p = resolve(*at, len, starts);
            bytes.truncate(p);
        }
    }
}

fn mutation() -> impl Strategy<Value = Mutation> {
    let bytes = prop::collection::vec(any::<u8>(), 1..16);
    prop_oneof![
        4 => (any::<u64>(), any::<u8>()).prop_map(|(at, bit)| Mutation::Flip { at, bit }),
        2 => (any::<u64>(), bytes.clone()).prop_map(|(at, bytes)| Mutation::Insert { at, bytes }),
        2 => (any::<u64>(), 1u16..64).prop_map(|(at, len)| Mutation::Delete { at, len }),
        2 => (any::<u64>(), bytes).prop_map(|(at, bytes)| Mutation::Overwrite { at, bytes }),
        1 => any::<u64>().prop_map(|at| Mutation::Truncate { at }),
    ]
}

// ---------------------------------------------------------------------------------------------
// Structurally valid files with hostile payloads.

/// A payload for a channel: a generated record's canonical bytes, possibly mutated, or garbage.
fn payload_for(c: Channel) -> BoxedStrategy<Vec<u8>> {
    let canonical: BoxedStrategy<Vec<u8>> = match c {
        Channel::Config => {
            let cfg = enc(&ControllerConfig::ur10());
            // Flip bytes of the configuration: most land in f64s and stay canonical, so the
            // controller is built from a hostile configuration.
            prop::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..4)
                .prop_map(move |edits| {
                    let mut b = cfg.clone();
                    for (i, x) in edits {
                        let at = i.index(b.len());
                        b[at] ^= x;
                    }
                    b
                })
                .boxed()
        }
        Channel::Input => (any::<u64>(), common::input())
            .prop_map(|(index, input)| {
                enc(&InputRecord {
                    index,
                    input: schema::logged_input(&input),
                })
            })
            .boxed(),
        Channel::Image => common::image().prop_map(|r| enc(&r)).boxed(),
        Channel::Command => (common::u64_any(), common::command())
            .prop_map(|(input_index, command)| enc(&CommandRecord { input_index, command }))
            .boxed(),
        Channel::Trace => (common::u64_any(), common::trace())
            .prop_map(|(input_index, trace)| enc(&TraceRecord { input_index, trace }))
            .boxed(),
        Channel::Digest => (common::u64_any(), any::<u64>())
            .prop_map(|(input_index, digest)| enc(&DigestRecord { input_index, digest }))
            .boxed(),
        Channel::Chain => (any::<u64>(), any::<[u8; 32]>())
            .prop_map(|(count, head)| enc(&ChainCheckpoint { count, head }))
            .boxed(),
    };
    prop_oneof![
        16 => canonical.clone(),
        1 => (canonical, prop::collection::vec(mutation(), 1..3)).prop_map(|(mut b, ms)| {
            for m in &ms {
                mutate(&mut b, m, &[0]);
            }
            b
        }),
        1 => prop::collection::vec(any::<u8>(), 0..64),
    ]
    .boxed()
}

fn raw_message() -> impl Strategy<Value = (Channel, u64, Vec<u8>)> {
    prop::sample::select(Channel::ALL.to_vec()).prop_flat_map(|c| (Just(c), common::u64_any(), payload_for(c)))
}

/// Writes a log with valid MCAP structure and CRCs around the given messages.
fn raw_log(messages: &[(Channel, u64, Vec<u8>)]) -> Vec<u8> {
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
        ids.insert(
            c,
            w.add_channel(sid, c.topic(), MESSAGE_ENCODING, &BTreeMap::new())
                .unwrap(),
        );
    }
    let mut seq: BTreeMap<Channel, u32> = BTreeMap::new();
    for (c, time, payload) in messages {
        let s = seq.entry(*c).or_default();
        w.write_to_known_channel(
            &MessageHeader {
                channel_id: ids[c],
                sequence: *s,
                log_time: *time,
                publish_time: *time,
            },
            payload,
        )
        .unwrap();
        *s += 1;
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

// ---------------------------------------------------------------------------------------------
// decode_canonical.

/// `decode_canonical` on `bytes`: no panic; acceptance implies the bytes are canonical.
fn check_decode<T: Serialize + DeserializeOwned>(bytes: &[u8]) -> Result<(), TestCaseError> {
    if let Ok(v) = decode_canonical::<T>(bytes) {
        prop_assert_eq!(
            enc(&v),
            bytes.to_vec(),
            "{} accepted non-canonical bytes",
            std::any::type_name::<T>()
        );
    }
    Ok(())
}

fn check_decode_all(bytes: &[u8]) -> Result<(), TestCaseError> {
    check_decode::<InputRecord>(bytes)?;
    check_decode::<CommandRecord>(bytes)?;
    check_decode::<TraceRecord>(bytes)?;
    check_decode::<DigestRecord>(bytes)?;
    check_decode::<ImageRecord>(bytes)?;
    check_decode::<ChainCheckpoint>(bytes)?;
    check_decode::<ConfigRecord>(bytes)?;
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: cases(),
        // Shrinking a 1.6 MB input is slow and the mutation list already is the minimal repro.
        max_shrink_iters: 64,
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(
            "tests/proptest-regressions/fuzz_reader.txt"
        ))),
        ..ProptestConfig::default()
    })]

    /// A valid log with mutations.
    #[test]
    fn mutated_log(ms in prop::collection::vec(mutation(), 1..8)) {
        let base = base();
        let mut b = base.bytes.clone();
        for m in &ms {
            mutate(&mut b, m, &base.starts);
        }
        exercise(&b)?;
    }

    /// Garbage, bare or framed by the MCAP magic.
    #[test]
    fn garbage(body in prop::collection::vec(any::<u8>(), 0..2048), framing in 0u8..4) {
        const MAGIC: &[u8] = b"\x89MCAP0\r\n";
        let mut b = Vec::new();
        if framing & 1 == 1 {
            b.extend_from_slice(MAGIC);
        }
        b.extend_from_slice(&body);
        if framing & 2 == 2 {
            b.extend_from_slice(MAGIC);
        }
        exercise(&b)?;
        check_decode_all(&body)?;
    }

    /// Valid structure and CRCs, hostile payloads and times. The configuration comes first
    /// (possibly mutated) so that most files get past it and the rest is decoded and replayed.
    #[test]
    fn hostile_payloads(
        config in payload_for(Channel::Config),
        messages in prop::collection::vec(raw_message(), 0..24),
    ) {
        let mut all = vec![(Channel::Config, 0, config)];
        all.extend(messages);
        exercise(&raw_log(&all))?;
    }

    /// `decode_canonical` of every record type on random bytes and on mutated encodings of
    /// generated records.
    #[test]
    fn decode_canonical_never_panics(
        random in prop::collection::vec(any::<u8>(), 0..256),
        generated in prop::sample::select(Channel::ALL.to_vec()).prop_flat_map(payload_for),
    ) {
        check_decode_all(&random)?;
        check_decode_all(&generated)?;
    }
}

/// Bytes appended after the end magic are not part of any record, CRC or index: a file so
/// altered is not the file the recorder wrote, and "reads and validates a whole file" should
/// refuse it (recovery already counts them as lost bytes).
#[test]
fn trailing_bytes_after_end_magic_are_refused() {
    let mut b = base().bytes.clone();
    b.extend_from_slice(b"appended");
    assert!(
        ProcedureLog::from_bytes(&b).is_err(),
        "bytes after the end magic accepted"
    );
    let _ = schema::encode(&0u8);
}
