//! `foramen`: the command-line front end of the Foramen TLESI system.
//!
//! `foramen simulate` runs a simulated procedure in the simulated operating room and prints its
//! report. Later subcommands (replay, registration, calibration, planning) join it here.
#![forbid(unsafe_code)]

mod calibrate_cmd;
mod drr_cmd;
mod evaluate_cmd;
mod peak_memory;
mod plan_cmd;
mod register_cmd;
mod report;
mod study_cmd;

use std::process::ExitCode;
use std::time::Instant;

use std::path::{Path, PathBuf};

use clap::{Parser, Subcommand, ValueEnum};
use foramen_controller::kinematics::RobotModel;
use foramen_controller::output::{Command, Trace};
use foramen_controller::{Controller, Input, PhaseKind};
use foramen_logs::inspect::{self, ChainBreak};
use foramen_logs::{Backpressure, LogError, LogMeta, ProcedureLog, Recorder, RecorderOptions};
use foramen_sim::{FaultScenario, RunOutcome, Scenario, ScenarioConfig, StepSink};

/// `println!` that ends quietly when stdout is closed (e.g. piped into `head`) instead of
/// panicking.
macro_rules! outln {
    ($($t:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stdout(), $($t)*);
    }};
}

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
    /// Replay a procedure log: rebuild the controller from its configuration, feed every logged
    /// input, and compare every output bit for bit. Exits non-zero on any difference.
    Replay {
        /// The log.
        log: PathBuf,
    },
    /// Look at, check or salvage procedure logs.
    Log {
        #[command(subcommand)]
        command: LogCmd,
    },
    /// The paper's simulation study (Table I): every registration workflow over seeded trials
    /// on the example CT; CSV per trial, summary table, joint error histograms.
    Study(study_cmd::StudyArgs),
    /// Register C-arm images to the CT and the device model (a documented JSON problem →
    /// JSON result with poses, quality metrics and timings; `--overlay` draws the outlines).
    Register(register_cmd::RegisterArgs),
    /// Render a DRR of a CT (NIfTI or DICOM series) for an explicit C-arm geometry
    /// (intrinsics and pose, or source and detector corners) to `.npy`, PNG or DICOM
    /// (docs/drr.md).
    Drr(drr_cmd::DrrArgs),
    /// Injection plans: propose, render review pictures, check against the CT, exchange with
    /// 3D Slicer.
    Plan {
        #[command(subcommand)]
        command: plan_cmd::PlanCmd,
    },
    /// System calibration: `needle FILE`, `hand-eye FILE [--needle N]` from files, or
    /// `--simulate` (the simulated operating room, the paper's figures beside ours).
    Calibrate(calibrate_cmd::CalibrateArgs),
    /// Post-operative evaluation of achieved needle tips against a plan: tip and orientation
    /// errors, inside-zone verdicts, the Table II summary and a CSV (docs/planning.md).
    Evaluate(evaluate_cmd::EvaluateArgs),
}

#[derive(Subcommand, Debug)]
enum LogCmd {
    /// Channels, counts, time span, provenance, phase timeline and every guard event.
    Inspect {
        /// The log.
        log: PathBuf,
    },
    /// Check every CRC, every payload and the SHA-256 hash chain; say where it breaks.
    Verify {
        /// The log.
        log: PathBuf,
    },
    /// Write a second MCAP with Foxglove well-known schemas (frame tree, planned trajectories
    /// and zones, needle, X-rays, trace records) to watch a procedure in Foxglove.
    Export {
        /// The procedure log.
        log: PathBuf,
        /// Output file.
        #[arg(long)]
        foxglove: PathBuf,
    },
    /// Salvage a truncated or damaged log into a valid, indexed one, reporting what was lost.
    Recover {
        /// The damaged log.
        input: PathBuf,
        /// Where to write the recovered log.
        output: PathBuf,
    },
}

#[derive(Copy, Clone, Debug, ValueEnum)]
enum Robot {
    /// UR-10 (CB3, 125 Hz).
    Ur10,
    /// UR10e (e-Series, 500 Hz).
    Ur10e,
}

/// The fault scenarios (docs/simulation.md has the table: guard, expected end, measured).
#[derive(Copy, Clone, Debug, ValueEnum, PartialEq, Eq)]
enum FaultArg {
    /// The injector's marker is occluded for 1 s, 10 mm into the first insertion (ends Done).
    TrackerDropout,
    /// The patient moves 2.8 mm, 10 mm into the first insertion (ends Done, first target
    /// retracted, re-registered).
    PatientMotion,
    /// The registration result fails verification (device pose off by 5 mm; ends in Hold).
    BadRegistration,
    /// The load cell reads 25 N for 50 ms, 10 mm into the first insertion (ends Done, first
    /// target retracted).
    ForceSpike,
    /// The e-stop is pressed 10 mm into the first insertion, released 3 s later (ends Done,
    /// aborted, after a retract).
    EStop,
    /// The robot makes a protective stop 10 mm into the first insertion for 1 s (ends Done).
    ProtectiveStop,
    /// The second image never arrives (ends Done).
    LostImage,
    /// The robot's state stream freezes for 200 ms, 10 mm into the first insertion (ends Done).
    StaleRobot,
}

