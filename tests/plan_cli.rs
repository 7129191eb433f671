//! `foramen plan propose|render` and `foramen evaluate` from the command line: outputs and the
//! errors for bad input (exit 2, naming the input). The example-CT parts skip with a notice when
//! the CT is not cached (`scripts/fetch-ct.sh`).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

const BIN: &str = env!("CARGO_BIN_EXE_foramen");

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn tmp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("foramen-plan-cli-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn run(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run foramen")
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn plan_path() -> String {
    repo().join("plans/example-ct.plan.json").display().to_string()
}

/// Achieved points at the planned targets of the shipped plan, the base 30 mm back on the line;
/// the second target's tip moved `dz` mm along z.
fn write_achieved(dir: &Path, dz: f64) -> PathBuf {
    let plan = foramen_planning::PlanFile::load(plan_path()).unwrap();
    let targets: Vec<serde_json::Value> = plan
        .targets
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let len = t.line().length();
            let base: Vec<f64> = (0..3)
                .map(|a| t.target[a] + (t.entry[a] - t.target[a]) * 30.0 / len)
                .collect();
            let mut tip = t.target;
            if i == 1 {
                tip[2] += dz;
            }
            serde_json::json!({"label": t.label, "tip": tip, "base": base})
        })
        .collect();
    let p = dir.join("achieved.json");
    let doc = serde_json::json!({"version": 1, "frame": "ct_lps", "targets": targets});
    std::fs::write(&p, doc.to_string()).unwrap();
    p
}

#[test]
fn evaluate_prints_table_ii_and_writes_csv() {
    let dir = tmp_dir("eval");
    let ach = write_achieved(&dir, 0.0);
    let csv = dir.join("eval.csv");
    let o = run(&[
        "evaluate",
        &plan_path(),
        "--achieved",
        ach.to_str().unwrap(),
        "--csv",
        csv.to_str().unwrap(),
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{out}\n{err}");
    assert!(out.contains("tip error 0.00 ± 0.00 mm (max 0.00)"), "{out}");
    assert!(out.contains("6 of 6 tips inside"), "{out}");
    let c = std::fs::read_to_string(&csv).unwrap();
    assert_eq!(c.lines().count(), 7);
    assert!(c.starts_with("label,tip_error_mm,orientation_error_deg,zone_depth_mm,inside"));
    // A tip 30 mm off is outside its zone: exit 1, reported.
    let ach = write_achieved(&dir, 30.0);
    let o = run(&["evaluate", &plan_path(), "--achieved", ach.to_str().unwrap()]);
    let (out, _) = text(&o);
    assert_eq!(o.status.code(), Some(1), "{out}");
    assert!(out.contains("5 of 6 tips inside") && out.contains("NO"), "{out}");
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn bad_input_is_refused_with_exit_2_naming_it() {
    let dir = tmp_dir("bad");
    let ach = dir.join("a.json");
    std::fs::write(
        &ach,
        r#"{"version":1,"frame":"ct_lps","targets":[{"label":"L4/L5 left","tip":[0,0,0],"base":[0,0,9]}]}"#,
    )
    .unwrap();
    let o = run(&["evaluate", &plan_path(), "--achieved", ach.to_str().unwrap()]);
    let (_, err) = text(&o);
    assert_eq!(o.status.code(), Some(2));
    assert!(err.contains("a.json") && err.contains("L4/L5 left"), "{err}");
    let missing = dir.join("none");
    let m = missing.to_str().unwrap();
    for args in [
        vec!["plan", "propose", "out.json", "--ct-dir", m],
        vec!["plan", "render", &plan_path(), m, "--ct-dir", m],
    ] {
        let o = run(&args);
        let (_, err) = text(&o);
        assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains("cxr.nii.gz"), "{args:?}: {err}");
    }
    let o = run(&["plan", "propose", "out.json", "--levels", "L1-L2", "--ct-dir", m]);
    let (_, err) = text(&o);
    assert!(
        o.status.code() == Some(2) && err.contains("--levels") && err.contains("L1-L2"),
        "{err}"
    );
    let o = run(&["plan", "propose", "out.json", "--sides", "up", "--ct-dir", m]);
    assert!(text(&o).1.contains("--sides"));
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn render_writes_five_views_per_target_and_an_index() {
    let ct_dir =
        std::env::var_os("FORAMEN_CT_DIR").map_or_else(|| repo().join(".cache/diffdrr/example-ct"), PathBuf::from);
    if !ct_dir.join("cxr.nii.gz").exists() {
        eprintln!("skipped: {} not present (run scripts/fetch-ct.sh)", ct_dir.display());
        return;
    }
    let dir = tmp_dir("render");
    let out = dir.join("pics");
    let o = run(&[
        "plan",
        "render",
        &plan_path(),
        out.to_str().unwrap(),
        "--ct-dir",
        ct_dir.to_str().unwrap(),
    ]);
    let (so, se) = text(&o);
    assert!(o.status.success(), "{so}\n{se}");
    let index = std::fs::read_to_string(out.join("index.md")).unwrap();
    let pngs: Vec<_> = std::fs::read_dir(&out)
        .unwrap()
        .filter_map(|e| e.ok())
        .filter(|e| e.path().extension().is_some_and(|x| x == "png"))
        .collect();
    assert_eq!(pngs.len(), 6 * 5);
    for p in &pngs {
        let name = p.file_name().to_string_lossy().into_owned();
        assert!(index.contains(&name), "{name} not in the index");
        let bytes = std::fs::read(p.path()).unwrap();
        assert_eq!(&bytes[1..4], b"PNG");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}
