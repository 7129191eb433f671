//! Throughput of the procedure log: recording and replay.
//!
//! Set-up (not timed): one default simulated procedure (`ScenarioConfig::default()`) is run with
//! a [`StepSink`] that writes every step through a [`LogWriter`] into memory, exactly as the
//! CLI's `LogSink` does through the threaded [`Recorder`] (input before it is handled; its
//! commands and traces after, and `state_digest()` after every 16th input and every input that
//! produced a trace). The sink also keeps the records, so that the
//! recording benchmarks can write the same stream again.
//!
//! Criterion benchmarks:
//!
//! * `record/log_writer_mem`: the whole procedure through a fresh `LogWriter` into a
//!   `Cursor<Vec<u8>>` (schema, metadata and summary included).
//! * `record/recorder_file_{never,every_flush}`: the first [`RECORDER_SLICE_NS`] of the
//!   procedure through the threaded `Recorder` into a temp file, from `Recorder::create` to
//!   `finish` (thread start, queue, writer thread, file writes, and with `EveryFlush` one
//!   `sync_data` per 100 ms of procedure time). A slice, because `EveryFlush` is fsync-bound.
//! * `replay/from_bytes` (read + chunk CRCs + canonical decode), `replay/replay` (pre-decoded
//!   log), `replay/from_bytes_and_replay`, and `replay/stream` (what `foramen replay` runs: one
//!   streaming pass that reads, checks CRCs, decodes canonically, verifies the hash chain and
//!   replays), per input.
//!
//! A custom pass (printed to stdout) gives one line each for recording, replay end to end and
//! replay alone, then breaks the replay time down: MCAP scan with CRCs only, payload decoding
//! (plain postcard vs the canonical decode → re-encode → compare the reader does), and within
//! `replay()`: controller steps, `state_digest()`, the comparison of every output with its
//! logged payload, and the rest (bookkeeping).
//!
//! Target (issue): replay ≥ 2 M events/s on one core.
//!
//! Run: `cargo bench --bench log_throughput -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;
use std::io::Cursor;
use std::path::PathBuf;
use std::time::{Duration, Instant};

use criterion::{Criterion, SamplingMode, Throughput};
use foramen_controller::config::ControllerConfig;
use foramen_controller::output::{Command, Trace};
use foramen_controller::{Controller, Input};
use foramen_logs::compare::output_encodes_to;
use foramen_logs::reader::{RawMessage, scan};
use foramen_logs::schema::{self, CommandRecord, DigestRecord, InputRecord, TraceRecord};
use foramen_logs::{Backpressure, FsyncPolicy, LogMeta, LogWriter, ProcedureLog, Recorder, RecorderOptions};
use foramen_sim::{Scenario, ScenarioConfig, StepSink};

/// Procedure time recorded by the `Recorder` benchmarks (ns).
const RECORDER_SLICE_NS: u64 = 20_000_000_000;
/// Inputs between state digests, as in `src/main.rs` (`DIGEST_EVERY`).
const DIGEST_EVERY: u64 = 16;
/// Repetitions of each timing in the custom pass (the minimum is reported).
const REPEATS: usize = 5;

/// One record of the procedure, in recording order.
#[derive(Clone)]
enum Rec {
    Input(u64, Box<Input>),
    Command(u64, u64, Box<Command>),
    Trace(u64, u64, Trace),
    Digest(u64, u64, u64),
}

impl Rec {
    fn time(&self) -> u64 {
        match self {
            Rec::Input(t, _) | Rec::Command(t, ..) | Rec::Trace(t, ..) | Rec::Digest(t, ..) => *t,
        }
    }
}

/// Writes every step through a `LogWriter` into memory (the CLI's `LogSink` pattern) and keeps
/// the records.
struct MemSink {
    writer: Option<LogWriter<Cursor<Vec<u8>>>>,
    records: Vec<Rec>,
    input_index: u64,
}

