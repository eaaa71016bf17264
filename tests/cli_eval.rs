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

/// MOT15 ground truth as MOTChallenge publishes it for sequences with world coordinates (the
/// layout of TUD-Stadtmitte's: columns 8–10 are x, y, z on the ground plane). Frame 3 of object
/// 2 is not considered.
const GT_WORLD: &str = "\
1,1,88,99,61.08,218.56,1,4.4852,5.5016,0
1,2,252,116,49.98,181.52,1,2.8103,10.7183,0
2,1,91,100,61.08,218.56,1,4.4707,5.4826,0
2,2,256,116,49.98,181.52,1,2.8231,10.6549,0
3,1,94,101,61.08,218.56,1,4.4562,5.4636,0
3,2,260,117,49.98,181.52,0,2.8359,10.5915,0
4,1,97,101,61.08,218.56,1,4.4417,5.4446,0
";

/// Results: object 1 tracked throughout (an id switch at frame 3), object 2 in frame 1 only,
/// one false positive.
const RESULTS_WORLD: &str = "\
1,7,89,99,61,218,0.9,-1,-1,-1
1,8,250,117,50,180,0.8,-1,-1,-1
2,7,92,100,61,218,0.9,-1,-1,-1
3,9,95,101,61,218,0.9,-1,-1,-1
4,9,97,102,61,218,0.9,-1,-1,-1
4,10,600,100,40,80,0.4,-1,-1,-1
";

/// The same ground truth with the world coordinates unset (-1), as in TUD-Campus.
fn without_world(gt: &str) -> String {
    gt.lines()
        .map(|l| {
            let fields: Vec<&str> = l.split(',').collect();
            format!("{},-1,-1,-1\n", fields[..7].join(","))
        })
        .collect()
}

#[test]
fn mot15_ground_truth_with_world_coordinates_scores_as_without() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world.txt");
    let unset = dir.path().join("unset.txt");
    let res = dir.path().join("res.txt");
    fs::write(&world, GT_WORLD).unwrap();
    fs::write(&unset, without_world(GT_WORLD)).unwrap();
    fs::write(&res, RESULTS_WORLD).unwrap();
    let (world, unset, res) = (
        world.display().to_string(),
        unset.display().to_string(),
        res.display().to_string(),
    );
    let reference = eval_json(&["--gt", &unset, "--results", &res]);
    let m = &reference["combined"];
    // The case is not trivial: 6 scored boxes, the unconsidered one neither a miss nor an FP.
    assert_eq!(
        (m["gt"].as_u64(), m["tp"].as_u64()),
        (Some(6), Some(5)),
        "{m}"
    );
    assert_eq!(
        (m["fp"].as_u64(), m["fn"].as_u64()),
        (Some(1), Some(1)),
        "{m}"
    );
    assert_eq!(m["idsw"].as_u64(), Some(1), "{m}");
    for benchmark in [None, Some("mot15")] {
        let mut args = vec!["--gt", world.as_str(), "--results", res.as_str()];
        if let Some(b) = benchmark {
            args.extend(["--benchmark", b]);
        }
        let v = eval_json(&args);
        assert_eq!(v["combined"], reference["combined"], "{benchmark:?}");
        assert_eq!(
            v["sequences"][0]["metrics"],
            reference["sequences"][0]["metrics"]
        );
    }
    // Stated as MOT15, the -1 file reads the same too.
    let v = eval_json(&["--gt", &unset, "--results", &res, "--benchmark", "mot15"]);
    assert_eq!(v["combined"], reference["combined"]);
}

#[test]
fn ground_truth_that_does_not_fit_its_benchmark_is_an_error_naming_the_line() {
    let dir = tempfile::tempdir().unwrap();
    let world = dir.path().join("world.txt");
    let res = dir.path().join("res.txt");
    fs::write(&world, GT_WORLD).unwrap();
    fs::write(&res, RESULTS_WORLD).unwrap();
    let (world_s, res) = (world.display().to_string(), res.display().to_string());

    // Stated MOT17: the world coordinate is no class.
    let e = failure(&["--gt", &world_s, "--results", &res, "--benchmark", "mot17"]);
    assert!(
        e.contains("world.txt:1: field `class`: `4.4852` is not a whole number"),
        "{e}"
    );

    // Rows of both layouts: an error at the first row that disagrees.
    let mixed = dir.path().join("mixed.txt");
    fs::write(
        &mixed,
        format!("{GT_WORLD}5,1,97,101,61.08,218.56,1,1,0.75\n"),
    )
    .unwrap();
    let e = failure(&["--gt", &mixed.display().to_string(), "--results", &res]);
    assert!(e.contains("mixed.txt:8: field `world_z`"), "{e}");
    assert!(e.contains("line 1 reads only as MOT15"), "{e}");

    // Stated MOT15 on MOT17 rows.
    let mot17 = dir.path().join("mot17.txt");
    fs::write(&mot17, "1,1,88,99,61,218,1,1,0.5\n").unwrap();
    let e = failure(&[
        "--gt",
        &mot17.display().to_string(),
        "--results",
        &res,
        "--benchmark",
        "mot15",
    ]);
    assert!(e.contains("mot17.txt:1: field `world_z`"), "{e}");

    // Not for KITTI.
    let e = failure(&[
        "--gt",
        &world_s,
        "--results",
        &res,
        "--format",
        "kitti",
        "--benchmark",
        "mot15",
    ]);
    assert!(e.contains("--benchmark applies to --format mot"), "{e}");
}
