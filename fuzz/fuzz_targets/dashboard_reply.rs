//! The UR Dashboard client on arbitrary reply bytes (the greeting, a `robotmode` reply, a
//! `safetymode` reply): it must never panic. The same body runs in CI as the proptest
//! `fuzz_dashboard_reply_never_panics` (drivers/src/ur/tests.rs).
#![no_main]

use foramen_drivers::transport::{Step, Transcript};
use foramen_drivers::ur::Dashboard;
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let a = data.len() / 3;
    let b = 2 * data.len() / 3;
    let t = Transcript::new([
        Step::Reply(data[..a].to_vec()),
        Step::Expect(b"robotmode\n".to_vec()),
        Step::Reply(data[a..b].to_vec()),
        Step::Expect(b"safetymode\n".to_vec()),
        Step::Reply(data[b..].to_vec()),
    ]);
    if let Ok(mut d) = Dashboard::new(t) {
        let _ = d.robot_mode();
        let _ = d.safety_mode();
    }
});
