//! Looking at a procedure log: summary, phase timeline, guard events, and the hash-chain check.

use std::fmt::Write as _;

use foramen_controller::output::{Decision, Trace};

use crate::chain::{CHECKPOINT_EVERY, HashChain};
use crate::reader::ProcedureLog;
use crate::schema::{self, Channel};

/// Where the hash chain broke.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum ChainBreak {
    /// A checkpoint does not match the recomputed chain: the tampering is in input records
    /// `after_record..=at_record` (0-based, over the config, input and image channels).
    Checkpoint {
        /// Index of the checkpoint.
        checkpoint: usize,
        /// First record not yet proven intact.
        after_record: u64,
        /// The checkpoint's record count.
        at_record: u64,
    },
    /// The final head in `foramen.chain` does not match: the tampering is after the last good
    /// checkpoint.
    Head {
        /// First record not proven intact.
        after_record: u64,
    },
    /// The log has no `foramen.chain` metadata (truncated or recovered file).
    MissingHead {
        /// Records proven by checkpoints.
        proven: u64,
    },
}

/// Recomputes the chain and compares it with every checkpoint and the head.
pub fn verify_chain(log: &ProcedureLog) -> Result<(u64, String), ChainBreak> {
    let mut chain = HashChain::new();
    let mut cps = log.checkpoints.iter().enumerate();
    let mut proven = 0u64;
    for m in &log.chain_messages {
        chain.push(m.channel_id, m.sequence, m.log_time, &m.payload);
        if chain.checkpoint_due() {
            match cps.next() {
                Some((_, cp)) if cp.count == chain.count() && cp.head == chain.head() => proven = cp.count,
                Some((k, _)) => {
                    return Err(ChainBreak::Checkpoint {
                        checkpoint: k,
                        after_record: proven,
                        at_record: chain.count(),
                    });
                }
                // No checkpoint where one is due. In a complete file (it has its final head) a
                // checkpoint was removed; in an incomplete one it was lost with the open chunk.
                None if log.metadata.contains_key("foramen.chain") => {
                    return Err(ChainBreak::Checkpoint {
                        checkpoint: (chain.count() / CHECKPOINT_EVERY) as usize - 1,
                        after_record: proven,
                        at_record: chain.count(),
                    });
                }
                None => {}
            }
        }
    }
    let head = schema::hex(&chain.head());
    match log.metadata.get("foramen.chain") {
        Some(md) => {
            let ok = md.get("head") == Some(&head) && md.get("count") == Some(&chain.count().to_string());
            if ok {
                Ok((chain.count(), head))
            } else {
                Err(ChainBreak::Head { after_record: proven })
            }
        }
        None => Err(ChainBreak::MissingHead { proven }),
    }
}

/// A human-readable description of a log: channels, counts, time span, provenance, phase
/// timeline and every guard event with its numbers.
#[must_use]
pub fn describe(log: &ProcedureLog) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "library: {}", log.library);
    if let Some(p) = log.metadata.get("foramen.provenance") {
        for (k, v) in p {
            let _ = writeln!(s, "  {k}: {v}");
        }
    }
    let _ = writeln!(s, "channels:");
    for c in Channel::ALL {
        let _ = writeln!(
            s,
            "  {:<18} {:>9} messages",
            c.topic(),
            log.counts.get(&c).copied().unwrap_or(0)
        );
    }
    let first = log.inputs.first().map_or(0, |(m, _)| m.log_time);
    let last = log.inputs.last().map_or(0, |(m, _)| m.log_time);
    let _ = writeln!(
        s,
        "time span: {:.3} s .. {:.3} s ({:.3} s)",
        first as f64 * 1e-9,
        last as f64 * 1e-9,
        last.saturating_sub(first) as f64 * 1e-9
    );
    let _ = writeln!(
        s,
        "attachments: {}",
        log.attachments
            .iter()
            .map(|a| a.0.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    );
    let _ = writeln!(s, "phase timeline:");
    for (_, t) in &log.traces {
        if let Trace::Transition {
            time_ns,
            from,
            to,
            cause,
        } = &t.trace
        {
            let _ = writeln!(
                s,
                "  {:>10.3} s  {from:?} -> {to:?}  ({cause:?})",
                *time_ns as f64 * 1e-9
            );
        }
    }
    let _ = writeln!(s, "guard events (decision, hazard, quantity, value, threshold):");
    let mut n = 0usize;
    for (_, t) in &log.traces {
        match &t.trace {
            Trace::Guard { time_ns, record } if record.decision != Decision::Pass => {
                n += 1;
                let _ = writeln!(
                    s,
                    "  {:>10.3} s  {:?} {:?} {:?}[{}] value {:.6} threshold {:.6}",
                    *time_ns as f64 * 1e-9,
                    record.decision,
                    record.hazard,
                    record.quantity,
                    record.index,
                    record.value,
                    record.threshold
                );
            }
            Trace::InputRejected { time_ns, fault } => {
                let _ = writeln!(s, "  {:>10.3} s  input rejected: {fault:?}", *time_ns as f64 * 1e-9);
            }
            Trace::PlanRejected {
                time_ns,
                target,
                check,
                value,
                threshold,
            } => {
                let _ = writeln!(
                    s,
                    "  {:>10.3} s  plan rejected: target {target} {check:?} value {value} threshold {threshold}",
                    *time_ns as f64 * 1e-9
                );
            }
            Trace::RegistrationRejected {
                time_ns,
                check,
                index,
                value,
                threshold,
            } => {
                let _ = writeln!(
                    s,
                    "  {:>10.3} s  registration rejected: {check:?}[{index}] value {value} threshold {threshold}",
                    *time_ns as f64 * 1e-9
                );
            }
            _ => {}
        }
    }
    if n == 0 {
        let _ = writeln!(s, "  (none other than the above)");
    }
    s
}
