//! Bit-exact replay: rebuild the controller from the logged configuration, feed every logged
//! input in logged order, and compare every output with the log, byte for byte.

use foramen_controller::Controller;

use crate::compare::output_encodes_to;
use crate::reader::ProcedureLog;
use crate::schema::{CommandRecord, TraceRecord};

/// Where a replay first differed from the log.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Divergence {
    /// The input whose outputs differ.
    pub input_index: u64,
    /// Its time (ns).
    pub log_time: u64,
    /// Which stream differed: `command`, `trace` or `digest`.
    pub stream: &'static str,
    /// Position of the record within that stream.
    pub position: u64,
    /// The logged record (debug form), or `<none>`.
    pub expected: String,
    /// The replayed record (debug form), or `<none>`.
    pub got: String,
    /// The last input after which the state digests still agreed.
    pub last_matching_digest: Option<u64>,
}

/// The verdict of a replay.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct ReplayReport {
    /// Inputs fed.
    pub inputs: u64,
    /// Commands compared.
    pub commands: u64,
    /// Traces compared.
    pub traces: u64,
    /// Digests compared.
    pub digests: u64,
    /// The first difference, if any.
    pub divergence: Option<Divergence>,
}

impl ReplayReport {
    /// True when every output matched bit for bit.
    #[must_use]
    pub fn is_exact(&self) -> bool {
        self.divergence.is_none()
    }
}

/// Replays a log. Never panics; a divergence is reported, not raised.
#[must_use]
pub fn replay(log: &ProcedureLog) -> ReplayReport {
    let mut c = Controller::new(log.config.clone());
    let (mut ci, mut ti, mut di) = (0usize, 0usize, 0usize);
    let mut report = ReplayReport {
        inputs: 0,
        commands: 0,
        traces: 0,
        digests: 0,
        divergence: None,
    };
    let mut last_digest_ok = None;
    for (msg, rec) in &log.inputs {
        let now = msg.log_time;
        let idx = rec.index;
        c.handle(now, &rec.input);
        report.inputs += 1;
        let diverge = |stream: &'static str, position: usize, expected: String, got: String| Divergence {
            input_index: idx,
            log_time: now,
            stream,
            position: position as u64,
            expected,
            got,
            last_matching_digest: last_digest_ok,
        };
        // Commands of this input.
        while let Some(cmd) = c.poll_command() {
            match log.commands.get(ci) {
                Some((m, _)) if output_encodes_to(idx, &cmd, &m.payload) => {
                    ci += 1;
                    report.commands += 1;
                }
                other => {
                    let expected = other.map_or("<none>".into(), |(_, e)| format!("{e:?}"));
                    let got = CommandRecord {
                        input_index: idx,
                        command: cmd,
                    };
                    report.divergence = Some(diverge("command", ci, expected, format!("{got:?}")));
                    return report;
                }
            }
        }
        if let Some((_, exp)) = log.commands.get(ci)
            && exp.input_index == idx
        {
            report.divergence = Some(diverge("command", ci, format!("{exp:?}"), "<none>".into()));
            return report;
        }
        while let Some(t) = c.poll_trace() {
            match log.traces.get(ti) {
                Some((m, _)) if output_encodes_to(idx, &t, &m.payload) => {
                    ti += 1;
                    report.traces += 1;
                }
                other => {
                    let expected = other.map_or("<none>".into(), |(_, e)| format!("{e:?}"));
                    let got = TraceRecord {
                        input_index: idx,
                        trace: t,
                    };
                    report.divergence = Some(diverge("trace", ti, expected, format!("{got:?}")));
                    return report;
                }
            }
        }
        if let Some((_, exp)) = log.traces.get(ti)
            && exp.input_index == idx
        {
            report.divergence = Some(diverge("trace", ti, format!("{exp:?}"), "<none>".into()));
            return report;
        }
        if let Some(d) = log.digests.get(di)
            && d.input_index == idx
        {
            let got = c.state_digest();
            if got != d.digest {
                report.divergence = Some(diverge(
                    "digest",
                    di,
                    format!("{:016x}", d.digest),
                    format!("{got:016x}"),
                ));
                return report;
            }
            last_digest_ok = Some(idx);
            di += 1;
            report.digests += 1;
        }
    }
    if ci < log.commands.len() || ti < log.traces.len() {
        let (stream, pos, expected) = if ci < log.commands.len() {
            ("command", ci, format!("{:?}", log.commands[ci].1))
        } else {
            ("trace", ti, format!("{:?}", log.traces[ti].1))
        };
        report.divergence = Some(Divergence {
            input_index: report.inputs,
            log_time: log.inputs.last().map_or(0, |(m, _)| m.log_time),
            stream,
            position: pos as u64,
            expected,
            got: "<none: the log has outputs after its last input>".into(),
            last_matching_digest: last_digest_ok,
        });
    }
    report
}