impl FaultArg {
    fn scenario(self) -> FaultScenario {
        match self {
            FaultArg::TrackerDropout => FaultScenario::TrackerDropout,
            FaultArg::PatientMotion => FaultScenario::PatientMotion,
            FaultArg::BadRegistration => FaultScenario::BadRegistration,
            FaultArg::ForceSpike => FaultScenario::ForceSpike,
            FaultArg::EStop => FaultScenario::EStop,
            FaultArg::ProtectiveStop => FaultScenario::ProtectiveStop,
            FaultArg::LostImage => FaultScenario::LostImage,
            FaultArg::StaleRobot => FaultScenario::StaleRobot,
        }
    }
}

#[derive(Copy, Clone, Debug, ValueEnum, PartialEq, Eq)]
enum RegistrationArg {
    /// The true poses (tests the controller and the closed loop in isolation).
    Perfect,
    /// The real registration pipeline on simulated X-rays of the example CT and the injector.
    Pipeline,
}

#[derive(clap::Args, Debug)]
struct SimulateArgs {
    /// Where registration results come from (default: the pipeline; with `--fault
    /// bad-registration`, which replaces the registration's result, perfect).
    #[arg(long, value_enum)]
    registration: Option<RegistrationArg>,
    /// With `--registration pipeline`: the plan (made on the example CT).
    #[arg(long, default_value = "plans/example-ct.plan.json")]
    plan: PathBuf,
    /// With `--registration pipeline`: the example CT's folder (default: `FORAMEN_CT_DIR` or
    /// `.cache/diffdrr/example-ct`).
    #[arg(long)]
    ct_dir: Option<PathBuf>,
    /// With `--registration pipeline`: the side views' orbital angle (deg; the paper's
    /// simulation 20–25, its cadaver study 40–50).
    #[arg(long, default_value_t = 22.5)]
    side_view_deg: f64,
    /// With `--registration pipeline`: the injection device's centre above the spine centre at
    /// the taught acquisition configurations (mm, towards the detector). A height that puts the
    /// device's grid at or below the plan's highest skin entry is refused (on the example CT
    /// that entry is 65.7 mm above the spine centre, and 110 mm is refused).
    #[arg(long, default_value_t = 130.0)]
    device_height_mm: f64,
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
    /// The patient's breathing: peak anterior–posterior displacement of the anatomy against
    /// the patient reference marker (mm; half of it cranio-caudal, period about 4 s, phase from
    /// the seed; 0: a still patient, as the paper assumes). The C-arm's exposures are
    /// respiratory-gated: each taken as the anatomy passes its mean position, so every view sees
    /// the spine in the same place.
    #[arg(long, default_value_t = 0.5)]
    breathing_mm: f64,
    /// Take the exposures at whatever phase the breathing patient is in, instead of gated
    /// (docs/simulation.md has what that does to the registration; no effect on a still patient).
    #[arg(long)]
    no_respiratory_gating: bool,
    /// The needle type's deflection in tissue: how far its tip leaves the straight line at
    /// 60 mm inserted (mm; quadratic in depth, towards the bevel as the injector mounts it;
    /// each needle bends ±30 % of it and its bevel sits ±10° off the mount, drawn per target
    /// from the seed; 0: a straight needle). The host predicts the type's bend at each target's
    /// depth and the controller aims around it.
    #[arg(long, default_value_t = 0.5)]
    deflection_mm: f64,
    /// Aim the straight shaft at each target instead of around the predicted bend (shows what
    /// the compensation is worth; no effect on a straight needle).
    #[arg(long)]
    no_deflection_compensation: bool,
    /// Standard deviation of the simulated robot's DH length errors (mm).
    #[arg(long, default_value_t = 1.0)]
    dh_error_mm: f64,
    /// Standard deviation of its DH angle errors (rad).
    #[arg(long, default_value_t = 0.002)]
    dh_error_rad: f64,
    /// Write the procedure log here (with `--runs N`, one file per seed: `NAME-seedS.mcap`).
    #[arg(long, default_value = "procedure.mcap")]
    log: PathBuf,
    /// Do not write a log.
    #[arg(long)]
    no_log: bool,
    /// Write the report (report.md, report.html with pictures, plan.json, achieved.json,
    /// evaluation.csv) here; with `--runs N` one folder per seed (`seed-S`) and summary.md.
    /// Default: next to the log, `NAME-report` for `--log NAME.mcap`.
    #[arg(long)]
    report: Option<PathBuf>,
    /// Do not write a report (the evaluation is still printed and checked).
    #[arg(long)]
    no_report: bool,
    /// Run at most this many times faster than real time (default: as fast as possible).
    #[arg(long)]
    pace: Option<f64>,
    /// The controller's calibration: `simulate` (the simulated calibration against the OR's
    /// true chain, seeded from the scenario seed), `simulate-images` (the same with BBs detected
    /// in simulated images, about a minute), `truth` (the true chain) or a calibration file.
    #[arg(long, default_value = "simulate")]
    calibration: calibrate_cmd::CalibrationSpec,
    /// Reach the robot, the tracker and the C-arm over the wire: our RTDE driver on loopback
    /// TCP to the UR emulator, which runs our uploaded URScript program and integrates the
    /// simulated OR's joints (the robot's states are the in-process run's, bit for bit); our NDI
    /// Combined API driver polling BX from the NDI emulator, which serves the simulated
    /// tracker's frames (their poses rounded to BX's f32); and the C-arm emulator pushing each
    /// image by DICOM C-STORE to our Storage SCP (the registration works on the pixels it
    /// decodes). The injector, which has no wire protocol, is reached in-process.
    #[arg(long)]
    over_wire: bool,
    /// Stream the procedure to 3D Slicer over OpenIGTLink: listen on this address (e.g.
    /// `127.0.0.1:18944`, Slicer's OpenIGTLinkIF connector in client mode connects to it,
    /// whenever it likes) and send the plan, the needle as the controller measures it (20 Hz)
    /// and the registered X-rays. Output only: the procedure never waits for it. With
    /// `--over-wire` and no `--slicer`, a Slicer stand-in on a loopback port receives it.
    #[arg(long, value_name = "ADDR")]
    slicer: Option<String>,
}

