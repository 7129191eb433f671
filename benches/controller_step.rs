//! Cost of one controller step during a needle insertion.
//!
//! One nominal simulated procedure (`ScenarioConfig::default()`) is run once; its input log
//! (`Scenario::inputs`) is then replayed through fresh controllers.
//!
//! * Criterion benchmark `controller_step/insert_robot_event`: one `handle_event` of a robot
//!   state (the control-cycle tick) in the middle of the first insertion, plus draining
//!   `poll_command` and `poll_trace`. Each iteration starts from a clone of the controller in the
//!   state just before that input (the clone is set-up, not timed).
//! * A custom pass (printed to stdout): the whole log is replayed from the start, and every input
//!   handled while the controller is in `Insert` (up to and including the input that moves it to
//!   `Detach`) is timed with `std::time::Instant`, handling plus drains. The insertion replay is
//!   repeated with a fresh controller each time; median, p99 and max are reported over control
//!   cycles (robot-state events) and over all inputs.
//!
//! Target (on the development machine): median ≤ 2 µs, max ≤ 20 µs.
//!
//! Run: `cargo bench --bench controller_step -- --warm-up-time 1 --measurement-time 3`.

use std::hint::black_box;
use std::time::Instant;

use criterion::{BatchSize, Criterion};
use foramen_controller::{Controller, Event, PhaseKind, Trace};
use foramen_sim::{Input, Scenario, ScenarioConfig};

/// Replays of the insertion in the custom pass under `cargo bench`.
const REPEATS: usize = 20;

/// The input log of one nominal procedure and where its first insertion lies in it.
struct Recording {
    /// A controller in its initial state (as the scenario built it).
    fresh: Controller,
    /// Every input fed, in order.
    inputs: Vec<(u64, Input)>,
    /// Index of the first input handled in `Insert`.
    start: usize,
    /// One past the index of the input that moved the controller from `Insert` to `Detach`.
    end: usize,
}

/// Feeds one input and drains both queues, like a host would.
#[inline(always)]
fn step(c: &mut Controller, now: u64, input: &Input) -> usize {
    match input {
        Input::Event(e) => c.handle_event(now, e),
        Input::Timeout => c.handle_timeout(now),
    }
    let mut n = 0;
    while let Some(cmd) = c.poll_command() {
        black_box(&cmd);
        n += 1;
    }
    while let Some(t) = c.poll_trace() {
        black_box(&t);
        n += 1;
    }
    n
}

fn record() -> Recording {
    let mut scenario = Scenario::new(ScenarioConfig::default());
    let fresh = scenario.controller.clone();
    let outcome = scenario.run();
    let inputs = scenario.inputs.clone();

    // Locate the first insertion by replaying through a fresh controller.
    let mut c = fresh.clone();
    let mut start = None;
    let mut end = None;
    for (i, (now, input)) in inputs.iter().enumerate() {
        let before = c.phase().kind();
        step(&mut c, *now, input);
        let after = c.phase().kind();
        if start.is_none() && before == PhaseKind::Insert {
            start = Some(i);
        }
        if start.is_some() && before == PhaseKind::Insert && after == PhaseKind::Detach {
            end = Some(i + 1);
            break;
        }
    }
    let (Some(start), Some(end)) = (start, end) else {
        panic!(
            "the nominal run has no complete insertion (final phase {:?})",
            outcome.final_phase
        );
    };
    // Cross-check against the recorded transition traces.
    let insert_traces: Vec<_> = scenario
        .traces
        .iter()
        .filter_map(|t| match t {
            Trace::Transition { time_ns, from, to, .. } if *to == PhaseKind::Insert || *from == PhaseKind::Insert => {
                Some((*time_ns, *from, *to))
            }
            _ => None,
        })
        .collect();
    println!(
        "nominal run: {} inputs, final phase {:?}; first insertion = inputs {}..{} ({} inputs, {:.3} s simulated); \
         transitions touching Insert: {:?}",
        inputs.len(),
        outcome.final_phase,
        start,
        end,
        end - start,
        (inputs[end - 1].0 - inputs[start].0) as f64 * 1e-9,
        insert_traces
    );
    Recording {
        fresh,
        inputs,
        start,
        end,
    }
}

fn is_robot(input: &Input) -> bool {
    matches!(input, Input::Event(Event::Robot(_)))
}

