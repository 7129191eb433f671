//! The reduced CI check of issue 7's targets and the report of `foramen simulate`: three seeded
//! procedures (perfect registration, the simulated calibration) must meet the targets (tip
//! error ≤ 2.0 mm mean and ≤ 4.0 mm max, orientation ≤ 1.5° mean, every tip in its zone, every
//! procedure completed; the exit status fails otherwise), and each seed's report must hold the
//! files it promises, with an achieved-points file that `foramen evaluate` scores exactly as the
//! procedure printed. The full figure is `foramen simulate --runs 50` (docs/simulation.md).

use std::path::PathBuf;
use std::process::Command;

const BIN: &str = env!("CARGO_BIN_EXE_foramen");

#[test]
fn three_seeded_procedures_meet_the_targets_and_their_reports_reproduce() {
    let dir = std::env::temp_dir().join(format!("foramen-simulate-report-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rep = dir.join("rep");
    let o = Command::new(BIN)
        .args([
            "simulate",
            "--registration",
            "perfect",
            "--runs",
            "3",
            "--seed",
            "1",
            "--no-log",
            "--report",
        ])
        .arg(&rep)
        .output()
        .expect("run foramen simulate");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(
        o.status.success(),
        "foramen simulate --runs 3 failed:\n{out}\n{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.contains("targets: PASS"), "{out}");
    for what in [
        "tip error, mean",
        "tip error, max",
        "orientation error",
        "inside their zones",
        "completed",
    ] {
        let line = out
            .lines()
            .find(|l| l.starts_with("| ") && l.contains(what))
            .unwrap_or_else(|| panic!("no {what} line:\n{out}"));
        assert!(line.ends_with("| PASS |"), "{line}");
    }
    let summary = std::fs::read_to_string(rep.join("summary.md")).expect("summary.md");
    assert!(summary.contains("3 procedures, 6 insertions evaluated"), "{summary}");
    let printed: Vec<&str> = out
        .lines()
        .filter_map(|l| l.strip_prefix("post-operative evaluation: "))
        .collect();
    assert_eq!(printed.len(), 3, "{out}");
    for (k, seed) in [1, 2, 3].into_iter().enumerate() {
        let d: PathBuf = rep.join(format!("seed-{seed}"));
        for f in [
            "report.md",
            "report.html",
            "plan.json",
            "achieved.json",
            "evaluation.csv",
            "projection-ap.png",
            "projection-lateral.png",
        ] {
            assert!(d.join(f).is_file(), "seed {seed}: no {f}");
        }
        let html = std::fs::read_to_string(d.join("report.html")).unwrap();
        assert_eq!(
            html.matches("data:image/png;base64,").count(),
            2,
            "two embedded pictures"
        );
        let md = std::fs::read_to_string(d.join("report.md")).unwrap();
        assert!(md.contains("## Error budget") && md.contains("| L1/L2 left |"), "{md}");
        // `foramen evaluate` on the written files gives the printed evaluation.
        let e = Command::new(BIN)
            .arg("evaluate")
            .arg(d.join("plan.json"))
            .arg("--achieved")
            .arg(d.join("achieved.json"))
            .output()
            .expect("run foramen evaluate");
        let eout = String::from_utf8_lossy(&e.stdout);
        assert!(e.status.success(), "{eout}");
        let last = eout.lines().last().unwrap_or_default();
        assert_eq!(last, printed[k], "seed {seed}");
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_breathing_patient_and_a_bending_needle_are_reported_and_booked_and_bad_values_refused() {
    // Two procedures with 0.5 mm of breathing (perfect registration of the still anatomy) and
    // needles bending 0.5 mm at 60 mm: the report says so, the budget books both, the targets
    // still hold; the compensation leaves less than half of the bend it leaves without.
    let dir = std::env::temp_dir().join(format!("foramen-simulate-breathing-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let rep = dir.join("rep");
    let o = Command::new(BIN)
        .args([
            "simulate",
            "--registration",
            "perfect",
            "--runs",
            "2",
            "--breathing-mm",
            "0.5",
            "--deflection-mm",
            "0.5",
            "--no-log",
            "--report",
        ])
        .arg(&rep)
        .output()
        .expect("run foramen simulate");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("targets: PASS"), "{out}");
    let budget = out
        .lines()
        .find(|l| l.starts_with("error budget over 4 insertions"))
        .unwrap_or_else(|| panic!("no budget line:\n{out}"));
    let breathing: f64 = budget
        .split("breathing ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no breathing part in `{budget}`"));
    assert!(breathing > 0.05 && breathing <= 0.56, "{budget}");
    let deflection: f64 = budget
        .split("deflection ")
        .nth(1)
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no deflection part in `{budget}`"));
    // Compensated (the default): what is left is the needles' own spread about the
    // prediction, about a third of the bend (0.150 mm mean over seeds 1–20, measured).
    assert!(deflection > 0.0 && deflection < 0.3, "{budget}");
    let report = std::fs::read_to_string(rep.join("seed-1").join("report.md")).expect("report.md");
    assert!(report.contains("Patient: breathing"), "{report}");
    assert!(report.contains("breathing mm (share)"), "{report}");
    assert!(report.contains("Needle: bends in tissue, 0.50 mm"), "{report}");
    assert!(report.contains("the controller aimed around the bend"), "{report}");
    assert!(report.contains("deflection mm (share)"), "{report}");
    // Not compensated, the same needles: the whole bend (0.521 mm mean over seeds 1–20).
    let o = Command::new(BIN)
        .args([
            "simulate",
            "--registration",
            "perfect",
            "--runs",
            "2",
            "--deflection-mm",
            "0.5",
            "--no-deflection-compensation",
            "--no-log",
            "--no-report",
        ])
        .output()
        .expect("run foramen simulate");
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{out}\n{}", String::from_utf8_lossy(&o.stderr));
    let uncompensated: f64 = out
        .lines()
        .find(|l| l.starts_with("error budget over 4 insertions"))
        .and_then(|l| l.split("deflection ").nth(1))
        .and_then(|s| s.split_whitespace().next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("no deflection part in:\n{out}"));
    assert!(
        uncompensated > 0.3 && uncompensated < 0.8 && uncompensated > 2.0 * deflection,
        "{uncompensated} mm uncompensated vs {deflection} mm compensated"
    );
    let _ = std::fs::remove_dir_all(&dir);

    for (bad, flag) in [
        ("--breathing-mm=-1", "--breathing-mm"),
        ("--breathing-mm=nan", "--breathing-mm"),
        ("--breathing-mm=11", "--breathing-mm"),
        ("--deflection-mm=-0.1", "--deflection-mm"),
        ("--deflection-mm=inf", "--deflection-mm"),
    ] {
        let o = Command::new(BIN)
            .args(["simulate", "--registration", "perfect", "--no-log", "--no-report", bad])
            .output()
            .expect("run foramen simulate");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{bad} was accepted");
        assert!(err.contains(flag) && err.contains("0–10 mm"), "{bad}: {err}");
    }
}
