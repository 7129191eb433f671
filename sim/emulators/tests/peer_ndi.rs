//! The NDI emulator against a real Combined API client: PLUS's ndicapi (PyPI `ndicapi` 3.7.6,
//! `ndicapy`), run as `tests/peers/ndi.py` with the peers' venv. It opens the emulator with
//! `ndiOpenNetwork("127.0.0.1", port)` (port 0 picked here, so tests may run in parallel), or
//! with `ndiOpen` on a pty (then `COMM` to 115200), loads two tools from ROM files (`PHRQ`,
//! `ndiPVWRFromFile`, `PINIT`, `PENA`), starts tracking and decodes BX replies; the transforms
//! it decodes must be the emulator model's, the hidden tool must be MISSING, and the frame
//! numbers must advance at 60 Hz.
//!
//! The script runs with an empty `PATH`: `ndiOpenNetwork` needs no `ping` (only
//! scikit-surgerynditracker runs one), so no shim is installed.

use std::io::Read;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use foramen_emulators::ndi::{NdiEmulator, NdiEmulatorConfig, NdiFaults};

mod common;

struct Line {
    handle: u8,
    frame: u32,
    port_status: u32,
    t_s: f64,
    /// `q0 qx qy qz x y z err`, or `None` when MISSING/DISABLED.
    values: Option<[f64; 8]>,
    status: String,
}

fn parse_frame(rest: &str) -> Line {
    let f: Vec<&str> = rest.split_whitespace().collect();
    let values = (f[4] == "VALID").then(|| {
        let v: Vec<f64> = f[5..13].iter().map(|x| x.parse().unwrap()).collect();
        [v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7]]
    });
    Line {
        handle: f[0].parse().unwrap(),
        frame: f[1].parse().unwrap(),
        port_status: f[2].parse().unwrap(),
        t_s: f[3].parse().unwrap(),
        values,
        status: f[4].to_string(),
    }
}

