//! `tracker calibrate`: fitted maps say how often a box with a given score is real.

mod common;

use std::fmt::Write as _;
use std::fs;

use common::{run, shared_data, stderr, stdout, Rng};
use tracker::formats::calibration;

/// A KITTI-style sequence of parked cars and PointRCNN-style detections: every car is detected
/// with score 2 or 6, and false boxes (nothing there) get score 2 or 6 too; with score 6 a box
/// is real 90 % of the time, with score 2 half the time.
fn write_scene(dir: &std::path::Path, rng: &mut Rng) {
    let gt_dir = dir.join("label_02");
    let det_dir = dir.join("det");
    fs::create_dir_all(&gt_dir).unwrap();
    fs::create_dir_all(&det_dir).unwrap();
    for seq in ["0000", "0001"] {
        let (mut gt, mut det) = (String::new(), String::new());
        for frame in 0..200 {
            for car in 0..4 {
                let x = 50.0 + 250.0 * car as f64;
                let (y1, x2, y2) = (150.0, x + 120.0, 250.0);
                let high = rng.chance(0.5);
                let score = if high { 6.0 } else { 2.0 };
                writeln!(
                    gt,
                    "{frame} {car} Car 0 0 0 {x} {y1} {x2} {y2} 1.5 1.6 3.9 1 1 10 0"
                )
                .unwrap();
                writeln!(
                    det,
                    "{frame},2,{x},{y1},{x2},{y2},{score},1.5,1.6,3.9,1,1,10,0,0"
                )
                .unwrap();
                let false_rate = if high { 1.0 / 9.0 } else { 1.0 };
                if rng.chance(false_rate) {
                    let fx = 60.0 + 250.0 * car as f64;
                    writeln!(
                        det,
                        "{frame},2,{fx},20,{},120,{score},1.5,1.6,3.9,1,1,10,0,0",
                        fx + 100.0
                    )
                    .unwrap();
                }
            }
        }
        fs::write(gt_dir.join(format!("{seq}.txt")), gt).unwrap();
        fs::write(det_dir.join(format!("{seq}.txt")), det).unwrap();
    }
}

#[test]
fn fitted_map_recovers_how_often_boxes_are_real() {
    let dir = tempfile::tempdir().unwrap();
    write_scene(dir.path(), &mut Rng::new(5));
    let out = dir.path().join("cal.toml");
    for method in ["isotonic", "logistic"] {
        let output = run(&[
            "calibrate",
            "--format",
            "kitti",
            "--gt",
            dir.path().join("label_02").to_str().unwrap(),
            "--detections",
            dir.path().join("det").to_str().unwrap(),
            "--holdout",
            "0001",
            "--method",
            method,
            "--output",
            out.to_str().unwrap(),
        ]);
        assert!(output.status.success(), "{}", stderr(&output));
        assert!(stdout(&output).contains("holdout"), "{}", stdout(&output));
        let (file, map) = calibration::read(&out).unwrap();
        assert_eq!(file.fit.as_ref().unwrap().sequences, ["0000"]);
        // Two score levels: both maps pass through the empirical frequencies.
        let (low, high) = (map.probability(2.0), map.probability(6.0));
        assert!((low - 0.5).abs() < 0.06, "{method}: P(real | 2) = {low}");
        assert!((high - 0.9).abs() < 0.04, "{method}: P(real | 6) = {high}");
    }
}

#[test]
fn bad_requests_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    write_scene(dir.path(), &mut Rng::new(1));
    let gt = dir.path().join("label_02");
    let det = dir.path().join("det");
    let out = dir.path().join("cal.toml");
    let base = [
        "calibrate",
        "--format",
        "kitti",
        "--gt",
        gt.to_str().unwrap(),
        "--detections",
        det.to_str().unwrap(),
        "--output",
        out.to_str().unwrap(),
    ];
    let with = |extra: &[&str]| {
        let mut args = base.to_vec();
        args.extend_from_slice(extra);
        let output = run(&args);
        assert!(!output.status.success());
        stderr(&output)
    };
    assert!(with(&["--holdout", "0009"]).contains("`0009`"));
    assert!(with(&["--holdout", "0000,0001"]).contains("no labelled boxes"));
    // No pedestrians in these files: nothing to fit on.
    assert!(with(&["--class", "pedestrian"]).contains("no labelled boxes"));
    assert!(!out.exists(), "no file is written when fitting fails");
}