impl StepSink for MemSink {
    fn input(&mut self, now: u64, input: &Input) {
        let w = self.writer.as_mut().expect("writer");
        self.input_index = w.input(now, input).expect("in-memory write");
        self.records.push(Rec::Input(now, Box::new(input.clone())));
    }
    fn outputs(&mut self, now: u64, commands: &[Command], traces: &[Trace], controller: &Controller) {
        let w = self.writer.as_mut().expect("writer");
        let i = self.input_index;
        for c in commands {
            w.command(now, i, c).expect("in-memory write");
            self.records.push(Rec::Command(now, i, Box::new(c.clone())));
        }
        for t in traces {
            w.trace(now, i, t).expect("in-memory write");
            self.records.push(Rec::Trace(now, i, t.clone()));
        }
        // The CLI's rule (src/main.rs `LogSink::outputs`): a digest after every
        // DIGEST_EVERY-th input and after every input that produced a trace.
        if i.is_multiple_of(DIGEST_EVERY) || !traces.is_empty() {
            let d = controller.state_digest();
            w.digest(now, i, d).expect("in-memory write");
            self.records.push(Rec::Digest(now, i, d));
        }
    }
}

/// The simulated procedure, as records and as a finished log.
struct Procedure {
    config: ControllerConfig,
    meta: LogMeta,
    records: Vec<Rec>,
    bytes: Vec<u8>,
    log: ProcedureLog,
}

fn meta_for(cfg: &ScenarioConfig) -> LogMeta {
    let mut meta = LogMeta {
        software_version: env!("CARGO_PKG_VERSION").to_string(),
        git_commit: "bench".to_string(),
        ..LogMeta::default()
    };
    meta.seeds.insert("scenario".into(), cfg.seed.to_string());
    meta.extra.insert("scenario".into(), format!("{cfg:?}"));
    meta
}

fn simulate() -> Procedure {
    let cfg = ScenarioConfig::default();
    let meta = meta_for(&cfg);
    let mut scenario = Scenario::new(cfg);
    let config = scenario.controller.config().clone();
    let writer = LogWriter::new(Cursor::new(Vec::new()), &config, &meta).expect("in-memory log");
    scenario.sink = Some(Box::new(MemSink {
        writer: Some(writer),
        records: Vec::new(),
        input_index: 0,
    }));
    let outcome = scenario.run();
    let sink: Box<dyn std::any::Any> = scenario.sink.take().expect("sink");
    let mut sink = sink.downcast::<MemSink>().expect("our sink");
    let (summary, out) = sink.writer.take().expect("writer").finish().expect("finish");
    let bytes = out.into_inner();
    let log = ProcedureLog::from_bytes(&bytes).expect("the log reads back");
    let report = foramen_logs::replay(&log);
    assert!(report.is_exact(), "the bench log replays bit-exactly: {report:?}");
    // Writing the kept records again gives the same bytes (what the recording benches write).
    assert_eq!(write_mem(&config, &meta, &sink.records).0, bytes);
    println!(
        "procedure: {} inputs, {} commands, {} traces, {} records in all, final phase {:?}, {:.1} s simulated; \
         log {:.2} MB",
        summary.inputs,
        summary.commands,
        summary.traces,
        sink.records.len(),
        outcome.final_phase,
        outcome.end_time_ns as f64 * 1e-9,
        bytes.len() as f64 * 1e-6
    );
    Procedure {
        config,
        meta,
        records: sink.records,
        bytes,
        log,
    }
}

/// Writes records through a fresh `LogWriter` into memory; returns the bytes and the records
/// written.
fn write_mem(config: &ControllerConfig, meta: &LogMeta, records: &[Rec]) -> (Vec<u8>, u64) {
    let mut w = LogWriter::new(Cursor::new(Vec::with_capacity(32 << 20)), config, meta).expect("log");
    for r in records {
        match r {
            Rec::Input(t, i) => {
                w.input(*t, i).expect("write");
            }
            Rec::Command(t, i, c) => w.command(*t, *i, c).expect("write"),
            Rec::Trace(t, i, tr) => w.trace(*t, *i, tr).expect("write"),
            Rec::Digest(t, i, d) => w.digest(*t, *i, *d).expect("write"),
        }
    }
    let (_, out) = w.finish().expect("finish");
    (out.into_inner(), records.len() as u64)
}

/// Records through the threaded `Recorder` into `path`; returns the file size.
fn write_recorder(p: &Procedure, records: &[Rec], path: &PathBuf, fsync: FsyncPolicy) -> u64 {
    let options = RecorderOptions {
        fsync,
        backpressure: Backpressure::Block,
        ..RecorderOptions::default()
    };
    let mut r = Recorder::create(path, &p.config, &p.meta, options).expect("create");
    for rec in records {
        match rec {
            Rec::Input(t, i) => {
                r.record_input(*t, i).expect("record");
            }
            Rec::Command(t, i, c) => r.record_command(*t, *i, c).expect("record"),
            Rec::Trace(t, i, tr) => r.record_trace(*t, *i, tr).expect("record"),
            Rec::Digest(t, i, d) => r.record_digest(*t, *i, *d).expect("record"),
        }
    }
    r.finish().expect("finish");
    std::fs::metadata(path).map_or(0, |m| m.len())
}

