//! Streaming replay and verification: one pass over the file, bounded memory.
//!
//! [`replay_stream`] validates every CRC, decodes and canonically re-checks every payload,
//! recomputes the hash chain (checkpoints and head), rebuilds the controller from the logged
//! configuration and replays every input as it is read, comparing each logged output with the
//! replayed one byte for byte. Nothing but the controller, a queue of the current input's
//! outputs is kept, so a 30-minute procedure replays in the memory of a
//! short one. [`crate::replay()`] does the same on an already decoded [`crate::ProcedureLog`].

use std::collections::VecDeque;

use foramen_controller::Controller;
use foramen_controller::output::{Command, Trace};
use mcap::records::Record;

use crate::chain::HashChain;
use crate::compare::{encodes_to, output_encodes_to};
use crate::inspect::ChainBreak;
use crate::reader::{ReadError, scan};
use crate::replay::{Divergence, ReplayReport};
use crate::schema::{
    self, ChainCheckpoint, Channel, CommandRecord, DecodeError, DigestRecord, InputRecord, PROFILE, TraceRecord,
};

/// The verdict of one streaming pass.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StreamVerdict {
    /// The replay comparison.
    pub replay: ReplayReport,
    /// The hash chain: records covered and head, or where it breaks.
    pub chain: Result<(u64, String), ChainBreak>,
    /// Messages read, all channels.
    pub messages: u64,
}

#[allow(clippy::large_enum_variant)] // a handful per input, in a reused queue
enum Produced {
    Command(Command),
    Trace(Trace),
}

struct State {
    /// The channel of each declared id, indexed by id (a lookup per message).
    channels: Vec<Option<Channel>>,
    controller: Option<Controller>,
    chain: HashChain,
    proven: u64,
    chain_break: Option<ChainBreak>,
    head: Option<(String, String)>,
    pending: VecDeque<Produced>,
    last_input: Option<(u64, u64)>,
    last_digest_ok: Option<u64>,
    report: ReplayReport,
    messages: u64,
    checkpoints: u64,
}

impl State {
    fn diverge(&mut self, stream: &'static str, position: u64, expected: String, got: String) {
        if self.report.divergence.is_none() {
            let (input_index, log_time) = self.last_input.unwrap_or((0, 0));
            self.report.divergence = Some(Divergence {
                input_index,
                log_time,
                stream,
                position,
                expected,
                got,
                last_matching_digest: self.last_digest_ok,
            });
        }
    }

    /// Outputs the replay produced that the log does not have, before the next input.
    fn expect_drained(&mut self) {
        if let Some(p) = self.pending.pop_front() {
            let (stream, position, got) = match &p {
                Produced::Command(c) => ("command", self.report.commands, format!("{c:?}")),
                Produced::Trace(t) => ("trace", self.report.traces, format!("{t:?}")),
            };
            self.diverge(stream, position, "<none>".into(), got);
        }
    }