fn bench_insert_robot_event(c: &mut Criterion, rec: &Recording) {
    // The robot event in the middle of the insertion, and the controller just before it.
    let robot: Vec<usize> = (rec.start..rec.end).filter(|&i| is_robot(&rec.inputs[i].1)).collect();
    let k = robot[robot.len() / 2];
    let mut before = rec.fresh.clone();
    for (now, input) in &rec.inputs[..k] {
        step(&mut before, *now, input);
    }
    assert_eq!(before.phase().kind(), PhaseKind::Insert);
    let (now, input) = rec.inputs[k].clone();
    let Input::Event(event) = input else {
        unreachable!("robot input is an event")
    };

    let mut group = c.benchmark_group("controller_step");
    // `PerIteration` with `iter_batched_ref`: the clone is made just before the timed call (so
    // the controller is cache-hot, as on a host that steps it every cycle) and is dropped, not
    // moved, outside the timing. Larger batches pre-build thousands of clones and time a
    // cache-cold controller (about 3x slower here), which is not what a control loop sees.
    group.bench_function("insert_robot_event", |b| {
        b.iter_batched_ref(
            || before.clone(),
            |ctl| {
                ctl.handle_event(black_box(now), black_box(&event));
                while let Some(cmd) = ctl.poll_command() {
                    black_box(&cmd);
                }
                while let Some(t) = ctl.poll_trace() {
                    black_box(&t);
                }
            },
            BatchSize::PerIteration,
        );
    });
    group.finish();
}

fn percentile(sorted: &[u64], p: f64) -> f64 {
    let idx = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[idx] as f64 * 1e-3
}

fn summary(label: &str, mut ns: Vec<u64>, repeats: usize) {
    ns.sort_unstable();
    println!(
        "controller step over a full insertion ({label}): {} steps ({} per insertion x {repeats}), median {:.3} µs, p99 {:.3} µs, max {:.3} µs",
        ns.len(),
        ns.len() / repeats,
        percentile(&ns, 0.5),
        percentile(&ns, 0.99),
        *ns.last().expect("non-empty") as f64 * 1e-3,
    );
}

fn insertion_pass(rec: &Recording, repeats: usize) {
    let mut control = Vec::new();
    let mut all = Vec::new();
    let mut best = vec![u64::MAX; rec.end - rec.start];
    for _ in 0..repeats {
        let mut c = rec.fresh.clone();
        for (now, input) in &rec.inputs[..rec.start] {
            step(&mut c, *now, input);
        }
        for (j, (now, input)) in rec.inputs[rec.start..rec.end].iter().enumerate() {
            let t0 = Instant::now();
            black_box(step(&mut c, black_box(*now), black_box(input)));
            let dt = t0.elapsed().as_nanos() as u64;
            best[j] = best[j].min(dt);
            all.push(dt);
            if is_robot(input) {
                control.push(dt);
            }
        }
        assert_eq!(c.phase().kind(), PhaseKind::Detach);
    }
    summary("control cycles, robot-state events", control, repeats);
    summary("all inputs", all, repeats);
    // The slowest input once timer and scheduler noise is removed (min over the repeats).
    let (i, worst) = best.iter().enumerate().max_by_key(|(_, t)| **t).expect("non-empty");
    let (now, input) = &rec.inputs[rec.start + i];
    let kind = match input {
        Input::Event(Event::LoadPlan(_)) => "LoadPlan",
        Input::Event(Event::Tracker(_)) => "Tracker",
        Input::Event(Event::Robot(_)) => "Robot",
        Input::Event(Event::Injector(_)) => "Injector",
        Input::Event(Event::Image(_)) => "Image",
        Input::Event(Event::Registration(_)) => "Registration",
        Input::Event(Event::Operator(_)) => "Operator",
        Input::Timeout => "Timeout",
    };
    println!(
        "slowest insertion input, min over {repeats} replays: {:.3} µs (input {}, t = {:.3} s, {kind}); \
         controller size {} bytes",
        *worst as f64 * 1e-3,
        rec.start + i,
        *now as f64 * 1e-9,
        core::mem::size_of::<Controller>()
    );
}

fn main() {
    // Under `cargo test --benches` (no `--bench` argument) run everything once, quickly.
    let bench_mode = std::env::args().any(|a| a == "--bench");
    let rec = record();
    let mut criterion = Criterion::default().configure_from_args();
    bench_insert_robot_event(&mut criterion, &rec);
    criterion.final_summary();
    insertion_pass(&rec, if bench_mode { REPEATS } else { 1 });
}