fn slice(records: &[Rec]) -> &[Rec] {
    let n = records.partition_point(|r| r.time() <= RECORDER_SLICE_NS);
    &records[..n]
}

fn temp_log() -> PathBuf {
    std::env::temp_dir().join(format!("foramen-log-throughput-{}.mcap", std::process::id()))
}

fn bench_record(c: &mut Criterion, p: &Procedure) {
    let mut group = c.benchmark_group("record");
    group.sample_size(10).sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::ElementsAndBytes {
        elements: p.records.len() as u64,
        bytes: p.bytes.len() as u64,
    });
    group.bench_function("log_writer_mem", |b| {
        b.iter(|| black_box(write_mem(&p.config, &p.meta, black_box(&p.records))));
    });
    let part = slice(&p.records);
    let path = temp_log();
    let part_bytes = write_recorder(p, part, &path, FsyncPolicy::Never);
    group.throughput(Throughput::ElementsAndBytes {
        elements: part.len() as u64,
        bytes: part_bytes,
    });
    for (name, policy) in [
        ("recorder_file_never", FsyncPolicy::Never),
        ("recorder_file_every_flush", FsyncPolicy::EveryFlush),
    ] {
        group.bench_function(name, |b| {
            b.iter(|| black_box(write_recorder(p, part, &path, policy)));
        });
    }
    group.finish();
    let _ = std::fs::remove_file(&path);
}

fn bench_replay(c: &mut Criterion, p: &Procedure) {
    let mut group = c.benchmark_group("replay");
    group.sample_size(10).sampling_mode(SamplingMode::Flat);
    group.throughput(Throughput::Elements(p.log.inputs.len() as u64));
    group.bench_function("from_bytes", |b| {
        b.iter(|| black_box(ProcedureLog::from_bytes(black_box(&p.bytes)).expect("reads")));
    });
    group.bench_function("replay", |b| {
        b.iter(|| black_box(foramen_logs::replay(black_box(&p.log))));
    });
    group.bench_function("from_bytes_and_replay", |b| {
        b.iter(|| {
            let log = ProcedureLog::from_bytes(black_box(&p.bytes)).expect("reads");
            black_box(foramen_logs::replay(&log))
        });
    });
    // What `foramen replay` runs: read, CRCs, canonical decode, hash chain and replay in one
    // streaming pass.
    group.bench_function("stream", |b| {
        b.iter(|| black_box(foramen_logs::replay_stream(black_box(&p.bytes)).expect("reads")));
    });
    group.finish();
}

/// Minimum wall time of `f` over `repeats` runs.
fn best<T>(repeats: usize, mut f: impl FnMut() -> T) -> Duration {
    (0..repeats)
        .map(|_| {
            let t0 = Instant::now();
            black_box(f());
            t0.elapsed()
        })
        .min()
        .unwrap_or_default()
}

/// Feeds every logged input to a fresh controller and drains its queues (the controller's
/// share of `replay()`).
fn step_all(log: &ProcedureLog) -> usize {
    let mut c = Controller::new(log.config.clone());
    let mut n = 0;
    for (msg, rec) in &log.inputs {
        c.handle(msg.log_time, &rec.input);
        while let Some(cmd) = c.poll_command() {
            black_box(&cmd);
            n += 1;
        }
        while let Some(t) = c.poll_trace() {
            black_box(&t);
            n += 1;
        }
    }
    n
}

fn per_s(n: u64, d: Duration) -> f64 {
    n as f64 / d.as_secs_f64().max(1e-12)
}

fn ns_per(d: Duration, n: u64) -> f64 {
    d.as_secs_f64() * 1e9 / n.max(1) as f64
}

