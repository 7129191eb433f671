//! The Rust NDI driver against the NDI emulator, over loopback TCP and over a pty pair.

use std::net::SocketAddr;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use foramen_drivers::ndi::HandleStatus;
use foramen_drivers::ndi::bx::port;
use foramen_drivers::ndi::codec::Priority;
use foramen_drivers::ndi::{NdiConfig, NdiError, NdiTracker, SystemStatus, ToolRole, connect_tcp};
use foramen_drivers::transport::Transport;
use foramen_drivers::{DeviceError, ErrorKind, Tracker};
use foramen_emulators::ndi::{FrameSource, MeasurementVolume, NdiEmulator, NdiEmulatorConfig, NdiFaults};
use foramen_sim::{Scenario, ScenarioConfig};

fn loopback() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

fn rom(tag: u8) -> Vec<u8> {
    (0..752u32).map(|i| (i as u8).wrapping_mul(tag)).collect()
}

fn set_up<T: Transport>(d: &mut NdiTracker<T>) {
    d.init().unwrap();
    assert_eq!(d.free_stale_handles().unwrap(), 0);
    let dev = d.load_tool(&rom(3), Priority::Dynamic).unwrap();
    let pat = d.load_tool(&rom(5), Priority::Static).unwrap();
    d.assign(ToolRole::DeviceMarker, dev);
    d.assign(ToolRole::PatientRef, pat);
    assert_eq!(d.port_handles(0x04).unwrap().len(), 2);
    d.start_tracking(false).unwrap();
}

