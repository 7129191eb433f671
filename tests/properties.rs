//! Property tests of the controller's safety invariants (H1–H8, H11), driven through the
//! simulated OR. Each case is a random sequence of operations: nominal driving (robot tick every
//! period, tracker frames at 60 Hz after their latency, injector every 10 ms, scripted device
//! answers, controller timeouts, a scripted operator resolving holds) interleaved with injected
//! faults (occlusion, lost tracker frames, corrupt frames, NaN robot states, time going
//! backwards, robot-state gaps and late states, patient motion, force spikes and drops, operator
//! EStop/Abort/Resume/Retract, unknown ids, corrupted registration results). After every
//! controller input the reference model in `tests/common/mod.rs` checks the invariants; see
//! there for the list.
//!
//! Random runs persist failures to `proptest-regressions/properties.txt` (commit it); proptest
//! replays the persisted cases first on every run.
//!
//! The certification run uses a fixed seed so that its cases are the same on every machine:
//! `cargo test --test properties certification -- --nocapture`.

mod common;

use common::{Case, case_strategy, check_case, outputs_bytes};
use proptest::prelude::*;
use proptest::test_runner::{FileFailurePersistence, RngSeed, TestRunner};

/// File-based failure persistence at the crate root's `proptest-regressions/` (the test runs
/// with the package root as its working directory).
fn persistence() -> Option<Box<dyn proptest::test_runner::FailurePersistence>> {
    Some(Box::new(FileFailurePersistence::Direct(
        "proptest-regressions/properties.txt",
    )))
}

fn property(case: &Case) -> Result<(), TestCaseError> {
    check_case(case, &[]).map(|_| ()).map_err(TestCaseError::fail)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, max_shrink_iters: 200, failure_persistence: persistence(), ..ProptestConfig::default() })]

    /// H1–H8, H11: every invariant of the reference model holds after every input, for random
    /// operation sequences.
    #[test]
    fn safety_invariants(case in case_strategy()) {
        property(&case)?;
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 4, max_shrink_iters: 50, failure_persistence: persistence(), ..ProptestConfig::default() })]

    /// Determinism: the same operation sequence on two fresh scenarios gives bit-identical
    /// commands and traces.
    #[test]
    fn determinism(case in case_strategy()) {
        let a = check_case(&case, &[]).map_err(TestCaseError::fail)?;
        let b = check_case(&case, &[]).map_err(TestCaseError::fail)?;
        prop_assert!(outputs_bytes(&a) == outputs_bytes(&b), "outputs differ between two identical runs");
        prop_assert_eq!(a.sc.inputs.len(), b.sc.inputs.len());
    }
}

/// The certification run: the same property with a fixed seed, so that the exact cases are
/// reproducible (`cargo test --test properties certification -- --nocapture`). It prints its
/// coverage (cases reaching Insert, insertions completed, guard stops).
#[test]
fn certification() {
    let config = ProptestConfig {
        cases: 24,
        rng_seed: RngSeed::Fixed(20_261_212),
        failure_persistence: persistence(),
        max_shrink_iters: 200,
        ..ProptestConfig::default()
    };
    let mut runner = TestRunner::new(config);
    let stats = std::cell::RefCell::new((0usize, 0usize, 0usize, 0usize, 0u64));
    let result = runner.run(&case_strategy(), |case| {
        let w = check_case(&case, &[]).map_err(TestCaseError::fail)?;
        let mut s = stats.borrow_mut();
        s.0 += 1;
        s.1 += usize::from(w.coverage.insert);
        s.2 += w.coverage.completions;
        s.3 += w.coverage.stops;
        s.4 += w.coverage.ticks;
        Ok(())
    });
    let s = stats.borrow();
    eprintln!(
        "certification: {} case runs, {} reached Insert, {} insertions completed, {} guard/operator stops, {} robot ticks",
        s.0, s.1, s.2, s.3, s.4
    );
    if let Err(e) = result {
        panic!("certification run failed: {e}");
    }
}