/// Runs `ndi.py <mode> <where>` against `emu` with the patient tool (handle 2) hidden, and
/// checks what ndicapi decoded against the emulator's model; returns the script's output.
fn run_and_check(emu: &NdiEmulator, mode: &str, place: &str) -> String {
    let py = common::python();
    let script = common::repo_root().join("tests/peers/ndi.py");
    emu.set_faults(NdiFaults {
        missing: vec![2],
        ..NdiFaults::default()
    });
    let dir = std::env::temp_dir().join(format!("foramen-peer-ndi-{}-{mode}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let roms = [dir.join("device.rom"), dir.join("patient.rom")];
    for (k, r) in roms.iter().enumerate() {
        let bytes: Vec<u8> = (0..752u32).map(|i| (i as u8).wrapping_mul(3 + 2 * k as u8)).collect();
        std::fs::write(r, bytes).unwrap();
    }
    let empty_path = dir.join("empty-path");
    std::fs::create_dir_all(&empty_path).unwrap();
    let mut child = Command::new(&py)
        .arg(&script)
        .args([mode, place])
        .args(&roms)
        .arg("20")
        .env("PATH", &empty_path)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut out = child.stdout.take().unwrap();
    let mut err = child.stderr.take().unwrap();
    let reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = out.read_to_string(&mut s);
        s
    });
    let err_reader = std::thread::spawn(move || {
        let mut s = String::new();
        let _ = err.read_to_string(&mut s);
        s
    });
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break s;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            let _ = child.wait();
            panic!("ndi.py did not finish in 30 s");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    let stdout = reader.join().unwrap();
    let stderr = err_reader.join().unwrap();
    let _ = std::fs::remove_dir_all(&dir);
    assert!(status.success(), "ndi.py failed ({status}):\n{stdout}\n{stderr}");

    let mut handles = Vec::new();
    let mut frames = Vec::new();
    let mut refused = None;
    for line in stdout.lines() {
        if let Some(rest) = line.strip_prefix("HANDLE ") {
            handles.push(rest.split_whitespace().nth(1).unwrap().parse::<u8>().unwrap());
        } else if let Some(rest) = line.strip_prefix("FRAME ") {
            frames.push(parse_frame(rest));
        } else if let Some(rest) = line.strip_prefix("REFUSED ") {
            refused = Some(rest.to_string());
        } else if let Some(rest) = line.strip_prefix("SYSTEM ") {
            assert_eq!(rest, "0");
        }
    }
    assert!(stdout.trim_end().ends_with("DONE"), "{stdout}");
    // Our ERROR08 reached ndicapi with its meaning.
    assert_eq!(
        refused.as_deref(),
        Some("8 POLARIS 0x08: Invalid port handle selected"),
        "{stdout}"
    );
    assert_eq!(handles, vec![1, 2]);

    let device: Vec<&Line> = frames.iter().filter(|l| l.handle == 1).collect();
    let patient: Vec<&Line> = frames.iter().filter(|l| l.handle == 2).collect();
    assert_eq!(device.len(), 20);
    assert_eq!(patient.len(), 20);
    for p in &patient {
        assert_eq!(p.status, "MISSING");
        assert!(p.values.is_none());
    }
    for l in &device {
        // Occupied, initialised, enabled.
        assert_eq!(l.port_status, 0x31);
        let v = l.values.expect("the device marker is valid");
        let m = emu
            .sample_for_frame(l.frame)
            .and_then(|s| s.device_marker)
            .expect("the frame is in the emulator's history");
        for k in 0..4 {
            assert!((v[k] - m.rotation_wxyz[k]).abs() < 1e-6, "{v:?} vs {m:?}");
        }
        for k in 0..3 {
            assert!((v[4 + k] - m.translation[k]).abs() < 1e-3, "{v:?} vs {m:?}");
        }
        assert!((v[7] - 0.25).abs() < 1e-6, "rms {}", v[7]);
    }
    // Frame numbers increase and advance at the tracker's 60 Hz.
    for w in device.windows(2) {
        assert!(w[1].frame > w[0].frame);
    }
    let (a, b) = (device[0], device[device.len() - 1]);
    let rate = f64::from(b.frame - a.frame) / (b.t_s - a.t_s);
    assert!((40.0..80.0).contains(&rate), "{rate} Hz");
    // ndiPVWRFromFile wrote each ROM as 16 chunks of 64 bytes.
    let seen = emu.commands_seen();
    assert_eq!(seen.iter().filter(|c| *c == "PVWR").count(), 32);
    for c in ["INIT", "PHSR", "PHRQ", "PINIT", "PENA", "TSTART", "BX", "TSTOP"] {
        assert!(seen.iter().any(|s| s == c), "{c} not seen: {seen:?}");
    }
    stdout
}

#[test]
fn ndicapi_tracks_two_tools_over_tcp_and_decodes_the_models_transforms() {
    let emu = NdiEmulator::start("127.0.0.1:0".parse().unwrap(), NdiEmulatorConfig::default()).unwrap();
    let port = emu.local_addr().port().to_string();
    run_and_check(&emu, "tcp", &port);
    emu.shutdown();
}

#[cfg(unix)]
#[test]
fn ndicapi_tracks_over_a_serial_pty_after_comm_to_115200() {
    use serialport::{SerialPort, TTYPort};
    let (mut device_end, host_end) = TTYPort::pair().expect("a pty pair");
    device_end.set_timeout(Duration::from_millis(20)).unwrap();
    let path = host_end.name().expect("the pty's path");
    let emu = NdiEmulator::start("127.0.0.1:0".parse().unwrap(), NdiEmulatorConfig::default()).unwrap();
    emu.serve_serial(device_end).unwrap();
    let out = run_and_check(&emu, "serial", &path);
    assert!(out.contains("COMM COMM:50000"), "{out}");
    assert!(emu.commands_seen().iter().any(|c| c == "COMM"));
    assert_eq!(emu.serial_baud(), Some(115_200));
    drop(host_end);
    emu.shutdown();
}