impl SimulateArgs {
    /// The registration the run uses: the one asked for, else the pipeline, except with
    /// `--fault bad-registration` (its wrong result replaces a perfect one).
    fn registration(&self) -> RegistrationArg {
        self.registration
            .unwrap_or(if self.fault == Some(FaultArg::BadRegistration) {
                RegistrationArg::Perfect
            } else {
                RegistrationArg::Pipeline
            })
    }
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::from_default_env())
        .with_writer(std::io::stderr)
        .init();
    let cli = Cli::parse();
    match cli.command {
        Cmd::Simulate(args) => simulate(&args),
        Cmd::Replay { log } => replay_cmd(&log),
        Cmd::Study(args) => study_cmd::study_cmd(&args),
        Cmd::Register(args) => register_cmd::register_cmd(&args),
        Cmd::Drr(args) => drr_cmd::drr_cmd(&args),
        Cmd::Plan { command } => plan_cmd::plan_cmd(&command),
        Cmd::Calibrate(args) => calibrate_cmd::calibrate_cmd(&args),
        Cmd::Evaluate(args) => evaluate_cmd::evaluate_cmd(&args),
        Cmd::Log {
            command: LogCmd::Inspect { log },
        } => inspect_cmd(&log),
        Cmd::Log {
            command: LogCmd::Verify { log },
        } => verify_cmd(&log),
        Cmd::Log {
            command: LogCmd::Recover { input, output },
        } => recover_cmd(&input, &output),
        Cmd::Log {
            command: LogCmd::Export { log, foxglove },
        } => export_cmd(&log, &foxglove),
    }
}

/// Inputs between state digests in the log (see [`LogSink::outputs`]).
const DIGEST_EVERY: u64 = 16;

/// Records every step of a simulated procedure on the live path.
struct LogSink {
    recorder: Recorder,
    input_index: u64,
    error: Option<LogError>,
}

impl LogSink {
    fn keep(&mut self, r: Result<(), LogError>) {
        if let Err(e) = r
            && self.error.is_none()
        {
            self.error = Some(e);
        }
    }
}

impl StepSink for LogSink {
    fn input(&mut self, now: u64, input: &Input) {
        match self.recorder.record_input(now, input) {
            Ok(i) => self.input_index = i,
            Err(e) => self.keep(Err(e)),
        }
    }
    fn outputs(&mut self, now: u64, commands: &[Command], traces: &[Trace], controller: &Controller) {
        let i = self.input_index;
        for c in commands {
            let r = self.recorder.record_command(now, i, c);
            self.keep(r);
        }
        for t in traces {
            let r = self.recorder.record_trace(now, i, t);
            self.keep(r);
        }
        // The state digest is recorded after every 16th input and after every input that
        // produced a trace (phase changes, guard decisions): outputs are compared at every
        // input, and the digest locates a divergence of hidden state to within 16 inputs.
        if i.is_multiple_of(DIGEST_EVERY) || !traces.is_empty() {
            let r = self.recorder.record_digest(now, i, controller.state_digest());
            self.keep(r);
        }
    }
}

fn git_commit() -> String {
    option_env!("FORAMEN_GIT_COMMIT").unwrap_or("unknown").to_string()
}

fn log_path(base: &Path, runs: u32, seed: u64) -> PathBuf {
    if runs <= 1 {
        return base.to_path_buf();
    }
    let stem = base.file_stem().and_then(|s| s.to_str()).unwrap_or("procedure");
    base.with_file_name(format!("{stem}-seed{seed}.mcap"))
}

fn replay_cmd(path: &Path) -> ExitCode {
    if stream_replay(path) {
        ExitCode::SUCCESS
    } else {
        ExitCode::FAILURE
    }
}

/// Reads, verifies and replays a log in one streaming pass and prints the verdict; true when
/// the replay is bit-exact and the hash chain is intact (or only incomplete, as after recovery).
fn stream_replay(path: &Path) -> bool {
    let start = Instant::now();
    let bytes = match std::fs::read(path) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: cannot read {}: {e}", path.display());
            return false;
        }
    };
    let verdict = match foramen_logs::replay_stream(&bytes) {
        Ok(v) => v,
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            return false;
        }
    };
    let secs = start.elapsed().as_secs_f64();
    print_replay(&verdict.replay, secs);
    match &verdict.chain {
        Ok((n, head)) => outln!("hash chain: intact over {n} input records, head {head}"),
        Err(b) => outln!("hash chain: {}", describe_break(b)),
    }
    let chain_ok = matches!(verdict.chain, Ok(_) | Err(ChainBreak::MissingHead { .. }));
    verdict.replay.is_exact() && chain_ok
}

