//! The study's outputs: CSV round trip, shard merging, summaries and thresholds.

use foramen_study::report::{self, failures, from_csv, summarise, to_csv};
use foramen_study::trial::Row;

fn row(workflow: &str, trial: usize, t: f64, r: f64) -> Row {
    Row {
        workflow: workflow.into(),
        trial,
        seed: 1000 + trial as u64,
        trans_mm: t,
        rot_deg: r,
        max_trans_mm: t * 1.5,
        max_rot_deg: r * 1.5,
        init_trans_mm: 5.0,
        init_rot_deg: 6.0,
        seconds: 2.0 + trial as f64,
        similarity: 0.3,
    }
}

#[test]
fn csv_round_trips_and_bad_lines_are_named() {
    let rows = vec![
        row("multi_view_vertebra", 0, 0.25, 0.3),
        row("multi_view_device", 1, 0.1, 0.2),
    ];
    let back = from_csv(&to_csv(&rows), "x.csv").unwrap();
    assert_eq!(back.len(), 2);
    assert_eq!(back[1].workflow, "multi_view_device");
    assert!((back[0].trans_mm - 0.25).abs() < 1e-6);
    let err = from_csv(&format!("{}\nfoo,1,2,3\n", report::CSV_HEADER), "bad.csv")
        .unwrap_err()
        .to_string();
    assert!(err.contains("bad.csv") && err.contains("line 2"), "{err}");
    let err = from_csv("nonsense\n", "h.csv").unwrap_err().to_string();
    assert!(err.contains("h.csv") && err.contains("header"), "{err}");
}

#[test]
fn shards_merge_in_order_and_duplicates_are_refused() {
    let dir = std::env::temp_dir().join(format!("foramen-study-merge-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let a = dir.join("a.csv");
    let b = dir.join("b.csv");
    std::fs::write(&a, to_csv(&[row("w", 2, 1.0, 1.0), row("w", 0, 1.0, 1.0)])).unwrap();
    std::fs::write(&b, to_csv(&[row("w", 1, 1.0, 1.0)])).unwrap();
    let merged = report::merge(&[a.as_path(), b.as_path()]).unwrap();
    assert_eq!(merged.iter().map(|r| r.trial).collect::<Vec<_>>(), vec![0, 1, 2]);
    let err = report::merge(&[a.as_path(), a.as_path()]).unwrap_err().to_string();
    assert!(err.contains("also in another shard"), "{err}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn summaries_and_thresholds() {
    let rows: Vec<Row> = (0..10)
        .map(|i| row("multi_view_vertebra", i, 0.2 + 0.02 * i as f64, 0.3))
        .collect();
    let s = summarise(&rows);
    assert_eq!(s.len(), 1);
    assert_eq!(s[0].n, 10);
    assert!((s[0].trans_mean - 0.29).abs() < 1e-9);
    assert!(failures(&s, 1.0).is_empty(), "{:?}", failures(&s, 1.0));
    let bad: Vec<Row> = (0..10).map(|i| row("multi_view_vertebra", i, 0.9, 0.3)).collect();
    let f = failures(&summarise(&bad), 1.0);
    assert!(f.iter().any(|x| x.contains("mean translation")), "{f:?}");
    // A trial outside 2 mm / 2° counts against the success rate.
    let mut some = rows.clone();
    some[3].max_trans_mm = 3.0;
    let f = failures(&summarise(&some), 1.0);
    assert!(f.iter().any(|x| x.contains("success")), "{f:?}");
    assert!(report::table(&s).contains("0.8 ± 0.3"));
}

#[test]
fn the_automatic_initialisation_counts_its_capture_and_ci_gates_its_rate() {
    // Mean translation within 5 mm counts, whatever the rotation (the simulated deformation).
    let rows: Vec<Row> = [1.0, 4.9, 5.1, 30.0]
        .iter()
        .enumerate()
        .map(|(i, t)| row("auto_init_rigid_spine", i, *t, 5.0))
        .collect();
    assert!(report::succeeded(&rows[1]) && !report::succeeded(&rows[2]));
    let s = summarise(&rows);
    assert!((s[0].success - 0.5).abs() < 1e-12);
    assert!(report::ci_failures(&s).is_empty(), "{:?}", report::ci_failures(&s));
    let s = summarise(&rows[1..]);
    let f = report::ci_failures(&s);
    assert!(
        f.len() == 1 && f[0].contains("auto_init_rigid_spine: success 33.3 %"),
        "{f:?}"
    );
    // Elsewhere a success is every object within 2 mm and 2°.
    assert!(!report::succeeded(&row("single_view_vertebra", 0, 1.9, 1.0)));
    assert!(report::succeeded(&row("single_view_vertebra", 0, 1.3, 1.3)));
}

#[test]
fn workflow_groups_parse_and_unknown_ones_are_named() {
    use foramen_study::trial::Workflows;
    let w = Workflows::parse("single,auto").unwrap();
    assert!(w.single_device && w.single_spine && w.auto_init);
    assert!(!w.joint_device && !w.multi_device && !w.multi_spine && !w.recovered);
    let m = Workflows::parse("multi").unwrap();
    assert!(m.joint_device && m.multi_device && m.multi_spine && !m.recovered && !m.single_spine);
    assert_eq!(Workflows::parse("all").unwrap(), Workflows::ALL);
    let e = Workflows::parse("single,bogus").unwrap_err();
    assert!(e.contains("\"bogus\""), "{e}");
}
