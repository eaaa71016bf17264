//! `tracker replay --format mot|kitti --tracker particle|baseline`: detections in, MOT text out,
//! scored by `tracker eval`; deterministic; clear errors for bad input.

mod common;

use std::fs;
use std::path::Path;

use common::{eval_json, run, shared_data, stderr, stdout, write_box_scene as write_scene};
use tracker::synth::boxes::BoxSceneConfig;

fn replay(
    input: &Path,
    format: &str,
    tracker: &str,
    output: &Path,
    extra: &[&str],
) -> std::process::Output {
    let mut args = vec![
        "replay",
        "--input",
        input.to_str().unwrap(),
        "--format",
        format,
        "--tracker",
        tracker,
        "--output",
        output.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    run(&args)
}

#[test]
fn generated_scene_is_tracked_scored_and_replayed_identically() {
    let dir = tempfile::tempdir().unwrap();
    let config = BoxSceneConfig {
        frames: 150,
        objects: 6,
        ..BoxSceneConfig::default()
    };
    write_scene(dir.path(), &config, 4);
    for tracker in ["particle", "baseline"] {
        let out = dir.path().join(tracker);
        let o = replay(dir.path(), "mot", tracker, &out, &["--seed", "3", "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let figures: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(figures["total"]["frames"], 150);
        assert!(
            figures["total"]["tracker_frames_per_second"]
                .as_f64()
                .unwrap()
                > 0.0
        );
        let first = fs::read(out.join("scene.txt")).unwrap();
        let again = dir.path().join(format!("{tracker}-again"));
        assert!(replay(dir.path(), "mot", tracker, &again, &["--seed", "3"])
            .status
            .success());
        assert_eq!(
            first,
            fs::read(again.join("scene.txt")).unwrap(),
            "same inputs and seed, same bytes"
        );
        let gt = dir.path().join("scene/gt/gt.txt");
        let m = eval_json(&[
            "--gt",
            gt.to_str().unwrap(),
            "--results",
            out.join("scene.txt").to_str().unwrap(),
        ]);
        let mota = m["combined"]["mota"].as_f64().unwrap();
        let idf1 = m["combined"]["idf1"].as_f64().unwrap();
        assert!(
            mota > 0.75 && idf1 > 0.75,
            "{tracker}: MOTA {mota} IDF1 {idf1}"
        );
    }
}

#[test]
fn bad_detections_and_mismatched_flags_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let cases = [
        ("1,-1,10,10,-5,20,0.9,-1,-1,-1\n", "det.txt:1"),
        ("1,-1,10,10,5,20,nan,-1,-1,-1\n", "det.txt:1"),
        ("1,-1,10,10,5\n", "det.txt:1"),
    ];
    for (text, needle) in cases {
        let det = dir.path().join("det.txt");
        fs::write(&det, text).unwrap();
        let o = replay(&det, "mot", "particle", &dir.path().join("out"), &[]);
        assert!(!o.status.success());
        assert!(stderr(&o).contains(needle), "{text:?}: {}", stderr(&o));
    }
    let det = dir.path().join("det.txt");
    fs::write(&det, "1,-1,10,10,5,20,0.9,-1,-1,-1\n").unwrap();
    let o = replay(&det, "mot", "occupancy", &dir.path().join("out"), &[]);
    assert!(
        stderr(&o).contains("does not read --format mot"),
        "{}",
        stderr(&o)
    );
    let o = replay(
        &det,
        "mot",
        "particle",
        &dir.path().join("out"),
        &["--class", "car"],
    );
    assert!(stderr(&o).contains("--class"), "{}", stderr(&o));
    let config = dir.path().join("c.toml");
    fs::write(&config, "[particle]\nsurvival = 2\n").unwrap();
    let o = replay(
        &det,
        "mot",
        "particle",
        &dir.path().join("out"),
        &["--config", config.to_str().unwrap()],
    );
    assert!(
        stderr(&o).contains("c.toml") && stderr(&o).contains("survival"),
        "{}",
        stderr(&o)
    );
    // The file-level check passes this frame, but a box must have area to be a measurement: it is
    // skipped and counted.
    fs::write(
        &det,
        "1,-1,10,10,0,20,0.9,-1,-1,-1\n2,-1,10,10,5,20,0.9,-1,-1,-1\n",
    )
    .unwrap();
    let o = replay(
        &det,
        "mot",
        "particle",
        &dir.path().join("out"),
        &["--json"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let figures: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(figures["total"]["skipped_boxes"], 1, "{}", stdout(&o));
}

#[test]
fn shared_kitti_cars_replay_with_the_shipped_config() {
    let Some(data) = shared_data("shared_kitti_cars_replay_with_the_shipped_config") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let input = data.join("kitti/detections/pointrcnn_Car/0006.txt");
    let config = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/kitti_pointrcnn.toml");
    for tracker in ["particle", "baseline"] {
        let out = dir.path().join(tracker);
        let o = replay(
            &input,
            "kitti",
            tracker,
            &out,
            &["--config", config.to_str().unwrap(), "--class", "car"],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(
            !stderr(&o).contains("warning"),
            "the shipped config fits its detector: {}",
            stderr(&o)
        );
        let text = fs::read_to_string(out.join("0006.txt")).unwrap();
        assert!(text.lines().count() > 100, "tracks were written");
        let m = eval_json(&[
            "--gt",
            data.join("kitti/label_02").to_str().unwrap(),
            "--results",
            out.to_str().unwrap(),
            "--format",
            "kitti",
        ]);
        let mota = m["combined"]["mota"].as_f64().unwrap();
        assert!(mota > 0.6, "{tracker} on 0006: MOTA {mota}");
    }
}

/// A MOTChallenge `det.txt` whose scores are probabilities, as MOT15's are: three people walking
/// for 40 frames, scores in [0.6, 1].
fn write_probability_detections(path: &Path) {
    let mut rng = common::Rng::new(11);
    let mut det = String::new();
    for frame in 1..=40 {
        for person in 0..3 {
            let x = 100.0 + 300.0 * f64::from(person) + 4.0 * f64::from(frame);
            let score = 0.6 + 0.4 * rng.unit();
            det.push_str(&format!("{frame},-1,{x},120,50,120,{score},-1,-1,-1\n"));
        }
    }
    fs::write(path, det).unwrap();
}

fn shipped_config() -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("configs/kitti_pointrcnn.toml")
        .display()
        .to_string()
}

#[test]
fn a_config_that_does_not_fit_the_scores_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let det = dir.path().join("walk.txt");
    write_probability_detections(&det);
    let config = shipped_config();
    // The KITTI calibration maps every such score to P(real) ≈ 0.2: below the particle
    // tracker's report score, and (the baseline's sigmoid) below its threshold.
    for (tracker, key) in [("particle", "report_min_score"), ("baseline", "threshold")] {
        let out = dir.path().join(tracker);
        let o = replay(&det, "mot", tracker, &out, &["--config", &config, "--json"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let err = stderr(&o);
        assert_eq!(
            err.matches("warning:").count(),
            1,
            "once per sequence: {err}"
        );
        assert!(
            err.contains("warning: sequence walk: 120 of 120 boxes"),
            "{err}"
        );
        assert!(err.contains(&format!("[{tracker}] {key} = ")), "{err}");
        assert!(err.contains("kitti_pointrcnn.toml"), "{err}");
        assert!(err.contains("Scores 0.6"), "{err}");
        if tracker == "particle" {
            assert!(
                err.contains("calibration/kitti_pointrcnn_car.toml"),
                "{err}"
            );
        }
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        let m = &v["sequences"][0]["score_misfit"];
        assert_eq!(m["boxes"], 120, "{m}");
        assert_eq!(m["below_level"], 120, "{m}");
        assert_eq!(m["key"], key, "{m}");
        assert_eq!(m["section"], tracker, "{m}");
        assert!(
            m["config"]
                .as_str()
                .unwrap()
                .ends_with("kitti_pointrcnn.toml"),
            "{m}"
        );
        let (smin, smax) = (
            m["score_min"].as_f64().unwrap(),
            m["score_max"].as_f64().unwrap(),
        );
        assert!(
            (0.6..1.0).contains(&smin) && smin < smax && smax <= 1.0,
            "{m}"
        );
        assert!(
            m["probability_max"].as_f64().unwrap() < m["level"].as_f64().unwrap(),
            "{m}"
        );
        assert!(err.contains(m["message"].as_str().unwrap()), "{err}");
        assert!(v["total"]["score_misfit"].is_null());
        // And indeed no track came out.
        assert_eq!(fs::read_to_string(out.join("walk.txt")).unwrap(), "");
    }

    // A config whose calibration reads the scores as the probabilities they are: no warning,
    // and tracks.
    let fitting = dir.path().join("probabilities.toml");
    fs::write(
        &fitting,
        "[particle]\ncalibration = \"identity\"\nreport_min_score = -0.1\n\
         [baseline]\ncalibration = \"identity\"\nthreshold = 0.5\n",
    )
    .unwrap();
    for tracker in ["particle", "baseline"] {
        let out = dir.path().join(format!("{tracker}-fit"));
        let o = replay(
            &det,
            "mot",
            tracker,
            &out,
            &["--config", fitting.to_str().unwrap(), "--json"],
        );
        assert!(o.status.success(), "{}", stderr(&o));
        assert!(!stderr(&o).contains("warning"), "{}", stderr(&o));
        let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert!(v["sequences"][0]["score_misfit"].is_null(), "{v}");
        let tracks = fs::read_to_string(out.join("walk.txt")).unwrap();
        assert!(tracks.lines().count() > 60, "{tracker}: {tracks}");
    }
}

#[test]
fn shared_mot15_detections_with_the_kitti_config_are_warned_about() {
    let Some(data) = shared_data("shared_mot15_detections_with_the_kitti_config_are_warned_about")
    else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let det = data.join("mot15/TUD-Campus/det/det.txt");
    let o = replay(
        &det,
        "mot",
        "particle",
        dir.path(),
        &["--config", &shipped_config()],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(
        stderr(&o).contains("warning: sequence TUD-Campus:"),
        "{}",
        stderr(&o)
    );
}