fn print_replay(report: &foramen_logs::ReplayReport, secs: f64) {
    match &report.divergence {
        None => outln!(
            "replay: BIT-EXACT — {} inputs, {} commands, {} traces, {} state digests identical (read, verify and replay in {:.3} s: {:.2} M inputs/s)",
            report.inputs,
            report.commands,
            report.traces,
            report.digests,
            secs,
            report.inputs as f64 / secs.max(1e-9) * 1e-6
        ),
        Some(d) => {
            outln!(
                "replay: DIVERGED at input {} (t = {:.6} s), {} record {}",
                d.input_index,
                d.log_time as f64 * 1e-9,
                d.stream,
                d.position
            );
            outln!("  expected: {}", d.expected);
            outln!("  got:      {}", d.got);
            match d.last_matching_digest {
                Some(i) => outln!("  state digests agreed up to input {i}"),
                None => outln!("  no state digest agreed"),
            }
        }
    }
}

fn describe_break(b: &ChainBreak) -> String {
    match b {
        ChainBreak::Checkpoint {
            checkpoint,
            after_record,
            at_record,
        } => {
            format!(
                "BROKEN: checkpoint {checkpoint} does not match: input records {after_record}..{at_record} were altered"
            )
        }
        ChainBreak::Head { after_record } => {
            format!("BROKEN: final head does not match: input records after {after_record} were altered")
        }
        ChainBreak::MissingHead { proven } => {
            format!(
                "INCOMPLETE: no final head (truncated or recovered log); {proven} input records proven by checkpoints"
            )
        }
    }
}

fn inspect_cmd(path: &Path) -> ExitCode {
    match ProcedureLog::open(path) {
        Ok(log) => {
            use std::io::Write as _;
            // A closed pipe (`| head`) ends the output quietly.
            let _ = std::io::stdout().lock().write_all(inspect::describe(&log).as_bytes());
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            ExitCode::FAILURE
        }
    }
}

fn verify_cmd(path: &Path) -> ExitCode {
    let log = match ProcedureLog::open(path) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
    };
    outln!(
        "{}: every CRC and payload valid ({} inputs)",
        path.display(),
        log.inputs.len()
    );
    match inspect::verify_chain(&log) {
        Ok((n, head)) => {
            outln!("hash chain: intact over {n} input records, head {head}");
            ExitCode::SUCCESS
        }
        Err(b) => {
            outln!("hash chain: {}", describe_break(&b));
            // 2: incomplete (truncated or recovered), 1: altered.
            if matches!(b, ChainBreak::MissingHead { .. }) {
                ExitCode::from(2)
            } else {
                ExitCode::FAILURE
            }
        }
    }
}

fn export_cmd(path: &Path, out: &Path) -> ExitCode {
    let log = match ProcedureLog::open(path) {
        Ok(l) => l,
        Err(e) => {
            eprintln!("error: {}: {e}", path.display());
            return ExitCode::FAILURE;
        }
    };
    let file = match std::fs::File::create(out) {
        Ok(f) => std::io::BufWriter::new(f),
        Err(e) => {
            eprintln!("error: cannot create {}: {e}", out.display());
            return ExitCode::FAILURE;
        }
    };
    match foramen_logs::foxglove::export_foxglove(&log, file) {
        Ok(s) => {
            outln!(
                "wrote {}: {} transforms, {} static, {} scene updates, {} log records, {} images",
                out.display(),
                s.transforms,
                s.static_transforms,
                s.scene_updates,
                s.logs,
                s.images
            );
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: exporting {}: {e}", path.display());
            ExitCode::FAILURE
        }
    }
}

fn recover_cmd(input: &Path, output: &Path) -> ExitCode {
    let bytes = match std::fs::read(input) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: cannot read {}: {e}", input.display());
            return ExitCode::FAILURE;
        }
    };
    let out = match std::fs::File::create(output) {
        Ok(f) => std::io::BufWriter::new(f),
        Err(e) => {
            eprintln!("error: cannot create {}: {e}", output.display());
            return ExitCode::FAILURE;
        }
    };
    match foramen_logs::recover::recover(&bytes, out) {
        Ok(r) => {
            outln!("recovered {} -> {}", input.display(), output.display());
            for (topic, n) in &r.messages {
                outln!("  {topic:<18} {n:>9} messages kept");
            }
            outln!("  last log time kept: {:.6} s", r.last_log_time as f64 * 1e-9);
            outln!(
                "  lost: {} of {} bytes after the last intact record",
                r.lost_bytes,
                r.source_bytes
            );
            if let Some(why) = &r.stopped_by {
                outln!("  scan stopped by: {why}");
            }
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {}: {e}", input.display());
            ExitCode::FAILURE
        }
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
        dh_error_mm: args.dh_error_mm,
        dh_error_rad: args.dh_error_rad,
        breathing_mm: args.breathing_mm,
        respiratory_gating: !args.no_respiratory_gating,
        deflection_mm: args.deflection_mm,
        compensate_deflection: !args.no_deflection_compensation,
        pace: args.pace,
        ..ScenarioConfig::default()
    };
    if args.registration() == RegistrationArg::Pipeline {
        // The acquisition in the simulated OR (three views, three configurations each) and
        // the registration's 15 s latency come before the six targets: 600 s of simulated
        // time ended a measured seed-1 procedure in its last retraction.
        cfg.max_time_ns = cfg.max_time_ns.max(1_200_000_000_000);
    }
    if let Some(f) = args.fault {
        f.scenario().apply(&mut cfg);
    }
    cfg
}

