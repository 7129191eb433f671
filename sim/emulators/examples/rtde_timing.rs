//! Loopback timing of our UR driver against our UR emulator at 500 Hz (a UR10e, e-Series):
//! every cycle the driver reads the state package and sends a `speedj` command (through the
//! RTDE input registers our URScript program reads); the program echoes each command's counter
//! on `output_int_register_24`. Reports the cycles, the late packages (arriving more than one
//! period after the one before was due to be followed), the commands not echoed by the next
//! package, and the round trip from sending a command to receiving the package that echoes it.
//!
//! ```text
//! cargo run --release -p foramen-emulators --example rtde_timing -- --seconds 60
//! ```

use std::collections::VecDeque;
use std::net::TcpStream;
use std::time::{Duration, Instant};

use foramen_controller::event::RobotMode;
use foramen_controller::kinematics::RobotModel;
use foramen_drivers::Robot;
use foramen_drivers::ur::{UrConfig, UrRobot, connect, upload_script};
use foramen_emulators::ur::{UrEmulator, UrEmulatorConfig};
use foramen_sim::{Scenario, ScenarioConfig};

fn seconds() -> Result<f64, String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.as_slice() {
        [] => Ok(60.0),
        [flag, n] if flag == "--seconds" => n
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| format!("--seconds {n:?}: not a positive number")),
        _ => Err(format!("usage: rtde_timing [--seconds N] (got {args:?})")),
    }
}

fn percentile(sorted: &[f64], p: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((sorted.len() - 1) as f64 * p).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

fn next_package(r: &mut UrRobot<TcpStream>, t0: Instant) -> Result<Instant, String> {
    let give_up = Instant::now() + Duration::from_secs(2);
    loop {
        let now_ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
        match r.poll_state(now_ns) {
            Ok(Some(_)) => return Ok(Instant::now()),
            Ok(None) if Instant::now() < give_up => {}
            Ok(None) => return Err("no state package for 2 s".into()),
            Err(e) => return Err(e.to_string()),
        }
    }
}

fn main() -> Result<(), String> {
    let secs = seconds()?;
    let dev = Scenario::new(ScenarioConfig {
        robot: RobotModel::Ur10e,
        ..ScenarioConfig::default()
    })
    .into_devices();
    let emu = UrEmulator::start(dev, &UrEmulatorConfig::loopback()).map_err(|e| e.to_string())?;
    let period_s = emu.period_ns() as f64 * 1e-9;
    let timeout = Duration::from_secs(2);
    let stream = connect(emu.rtde_addr(), timeout).map_err(|e| format!("connecting: {e}"))?;
    let mut r = UrRobot::new(stream, UrConfig::default()).map_err(|e| e.to_string())?;
    let mut script = connect(emu.secondary_addr(), timeout).map_err(|e| format!("connecting: {e}"))?;
    upload_script(&mut script).map_err(|e| format!("uploading the program: {e}"))?;
    let t0 = Instant::now();
    while r.last_status().is_none_or(|s| s.mode() != RobotMode::Normal) {
        next_package(&mut r, t0)?;
        if t0.elapsed() > Duration::from_secs(5) {
            return Err("the program did not start".into());
        }
    }

    let start = Instant::now();
    let start_ts = r.last_status().map_or(0.0, |s| s.timestamp);
    let stats0 = emu.stats();
    let mut cycles: u64 = 0;
    let mut late: u64 = 0;
    let mut ts_gaps: u64 = 0;
    let mut prev_arrival = start;
    let mut prev_ts = start_ts;
    // (counter, sent at, packages received when sent)
    let mut pending: VecDeque<(i32, Instant, u64)> = VecDeque::new();
    let mut rtt_ms: Vec<f64> = Vec::new();
    let mut echoed_next: u64 = 0;
    let mut echoed_later: u64 = 0;
    let mut sent: u64 = 0;
    while start.elapsed().as_secs_f64() < secs {
        let arrival = next_package(&mut r, t0)?;
        cycles += 1;
        let Some(s) = r.last_status().copied() else {
            continue;
        };
        if arrival.duration_since(prev_arrival).as_secs_f64() > 2.0 * period_s {
            late += 1;
        }
        if s.timestamp - prev_ts > 1.5 * period_s {
            ts_gaps += 1;
        }
        prev_arrival = arrival;
        prev_ts = s.timestamp;
        while let Some(&(c, at, k)) = pending.front() {
            if s.ack.wrapping_sub(c) < 0 {
                break;
            }
            pending.pop_front();
            rtt_ms.push(arrival.duration_since(at).as_secs_f64() * 1e3);
            if cycles == k + 1 {
                echoed_next += 1;
            } else {
                echoed_later += 1;
            }
        }
        let t = s.timestamp - start_ts;
        let w = 0.05 * (2.0 * std::f64::consts::PI * 0.2 * t).sin();
        let qd = [w, -w, 0.5 * w, 0.0, 0.0, 0.0];
        let now_ns = u64::try_from(t0.elapsed().as_nanos()).unwrap_or(u64::MAX);
        r.command_joint_velocity(now_ns, &qd, 2 * emu.period_ns())
            .map_err(|e| e.to_string())?;
        sent += 1;
        pending.push_back((r.counter(), Instant::now(), cycles));
    }
    let wall = start.elapsed().as_secs_f64();
    let ctrl = prev_ts - start_ts;
    let stats = emu.stats();
    rtt_ms.sort_by(f64::total_cmp);
    // Still pending at the end and already past their next package: missed too.
    let overdue = pending.iter().filter(|(_, _, k)| k + 1 < cycles).count() as u64;
    let missed = echoed_later + overdue;
    println!(
        "rtde_timing: UR10e emulator ({:.0} Hz) + UrRobot over loopback TCP, {secs} s",
        1.0 / period_s
    );
    println!(
        "cycles {cycles} (wall {wall:.3} s, controller time {ctrl:.3} s, expected {:.0} cycles)",
        wall / period_s
    );
    println!(
        "late packages (> one period late): {late} ({:.3} %); timestamp gaps: {ts_gaps}; emulator tick overruns: {}",
        100.0 * late as f64 / cycles.max(1) as f64,
        stats.overruns - stats0.overruns
    );
    println!(
        "commands {sent}: echoed in the next package {echoed_next}, later {echoed_later}, unanswered at the end {}; missed (not in the next package) {missed} ({:.3} %)",
        pending.len(),
        100.0 * missed as f64 / sent.max(1) as f64
    );
    println!(
        "round trip command -> echo: p50 {:.3} ms, p99 {:.3} ms, max {:.3} ms",
        percentile(&rtt_ms, 0.5),
        percentile(&rtt_ms, 0.99),
        rtt_ms.last().copied().unwrap_or(f64::NAN)
    );
    println!("watchdog trips {}", stats.watchdog_trips);
    Ok(())
}
