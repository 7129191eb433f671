//! The procedure log round-trips: every record written through [`LogWriter`] reads back
//! byte-identical, in order, with its log time; the file is deterministic; the hash chain
//! verifies; and a simulated procedure replays bit-exactly, while a one-ulp edit of one logged
//! command is reported as a divergence at exactly that input.
//!
//! Run: `cargo test -p foramen-logs --test roundtrip`. Case counts: `PROPTEST_CASES=N` overrides
//! the default of the generator test.

mod common;

use common::{Edits, Step, enc, rebuild, simulate, step, write_steps};
use foramen_controller::config::ControllerConfig;
use foramen_controller::event::{ImageKind, Operator, RobotMode};
use foramen_controller::output::{
    Cause, Command, Decision, Hazard, InputFault, PlanCheck, Quantity, RegistrationCheck, StopCause, Trace,
};
use foramen_controller::{Input, PhaseKind};
use foramen_logs::chain::CHECKPOINT_EVERY;
use foramen_logs::inspect::verify_chain;
use foramen_logs::schema::{Channel, InputRecord, PixelFormat, logged_input};
use foramen_logs::writer::LIBRARY;
use foramen_logs::{ProcedureLog, replay};
use proptest::prelude::*;
use proptest::test_runner::FileFailurePersistence;

const MINUTE_NS: u64 = 60 * common::S;

/// Checks that `bytes` decode to exactly `steps`, byte for byte and in order.
fn check_roundtrip(steps: &[Step], bytes: &[u8], summary: &foramen_logs::LogSummary) -> Result<(), TestCaseError> {
    let log = ProcedureLog::from_bytes(bytes).map_err(|e| TestCaseError::fail(format!("read back: {e}")))?;
    prop_assert_eq!(&log.library, LIBRARY);
    prop_assert_eq!(&log.config, &ControllerConfig::ur10());
    prop_assert_eq!(enc(&log.config), enc(&ControllerConfig::ur10()));
    prop_assert!(log.metadata.contains_key("foramen.provenance"));
    prop_assert_eq!(log.attachments.len(), 1);

    // Inputs: index, sequence, time and payload.
    prop_assert_eq!(log.inputs.len(), steps.len());
    for (k, (s, (m, rec))) in steps.iter().zip(&log.inputs).enumerate() {
        // The record as the log keeps it (plan and registration boxed) encodes to the same
        // bytes as the controller's inline input that the writer was given.
        let want = enc(&InputRecord {
            index: k as u64,
            input: logged_input(&s.input),
        });
        prop_assert_eq!(rec.index, k as u64);
        prop_assert_eq!(m.sequence, k as u32);
        prop_assert_eq!(m.log_time, s.now, "input {} log_time", k);
        prop_assert_eq!(log.channels.get(&m.channel_id), Some(&Channel::Input));
        prop_assert_eq!(&m.payload, &want, "input {} raw payload", k);
        prop_assert_eq!(enc(rec), want, "input {} decoded", k);
    }

    // Commands, traces, digests, images: the flattened streams in write order.
    let commands: Vec<_> = steps
        .iter()
        .enumerate()
        .flat_map(|(k, s)| s.commands.iter().map(move |c| (k as u64, s.now, c)))
        .collect();
    prop_assert_eq!(log.commands.len(), commands.len());
    for (n, ((k, now, c), (m, rec))) in commands.iter().zip(&log.commands).enumerate() {
        prop_assert_eq!(rec.input_index, *k);
        prop_assert_eq!(m.log_time, *now);
        prop_assert_eq!(m.sequence, n as u32);
        prop_assert_eq!(enc(&rec.command), enc(*c), "command {}", n);
        prop_assert_eq!(&m.payload, &enc(rec));
    }
    let traces: Vec<_> = steps
        .iter()
        .enumerate()
        .flat_map(|(k, s)| s.traces.iter().map(move |t| (k as u64, s.now, t)))
        .collect();
    prop_assert_eq!(log.traces.len(), traces.len());
    for (n, ((k, now, t), (m, rec))) in traces.iter().zip(&log.traces).enumerate() {
        prop_assert_eq!(rec.input_index, *k);
        prop_assert_eq!(m.log_time, *now);
        prop_assert_eq!(m.sequence, n as u32);
        prop_assert_eq!(enc(&rec.trace), enc(*t), "trace {}", n);
        prop_assert_eq!(&m.payload, &enc(rec));
    }
    let digests: Vec<_> = steps
        .iter()
        .enumerate()
        .filter_map(|(k, s)| s.digest.map(|d| (k as u64, d)))
        .collect();
    prop_assert_eq!(
        log.digests
            .iter()
            .map(|d| (d.input_index, d.digest))
            .collect::<Vec<_>>(),
        digests
    );
    let images: Vec<_> = steps.iter().filter_map(|s| s.image.as_ref()).collect();
    prop_assert_eq!(log.images.len(), images.len());
    for (got, want) in log.images.iter().zip(&images) {
        prop_assert_eq!(enc(got), enc(*want));
    }

    // Counts and the hash chain (config + inputs + images).
    let chained = 1 + steps.len() as u64 + images.len() as u64;
    prop_assert_eq!(log.chain_messages.len() as u64, chained);
    prop_assert_eq!(summary.inputs, steps.len() as u64);
    prop_assert_eq!(summary.commands, commands.len() as u64);
    prop_assert_eq!(summary.traces, traces.len() as u64);
    prop_assert_eq!(summary.chain_count, chained);
    prop_assert_eq!(log.checkpoints.len() as u64, chained / CHECKPOINT_EVERY);
    match verify_chain(&log) {
        Ok((count, head)) => {
            prop_assert_eq!(count, chained);
            prop_assert_eq!(&head, &summary.chain_head);
        }
        Err(e) => return Err(TestCaseError::fail(format!("chain does not verify: {e:?}"))),
    }
    Ok(())
}

