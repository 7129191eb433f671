//! Universal Robots UR-10 / UR10e: the RTDE codec ([`rtde`], TCP 30004), the robot driver
//! ([`UrRobot`], state over RTDE, joint-velocity commands through RTDE input registers read by
//! our URScript program [`SCRIPT`]), the program upload (TCP 30002/30003, [`upload_script`]) and
//! the Dashboard client ([`dashboard`], TCP 29999).
//!
//! The register protocol of [`SCRIPT`] (upper register range, so a ur_rtde program's lower range
//! stays free): `input_int_register_24` command ([`CMD_KEEP_ALIVE`], [`CMD_SPEEDJ`],
//! [`CMD_STOP`]), `input_int_register_25` a counter written with every command, doubles 24..29
//! `qd`, 30 the hold time, 31 the acceleration; `output_int_register_24` echoes the last counter
//! taken. The program runs `speedj(qd, a, steptime)` every cycle while the hold lasts, and the
//! RTDE watchdog (`rtde_set_watchdog` on the counter, [`WATCHDOG_HZ`]) stops it when the host
//! stops writing.

pub mod dashboard;
mod driver;
pub mod rtde;

pub use dashboard::{Dashboard, DashboardError};
pub use driver::{OUTPUT_NAMES, UrConfig, UrError, UrRobot, UrStatus, connect, input_names};

use std::io::{self, Write};

/// Our URScript program (uploaded to port 30002 or 30003).
pub const SCRIPT: &str = include_str!("foramen_speedj.script");

/// The marker line that identifies [`SCRIPT`] (the emulator looks for it).
pub const SCRIPT_MARKER: &str = "# FORAMEN_SPEEDJ v1";

/// The minimum frequency (Hz) at which the host must write the counter register, or the
/// program stops (the value in [`SCRIPT`]'s `rtde_set_watchdog`).
pub const WATCHDOG_HZ: f64 = 10.0;

/// The command register.
pub const REG_COMMAND: usize = 24;
/// The counter register (int).
pub const REG_COUNTER: usize = 25;
/// The first of the six `qd` double registers; then the hold time and the acceleration.
pub const REG_QD: usize = 24;
/// The hold-time double register.
pub const REG_HOLD: usize = 30;
/// The acceleration double register.
pub const REG_ACCEL: usize = 31;
/// The output int register echoing the last counter taken.
pub const REG_ACK: usize = 24;

/// Command: keep-alive (feeds the watchdog; the current hold runs on).
pub const CMD_KEEP_ALIVE: i32 = 0;
/// Command: `speedj(qd, a, t)` held for the hold time.
pub const CMD_SPEEDJ: i32 = 1;
/// Command: zero velocity now.
pub const CMD_STOP: i32 = 2;

/// RTDE `robot_mode` RUNNING (powered, brakes released).
pub const ROBOT_MODE_RUNNING: i32 = 7;
/// RTDE `safety_mode` NORMAL.
pub const SAFETY_MODE_NORMAL: i32 = 1;
/// RTDE `safety_mode` REDUCED.
pub const SAFETY_MODE_REDUCED: i32 = 2;
/// RTDE `safety_mode` PROTECTIVE_STOP.
pub const SAFETY_MODE_PROTECTIVE_STOP: i32 = 3;
/// RTDE `safety_mode` SAFEGUARD_STOP.
pub const SAFETY_MODE_SAFEGUARD_STOP: i32 = 5;
/// RTDE `safety_mode` SYSTEM_EMERGENCY_STOP.
pub const SAFETY_MODE_SYSTEM_ESTOP: i32 = 6;
/// RTDE `safety_mode` ROBOT_EMERGENCY_STOP.
pub const SAFETY_MODE_ROBOT_ESTOP: i32 = 7;
/// RTDE `runtime_state` STOPPED.
pub const RUNTIME_STOPPED: u32 = 1;
/// RTDE `runtime_state` PLAYING.
pub const RUNTIME_PLAYING: u32 = 2;
/// `safety_status_bits`: protective stop.
pub const SAFETY_BIT_PROTECTIVE: u32 = 1 << 2;
/// `safety_status_bits`: safeguard stop.
pub const SAFETY_BIT_SAFEGUARD: u32 = 1 << 4;
/// `safety_status_bits`: system, robot or any emergency stop (bits 5, 6, 7).
pub const SAFETY_BITS_ESTOP: u32 = (1 << 5) | (1 << 6) | (1 << 7);

