//! A recording process killed with SIGKILL in the middle of a procedure loses at most its open
//! chunk, and `foramen log recover` salvages the rest into a valid, indexed log (issue: "If the
//! process is killed (SIGKILL) during a procedure, at most the last chunk is lost").
//!
//! The test drives the real binary:
//!
//! 1. `foramen simulate --seed 3 --pace 40 --log killed.mcap` (about 6 s of wall time for the
//!    ~230 s procedure) is killed with SIGKILL once its file has grown past [`KILL_AFTER_BYTES`].
//! 2. `foramen simulate --seed 3 --log ref.mcap` then runs to completion (the reference) while
//!    the killed file is examined. Both runs are bound by `fsync` (one per 100 ms of procedure
//!    time), not by the CPU; the reference starts only after the kill because a concurrent one
//!    slows the paced run's fsyncs and lets its recorder queue fall seconds behind.
//! 3. The killed file must be refused by the reader with an error (not a panic); `foramen log
//!    recover` must turn it into a log that reads, whose inputs, commands and traces are exact
//!    prefixes of the reference's (raw payload bytes, log times and sequences), whose hash-chain
//!    checkpoints still verify, and that replays bit-exactly (up to the outputs of its very
//!    last input, see [`replay_of_the_recovered_prefix`]).
//!
//! **The loss bound.** The recorder's writer thread closes the open MCAP chunk (which also
//! writes its message indexes) and flushes the file every 100 ms of procedure time and whenever
//! the chunk passes [`CHUNK_SIZE`]. The mcap writer streams an open chunk to the file behind a
//! placeholder header (length `!0`) and only writes the real header when the chunk is closed,
//! so at any instant the bytes of the file are: complete, CRC-valid records, then at most one
//! incomplete tail, which is either
//!
//! * the open chunk (placeholder header plus part of its content): at most the 9-byte record
//!   prefix, the 40-byte chunk header and `CHUNK_SIZE` plus one message record of content (a
//!   chunk is closed before the first message written *after* it exceeded `CHUNK_SIZE`); or
//! * part of the message indexes of the chunk just closed (16 bytes per message of that chunk,
//!   far less than the chunk itself).
//!
//! Hence the bytes after the last intact record (`RecoverReport::lost_bytes`) are at most
//! `CHUNK_SIZE + CHUNK_OVERHEAD + largest message record`, which is what the test asserts.
//! What is *not* in the file at all when the process dies (records still in the recorder's
//! queue or in its 64 KiB `BufWriter`) is not counted by `lost_bytes`; the test prints how far
//! the recovered log lags behind the simulated time reached at the kill, for information only
//! (it depends on scheduling and on the speed of `fsync`).

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use foramen_logs::ProcedureLog;
use foramen_logs::chain::CHECKPOINT_EVERY;
use foramen_logs::reader::{RawMessage, ReadError};
use foramen_logs::recover::recover;
use foramen_logs::writer::CHUNK_SIZE;

const BIN: &str = env!("CARGO_BIN_EXE_foramen");

/// Kill once the file is this large: past the first hash-chain checkpoint (every
/// [`CHECKPOINT_EVERY`] input records, about 1.15 MB into this procedure), so that the
/// recovered log has a checkpoint to prove its prefix with.
const KILL_AFTER_BYTES: u64 = 2 * 1024 * 1024;
/// How long to wait for the paced run's file to reach [`KILL_AFTER_BYTES`].
const GROW_TIMEOUT: Duration = Duration::from_secs(30);
/// How long the reference run may take (it is fsync-bound: ~8 s on a quiet machine).
const REFERENCE_TIMEOUT: Duration = Duration::from_secs(180);
/// The pace of the killed run (times real time).
const PACE: f64 = 40.0;
/// Chunk record framing: opcode (1) + record length (8) + chunk header: start and end times
/// (8 + 8), uncompressed size (8), uncompressed CRC (4), compression name (4 + 0 bytes for
/// "none"), records length (8).
const CHUNK_OVERHEAD: u64 = 9 + 8 + 8 + 8 + 4 + 4 + 8;
/// Message record framing: opcode (1) + record length (8) + channel id (2) + sequence (4) +
/// log time (8) + publish time (8).
const MESSAGE_OVERHEAD: u64 = 1 + 8 + 2 + 4 + 8 + 8;

/// A scratch directory under the system temp dir, removed on drop (also when a check fails).
struct Scratch(PathBuf);