proptest! {
    #![proptest_config(ProptestConfig {
        cases: 96,
        failure_persistence: Some(Box::new(FileFailurePersistence::Direct(
            "tests/proptest-regressions/roundtrip.txt"
        ))),
        ..ProptestConfig::default()
    })]

    /// Arbitrary inputs, commands, traces, digests and images round-trip byte for byte, and the
    /// same calls give the same file.
    #[test]
    fn arbitrary_records_roundtrip(steps in prop::collection::vec(step(), 0..40)) {
        let (bytes, summary) = write_steps(&steps);
        check_roundtrip(&steps, &bytes, &summary)?;
        let (again, summary2) = write_steps(&steps);
        prop_assert!(again == bytes, "same inputs, different file ({} vs {} bytes)", again.len(), bytes.len());
        prop_assert_eq!(summary2, summary);
    }
}

/// The generators reach every variant of every small enum (a decoding trick finds them; this
/// pins the counts so that the trick silently finding fewer would fail).
#[test]
fn generators_cover_every_variant() {
    use common::variant_count as n;
    assert_eq!(n::<RobotMode>(), 4);
    assert_eq!(n::<ImageKind>(), 2);
    assert_eq!(n::<Operator>(), 6);
    assert_eq!(n::<foramen_controller::config::Side>(), 2);
    assert_eq!(n::<PhaseKind>(), 11);
    assert_eq!(n::<StopCause>(), 5);
    assert_eq!(n::<Cause>(), 5);
    assert_eq!(n::<Hazard>(), Hazard::ALL.len());
    assert_eq!(n::<Decision>(), 6);
    assert_eq!(n::<Quantity>(), 19);
    assert_eq!(n::<PlanCheck>(), 11);
    assert_eq!(n::<RegistrationCheck>(), 16);
    assert_eq!(n::<InputFault>(), 6);
    assert_eq!(n::<PixelFormat>(), 2);
    // Payload-carrying variants are found with every payload value.
    assert_eq!(common::small_values::<Operator>()[0].len(), 256); // ConfirmView(0..=255)
    assert_eq!(common::small_values::<Cause>()[1].len(), Hazard::ALL.len()); // Guard(h)
}

/// Enough inputs for checkpoints: they are written every `CHECKPOINT_EVERY` input records and
/// verify; the chain head matches the writer's summary.
#[test]
fn chain_checkpoints_roundtrip() {
    let n = 2 * CHECKPOINT_EVERY as usize + 10;
    let steps: Vec<Step> = (0..n)
        .map(|k| Step {
            now: k as u64 * 8 * common::MS,
            image: None,
            input: Input::Timeout,
            commands: if k % 100 == 0 {
                vec![Command::DetachNeedle]
            } else {
                vec![]
            },
            traces: if k % 333 == 0 {
                vec![Trace::Dropped { count: k as u32 }]
            } else {
                vec![]
            },
            digest: Some(k as u64),
        })
        .collect();
    let (bytes, summary) = write_steps(&steps);
    check_roundtrip(&steps, &bytes, &summary).unwrap();
    let log = ProcedureLog::from_bytes(&bytes).unwrap();
    assert_eq!(log.checkpoints.len(), 2);
    assert_eq!(log.checkpoints[0].count, CHECKPOINT_EVERY);
    assert_eq!(log.checkpoints[1].count, 2 * CHECKPOINT_EVERY);
}