    fn message(
        &mut self,
        c: Channel,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        payload: &[u8],
        offset: u64,
    ) -> Result<(), ReadError> {
        self.messages += 1;
        let bad = |source| ReadError::Payload {
            channel: c.topic().to_string(),
            sequence,
            offset,
            source,
        };
        if c.is_input() {
            self.chain.push(channel_id, sequence, log_time, payload);
        }
        let replaying = self.report.divergence.is_none();
        match c {
            Channel::Config => {
                let config = schema::decode_canonical(payload).map_err(bad)?;
                self.controller = Some(Controller::new(config));
            }
            Channel::Input => {
                // Decoded in place here rather than through `decode_canonical`: an input is
                // moved once instead of through three nested results.
                let rec: InputRecord = match postcard::from_bytes(payload) {
                    Ok(rec) => rec,
                    Err(e) => return Err(bad(DecodeError::Postcard(e))),
                };
                if !encodes_to(&rec, payload) {
                    return Err(bad(DecodeError::NotCanonical {
                        original: payload.len(),
                        reencoded: schema::encode(&rec).len(),
                    }));
                }
                if !replaying {
                    return Ok(());
                }
                self.expect_drained();
                let Some(ctl) = self.controller.as_mut() else {
                    return Err(ReadError::NoConfig);
                };
                self.last_input = Some((rec.index, log_time));
                ctl.handle(log_time, &rec.input);
                while let Some(cmd) = ctl.poll_command() {
                    self.pending.push_back(Produced::Command(cmd));
                }
                while let Some(t) = ctl.poll_trace() {
                    self.pending.push_back(Produced::Trace(t));
                }
                self.report.inputs += 1;
            }
            Channel::Image => {
                let _: schema::ImageRecord = schema::decode_canonical(payload).map_err(bad)?;
            }
            Channel::Command | Channel::Trace => {
                // The expected case first: the next output of the replay encodes to exactly these
                // bytes, which also proves them a valid, canonical record (so they need no
                // decoding). Anything else is decoded, checked and reported below.
                if replaying {
                    let index = self.last_input.map_or(u64::MAX, |(i, _)| i);
                    let matched = match (c, self.pending.front()) {
                        (Channel::Command, Some(Produced::Command(cmd))) => output_encodes_to(index, cmd, payload),
                        (Channel::Trace, Some(Produced::Trace(t))) => output_encodes_to(index, t, payload),
                        _ => false,
                    };
                    if matched {
                        self.pending.pop_front();
                        if c == Channel::Command {
                            self.report.commands += 1;
                        } else {
                            self.report.traces += 1;
                        }
                        return Ok(());
                    }
                }
                let logged_index;
                let logged_debug;
                if c == Channel::Command {
                    let r: CommandRecord = schema::decode_canonical(payload).map_err(bad)?;
                    logged_index = r.input_index;
                    logged_debug = move || format!("{r:?}");
                    if !replaying {
                        return Ok(());
                    }
                    let index = self.last_input.map_or(u64::MAX, |(i, _)| i);
                    match self.pending.front() {
                        Some(Produced::Command(cmd)) => {
                            if logged_index == index && output_encodes_to(index, cmd, payload) {
                                self.pending.pop_front();
                                self.report.commands += 1;
                            } else {
                                let got = CommandRecord {
                                    input_index: index,
                                    command: cmd.clone(),
                                };
                                self.diverge("command", self.report.commands, logged_debug(), format!("{got:?}"));
                            }
                        }
                        Some(Produced::Trace(t)) => {
                            let got = format!("{t:?}");
                            self.diverge("command", self.report.commands, logged_debug(), got);
                        }
                        None => self.diverge("command", self.report.commands, logged_debug(), "<none>".into()),
                    }
                } else {
                    let r: TraceRecord = schema::decode_canonical(payload).map_err(bad)?;
                    logged_index = r.input_index;
                    let logged_debug = move || format!("{r:?}");
                    if !replaying {
                        return Ok(());
                    }
                    let index = self.last_input.map_or(u64::MAX, |(i, _)| i);
                    match self.pending.front() {
                        Some(Produced::Trace(t)) => {
                            if logged_index == index && output_encodes_to(index, t, payload) {
                                self.pending.pop_front();
                                self.report.traces += 1;
                            } else {
                                let got = TraceRecord {
                                    input_index: index,
                                    trace: t.clone(),
                                };
                                self.diverge("trace", self.report.traces, logged_debug(), format!("{got:?}"));
                            }
                        }
                        Some(Produced::Command(cmd)) => {
                            let got = format!("{cmd:?}");
                            self.diverge("trace", self.report.traces, logged_debug(), got);
                        }
                        None => self.diverge("trace", self.report.traces, logged_debug(), "<none>".into()),
                    }
                }
            }
            Channel::Digest => {
                let d: DigestRecord = schema::decode_canonical(payload).map_err(bad)?;
                if !replaying {
                    return Ok(());
                }
                self.expect_drained();
                let index = self.last_input.map_or(u64::MAX, |(i, _)| i);
                let got = self.controller.as_ref().map_or(0, Controller::state_digest);
                if d.input_index == index && d.digest == got {
                    self.last_digest_ok = Some(index);
                    self.report.digests += 1;
                } else {
                    self.diverge(
                        "digest",
                        self.report.digests,
                        format!("input {} {:016x}", d.input_index, d.digest),
                        format!("input {index} {got:016x}"),
                    );
                }
            }
            Channel::Chain => {
                let cp: ChainCheckpoint = schema::decode_canonical(payload).map_err(bad)?;
                self.checkpoints += 1;
                if self.chain_break.is_none() {
                    if cp.count == self.chain.count() && cp.head == self.chain.head() {
                        self.proven = cp.count;
                    } else {
                        let k = (cp.count / crate::chain::CHECKPOINT_EVERY).saturating_sub(1) as usize;
                        self.chain_break = Some(ChainBreak::Checkpoint {
                            checkpoint: k,
                            after_record: self.proven,
                            at_record: cp.count,
                        });
                    }
                }
            }
        }
        Ok(())
    }
}