impl Scratch {
    fn new() -> Self {
        let nanos = SystemTime::now().duration_since(UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let dir = std::env::temp_dir().join(format!("foramen-kill-recording-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("create scratch dir");
        Self(dir)
    }
    fn path(&self, name: &str) -> PathBuf {
        self.0.join(name)
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

/// A child process that is killed and reaped on drop if the test fails before it ends.
struct Proc(Option<Child>);

impl Proc {
    fn spawn(args: &[&str], dir: &Path) -> Self {
        let child = Command::new(BIN)
            .args(args)
            .current_dir(dir)
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("spawn {BIN} {args:?}: {e}"));
        Self(Some(child))
    }
    fn child(&mut self) -> &mut Child {
        self.0.as_mut().expect("child not yet taken")
    }
    /// Waits for the process to end (killing it after `timeout`) and returns its output.
    fn wait(mut self, timeout: Duration) -> Output {
        let start = Instant::now();
        loop {
            match self.child().try_wait().expect("try_wait") {
                Some(_) => break,
                None if start.elapsed() > timeout => {
                    let _ = self.child().kill();
                    let out = self.0.take().expect("child").wait_with_output();
                    panic!("process did not finish within {timeout:?}: {out:?}");
                }
                None => std::thread::sleep(Duration::from_millis(50)),
            }
        }
        self.0
            .take()
            .expect("child")
            .wait_with_output()
            .expect("collect output")
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if let Some(mut c) = self.0.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

fn run(args: &[&str], dir: &Path) -> (Option<i32>, String) {
    let out = Command::new(BIN)
        .args(args)
        .current_dir(dir)
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("run {BIN} {args:?}: {e}"));
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.code(), text)
}

fn file_len(p: &Path) -> u64 {
    std::fs::metadata(p).map_or(0, |m| m.len())
}

/// Asserts that `got` is a prefix of `reference`, message by message (channel, sequence, log
/// time and raw payload bytes), and that the decoded records agree too.
fn assert_prefix<T: PartialEq + std::fmt::Debug>(what: &str, got: &[(RawMessage, T)], reference: &[(RawMessage, T)]) {
    assert!(
        got.len() <= reference.len(),
        "{what}: recovered log has {} records, the reference only {}",
        got.len(),
        reference.len()
    );
    for (i, ((gm, gr), (rm, rr))) in got.iter().zip(reference).enumerate() {
        assert!(
            gm == rm && gr == rr,
            "{what} {i} differs from the reference:\n  recovered: {gm:?} {gr:?}\n  reference: {rm:?} {rr:?}"
        );
    }
}

#[test]
fn sigkill_loses_at_most_the_open_chunk() {
    let t0 = Instant::now();
    let dir = Scratch::new();
    let (ref_path, killed, recovered) = (
        dir.path("ref.mcap"),
        dir.path("killed.mcap"),
        dir.path("recovered.mcap"),
    );

    // 1. The paced run is killed once its file has grown past KILL_AFTER_BYTES.
    let pace = PACE.to_string();
    let mut victim = Proc::spawn(
        &[
            "simulate",
            "--registration",
            "perfect",
            "--seed",
            "3",
            "--pace",
            &pace,
            "--log",
            "killed.mcap",
        ],
        &dir.0,
    );
    let started = Instant::now();
    loop {
        if file_len(&killed) > KILL_AFTER_BYTES {
            break;
        }
        if let Some(status) = victim.child().try_wait().expect("try_wait") {
            panic!(
                "the paced run ended ({status}) before its log reached {KILL_AFTER_BYTES} bytes ({} bytes)",
                file_len(&killed)
            );
        }
        assert!(
            started.elapsed() < GROW_TIMEOUT,
            "the paced run's log did not reach {KILL_AFTER_BYTES} bytes within {GROW_TIMEOUT:?} ({} bytes)",
            file_len(&killed)
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    let kill_wall = started.elapsed();
    victim.child().kill().expect("SIGKILL the recording process");
    let status = victim.child().wait().expect("reap the killed process");
    victim.0 = None;
    assert!(!status.success(), "the killed process reports failure: {status}");
    #[cfg(unix)]
    {
        use std::os::unix::process::ExitStatusExt;
        assert_eq!(status.signal(), Some(9), "the process died of SIGKILL: {status}");
    }
    // 2. The reference runs to completion in the background (started only now, so that its
    // fsyncs do not slow the killed run's writer thread down).
    let reference_run = Proc::spawn(
        &[
            "simulate",
            "--registration",
            "perfect",
            "--seed",
            "3",
            "--log",
            "ref.mcap",
        ],
        &dir.0,
    );
    let killed_bytes = std::fs::read(&killed).expect("read the killed file");
    assert!(killed_bytes.len() as u64 > KILL_AFTER_BYTES);

    // 3. The killed file is refused with a clear error, not a panic.
    let err = match std::panic::catch_unwind(|| ProcedureLog::open(&killed)) {
        Ok(Ok(_)) => panic!("a killed recording has no summary or footer: it must not read as complete"),
        Ok(Err(e)) => e,
        Err(_) => panic!("ProcedureLog::open panicked on a truncated file"),
    };
    assert!(
        matches!(err, ReadError::Corrupt { .. }),
        "a truncated file is reported as corrupt: {err:?}"
    );
    let message = err.to_string();
    assert!(message.contains("byte offset"), "the error names where: {message}");

    // 4. `foramen log recover` salvages it and says what was lost.
    let (code, out) = run(&["log", "recover", "killed.mcap", "recovered.mcap"], &dir.0);
    assert_eq!(code, Some(0), "log recover succeeds:\n{out}");
    assert!(
        out.contains("lost:") && out.contains("bytes after the last intact record"),
        "{out}"
    );
    // The library gives the same report and the same bytes (recovery is deterministic).
    let mut mem = Cursor::new(Vec::new());
    let report = recover(&killed_bytes, &mut mem).expect("recover in memory");
    assert_eq!(
        mem.into_inner(),
        std::fs::read(&recovered).expect("read recovered"),
        "the CLI and the library recover the same bytes"
    );
    assert!(
        out.contains(&format!("lost: {} of {} bytes", report.lost_bytes, report.source_bytes)),
        "the CLI reports the library's loss ({report:?}):\n{out}"
    );
    assert_eq!(report.source_bytes, killed_bytes.len() as u64);
    assert!(
        report.stopped_by.is_some(),
        "the scan of a killed file stops somewhere: {report:?}"
    );

    let rec = ProcedureLog::open(&recovered).unwrap_or_else(|e| panic!("the recovered log reads: {e}"));
    let md = rec
        .metadata
        .get("foramen.recovered")
        .unwrap_or_else(|| panic!("foramen.recovered metadata: {:?}", rec.metadata.keys()));
    assert_eq!(md.get("lost_bytes"), Some(&report.lost_bytes.to_string()), "{md:?}");
    assert_eq!(md.get("source_bytes"), Some(&report.source_bytes.to_string()), "{md:?}");
    assert!(md.contains_key("source_sha256"), "{md:?}");
    assert!(
        rec.metadata.contains_key("foramen.provenance"),
        "provenance survives recovery"
    );
    assert!(
        !rec.metadata.contains_key("foramen.chain"),
        "a recovered log has no final chain head"
    );

    // 5. The reference must be complete before the prefixes can be compared.
    let reference_out = reference_run.wait(REFERENCE_TIMEOUT);
    let reference_text = String::from_utf8_lossy(&reference_out.stdout);
    assert!(
        reference_out.status.success(),
        "reference run: {}\n{}",
        reference_text,
        String::from_utf8_lossy(&reference_out.stderr)
    );
    assert!(reference_text.contains("replay: BIT-EXACT"), "{reference_text}");
    let reference = ProcedureLog::open(&ref_path).expect("the reference log reads");

    assert!(
        rec.inputs.len() as u64 > CHECKPOINT_EVERY,
        "the kill came after the first checkpoint ({} inputs kept)",
        rec.inputs.len()
    );
    assert!(
        rec.inputs.len() < reference.inputs.len(),
        "the kill came before the end"
    );
    assert_eq!(rec.config, reference.config);
    assert_eq!(rec.channels, reference.channels, "channel ids survive recovery");
    assert_prefix("input", &rec.inputs, &reference.inputs);
    assert_prefix("command", &rec.commands, &reference.commands);
    assert_prefix("trace", &rec.traces, &reference.traces);
    assert_eq!(rec.digests[..], reference.digests[..rec.digests.len()], "digest prefix");
    assert_eq!(
        rec.checkpoints[..],
        reference.checkpoints[..rec.checkpoints.len()],
        "checkpoint prefix"
    );
    assert_eq!(
        rec.chain_messages[..],
        reference.chain_messages[..rec.chain_messages.len()],
        "chained-record prefix"
    );
    // Outputs of an input are recorded after it and before the next input, so nothing after
    // the last kept input's outputs can be in the file.
    let last_input = rec.inputs.last().expect("inputs kept").1.index;
    for (_, c) in &rec.commands {
        assert!(c.input_index <= last_input);
    }
    for (_, t) in &rec.traces {
        assert!(t.input_index <= last_input);
    }

    // The loss bound.
    let largest_message = reference
        .chain_messages
        .iter()
        .chain(reference.inputs.iter().map(|(m, _)| m))
        .chain(reference.commands.iter().map(|(m, _)| m))
        .chain(reference.traces.iter().map(|(m, _)| m))
        .map(|m| m.payload.len() as u64)
        .max()
        .unwrap_or(0)
        + MESSAGE_OVERHEAD;
    let bound = CHUNK_SIZE + CHUNK_OVERHEAD + largest_message;
    assert!(
        report.lost_bytes <= bound,
        "lost {} bytes after the last intact record; at most the open chunk ({bound} bytes) may be lost: {report:?}",
        report.lost_bytes
    );
    // How far recording lagged behind the procedure when it was killed (information only:
    // records still in the recorder's queue or BufWriter were never in the file). The wall time
    // since spawn includes process start-up, so this over-estimates the procedure time reached.
    let procedure_s_at_kill = kill_wall.as_secs_f64() * PACE;
    println!(
        "killed after {:.2} s wall (procedure time reached <= {procedure_s_at_kill:.1} s at pace {PACE}); \
         file {} bytes; recovered {} inputs up to t = {:.3} s; lost {} bytes (bound {bound}); stopped by: {}",
        kill_wall.as_secs_f64(),
        report.source_bytes,
        rec.inputs.len(),
        report.last_log_time as f64 * 1e-9,
        report.lost_bytes,
        report.stopped_by.as_deref().unwrap_or("-"),
    );

    // 6. verify: every CRC and payload valid, the chain proven up to the last checkpoint, and
    // no final head (a recovered log cannot have one). verify exits 2 (incomplete, not
    // altered) for that.
    let (code, out) = run(&["log", "verify", "recovered.mcap"], &dir.0);
    assert_eq!(code, Some(2), "verify reports a headless chain as incomplete:\n{out}");
    assert!(out.contains("INCOMPLETE"), "{out}");
    assert!(out.contains("every CRC and payload valid"), "{out}");
    let proven = (rec.chain_messages.len() as u64 / CHECKPOINT_EVERY) * CHECKPOINT_EVERY;
    assert!(
        out.contains(&format!(
            "no final head (truncated or recovered log); {proven} input records proven by checkpoints"
        )),
        "verify proves the prefix up to the last checkpoint ({proven} records):\n{out}"
    );

    // 7. Replay of the recovered prefix.
    replay_of_the_recovered_prefix(&rec, &dir.0);

    println!("kill_recording: {:.2} s", t0.elapsed().as_secs_f64());
}

/// A recovered log is a prefix of the procedure: replay must be bit-exact over every input
/// except possibly the last one kept. The kill may fall between an input and the records of its
/// outputs (commands, traces, state digest are written after the input), so the replayed
/// controller may produce a command or trace of that last input that the file no longer has;
/// any other divergence is a failure.
fn replay_of_the_recovered_prefix(rec: &ProcedureLog, dir: &Path) {
    let (last_msg, last_rec) = rec.inputs.last().expect("inputs kept");
    let last = last_rec.index;
    let report = foramen_logs::replay(rec);
    // What the file still holds of the last input's outputs (replay skips a missing digest,
    // and the CLI logs a digest only every 16th input and after inputs with traces).
    let kind = match &last_rec.input {
        foramen_controller::Input::Event(e) => format!("{e:?}").split('(').next().unwrap_or("?").to_string(),
        foramen_controller::Input::Timeout => "Timeout".into(),
    };
    let commands_of_last = rec.commands.iter().filter(|(_, c)| c.input_index == last).count();
    println!(
        "last kept input: {last} ({kind}, t = {:.3} s), {commands_of_last} of its commands kept; last digest kept: input {:?}",
        last_msg.log_time as f64 * 1e-9,
        rec.digests.last().map(|d| d.input_index)
    );
    if let Some(d) = &report.divergence {
        assert_eq!(
            d.input_index, last,
            "replay of a recovered log may only differ at its last input ({last}): {d:?}"
        );
        assert_eq!(
            d.expected, "<none>",
            "the log lacks the record, it does not contradict it: {d:?}"
        );
        // Every digest logged before the last input matched.
        let before_last = rec.digests.iter().map(|x| x.input_index).filter(|&i| i < last).max();
        assert_eq!(d.last_matching_digest, before_last, "{d:?}");
        println!(
            "replay of the recovered log: outputs of its last input {last} were cut off ({} record {})",
            d.stream, d.position
        );
    } else {
        println!(
            "replay of the recovered log: bit-exact over all {} inputs",
            report.inputs
        );
    }
    let (code, out) = run(&["replay", "recovered.mcap"], dir);
    match &report.divergence {
        None => assert!(out.contains("replay: BIT-EXACT"), "{out}"),
        Some(d) => assert!(
            out.contains(&format!("replay: DIVERGED at input {}", d.input_index)),
            "{out}"
        ),
    }
    // `foramen replay` also checks the chain: incomplete (no final head) but not altered, so a
    // bit-exact replay of the recovered prefix succeeds.
    assert!(out.contains("INCOMPLETE: no final head"), "{out}");
    if report.divergence.is_none() {
        assert_eq!(code, Some(0), "{out}");
    } else {
        assert_ne!(code, Some(0), "{out}");
    }
}
