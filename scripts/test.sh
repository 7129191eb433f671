#!/usr/bin/env bash
# The whole test suite, as CI runs it: formatting, lints, the no_std controller built for the
# embedded target, every unit/property/scenario test, and the guard-teeth suite that disables
# each guard in turn and shows the property tests catch it.
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TERM_COLOR="${CARGO_TERM_COLOR:-never}"
# Property tests run from a fixed seed here, so that CI is reproducible: a failure is a
# regression, never luck. Explore new cases with e.g. `PROPTEST_RNG_SEED=$RANDOM ./scripts/test.sh`
# (failures are persisted under proptest-regressions/ and replayed first on every run).
export PROPTEST_RNG_SEED="${PROPTEST_RNG_SEED:-20261213}"

echo "== cargo fmt --check"
cargo fmt --all -- --check

echo "== cargo clippy (all targets, -D warnings)"
cargo clippy --workspace --all-targets -- -D warnings
cargo clippy --workspace --all-targets --features guard-switches -- -D warnings

echo "== controller for thumbv7em-none-eabihf (no_std, no alloc)"
cargo build -p foramen-controller --target thumbv7em-none-eabihf --release

echo "== the release build carries no guard switches"
if cargo tree -p foramen -e features --target all 2>/dev/null | grep -q 'guard-switches'; then
  echo "error: guard-switches is enabled in the default build" >&2
  exit 1
fi

echo "== cargo test (workspace)"
cargo test --workspace

echo "== guard teeth: each guard disabled in turn must be caught"
cargo test --features guard-switches --test guard_teeth --test plan_checks
# The fault scenarios without the guard that answers each: their checks must fail.
cargo test --features guard-switches --test faults without_its_guard

echo "== reduced simulation study: 10 seeded trials of the single-view, joint and multi-view device workflows (CI preset), gated"
# The full study (1000 trials, every workflow) is `cargo run --release -- study` (README). This
# reduced run uses the test profile's build (already compiled above) and fails on a regression
# past the CI gate of sim/study/src/report.rs (ci_threshold).
cargo run --profile test --quiet -- study --preset ci --trials 10 --workflows single,joint_device,multi_device --check ci --out target/study-ci

echo "== reduced study of the automatic initialisation (no manual start), success rate gated"
cargo run --profile test --quiet -- study --preset ci --trials 4 --workflows auto --check ci --out target/study-ci-auto