/// Simulated procedures replay bit-exactly; rebuilding the decoded log gives the same bytes;
/// and a one-ulp change of one command (or one trace value, or one digest) is a divergence at
/// exactly that input and stream.
#[test]
fn simulated_procedures_replay_exactly_and_edits_diverge() {
    for seed in [1u64, 7, 42] {
        let bytes = simulate(seed, MINUTE_NS);
        let log = ProcedureLog::from_bytes(&bytes).expect("simulated log reads");
        let report = replay(&log);
        assert!(report.is_exact(), "seed {seed}: {:?}", report.divergence);
        assert_eq!(report.inputs, log.inputs.len() as u64);
        assert_eq!(report.commands, log.commands.len() as u64);
        assert_eq!(report.traces, log.traces.len() as u64);
        assert_eq!(report.digests, log.digests.len() as u64);
        assert_eq!(log.digests.len(), log.inputs.len(), "a digest after every input");
        let (count, _) = verify_chain(&log).expect("chain verifies");
        assert_eq!(count, 1 + log.inputs.len() as u64);

        // The reader keeps everything: rebuilding from it gives the identical file.
        assert!(
            rebuild(&log, &Edits::default()) == bytes,
            "seed {seed}: rebuilt log differs"
        );

        // One ulp in one joint velocity of the middle JointVelocity command.
        let velocities: Vec<usize> = (0..log.commands.len())
            .filter(|&i| matches!(log.commands[i].1.command, Command::JointVelocity { .. }))
            .collect();
        assert!(velocities.len() > 10, "seed {seed}: too few velocity commands");
        let at = velocities[velocities.len() / 2];
        let bump = |c: &mut foramen_logs::schema::CommandRecord| {
            if let Command::JointVelocity { qd, .. } = &mut c.command {
                qd[2] = f64::from_bits(qd[2].to_bits() + 1);
            }
        };
        let edited = rebuild(
            &log,
            &Edits {
                command: Some((at, &bump)),
                ..Edits::default()
            },
        );
        assert_ne!(edited, bytes);
        let edited_log = ProcedureLog::from_bytes(&edited).expect("edited log reads");
        let d = replay(&edited_log)
            .divergence
            .unwrap_or_else(|| panic!("seed {seed}: a one-ulp command edit replays exactly"));
        let input_index = log.commands[at].1.input_index;
        assert_eq!(d.stream, "command", "seed {seed}: {d:?}");
        assert_eq!(d.input_index, input_index, "seed {seed}: {d:?}");
        assert_eq!(d.position, at as u64, "seed {seed}: {d:?}");
        assert_eq!(d.log_time, log.inputs[input_index as usize].0.log_time);
        assert_eq!(d.last_matching_digest, input_index.checked_sub(1));
        // Outputs are not chained: the chain still verifies; only replay sees the edit.
        assert!(verify_chain(&edited_log).is_ok());

        // One ulp in a trace, and one bit of a digest.
        if let Some(tat) = log.traces.iter().position(|(_, t)| {
            matches!(
                t.trace,
                Trace::Transition { .. } | Trace::Guard { .. } | Trace::PlanAccepted { .. }
            )
        }) {
            let bump = |t: &mut foramen_logs::schema::TraceRecord| match &mut t.trace {
                Trace::Transition { time_ns, .. }
                | Trace::Guard { time_ns, .. }
                | Trace::PlanAccepted { time_ns, .. } => *time_ns ^= 1,
                _ => unreachable!(),
            };
            let edited = rebuild(
                &log,
                &Edits {
                    trace: Some((tat, &bump)),
                    ..Edits::default()
                },
            );
            let d = replay(&ProcedureLog::from_bytes(&edited).unwrap())
                .divergence
                .expect("trace edit diverges");
            assert_eq!(
                (d.stream, d.input_index, d.position),
                ("trace", log.traces[tat].1.input_index, tat as u64)
            );
        }
        let dat = log.digests.len() / 3;
        let flip = |d: &mut foramen_logs::schema::DigestRecord| d.digest ^= 1 << 40;
        let edited = rebuild(
            &log,
            &Edits {
                digest: Some((dat, &flip)),
                ..Edits::default()
            },
        );
        let d = replay(&ProcedureLog::from_bytes(&edited).unwrap())
            .divergence
            .expect("digest edit diverges");
        assert_eq!(
            (d.stream, d.input_index, d.position),
            ("digest", log.digests[dat].input_index, dat as u64)
        );
    }
}

/// `describe` must not panic on a valid log whose input times go backwards (the writer accepts
/// any times, and a log is evidence of whatever happened, clock faults included).
#[test]
fn describe_accepts_time_going_backwards() {
    let steps: Vec<Step> = [10 * common::S, 5 * common::S]
        .into_iter()
        .map(|now| Step {
            now,
            image: None,
            input: Input::Timeout,
            commands: vec![],
            traces: vec![],
            digest: None,
        })
        .collect();
    let (bytes, _) = write_steps(&steps);
    let log = ProcedureLog::from_bytes(&bytes).unwrap();
    let text = foramen_logs::inspect::describe(&log);
    assert!(text.contains("time span"));
}
