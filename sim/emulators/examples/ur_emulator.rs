//! Serves the UR emulator (a UR10e from the default scenario) on the standard ports of
//! 127.0.0.1 (RTDE 30004, Dashboard 29999, secondary 30002, realtime 30003) for `--seconds N`
//! (default 60), for trying clients by hand, then prints its counters.
//!
//! ```text
//! cargo run -p foramen-emulators --example ur_emulator -- --seconds 30
//! ```

use std::time::Duration;

use foramen_controller::kinematics::RobotModel;
use foramen_emulators::ur::{UrEmulator, UrEmulatorConfig};
use foramen_sim::{Scenario, ScenarioConfig};

fn main() -> Result<(), String> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let secs = match args.as_slice() {
        [] => 60.0,
        [flag, n] if flag == "--seconds" => n
            .parse::<f64>()
            .ok()
            .filter(|s| s.is_finite() && *s > 0.0)
            .ok_or_else(|| format!("--seconds {n:?}: not a positive number"))?,
        _ => return Err(format!("usage: ur_emulator [--seconds N] (got {args:?})")),
    };
    let dev = Scenario::new(ScenarioConfig {
        robot: RobotModel::Ur10e,
        ..ScenarioConfig::default()
    })
    .into_devices();
    let emu = UrEmulator::start(dev, &UrEmulatorConfig::standard_ports()).map_err(|e| e.to_string())?;
    println!(
        "UR emulator: RTDE {}, Dashboard {}, secondary {}, realtime {}",
        emu.rtde_addr(),
        emu.dashboard_addr(),
        emu.secondary_addr(),
        emu.realtime_addr()
    );
    std::thread::sleep(Duration::from_secs_f64(secs));
    println!("{:?}", emu.stats());
    println!("{:?}", emu.state());
    Ok(())
}
