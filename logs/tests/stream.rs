//! The streaming pass (`replay_stream`) agrees with the decoded-log replay and chain check on
//! exact logs, on edited outputs and on altered inputs.

mod common;

use common::{Edits, rebuild, simulate};
use foramen_controller::output::Command;
use foramen_logs::inspect::{ChainBreak, verify_chain};
use foramen_logs::schema::CommandRecord;
use foramen_logs::{ProcedureLog, replay, replay_stream};

#[test]
fn streaming_replay_matches_the_decoded_replay() {
    for seed in [2, 9] {
        let bytes = simulate(seed, 40_000_000_000);
        let log = ProcedureLog::from_bytes(&bytes).expect("valid log");
        let batch = replay(&log);
        let stream = replay_stream(&bytes).expect("valid log");
        assert!(
            batch.is_exact() && stream.replay.is_exact(),
            "{batch:?} {:?}",
            stream.replay
        );
        assert_eq!(batch, stream.replay, "seed {seed}");
        assert_eq!(verify_chain(&log), stream.chain);
        assert!(stream.chain.is_ok());
    }
}

#[test]
fn an_edited_command_diverges_at_the_same_place_in_both() {
    let bytes = simulate(4, 40_000_000_000);
    let log = ProcedureLog::from_bytes(&bytes).expect("valid log");
    let k = log
        .commands
        .iter()
        .position(|(_, c)| matches!(c.command, Command::JointVelocity { .. }))
        .expect("a velocity command");
    let edit = |c: &mut CommandRecord| {
        if let Command::JointVelocity { qd, .. } = &mut c.command {
            qd[1] = f64::from_bits(qd[1].to_bits() ^ 1);
        }
    };
    let edited = rebuild(
        &log,
        &Edits {
            command: Some((k, &edit)),
            ..Edits::default()
        },
    );
    let elog = ProcedureLog::from_bytes(&edited).expect("valid log");
    let batch = replay(&elog).divergence.expect("diverges");
    let stream = replay_stream(&edited)
        .expect("valid log")
        .replay
        .divergence
        .expect("diverges");
    assert_eq!(
        (batch.input_index, batch.stream, batch.position),
        (stream.input_index, stream.stream, stream.position)
    );
    assert_eq!(stream.stream, "command");
    assert_eq!(stream.position, k as u64);
}

#[test]
fn a_removed_output_is_reported_missing() {
    let bytes = simulate(5, 40_000_000_000);
    let log = ProcedureLog::from_bytes(&bytes).expect("valid log");
    let mut log2 = log.clone();
    let removed = log2.traces.remove(3);
    let rebuilt = rebuild(&log2, &Edits::default());
    let d = replay_stream(&rebuilt)
        .expect("valid log")
        .replay
        .divergence
        .expect("diverges");
    assert_eq!(d.stream, "trace");
    assert_eq!(d.expected, "<none>");
    assert_eq!(d.input_index, removed.1.input_index);
}

/// Copies a log record by record through a fresh MCAP writer (so every CRC is valid again),
/// flipping one bit in the payload of input message `victim` and keeping the original
/// checkpoints and chain head: the forgery CRCs cannot see.
fn forge(bytes: &[u8], victim: u32) -> Vec<u8> {
    use mcap::records::{MessageHeader, Record};
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new()
            .profile(foramen_logs::schema::PROFILE)
            .library(foramen_logs::writer::LIBRARY)
            .compression(None)
            .create(&mut out)
            .expect("writer");
        let mut topics = std::collections::BTreeMap::new();
        let mut ids = std::collections::BTreeMap::new();
        let mut schemas = std::collections::BTreeMap::new();
        foramen_logs::reader::scan(bytes, false, |record, _| match record {
            Record::Schema { header, data } => {
                schemas.insert(
                    header.id,
                    w.add_schema(&header.name, &header.encoding, &data).expect("schema"),
                );
            }
            Record::Channel(ch) => {
                let id = w
                    .add_channel(schemas[&ch.schema_id], &ch.topic, &ch.message_encoding, &ch.metadata)
                    .expect("channel");
                ids.insert(ch.id, id);
                topics.insert(ch.id, ch.topic.clone());
            }
            Record::Message { header, data } => {
                let mut data = data.into_owned();
                if topics[&header.channel_id] == "/in/input" && header.sequence == victim {
                    let last = data.len() - 1;
                    data[last] ^= 0x01;
                }
                let h = MessageHeader {
                    channel_id: ids[&header.channel_id],
                    ..header
                };
                w.write_to_known_channel(&h, &data).expect("message");
            }
            Record::Metadata(md) => w.write_metadata(&md).expect("metadata"),
            _ => {}
        })
        .expect("valid source");
        w.finish().expect("finish");
    }
    out.into_inner()
}

#[test]
fn an_altered_input_breaks_the_chain_in_the_stream_too() {
    let bytes = simulate(6, 40_000_000_000);
    let log = ProcedureLog::from_bytes(&bytes).expect("valid log");
    // An injector input (its last byte is the `needle_attached` bool: flipping it keeps the
    // payload canonical) early in the file, before the first checkpoint.
    let victim = log
        .inputs
        .iter()
        .position(|(_, r)| {
            matches!(
                r.input,
                foramen_controller::Input::Event(foramen_controller::Event::Injector(_))
            )
        })
        .expect("an injector input") as u32;
    let forged = forge(&bytes, victim);
    let v = replay_stream(&forged).expect("structurally valid: every CRC was recomputed");
    assert!(
        matches!(
            v.chain,
            Err(ChainBreak::Checkpoint {
                checkpoint: 0,
                after_record: 0,
                ..
            })
        ),
        "{:?}",
        v.chain
    );
    let flog = ProcedureLog::from_bytes(&forged).expect("valid");
    assert_eq!(verify_chain(&flog), v.chain);
}