#[test]
fn calibration_beats_raw_scores_on_held_out_kitti_sequences() {
    let Some(data) = shared_data("calibration_beats_raw_scores_on_held_out_kitti_sequences") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("cal.toml");
    let kitti = data.join("kitti");
    let output = run(&[
        "calibrate",
        "--format",
        "kitti",
        "--class",
        "car",
        "--gt",
        kitti.join("label_02").to_str().unwrap(),
        "--detections",
        kitti.join("detections/pointrcnn_Car").to_str().unwrap(),
        "--holdout",
        "0006,0008,0010,0012,0013",
        "--output",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert!(output.status.success(), "{}", stderr(&output));
    let report: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let loss = |map: &str| {
        report["reliability"]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r["map"] == map && r["set"] == "holdout")
            .unwrap()["log_loss"]
            .as_f64()
            .unwrap()
    };
    let raw = loss("sigmoid(score)");
    for map in ["logistic", "isotonic"] {
        assert!(loss(map) < 0.6 * raw, "{map}: {} vs raw {raw}", loss(map));
    }
    // The over-confidence FINDINGS.md reports: boxes the raw sigmoid puts in [0.95, 0.99) are
    // real far less often than that.
    let (_, map) = calibration::read(&out).unwrap();
    assert!(
        map.probability(3.5) < 0.8,
        "P(real | sigmoid 0.97) = {}",
        map.probability(3.5)
    );
}

/// MOT15 ground truth with world coordinates in columns 8–10 (as TUD-Stadtmitte's) calibrates
/// as MOT15, whether `--benchmark` says so or not; stated as MOT17 it is refused at its first
/// line.
#[test]
fn mot15_ground_truth_with_world_coordinates_calibrates() {
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng::new(3);
    let (mut gt, mut det) = (String::new(), String::new());
    for frame in 1..=100 {
        for person in 0..4 {
            let x = 40.0 + 150.0 * f64::from(person);
            let wx = 0.013 * x + 0.5;
            writeln!(gt, "{frame},{person},{x},100,50,120,1,{wx:.4},7.25,0").unwrap();
            writeln!(det, "{frame},-1,{x},100,50,120,0.9,-1,-1,-1").unwrap();
            if rng.chance(0.5) {
                writeln!(det, "{frame},-1,{},300,50,60,0.3,-1,-1,-1", x + 60.0).unwrap();
            }
        }
    }
    fs::create_dir_all(dir.path().join("gt/S1/gt")).unwrap();
    fs::create_dir_all(dir.path().join("det")).unwrap();
    fs::write(dir.path().join("gt/S1/gt/gt.txt"), gt).unwrap();
    fs::write(dir.path().join("det/S1.txt"), det).unwrap();
    let calibrate = |benchmark: &str, out: &str| {
        run(&[
            "calibrate",
            "--format",
            "mot",
            "--gt",
            dir.path().join("gt").to_str().unwrap(),
            "--detections",
            dir.path().join("det").to_str().unwrap(),
            "--benchmark",
            benchmark,
            "--output",
            dir.path().join(out).to_str().unwrap(),
        ])
    };
    for (benchmark, out) in [("auto", "auto.toml"), ("mot15", "mot15.toml")] {
        let output = calibrate(benchmark, out);
        assert!(output.status.success(), "{benchmark}: {}", stderr(&output));
        let (_, map) = calibration::read(&dir.path().join(out)).unwrap();
        assert!(
            map.probability(0.9) > 0.9 && map.probability(0.3) < 0.1,
            "{benchmark}"
        );
    }
    assert_eq!(
        fs::read(dir.path().join("auto.toml")).unwrap(),
        fs::read(dir.path().join("mot15.toml")).unwrap()
    );
    let output = calibrate("mot17", "mot17.toml");
    assert!(!output.status.success());
    assert!(
        stderr(&output).contains("gt.txt:1: field `class`"),
        "{}",
        stderr(&output)
    );
}