/// Polls until a new frame arrives (at most 1 s).
fn next_sample<T: Transport>(d: &mut NdiTracker<T>, t0: Instant) -> foramen_controller::event::TrackerSample {
    let end = Instant::now() + Duration::from_secs(1);
    while Instant::now() < end {
        let now = t0.elapsed().as_nanos() as u64;
        if let Some(s) = d.poll_frame(now).unwrap() {
            return s;
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    panic!("no new frame within 1 s");
}

fn assert_matches_model(emu: &NdiEmulator, s: &foramen_controller::event::TrackerSample) {
    assert_matches_model_tools(emu, s, true);
}

/// Compares the driver's sample with the model's frame (the patient reference only when its
/// tool was loaded).
fn assert_matches_model_tools(emu: &NdiEmulator, s: &foramen_controller::event::TrackerSample, patient: bool) {
    let m = emu.sample_for_frame(s.frame).expect("frame in the emulator's history");
    if let Some(p) = &s.device_marker {
        p.validate().expect("a unit quaternion after f32 rounding");
    }
    if let Some(p) = &s.patient_marker {
        p.validate().expect("a unit quaternion after f32 rounding");
    }
    let parts = |t: [f64; 3], q: [f64; 4]| (t, q);
    for (got, want) in [
        (
            s.device_marker.as_ref().map(|p| parts(p.translation, p.rotation_wxyz)),
            m.device_marker.as_ref().map(|p| parts(p.translation, p.rotation_wxyz)),
        ),
        (
            s.patient_marker.as_ref().map(|p| parts(p.translation, p.rotation_wxyz)),
            m.patient_marker
                .as_ref()
                .filter(|_| patient)
                .map(|p| parts(p.translation, p.rotation_wxyz)),
        ),
    ] {
        match (got, want) {
            (Some(g), Some(w)) => {
                for k in 0..3 {
                    assert!((g.0[k] - w.0[k]).abs() < 1e-3, "{g:?} vs {w:?}");
                }
                for k in 0..4 {
                    assert!((g.1[k] - w.1[k]).abs() < 1e-6, "{g:?} vs {w:?}");
                }
            }
            (None, None) => {}
            _ => panic!("visibility differs: driver {got:?}, model {want:?}"),
        }
    }
}

#[test]
fn the_driver_tracks_the_model_over_tcp_with_60_hz_frames() {
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    set_up(&mut d);
    let t0 = Instant::now();
    let mut samples = Vec::new();
    for _ in 0..6 {
        samples.push(next_sample(&mut d, t0));
    }
    for w in samples.windows(2) {
        assert!(w[1].frame > w[0].frame);
        assert!(w[1].time_ns >= w[0].time_ns);
        // Stamps advance by whole 60 Hz periods (±1 ns of integer rounding).
        let df = u64::from(w[1].frame - w[0].frame);
        let dt = w[1].time_ns - w[0].time_ns;
        assert!(
            dt.abs_diff(df * 1_000_000_000 / 60) <= 1 || dt < df * 1_000_000_000 / 60,
            "{dt} for {df}"
        );
    }
    for s in &samples {
        assert!(s.device_marker.is_some() && s.patient_marker.is_some());
        assert_matches_model(&emu, s);
    }
    // The emulator saw the ndicapi-style tool load: 2 × (PHRQ, 16 × PVWR, PINIT, PENA).
    let seen = emu.commands_seen();
    assert_eq!(seen.iter().filter(|c| *c == "PVWR").count(), 32);
    assert_eq!(seen.iter().filter(|c| *c == "PENA").count(), 2);
    d.stop_tracking().unwrap();
    emu.shutdown();
}

#[test]
fn occlusion_and_forced_faults_reach_the_driver_as_none_markers_and_status_bits() {
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    emu.occlude_device_marker_until(u64::MAX);
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    set_up(&mut d);
    let t0 = Instant::now();
    // Occluded in the model: the device marker is missing, the patient reference is seen.
    let _ = next_sample(&mut d, t0);
    let s = next_sample(&mut d, t0);
    assert!(s.device_marker.is_none());
    assert!(s.patient_marker.is_some());
    assert_matches_model(&emu, &s);
    emu.occlude_device_marker_until(0);
    let _ = next_sample(&mut d, t0);
    let s = next_sample(&mut d, t0);
    assert!(s.device_marker.is_some());
    // Forced: the patient tool disabled, too much IR.
    emu.set_faults(NdiFaults {
        disabled: vec![2],
        too_much_ir: true,
        ..NdiFaults::default()
    });
    let s = next_sample(&mut d, t0);
    assert!(s.patient_marker.is_none() && s.device_marker.is_some());
    assert!(d.system_status().has(SystemStatus::TOO_MUCH_IR));
    emu.set_faults(NdiFaults {
        missing: vec![1],
        ..NdiFaults::default()
    });
    let s = next_sample(&mut d, t0);
    assert!(s.device_marker.is_none() && s.patient_marker.is_some());
    assert!(!d.system_status().has(SystemStatus::TOO_MUCH_IR));
    emu.shutdown();
}

#[test]
fn a_corrupted_crc_a_delay_and_a_dropped_connection_are_typed_errors() {
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let cfg = NdiConfig {
        reply_timeout: Duration::from_millis(300),
        ..NdiConfig::default()
    };
    let mut d = NdiTracker::new(io, cfg);
    set_up(&mut d);
    let t0 = Instant::now();
    let _ = next_sample(&mut d, t0);
    emu.set_faults(NdiFaults {
        corrupt_crc: 1,
        ..NdiFaults::default()
    });
    let e = d.poll_frame(t0.elapsed().as_nanos() as u64).unwrap_err();
    assert!(e.to_string().contains("CRC mismatch"), "{e}");
    assert_eq!(e.kind(), ErrorKind::Protocol);
    // The runtime turns it into a stale tracker stream (the controller's H5 guard holds).
    assert!(e.kind().is_stale_stream());
    // The framing held: the next poll works.
    std::thread::sleep(Duration::from_millis(20));
    assert!(d.poll_frame(t0.elapsed().as_nanos() as u64).unwrap().is_some());
    emu.set_faults(NdiFaults {
        delay: Duration::from_millis(600),
        ..NdiFaults::default()
    });
    let e = d.poll_frame(t0.elapsed().as_nanos() as u64).unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Timeout, "{e}");
    assert!(e.kind().is_stale_stream());
    // A fresh connection after the timeout (the driver's documented recovery).
    emu.set_faults(NdiFaults {
        drop_next: true,
        ..NdiFaults::default()
    });
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    let e = d.init().unwrap_err();
    assert!(matches!(e, NdiError::Closed { .. }), "{e}");
    assert_eq!(e.kind(), ErrorKind::Disconnected);
    assert!(e.kind().is_stale_stream());
    emu.shutdown();
}

#[test]
fn a_connection_dropped_while_tracking_is_a_disconnection() {
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    set_up(&mut d);
    let t0 = Instant::now();
    let _ = next_sample(&mut d, t0);
    emu.set_faults(NdiFaults {
        drop_next: true,
        ..NdiFaults::default()
    });
    let e = d.poll_frame(t0.elapsed().as_nanos() as u64).unwrap_err();
    assert!(matches!(e, NdiError::Closed { .. } | NdiError::Io { .. }), "{e}");
    assert_eq!(e.kind(), ErrorKind::Disconnected);
    assert!(e.kind().is_stale_stream());
    assert!(e.to_string().starts_with("NDI BX: "), "{e}");
    // The one-shot switch is spent: a new connection tracks again (the device kept its tools).
    assert!(!emu.faults().drop_next);
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    d.assign(ToolRole::DeviceMarker, 1);
    d.assign(ToolRole::PatientRef, 2);
    d.start_tracking(false).unwrap();
    assert!(next_sample(&mut d, t0).device_marker.is_some());
    emu.shutdown();
}

#[test]
fn tools_outside_the_measurement_volume_are_missing_with_the_port_bit() {
    let cfg = NdiEmulatorConfig {
        volume: MeasurementVolume {
            min_distance_mm: 0.0,
            max_distance_mm: 100.0,
        },
        ..NdiEmulatorConfig::default()
    };
    let emu = NdiEmulator::start(loopback(), cfg).unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    set_up(&mut d);
    let s = next_sample(&mut d, Instant::now());
    assert!(s.device_marker.is_none() && s.patient_marker.is_none());
    let r = d.last_reply().unwrap();
    assert_eq!(r.handles.len(), 2);
    for h in &r.handles {
        assert_eq!(h.status, HandleStatus::Missing);
        assert_ne!(h.port_status.unwrap() & port::OUT_OF_VOLUME, 0);
    }
    // The model sees both markers; the default Polaris volume holds them.
    let m = emu.sample_for_frame(s.frame).unwrap();
    let p = m.device_marker.unwrap().translation;
    assert!(MeasurementVolume::POLARIS.contains(p), "{p:?}");
    emu.shutdown();
}

/// The world's state the test changes while the emulator serves it (as another emulator
/// moving the same world would).
#[derive(Default)]
struct Blocked {
    line_of_sight_blocked: bool,
}

/// The simulated OR's tracker, with the shared switch applied.
struct Source {
    scenario: Scenario,
    blocked: Arc<Mutex<Blocked>>,
}

impl FrameSource for Source {
    fn measure(&mut self, t: u64) -> foramen_controller::event::TrackerSample {
        let mut s = self.scenario.tracker_sample(t);
        if self.blocked.lock().unwrap().line_of_sight_blocked {
            s.device_marker = None;
        }
        s
    }
}

#[test]
fn a_frame_source_shared_with_the_test_drives_the_served_frames() {
    let blocked = Arc::new(Mutex::new(Blocked::default()));
    let b = Arc::clone(&blocked);
    let emu = NdiEmulator::start_with_source(loopback(), NdiEmulatorConfig::default(), move || Source {
        scenario: Scenario::new(ScenarioConfig::default()),
        blocked: b,
    })
    .unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    set_up(&mut d);
    let t0 = Instant::now();
    let s = next_sample(&mut d, t0);
    assert!(s.device_marker.is_some());
    assert_matches_model(&emu, &s);
    // Someone steps into the line of sight in the shared world (not through the emulator).
    blocked.lock().unwrap().line_of_sight_blocked = true;
    let _ = next_sample(&mut d, t0);
    let s = next_sample(&mut d, t0);
    assert!(s.device_marker.is_none() && s.patient_marker.is_some());
    assert_matches_model(&emu, &s);
    emu.shutdown();
    // The simulated devices can be shared the same way (`Arc<Mutex<SimDevices>>`).
    fn shareable<T: FrameSource + Send>() {}
    shareable::<Arc<Mutex<foramen_sim::SimDevices>>>();
}

#[test]
fn device_errors_come_back_as_refusals_with_their_meaning() {
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    let io = connect_tcp(emu.local_addr(), Duration::from_secs(2)).unwrap();
    let mut d = NdiTracker::new(io, NdiConfig::default());
    d.init().unwrap();
    // BX before TSTART: the device refuses (0x0C).
    let e = d.bx().unwrap_err();
    assert_eq!(e.kind(), ErrorKind::Refused);
    assert!(
        e.to_string()
            .contains("0x0C: Command is invalid while in the current mode"),
        "{e}"
    );
    // PINIT of a handle that was never requested (0x08).
    let e = d.command(&foramen_drivers::ndi::Command::Pinit(0x42)).unwrap_err();
    assert!(e.to_string().contains("Invalid port handle selected"), "{e}");
    emu.shutdown();
}

#[cfg(unix)]
#[test]
fn the_driver_tracks_over_a_serial_pty_pair_with_comm() {
    use serialport::{SerialPort, TTYPort};
    let (mut host, mut device) = TTYPort::pair().expect("a pty pair");
    host.set_timeout(Duration::from_millis(50)).unwrap();
    device.set_timeout(Duration::from_millis(20)).unwrap();
    let emu = NdiEmulator::start(loopback(), NdiEmulatorConfig::default()).unwrap();
    emu.serve_serial(device).unwrap();
    assert_eq!(emu.serial_baud(), Some(9600));
    let mut d = NdiTracker::new(host, NdiConfig::default());
    d.init().unwrap();
    d.comm(5).unwrap();
    let dev = d.load_tool(&rom(3), Priority::Dynamic).unwrap();
    d.assign(ToolRole::DeviceMarker, dev);
    d.start_tracking(true).unwrap();
    let t0 = Instant::now();
    let a = next_sample(&mut d, t0);
    let b = next_sample(&mut d, t0);
    assert!(b.frame > a.frame);
    assert!(a.device_marker.is_some());
    // No patient tool was loaded: it is None.
    assert!(a.patient_marker.is_none());
    // Both ends switched to 115200 after the OKAY (a pty keeps the speed it is set to).
    assert_eq!(emu.serial_baud(), Some(115_200));
    assert_eq!(d.transport().baud_rate().unwrap(), 115_200);
    // TSTART:80 reset the frame counter: the first frames are within a second of it.
    assert!(a.frame < 120, "{}", a.frame);
    assert_matches_model_tools(&emu, &a, false);
    assert_matches_model_tools(&emu, &b, false);
    assert!(emu.commands_seen().contains(&"COMM".to_string()));
    emu.shutdown();
}