fn custom_pass(p: &Procedure, repeats: usize) {
    let n_rec = p.records.len() as u64;
    let n_in = p.log.inputs.len() as u64;
    let mb = p.bytes.len() as f64 * 1e-6;

    // Recording.
    let t = best(repeats, || write_mem(&p.config, &p.meta, &p.records));
    println!(
        "recording: {:.2} M records/s ({:.1} MB/s) — LogWriter into memory, {n_rec} records, {mb:.2} MB, {:.3} s",
        per_s(n_rec, t) * 1e-6,
        mb / t.as_secs_f64(),
        t.as_secs_f64()
    );
    let part = slice(&p.records);
    let path = temp_log();
    for (name, policy) in [("Never", FsyncPolicy::Never), ("EveryFlush", FsyncPolicy::EveryFlush)] {
        let mut size = 0;
        let t = best(repeats.min(3), || size = write_recorder(p, part, &path, policy));
        println!(
            "recording: {:.2} M records/s ({:.1} MB/s) — threaded Recorder to a temp file, FsyncPolicy::{name}, \
             first {:.0} s of the procedure ({} records, {:.2} MB, {:.3} s)",
            per_s(part.len() as u64, t) * 1e-6,
            size as f64 * 1e-6 / t.as_secs_f64(),
            RECORDER_SLICE_NS as f64 * 1e-9,
            part.len(),
            size as f64 * 1e-6,
            t.as_secs_f64()
        );
    }
    let _ = std::fs::remove_file(&path);

    // Replay, end to end and alone.
    let read = best(repeats, || ProcedureLog::from_bytes(&p.bytes).expect("reads"));
    let rep = best(repeats, || foramen_logs::replay(&p.log));
    let both = read + rep;
    println!(
        "replay: {:.3} M inputs/s (read+decode+replay) — {n_in} inputs in {:.3} s: from_bytes {:.3} s + replay {:.3} s",
        per_s(n_in, both) * 1e-6,
        both.as_secs_f64(),
        read.as_secs_f64(),
        rep.as_secs_f64()
    );
    println!(
        "replay only (pre-decoded): {:.3} M inputs/s ({:.0} ns per input; target 2 M/s = 500 ns)",
        per_s(n_in, rep) * 1e-6,
        ns_per(rep, n_in)
    );

    // Breakdown of from_bytes.
    println!(
        "in-memory sizes: Input {} B (as logged, plan and registration boxed: {} B), (RawMessage, InputRecord) {} B, (RawMessage, CommandRecord) {} B, \
         (RawMessage, TraceRecord) {} B; ProcedureLog vectors of this log: {:.1} MB",
        size_of::<Input>(),
        size_of::<schema::LoggedInput>(),
        size_of::<(RawMessage, InputRecord)>(),
        size_of::<(RawMessage, CommandRecord)>(),
        size_of::<(RawMessage, TraceRecord)>(),
        (p.log.inputs.len() * size_of::<(RawMessage, InputRecord)>()
            + p.log.commands.len() * size_of::<(RawMessage, CommandRecord)>()
            + p.log.traces.len() * size_of::<(RawMessage, TraceRecord)>()
            + p.log.chain_messages.len() * size_of::<RawMessage>()) as f64
            * 1e-6
    );
    let scan_t = best(repeats, || scan(&p.bytes, false, |_, _| {}).expect("scans"));
    let n_msgs: u64 = p.log.counts.values().sum();
    let payloads: Vec<(&str, Vec<&[u8]>)> = vec![
        (
            "input",
            p.log.inputs.iter().map(|(m, _)| m.payload.as_slice()).collect(),
        ),
        (
            "command",
            p.log.commands.iter().map(|(m, _)| m.payload.as_slice()).collect(),
        ),
        (
            "trace",
            p.log.traces.iter().map(|(m, _)| m.payload.as_slice()).collect(),
        ),
    ];
    let digest_payloads: Vec<Vec<u8>> = p.log.digests.iter().map(schema::encode::<DigestRecord>).collect();
    let mut plain = Duration::ZERO;
    let mut canonical = Duration::ZERO;
    let mut lines = Vec::new();
    for (name, ps) in &payloads {
        let (tp, tc) = match *name {
            "input" => (
                best(repeats, || {
                    ps.iter()
                        .map(|b| postcard::from_bytes::<InputRecord>(b).expect("decodes").index)
                        .sum::<u64>()
                }),
                best(repeats, || {
                    ps.iter()
                        .map(|b| schema::decode_canonical::<InputRecord>(b).expect("decodes").index)
                        .sum::<u64>()
                }),
            ),
            "command" => (
                best(repeats, || {
                    ps.iter()
                        .map(|b| postcard::from_bytes::<CommandRecord>(b).expect("decodes").input_index)
                        .sum::<u64>()
                }),
                best(repeats, || {
                    ps.iter()
                        .map(|b| {
                            schema::decode_canonical::<CommandRecord>(b)
                                .expect("decodes")
                                .input_index
                        })
                        .sum::<u64>()
                }),
            ),
            _ => (
                best(repeats, || {
                    ps.iter()
                        .map(|b| postcard::from_bytes::<TraceRecord>(b).expect("decodes").input_index)
                        .sum::<u64>()
                }),
                best(repeats, || {
                    ps.iter()
                        .map(|b| schema::decode_canonical::<TraceRecord>(b).expect("decodes").input_index)
                        .sum::<u64>()
                }),
            ),
        };
        let avg = ps.iter().map(|b| b.len()).sum::<usize>() as f64 / ps.len().max(1) as f64;
        lines.push(format!(
            "    {name:<8} {:>6} payloads, {avg:>6.1} B avg: postcard decode {:>7.1} ms, canonical (decode+re-encode+compare) {:>7.1} ms",
            ps.len(),
            tp.as_secs_f64() * 1e3,
            tc.as_secs_f64() * 1e3
        ));
        plain += tp;
        canonical += tc;
    }
    let td = best(repeats, || {
        digest_payloads
            .iter()
            .map(|b| schema::decode_canonical::<DigestRecord>(b).expect("decodes").digest)
            .fold(0u64, u64::wrapping_add)
    });
    lines.push(format!(
        "    digest   {:>6} payloads: canonical decode {:>7.1} ms",
        digest_payloads.len(),
        td.as_secs_f64() * 1e3
    ));
    canonical += td;
    println!(
        "from_bytes breakdown ({:.1} ms total, {n_msgs} messages): MCAP scan + chunk CRCs + record parse {:.1} ms; \
         canonical payload decode {:.1} ms (of which plain postcard decode {:.1} ms); the rest (payload copies into \
         RawMessage, chain_messages clones, Vec growth) ≈ {:.1} ms",
        read.as_secs_f64() * 1e3,
        scan_t.as_secs_f64() * 1e3,
        canonical.as_secs_f64() * 1e3,
        plain.as_secs_f64() * 1e3,
        (read.saturating_sub(scan_t + canonical)).as_secs_f64() * 1e3
    );
    for l in lines {
        println!("{l}");
    }
    // What collecting the decoded inputs into a growing Vec costs (the reader's Builder pushes
    // each (RawMessage, InputRecord) into a Vec without reserving).
    let grow = best(repeats, || {
        let mut v = Vec::new();
        for x in &p.log.inputs {
            v.push(x.clone());
        }
        v.len()
    });
    let reserved = best(repeats, || {
        let mut v = Vec::with_capacity(p.log.inputs.len());
        for x in &p.log.inputs {
            v.push(x.clone());
        }
        v.len()
    });
    println!(
        "    cloning the decoded inputs into a growing Vec {:.1} ms, into a pre-sized Vec {:.1} ms (the size of Input is the cost)",
        grow.as_secs_f64() * 1e3,
        reserved.as_secs_f64() * 1e3
    );

    // Breakdown of replay(): one instrumented pass that does what replay() does, timing each
    // part with Instant (the pass with the smallest total of REPEATS is kept).
    let split = (0..repeats.max(3))
        .map(|_| instrumented_replay(&p.log))
        .min_by_key(|s| s.total)
        .expect("repeats > 0");
    let timer_ns = {
        let k = 100_000u64;
        let t = best(repeats, || {
            for _ in 0..k {
                black_box(Instant::now());
            }
        });
        ns_per(t, k)
    };
    let pct = |d: Duration| d.as_secs_f64() / split.total.as_secs_f64() * 100.0;
    let n_out = split.outputs;
    println!(
        "replay() breakdown, instrumented pass ({:.1} ms, {:.0} ns/input; 4 Instant::now per input at {timer_ns:.0} ns each \
         are included): controller handle+drain {:.1} ms ({:.0} ns/input, {:.0}%); state_digest ×{} {:.1} ms ({:.0} ns/digest, \
         {:.0}%); {n_out} outputs compared with their logged payloads (encoding into a comparing postcard flavor) {:.1} ms \
         ({:.0} ns/output, {:.0}%); loop/bookkeeping/timers {:.1} ms ({:.0}%)",
        split.total.as_secs_f64() * 1e3,
        ns_per(split.total, n_in),
        split.step.as_secs_f64() * 1e3,
        ns_per(split.step, n_in),
        pct(split.step),
        split.digests,
        split.digest.as_secs_f64() * 1e3,
        ns_per(split.digest, split.digests),
        pct(split.digest),
        split.compare.as_secs_f64() * 1e3,
        ns_per(split.compare, n_out),
        pct(split.compare),
        split.other().as_secs_f64() * 1e3,
        pct(split.other()),
    );
    // The same parts measured without timers around them.
    let steps = best(repeats, || step_all(&p.log));
    let compare_all = best(repeats, || {
        p.log
            .commands
            .iter()
            .filter(|(m, r)| output_encodes_to(r.input_index, &r.command, &m.payload))
            .count()
            + p.log
                .traces
                .iter()
                .filter(|(m, r)| output_encodes_to(r.input_index, &r.trace, &m.payload))
                .count()
    });
    let digest_hot = {
        let mut c = Controller::new(p.log.config.clone());
        for (msg, rec) in &p.log.inputs[..p.log.inputs.len() / 2] {
            c.handle(msg.log_time, &rec.input);
            while c.poll_command().is_some() {}
            while c.poll_trace().is_some() {}
        }
        let k = 20_000u64;
        let t = best(repeats, || {
            (0..k).fold(0u64, |a, _| a.wrapping_add(black_box(&c).state_digest()))
        });
        ns_per(t, k)
    };
    println!(
        "  untimed: controller handle+drain of every input {:.1} ms ({:.0} ns/input => {:.2} M inputs/s with no logging \
         work at all); state_digest of one mid-procedure state {digest_hot:.0} ns/call; comparing the {n_out} decoded output \
         records with their payloads in one sweep {:.1} ms ({:.0} ns/output)",
        steps.as_secs_f64() * 1e3,
        ns_per(steps, n_in),
        per_s(n_in, steps) * 1e-6,
        compare_all.as_secs_f64() * 1e3,
        ns_per(compare_all, n_out),
    );
}

