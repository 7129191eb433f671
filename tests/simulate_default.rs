//! The README's main command in CI: `foramen simulate` on its built-in default — the whole
//! procedure with the real registration pipeline on simulated X-rays of the example CT, the
//! shipped six-target plan, the simulated calibration — must complete every target inside the
//! issue's thresholds (the command's exit status fails above them), replay its log bit-exactly,
//! and write the report with its pictures. One seed: the reduced version of
//! `foramen simulate --runs N` (docs/simulation.md has the measured seeds).

use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_foramen");

#[test]
fn the_default_procedure_completes_within_the_targets_and_replays_bit_exactly() {
    let dir = std::env::temp_dir().join(format!("foramen-simulate-default-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let log = dir.join("procedure.mcap");
    // Run from the repository root (the default plan and CT paths are relative to it).
    let o = Command::new(BIN)
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .arg("simulate")
        .arg("--log")
        .arg(&log)
        .output()
        .expect("run foramen simulate");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "foramen simulate failed:\n{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    for must in [
        "final phase: Done",
        "guards: none fired",
        // The default world: the patient breathes (gated exposures), the needles bend
        // (compensated).
        "world: breathing 0.50 mm AP / 0.25 mm CC, period ",
        "exposures gated at its mean position; needles bending 0.50 mm at 60 mm, compensated",
        "registration (request",
        "replay: BIT-EXACT",
        "6 of 6 tips inside their safety zones",
        "end: Done, 6 targets; expected Done, 6 of 6 targets: as expected",
        "targets: PASS",
    ] {
        assert!(out.contains(must), "no `{must}` in:\n{out}");
    }
    // The registration's own report: every vertebra T11–L3 within 3 mm of the truth.
    let vertebrae: Vec<f64> = out
        .lines()
        .filter(|l| l.trim_start().starts_with("vertebrae_") && !l.contains(" in C0"))
        .map(|l| {
            let mm = l.split_whitespace().nth(1).expect("an error in mm");
            mm.parse().unwrap_or_else(|e| panic!("`{l}`: {e}"))
        })
        .collect();
    assert_eq!(vertebrae.len(), 5, "{out}");
    // The investigators' diagnostic: each vertebra's depth relative to the device in C0, the
    // part of the error that reaches the patient frame, within the same 3 mm.
    let line = out
        .lines()
        .find_map(|l| {
            l.trim_start()
                .strip_prefix("vertebrae relative to the device in C0: depth ")
        })
        .unwrap_or_else(|| panic!("no relative depth line in:\n{out}"));
    let depths: Vec<f64> = line
        .split(" mm")
        .next()
        .expect("depths")
        .split_whitespace()
        .map(|d| d.parse().unwrap_or_else(|e| panic!("`{line}`: {e}")))
        .collect();
    assert_eq!(depths.len(), 5, "{line}");
    assert!(depths.iter().all(|d| d.abs() < 3.0), "relative depths {depths:?}");
    assert!(vertebrae.iter().all(|&e| e < 3.0), "vertebra errors {vertebrae:?}");
    let report = dir.join("procedure-report");
    for f in [
        "report.md",
        "report.html",
        "plan.json",
        "achieved.json",
        "evaluation.csv",
        "projection-ap.png",
        "projection-lateral.png",
        "overlay-view0-spine.png",
        "overlay-view2-config2.png",
    ] {
        assert!(report.join(f).is_file(), "no {f} in {}", report.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
