//! `foramen`: the command-line front end of the Foramen TLESI system.
//!
//! `foramen simulate` runs a simulated procedure in the simulated operating room and prints its
//! report. Later subcommands (replay, registration, calibration, planning) join it here.
#![forbid(unsafe_code)]

use std::process::ExitCode;
use std::time::Instant;

use clap::{Parser, Subcommand, ValueEnum};
use foramen_controller::PhaseKind;
use foramen_controller::kinematics::RobotModel;
use foramen_sim::{Fault, RegistrationSource, RunOutcome, Scenario, ScenarioConfig};

/// Fluoroscopy-guided robotic transforaminal lumbar epidural injection.
#[derive(Parser, Debug)]
#[command(name = "foramen", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand, Debug)]
enum Cmd {
    /// Run a simulated procedure (closed loop: controller, simulated UR-10, tracker, injector)
    /// and print its report.
    Simulate(SimulateArgs),
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Robot {
    /// UR-10 (CB3, 125 Hz).
    Ur10,
    /// UR10e (e-Series, 500 Hz).
    Ur10e,
}

#[derive(Copy, Clone, Debug, ValueEnum, PartialEq, Eq)]
enum FaultArg {
    /// The injector's marker is occluded for 1 s, 10 mm into the first insertion.
    TrackerDropout,
    /// The registration result fails verification (device pose off by 5 mm).
    BadRegistration,
}

#[derive(clap::Args, Debug)]
struct SimulateArgs {
    /// Seed of every random number in the run (logged in the report).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Number of seeded procedures (seeds `seed`, `seed+1`, …).
    #[arg(long, default_value_t = 1)]
    runs: u32,
    /// Robot model.
    #[arg(long, value_enum, default_value_t = Robot::Ur10)]
    robot: Robot,
    /// Inject a fault.
    #[arg(long, value_enum)]
    fault: Option<FaultArg>,
    /// Tracker marker noise, 3D RMS (mm).
    #[arg(long, default_value_t = 0.25)]
    tracker_noise_mm: f64,
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Cmd::Simulate(args) => simulate(&args),
    }
}

fn scenario_config(args: &SimulateArgs, seed: u64) -> ScenarioConfig {
    let mut cfg = ScenarioConfig {
        seed,
        robot: match args.robot {
            Robot::Ur10 => RobotModel::Ur10,
            Robot::Ur10e => RobotModel::Ur10e,
        },
        tracker_noise_mm: args.tracker_noise_mm,
        ..ScenarioConfig::default()
    };
    match args.fault {
        Some(FaultArg::TrackerDropout) => {
            cfg.faults.push(Fault::TrackerDropout {
                at_depth_mm: 10.0,
                duration_ns: 1_000_000_000,
            });
        }
        Some(FaultArg::BadRegistration) => cfg.registration = RegistrationSource::Mislabelled,
        None => {}
    }
    cfg
}

fn simulate(args: &SimulateArgs) -> ExitCode {
    let mut all_ok = true;
    let mut errors = Vec::new();
    for k in 0..args.runs {
        let seed = args.seed + u64::from(k);
        let cfg = scenario_config(args, seed);
        tracing::info!(seed, "simulated procedure starting");
        let wall = Instant::now();
        let mut scenario = Scenario::new(cfg);
        let outcome = scenario.run();
        let elapsed = wall.elapsed();
        print_report(&outcome, elapsed.as_secs_f64());
        errors.extend(outcome.targets.iter().map(|t| t.tip_error_mm));
        let expected = if args.fault == Some(FaultArg::BadRegistration) {
            PhaseKind::Hold
        } else {
            PhaseKind::Done
        };
        all_ok &= outcome.final_phase == expected && !outcome.moved_while_stale;
    }
    if args.runs > 1 && !errors.is_empty() {
        let n = errors.len() as f64;
        let mean = errors.iter().sum::<f64>() / n;
        let max = errors.iter().cloned().fold(0.0, f64::max);
        println!(
            "\n{} procedures, {} insertions: tip error {:.3} mm mean, {:.3} mm max",
            args.runs,
            errors.len(),
            mean,
            max
        );
    }
    if all_ok { ExitCode::SUCCESS } else { ExitCode::FAILURE }
}

fn print_report(o: &RunOutcome, wall_s: f64) {
    println!("# Foramen simulated procedure (seed {})", o.seed);
    println!();
    println!(
        "final phase: {:?}   simulated time: {:.1} s   controller inputs: {}   wall: {:.2} s",
        o.final_phase,
        o.end_time_ns as f64 * 1e-9,
        o.inputs,
        wall_s
    );
    println!();
    println!("| target | tip error (mm) | axis error (deg) | max lateral (mm) | in zone |");
    println!("|---|---|---|---|---|");
    for t in &o.targets {
        println!(
            "| {} | {:.3} | {:.3} | {:.3} | {} |",
            t.target,
            t.tip_error_mm,
            t.axis_error_deg,
            t.max_lateral_mm,
            if t.in_zone { "yes" } else { "NO" }
        );
    }
    println!();
    println!(
        "max true tip speed past the skin: {:.2} mm/s (limit 2.0)",
        o.max_tissue_speed_mm_s
    );
    let stops: Vec<_> = o
        .guard_events
        .iter()
        .filter(|g| {
            !matches!(
                g.2,
                foramen_controller::output::Decision::Limit | foramen_controller::output::Decision::Warn
            )
        })
        .collect();
    if stops.is_empty() {
        println!("guards: none fired");
    } else {
        println!("guards that stopped or rejected:");
        for (t, h, d, v, th) in stops {
            println!(
                "  t={:.3} s  {:?}  {:?}  value {:.4}  threshold {:.4}",
                *t as f64 * 1e-9,
                h,
                d,
                v,
                th
            );
        }
    }
    let limits = o
        .guard_events
        .iter()
        .filter(|g| {
            matches!(
                g.2,
                foramen_controller::output::Decision::Limit | foramen_controller::output::Decision::Warn
            )
        })
        .count();
    println!("limit/warn records: {limits}");
    println!("phase timeline:");
    for (t, from, to) in &o.transitions {
        println!("  t={:8.3} s  {:?} -> {:?}", *t as f64 * 1e-9, from, to);
    }
}