/// Where one replay pass spends its time.
struct Split {
    step: Duration,
    compare: Duration,
    digest: Duration,
    total: Duration,
    outputs: u64,
    digests: u64,
}

impl Split {
    fn other(&self) -> Duration {
        self.total.saturating_sub(self.step + self.compare + self.digest)
    }
}

/// `replay()` re-done with timers around its parts (same work: step, drain, compare every
/// output with its logged payload by encoding it into the comparing flavor, state digest and
/// compare).
fn instrumented_replay(log: &ProcedureLog) -> Split {
    let mut s = Split {
        step: Duration::ZERO,
        compare: Duration::ZERO,
        digest: Duration::ZERO,
        total: Duration::ZERO,
        outputs: 0,
        digests: 0,
    };
    let start = Instant::now();
    let mut c = Controller::new(log.config.clone());
    let (mut ci, mut ti, mut di) = (0usize, 0usize, 0usize);
    let mut commands = Vec::new();
    let mut traces = Vec::new();
    for (msg, rec) in &log.inputs {
        let idx = rec.index;
        let t0 = Instant::now();
        c.handle(msg.log_time, &rec.input);
        while let Some(cmd) = c.poll_command() {
            commands.push(cmd);
        }
        while let Some(t) = c.poll_trace() {
            traces.push(t);
        }
        let t1 = Instant::now();
        for command in commands.drain(..) {
            let logged = log.commands.get(ci).map(|(m, _)| m.payload.as_slice());
            assert!(
                logged.is_some_and(|b| output_encodes_to(idx, &command, b)),
                "the bench log replays exactly"
            );
            ci += 1;
            s.outputs += 1;
        }
        for trace in traces.drain(..) {
            let logged = log.traces.get(ti).map(|(m, _)| m.payload.as_slice());
            assert!(
                logged.is_some_and(|b| output_encodes_to(idx, &trace, b)),
                "the bench log replays exactly"
            );
            ti += 1;
            s.outputs += 1;
        }
        let t2 = Instant::now();
        if let Some(d) = log.digests.get(di)
            && d.input_index == idx
        {
            assert_eq!(c.state_digest(), d.digest);
            di += 1;
            s.digests += 1;
        }
        let t3 = Instant::now();
        s.step += t1 - t0;
        s.compare += t2 - t1;
        s.digest += t3 - t2;
    }
    s.total = start.elapsed();
    s
}

fn main() {
    // Under `cargo test --benches` (no `--bench` argument) run everything once, quickly.
    let bench_mode = std::env::args().any(|a| a == "--bench");
    let p = simulate();
    let mut criterion = Criterion::default().configure_from_args();
    bench_record(&mut criterion, &p);
    bench_replay(&mut criterion, &p);
    criterion.final_summary();
    custom_pass(&p, if bench_mode { REPEATS } else { 1 });
}