fn simulate(args: &SimulateArgs) -> ExitCode {
    let mut all_ok = true;
    let mut errors = Vec::new();
    for (flag, what, mm) in [
        ("--breathing-mm", "the breathing amplitude", args.breathing_mm),
        (
            "--deflection-mm",
            "the needle's deflection at 60 mm",
            args.deflection_mm,
        ),
    ] {
        if !(mm.is_finite() && (0.0..=10.0).contains(&mm)) {
            eprintln!("error: {flag} {mm}: {what} must be 0–10 mm");
            return ExitCode::FAILURE;
        }
    }
    if args.registration == Some(RegistrationArg::Pipeline) && args.fault == Some(FaultArg::BadRegistration) {
        eprintln!("error: --fault bad-registration replaces the registration; it needs --registration perfect");
        return ExitCode::FAILURE;
    }
    let pipeline = if args.registration() == RegistrationArg::Pipeline {
        let dir = args
            .ct_dir
            .clone()
            .unwrap_or_else(foramen_study::anatomy::default_ct_dir);
        match foramen_sim::pipeline::load_assets(&dir, &args.plan) {
            Ok((plan, assets)) => Some((plan, std::sync::Arc::new(assets))),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    } else {
        None
    };
    let report_dir = args.report.clone().unwrap_or_else(|| {
        let stem = args.log.file_stem().and_then(|s| s.to_str()).unwrap_or("procedure");
        args.log.with_file_name(format!("{stem}-report"))
    });
    // The plan file the procedure is evaluated against, and the CT behind it (pictures).
    let (pipeline_plan, ct) = match &pipeline {
        Some((_, assets)) => match report::load_plan_and_ct(&args.plan, &assets.anatomy.dir, !args.no_report) {
            Ok((p, ct)) => (Some(p), ct),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        },
        None => (None, None),
    };
    let mut summary = report::RunsSummary::default();
    for k in 0..args.runs {
        let seed = args.seed + u64::from(k);
        let mut cfg = scenario_config(args, seed);
        let calibration = match calibrate_cmd::procedure_calibration(&args.calibration, &cfg) {
            Ok(c) => c,
            Err(e) => {
                eprintln!("error: calibration: {e}");
                return ExitCode::FAILURE;
            }
        };
        cfg.calibration = calibration.as_ref().map(|c| c.controller.clone());
        tracing::info!(seed, "simulated procedure starting");
        let wall = Instant::now();
        let mut scenario = match &pipeline {
            None => Scenario::new(cfg.clone()),
            Some((plan, assets)) => {
                let mut or = foramen_sim::OrSettings::new(seed);
                or.carm.side_view_deg = args.side_view_deg;
                or.device_height_mm = args.device_height_mm;
                match Scenario::with_pipeline(cfg.clone(), plan.clone(), assets.clone(), or) {
                    Ok(s) => s,
                    Err(e) => {
                        eprintln!("error: {e}");
                        return ExitCode::FAILURE;
                    }
                }
            }
        };
        let cfg = scenario.scenario_config().clone();
        if args.over_wire {
            // With the perfect registration the simulated OR renders nothing: the C-arm emulator
            // then pushes its own small phantom for each image.
            let carm_settings = scenario.operating_room().map_or_else(
                || foramen_sim::carm::CarmSettings {
                    detector_scale: 0.0625,
                    ..foramen_sim::carm::CarmSettings::default()
                },
                |o| o.settings().carm.clone(),
            );
            let links = foramen_emulators::wire::WireRobot::start(scenario.period()).and_then(|r| {
                let t = foramen_emulators::wire::WireTracker::start(&cfg)?;
                let c = foramen_emulators::wire::WireCarm::start(&carm_settings)?;
                Ok((r, t, c))
            });
            match links {
                Ok((robot, tracker, carm)) => {
                    scenario.robot_link = Some(Box::new(robot));
                    scenario.tracker_link = Some(Box::new(tracker));
                    scenario.carm_link = Some(Box::new(carm));
                }
                Err(e) => {
                    eprintln!("error: --over-wire: {e}");
                    return ExitCode::FAILURE;
                }
            }
            if args.slicer.is_none() {
                match foramen_emulators::wire::WireSlicer::start() {
                    Ok(s) => scenario.display_link = Some(Box::new(s)),
                    Err(e) => {
                        eprintln!("error: --over-wire: {e}");
                        return ExitCode::FAILURE;
                    }
                }
            }
        }
        if let Some(addr) = &args.slicer {
            match foramen_sim::SlicerDisplay::bind(addr.as_str()) {
                Ok(d) => {
                    outln!("3D Slicer: listening on {} (OpenIGTLink)", d.local_addr());
                    scenario.display_link = Some(Box::new(d));
                }
                Err(e) => {
                    eprintln!("error: --slicer {addr}: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
        let path = log_path(&args.log, args.runs, seed);
        if !args.no_log {
            let mut meta = LogMeta {
                software_version: env!("CARGO_PKG_VERSION").to_string(),
                git_commit: git_commit(),
                ..LogMeta::default()
            };
            meta.seeds.insert("scenario".into(), seed.to_string());
            meta.devices.insert(
                "robot".into(),
                if args.over_wire {
                    format!("simulated {:?} over UR RTDE to the UR emulator (loopback)", cfg.robot)
                } else {
                    format!("simulated {:?}", cfg.robot)
                },
            );
            meta.devices.insert(
                "tracker".into(),
                if args.over_wire {
                    "simulated optical tracker over the NDI Combined API to the NDI emulator (loopback)".into()
                } else {
                    "simulated optical tracker".into()
                },
            );
            // Pacing changes only the wall-clock speed, never an input: leave it out so that a
            // paced and an unpaced run of one seed give identical files.
            meta.extra.insert(
                "scenario".into(),
                format!(
                    "{:?}",
                    ScenarioConfig {
                        pace: None,
                        ..cfg.clone()
                    }
                ),
            );
            calibrate_cmd::record_procedure_calibration(&mut meta, calibration.as_ref());
            let plan_json = format!("{:?}", scenario.plan());
            meta.attachments
                .push(("plan.txt".into(), "text/plain".into(), plan_json.into_bytes()));
            let options = RecorderOptions {
                backpressure: Backpressure::Block,
                ..RecorderOptions::default()
            };
            match Recorder::create(&path, scenario.controller.config(), &meta, options) {
                Ok(recorder) => {
                    scenario.sink = Some(Box::new(LogSink {
                        recorder,
                        input_index: 0,
                        error: None,
                    }))
                }
                Err(e) => {
                    eprintln!("error: cannot create log {}: {e}", path.display());
                    return ExitCode::FAILURE;
                }
            }
        }
        let outcome = scenario.run();
        let elapsed = wall.elapsed();
        print_report(&outcome, elapsed.as_secs_f64());
        if let Some(link) = &scenario.robot_link {
            outln!("robot over the wire: {}", link.describe());
        }
        if let Some(link) = &scenario.tracker_link {
            outln!("tracker over the wire: {}", link.describe());
        }
        if let Some(link) = &scenario.carm_link {
            outln!("C-arm over the wire: {}", link.describe());
        }
        if let Some(display) = scenario.display_link.as_mut() {
            match display.finish() {
                Ok(line) => outln!("3D Slicer: {line}"),
                Err(e) => outln!("3D Slicer: {e}"),
            }
            for (t, e) in scenario.display_errors.iter().take(5) {
                outln!("  display error at t={:.3} s: {e}", *t as f64 * 1e-9);
            }
            if scenario.display_errors.len() > 5 {
                outln!("  … {} display error(s) in all", scenario.display_errors.len());
            }
        }
        outln!(
            "{}",
            calibrate_cmd::describe_procedure_calibration(calibration.as_ref())
        );
        if let Some(or) = scenario.operating_room() {
            outln!(
                "registration wall time: {:.1} s ({})",
                or.wall_s,
                or.stage_seconds
                    .iter()
                    .zip(&or.stage_evaluations)
                    .map(|((n, t), (_, e))| format!("{n} {t:.1} s / {e} evaluations"))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            for (name, stop, costs) in &or.finals {
                outln!("  final run {name:<22} {stop:?}, mean cost per view {costs:.3?}");
            }
        }
        let mut log = None;
        if let Some(sink) = scenario.sink.take() {
            let exact = finish_log(sink, &path);
            all_ok &= exact;
            log = Some((path.clone(), exact));
        }
        let plan_file = match &pipeline_plan {
            Some(p) => Ok(p.clone()),
            None => report::plan_file_of(scenario.plan(), cfg.robot),
        };
        let post_op = plan_file
            .as_ref()
            .map_err(Clone::clone)
            .and_then(|f| report::post_op(&outcome, scenario.plan(), f));
        let (plan_file, post_op) = match (plan_file, post_op) {
            (Ok(f), Ok(p)) => (f, p),
            (Err(e), _) | (_, Err(e)) => {
                eprintln!("error: post-operative evaluation: {e}");
                return ExitCode::FAILURE;
            }
        };
        match &post_op.evaluation {
            Some(ev) => outln!("post-operative evaluation: {}", ev.summary()),
            None => outln!("post-operative evaluation: no insertion completed"),
        }
        let completed =
            outcome.final_phase == PhaseKind::Done && outcome.targets.len() == scenario.plan().targets.len();
        summary.add(post_op.evaluation.as_ref(), completed, scenario.plan().targets.len());
        summary.add_budgets(&outcome);
        if !args.no_report {
            let dir = if args.runs > 1 {
                report_dir.join(format!("seed-{seed}"))
            } else {
                report_dir.clone()
            };
            let r = report::RunReport {
                outcome: &outcome,
                plan: scenario.plan(),
                plan_file: &plan_file,
                post_op: &post_op,
                registration: match args.registration() {
                    RegistrationArg::Perfect => "perfect (the true poses)",
                    RegistrationArg::Pipeline => "the pipeline on simulated X-rays",
                },
                calibration: calibrate_cmd::describe_procedure_calibration(calibration.as_ref()),
                wall_s: elapsed.as_secs_f64(),
                or: scenario.operating_room(),
                ct: ct.as_ref(),
                log,
            };
            match report::write_run_report(&dir, &r) {
                Ok(_) => outln!(
                    "report: {} and {}",
                    dir.join("report.md").display(),
                    dir.join("report.html").display()
                ),
                Err(e) => {
                    eprintln!("error: report: {e}");
                    return ExitCode::FAILURE;
                }
            }
        }
        errors.extend(outcome.targets.iter().map(|t| t.tip_error_mm));
        // The documented end of the scenario (Done with every target without a fault).
        let expected = cfg.expected_end();
        let targets = scenario.plan().targets.len();
        let as_expected = expected.matches(&outcome, targets);
        print_fault_outcome(&outcome, &expected.describe(targets), as_expected);
        all_ok &= as_expected && !outcome.moved_while_stale;
    }
    if args.runs > 1 && !errors.is_empty() {
        let n = errors.len() as f64;
        let mean = errors.iter().sum::<f64>() / n;
        let max = errors.iter().cloned().fold(0.0, f64::max);
        outln!(
            "\n{} procedures, {} insertions: tip error {:.3} mm mean, {:.3} mm max",
            args.runs,
            errors.len(),
            mean,
            max
        );
    }
    // The targets over the seeded procedures (not for an injected fault, whose run is
    // meant to stop short).
    if args.fault.is_none() {
        let table = summary.to_markdown();
        outln!("\n{table}");
        if !summary.passes() {
            outln!("targets: FAIL");
            all_ok = false;
        } else {
            outln!("targets: PASS");
        }
        if args.runs > 1 && !args.no_report {
            let p = report_dir.join("summary.md");
            let text = format!("# Foramen simulated procedures: summary\n\n{table}");
            if let Err(e) = std::fs::create_dir_all(&report_dir).and_then(|()| std::fs::write(&p, text)) {
                eprintln!("error: {}: {e}", p.display());
                all_ok = false;
            }
        }
    }
    if all_ok { ExitCode::SUCCESS } else { ExitCode::FAILURE }
}

/// Finishes the recorder, then reads the log back and replays it, printing the verdict.
fn finish_log(sink: Box<dyn StepSink>, path: &Path) -> bool {
    let sink: Box<dyn std::any::Any> = sink;
    let Ok(sink) = sink.downcast::<LogSink>() else {
        return false;
    };
    let LogSink { recorder, error, .. } = *sink;
    if let Some(e) = error {
        eprintln!("error: recording failed: {e}");
        return false;
    }
    match recorder.finish() {
        Ok(summary) => outln!(
            "\nlog: {} ({} inputs, {} commands, {} traces; chain head {})",
            path.display(),
            summary.inputs,
            summary.commands,
            summary.traces,
            &summary.chain_head[..16]
        ),
        Err(e) => {
            eprintln!("error: finishing log {}: {e}", path.display());
            return false;
        }
    }
    stream_replay(path)
}

fn print_report(o: &RunOutcome, wall_s: f64) {
    outln!("# Foramen simulated procedure (seed {})", o.seed);
    outln!();
    outln!(
        "final phase: {:?}   simulated time: {:.1} s   controller inputs: {}   wall: {:.2} s",
        o.final_phase,
        o.end_time_ns as f64 * 1e-9,
        o.inputs,
        wall_s
    );
    outln!();
    outln!("| target | tip error (mm) | axis error (deg) | max lateral (mm) | in zone |");
    outln!("|---|---|---|---|---|");
    for t in &o.targets {
        outln!(
            "| {} | {:.3} | {:.3} | {:.3} | {} |",
            t.target,
            t.tip_error_mm,
            t.axis_error_deg,
            t.max_lateral_mm,
            if t.in_zone { "yes" } else { "NO" }
        );
    }
    outln!();
    outln!(
        "max true tip speed past the skin: {:.2} mm/s (limit 2.0)",
        o.max_tissue_speed_mm_s
    );
    let b = &o.breathing;
    let patient = if b.moves() {
        format!(
            "breathing {:.2} mm AP / {:.2} mm CC, period {:.2} s, exposures {}",
            b.amplitude_ct_mm[1],
            b.amplitude_ct_mm[2],
            b.period_ns * 1e-9,
            if o.respiratory_gated {
                "gated at its mean position"
            } else {
                "not gated"
            }
        )
    } else {
        "a still patient".to_owned()
    };
    let needle = if o.deflection.bends() {
        format!(
            "needles bending {:.2} mm at 60 mm, {}",
            o.deflection.at_60mm,
            if o.deflection_compensated {
                "compensated"
            } else {
                "not compensated"
            }
        )
    } else {
        "straight needles".to_owned()
    };
    outln!("world: {patient}; {needle}");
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
        outln!("guards: none fired");
    } else {
        outln!("guards that stopped or rejected:");
        for (t, h, d, v, th) in stops {
            outln!(
                "  t={:.3} s  {:?}  {:?}  value {:.4}  threshold {:.4}",
                *t as f64 * 1e-9,
                h,
                d,
                v,
                th
            );
        }
    }
    if let Some((target, check, value, threshold)) = o.plan_rejected {
        outln!("plan rejected (H9): target {target}, check {check:?}, value {value:.4}, threshold {threshold:.4}");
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
    outln!("limit/warn records: {limits}");
    if let Some(r) = &o.registration {
        print_registration(r);
    }
    outln!("phase timeline:");
    for line in timeline_lines(&o.transitions) {
        outln!("{line}");
    }
}

/// The phase timeline as printed: each change of phase on its own line, and each run of steps
/// within one phase (the acquisition's views and device configurations) folded into one line.
fn timeline_lines<P: std::fmt::Debug + PartialEq>(transitions: &[(u64, P, P)]) -> Vec<String> {
    let secs = |t: u64| t as f64 * 1e-9;
    let mut out = Vec::new();
    let mut i = 0;
    while i < transitions.len() {
        let (t, from, to) = &transitions[i];
        if from != to {
            out.push(format!("  t={:8.3} s  {from:?} -> {to:?}", secs(*t)));
            i += 1;
            continue;
        }
        let run = transitions[i..]
            .iter()
            .take_while(|(_, f, g)| f == from && g == from)
            .count();
        let last = transitions[i + run - 1].0;
        out.push(if run == 1 {
            format!("  t={:8.3} s  {from:?}: 1 step", secs(*t))
        } else {
            format!(
                "  t={:8.3} s  {from:?}: {run} steps, the last at t={:.3} s",
                secs(*t),
                secs(last)
            )
        });
        i += run;
    }
    out
}

/// What was injected and how the procedure ended against its documented end.
fn print_fault_outcome(o: &RunOutcome, expected: &str, as_expected: bool) {
    for f in &o.faults {
        let until = f
            .ended_ns
            .map_or(String::new(), |t| format!(" until t={:.3} s", t as f64 * 1e-9));
        outln!(
            "fault: {} — injected at t={:.3} s{until}",
            f.what,
            f.started_ns as f64 * 1e-9
        );
    }
    for (t, op) in &o.operator {
        outln!("operator: {op:?} at t={:.3} s", *t as f64 * 1e-9);
    }
    let ended = if o.aborted {
        format!("{:?} (aborted), {} targets", o.final_phase, o.targets.len())
    } else {
        format!("{:?}, {} targets", o.final_phase, o.targets.len())
    };
    outln!(
        "end: {ended}; expected {expected}: {}",
        if as_expected { "as expected" } else { "NOT AS EXPECTED" }
    );
}

/// The pipeline's registration against the simulated truth (never fed back).
fn print_registration(r: &foramen_sim::RegistrationReport) {
    outln!(
        "registration (request {}), errors against the simulated truth:",
        r.request_id
    );
    if let Some(e) = &r.error {
        outln!("  failed: {e}");
    }
    for e in r
        .vertebrae
        .iter()
        .chain(&r.vertebrae_in_carm)
        .chain(&r.device)
        .chain(&r.views)
        .chain(&r.init)
    {
        outln!("  {:<22} {:7.3} mm  {:6.3}°", e.name, e.mm, e.deg);
    }
    if !r.relative_to_device.is_empty() {
        let depths: Vec<String> = r
            .relative_to_device
            .iter()
            .map(|o| format!("{:+.2}", o.depth_mm))
            .collect();
        let across = r.relative_to_device.iter().map(|o| o.in_plane_mm).fold(0.0, f64::max);
        outln!(
            "  vertebrae relative to the device in C0: depth {} mm, across the ray at most {across:.2} mm",
            depths.join(" ")
        );
    }
    if let Some(res) = &r.result {
        let m = &res.metrics;
        outln!(
            "  metrics: view cost {:.3?}, converged {}, spread {:.3} mm / {:.3}°",
            m.view_cost.as_slice(),
            m.converged,
            m.spread_mm,
            m.spread_rad.to_degrees()
        );
    }
}

#[cfg(test)]
mod tests {
    use super::{Cli, Cmd, RegistrationArg, timeline_lines};
    use clap::Parser;

    fn registration_of(args: &[&str]) -> RegistrationArg {
        match Cli::try_parse_from(args).expect("arguments").command {
            Cmd::Simulate(a) => a.registration(),
            _ => unreachable!("a simulate command"),
        }
    }

    #[test]
    fn the_default_procedure_runs_the_registration_pipeline() {
        assert_eq!(registration_of(&["foramen", "simulate"]), RegistrationArg::Pipeline);
        assert_eq!(
            registration_of(&["foramen", "simulate", "--registration", "perfect"]),
            RegistrationArg::Perfect
        );
        // The fault's wrong result replaces a perfect registration.
        assert_eq!(
            registration_of(&["foramen", "simulate", "--fault", "bad-registration"]),
            RegistrationArg::Perfect
        );
        assert_eq!(
            registration_of(&["foramen", "simulate", "--fault", "tracker-dropout"]),
            RegistrationArg::Pipeline
        );
    }

    #[test]
    fn the_timeline_folds_steps_within_a_phase() {
        let tr = [
            (0, "Idle", "Acquire"),
            (2_000_000_000, "Acquire", "Acquire"),
            (2_500_000_000, "Acquire", "Acquire"),
            (3_000_000_000, "Acquire", "Register"),
            (4_000_000_000, "Register", "Register"),
            (5_000_000_000, "Register", "Approach"),
        ];
        assert_eq!(
            timeline_lines(&tr),
            [
                "  t=   0.000 s  \"Idle\" -> \"Acquire\"",
                "  t=   2.000 s  \"Acquire\": 2 steps, the last at t=2.500 s",
                "  t=   3.000 s  \"Acquire\" -> \"Register\"",
                "  t=   4.000 s  \"Register\": 1 step",
                "  t=   5.000 s  \"Register\" -> \"Approach\"",
            ]
        );
    }
}