/// The names of the RTDE `robot_mode` values -1..=8 (the Dashboard's spelling).
pub const ROBOT_MODE_NAMES: [&str; 10] = [
    "NO_CONTROLLER",
    "DISCONNECTED",
    "CONFIRM_SAFETY",
    "BOOTING",
    "POWER_OFF",
    "POWER_ON",
    "IDLE",
    "BACKDRIVE",
    "RUNNING",
    "UPDATING_FIRMWARE",
];

/// The names of the RTDE `safety_mode` values 1..=13 (the Dashboard's spelling).
pub const SAFETY_MODE_NAMES: [&str; 13] = [
    "NORMAL",
    "REDUCED",
    "PROTECTIVE_STOP",
    "RECOVERY",
    "SAFEGUARD_STOP",
    "SYSTEM_EMERGENCY_STOP",
    "ROBOT_EMERGENCY_STOP",
    "VIOLATION",
    "FAULT",
    "VALIDATE_JOINT_ID",
    "UNDEFINED_SAFETY_MODE",
    "AUTOMATIC_MODE_SAFEGUARD_STOP",
    "SYSTEM_THREE_POSITION_ENABLING_STOP",
];

/// The name of a `robot_mode` value.
#[must_use]
pub fn robot_mode_name(mode: i32) -> Option<&'static str> {
    usize::try_from(mode + 1)
        .ok()
        .and_then(|i| ROBOT_MODE_NAMES.get(i))
        .copied()
}

/// The `robot_mode` value of a name.
#[must_use]
pub fn robot_mode_from_name(name: &str) -> Option<i32> {
    ROBOT_MODE_NAMES.iter().position(|n| *n == name).map(|i| i as i32 - 1)
}

/// The name of a `safety_mode` value.
#[must_use]
pub fn safety_mode_name(mode: i32) -> Option<&'static str> {
    usize::try_from(mode - 1)
        .ok()
        .and_then(|i| SAFETY_MODE_NAMES.get(i))
        .copied()
}

/// The `safety_mode` value of a name.
#[must_use]
pub fn safety_mode_from_name(name: &str) -> Option<i32> {
    SAFETY_MODE_NAMES.iter().position(|n| *n == name).map(|i| i as i32 + 1)
}

/// Uploads [`SCRIPT`] (send it to port 30002 or 30003; the controller runs it at once).
///
/// # Errors
/// The transport's write error.
pub fn upload_script<W: Write>(w: &mut W) -> io::Result<()> {
    w.write_all(SCRIPT.as_bytes())?;
    w.flush()
}

/// The controller's mode as the controller's events see it, from the RTDE state: an emergency
/// stop (safety mode or status bits) is `EmergencyStop`, a protective or safeguard stop is
/// `ProtectiveStop`, and a robot that is not RUNNING, a safety mode other than NORMAL/REDUCED,
/// or a program that is not PLAYING (nothing executes commands) is `NotReady`.
#[must_use]
pub fn robot_mode(
    robot_mode: i32,
    safety_mode: i32,
    safety_status_bits: u32,
    runtime_state: u32,
) -> foramen_controller::event::RobotMode {
    use foramen_controller::event::RobotMode;
    if matches!(safety_mode, SAFETY_MODE_SYSTEM_ESTOP | SAFETY_MODE_ROBOT_ESTOP)
        || safety_status_bits & SAFETY_BITS_ESTOP != 0
    {
        RobotMode::EmergencyStop
    } else if matches!(
        safety_mode,
        SAFETY_MODE_PROTECTIVE_STOP | SAFETY_MODE_SAFEGUARD_STOP | 12
    ) || safety_status_bits & (SAFETY_BIT_PROTECTIVE | SAFETY_BIT_SAFEGUARD) != 0
    {
        RobotMode::ProtectiveStop
    } else if robot_mode != ROBOT_MODE_RUNNING
        || !matches!(safety_mode, SAFETY_MODE_NORMAL | SAFETY_MODE_REDUCED)
        || runtime_state != RUNTIME_PLAYING
    {
        RobotMode::NotReady
    } else {
        RobotMode::Normal
    }
}

#[cfg(test)]
mod tests;