/// Replays and verifies a log in one pass (see the module docs). Structural damage and bad
/// payloads are errors; a replay difference or a chain break is part of the verdict.
pub fn replay_stream(bytes: &[u8]) -> Result<StreamVerdict, ReadError> {
    let mut st = State {
        channels: Vec::new(),
        controller: None,
        chain: HashChain::new(),
        proven: 0,
        chain_break: None,
        head: None,
        pending: VecDeque::new(),
        last_input: None,
        last_digest_ok: None,
        report: ReplayReport {
            inputs: 0,
            commands: 0,
            traces: 0,
            digests: 0,
            divergence: None,
        },
        messages: 0,
        checkpoints: 0,
    };
    let mut failure: Option<ReadError> = None;
    let result = scan(bytes, false, |record, offset| {
        if failure.is_some() {
            return;
        }
        let r = match record {
            Record::Header(h) if h.profile != PROFILE => Err(ReadError::Incompatible(format!(
                "profile {:?}, expected {PROFILE:?}",
                h.profile
            ))),
            Record::Schema { header, data } if data.as_ref() != schema::SCHEMA_SOURCE.as_bytes() => Err(
                ReadError::Incompatible(format!("schema {} differs from this build's", header.name)),
            ),
            Record::Channel(ch) => match Channel::from_topic(&ch.topic) {
                Some(c) => {
                    let id = usize::from(ch.id);
                    if st.channels.len() <= id {
                        st.channels.resize(id + 1, None);
                    }
                    st.channels[id] = Some(c);
                    Ok(())
                }
                None => Err(ReadError::Incompatible(format!("unknown channel {:?}", ch.topic))),
            },
            Record::Message { header, data } => {
                match st.channels.get(usize::from(header.channel_id)).copied().flatten() {
                    Some(c) => st.message(c, header.channel_id, header.sequence, header.log_time, &data, offset),
                    None => Err(ReadError::Corrupt {
                        offset,
                        channel: format!("channel {}", header.channel_id),
                        detail: "message on an undeclared channel".into(),
                    }),
                }
            }
            Record::Metadata(md) if md.name == "foramen.chain" => {
                st.head = Some((
                    md.metadata.get("head").cloned().unwrap_or_default(),
                    md.metadata.get("count").cloned().unwrap_or_default(),
                ));
                Ok(())
            }
            _ => Ok(()),
        };
        if let Err(e) = r {
            failure = Some(e);
        }
    });
    if let Some(e) = failure {
        return Err(e);
    }
    result.map_err(|(e, _)| e)?;
    if st.controller.is_none() {
        return Err(ReadError::NoConfig);
    }
    if st.report.divergence.is_none() {
        st.expect_drained();
    }
    let head = schema::hex(&st.chain.head());
    let due = st.chain.count() / crate::chain::CHECKPOINT_EVERY;
    if st.chain_break.is_none() && st.head.is_some() && st.checkpoints < due {
        // A complete file is missing a checkpoint that was due: one was removed.
        st.chain_break = Some(ChainBreak::Checkpoint {
            checkpoint: st.checkpoints as usize,
            after_record: st.proven,
            at_record: (st.checkpoints + 1) * crate::chain::CHECKPOINT_EVERY,
        });
    }
    let chain = match (st.chain_break.take(), st.head.take()) {
        (Some(b), _) => Err(b),
        (None, Some((h, n))) if h == head && n == st.chain.count().to_string() => Ok((st.chain.count(), head)),
        (None, Some(_)) => Err(ChainBreak::Head {
            after_record: st.proven,
        }),
        (None, None) => Err(ChainBreak::MissingHead { proven: st.proven }),
    };
    Ok(StreamVerdict {
        replay: st.report,
        chain,
        messages: st.messages,
    })
}
