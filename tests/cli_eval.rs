//! `tracker eval` as a user runs it: output shapes, and clear errors for bad input.

mod common;

use std::fs;

use common::{eval_json, run, stderr, stdout};

const GT: &str = "1,1,100,100,50,100,1,-1,-1,-1\n2,1,100,100,50,100,1,-1,-1,-1\n";
const RESULTS: &str = "1,3,100,100,50,100,1,-1,-1,-1\n2,3,100,100,50,100,1,-1,-1,-1\n";

const KEYS: [&str; 25] = [
    "mota",
    "motp",
    "miss",
    "mismatch",
    "fp_rate",
    "idf1",
    "idp",
    "idr",
    "recall",
    "precision",
    "hota",
    "deta",
    "assa",
    "loca",
    "gt",
    "tp",
    "fp",
    "fn",
    "idsw",
    "frag",
    "mt",
    "pt",
    "ml",
    "gt_ids",
    "frames",
];

fn write_dirs(dir: &std::path::Path) -> (String, String) {
    let gt = dir.join("gt");
    let res = dir.join("res");
    fs::create_dir_all(gt.join("S1/gt")).unwrap();
    fs::create_dir_all(&res).unwrap();
    fs::write(gt.join("S1/gt/gt.txt"), GT).unwrap();
    fs::write(gt.join("S2.txt"), GT).unwrap();
    fs::write(gt.join("S3.txt"), GT).unwrap();
    fs::write(res.join("S1.txt"), RESULTS).unwrap();
    fs::write(res.join("S2.txt"), "").unwrap();
    (gt.display().to_string(), res.display().to_string())
}

#[test]
fn json_has_every_key_per_sequence_and_combined() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, res) = write_dirs(dir.path());
    let v = eval_json(&["--gt", &gt, "--results", &res]);
    let names: Vec<_> = v["sequences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, ["S1", "S2"]);
    for metrics in [
        &v["sequences"][0]["metrics"],
        &v["sequences"][1]["metrics"],
        &v["combined"],
    ] {
        let mut keys: Vec<_> = metrics
            .as_object()
            .unwrap()
            .keys()
            .map(String::as_str)
            .collect();
        let mut expected = KEYS.to_vec();
        keys.sort_unstable();
        expected.sort_unstable();
        assert_eq!(keys, expected);
    }
    assert_eq!(v["sequences"][0]["metrics"]["mota"], 1.0);
    assert_eq!(v["sequences"][1]["metrics"]["fn"], 2);
    assert_eq!(v["combined"]["tp"], 2);
    assert_eq!(v["combined"]["mota"], 0.5);
}

#[test]
fn table_lists_sequences_combined_and_notes_unpaired() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, res) = write_dirs(dir.path());
    let output = run(&["eval", "--gt", &gt, "--results", &res]);
    assert!(output.status.success());
    let table = stdout(&output);
    let first_cells: Vec<_> = table
        .lines()
        .map(|l| l.split_whitespace().next().unwrap())
        .collect();
    assert_eq!(first_cells, ["sequence", "S1", "S2", "COMBINED"]);
    assert!(table.lines().nth(1).unwrap().contains("1.000000"));
    assert!(
        stderr(&output).contains("no results for S3"),
        "{}",
        stderr(&output)
    );

    let output = run(&[
        "eval",
        "--gt",
        &gt,
        "--results",
        &res,
        "--seqs",
        "S2",
        "--json",
    ]);
    let v: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(v["sequences"].as_array().unwrap().len(), 1);
}

/// Runs `tracker eval` expecting failure; returns its stderr.
fn failure(args: &[&str]) -> String {
    let mut full = vec!["eval"];
    full.extend_from_slice(args);
    let output = run(&full);
    assert!(
        !output.status.success(),
        "expected failure, got {}",
        stdout(&output)
    );
    assert!(stdout(&output).is_empty(), "no partial report on failure");
    stderr(&output)
}

#[test]
fn bad_input_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, res) = write_dirs(dir.path());
    let bad = dir.path().join("bad.txt");
    fs::write(&bad, "1,3,100,100,50,100,1\n2,3,100,oops,50,100,1\n").unwrap();
    let bad = bad.display().to_string();
    let gt_file = format!("{gt}/S2.txt");

    let e = failure(&["--gt", &gt_file, "--results", &bad]);
    assert!(
        e.contains("bad.txt:2: field `y`: `oops` is not a number"),
        "{e}"
    );

    let dup = dir.path().join("dup.txt");
    fs::write(&dup, "1,3,100,100,50,100,1\n1,3,0,0,5,5,1\n").unwrap();
    let e = failure(&["--gt", &gt_file, "--results", &dup.display().to_string()]);
    assert!(e.contains("id 3 more than once in frame 1"), "{e}");

    let e = failure(&["--gt", &gt, "--results", &res, "--seqs", "S9"]);
    assert!(e.contains("`S9`"), "{e}");
    let e = failure(&["--gt", &gt, "--results", &res, "--seqs", "S3"]);
    assert!(e.contains("no results file"), "{e}");
    let e = failure(&["--gt", &gt, "--results", &res, "--class", "car"]);
    assert!(e.contains("pedestrians only"), "{e}");
    let e = failure(&["--gt", &gt, "--results", &res, "--iou", "1.5"]);
    assert!(e.contains("--iou"), "{e}");
    let e = failure(&["--gt", "/nonexistent/gt", "--results", &res]);
    assert!(e.contains("does not exist"), "{e}");
    let e = failure(&["--gt", &gt, "--results", &res, "--format", "kitti"]);
    assert!(
        e.contains("field"),
        "MOT text read as KITTI labels must fail on a field: {e}"
    );
}

#[test]
fn results_beyond_seqinfo_length_are_rejected() {
    let dir = tempfile::tempdir().unwrap();
    let (gt, res) = write_dirs(dir.path());
    fs::write(format!("{gt}/S1/seqinfo.ini"), "[Sequence]\nseqLength=1\n").unwrap();
    let e = failure(&["--gt", &gt, "--results", &res, "--seqs", "S1"]);
    assert!(e.contains("beyond the sequence's 1 frames"), "{e}");
}
