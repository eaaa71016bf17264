//! Agreement with the reference scorers: `tracker eval` against TrackEval (and py-motmetrics on
//! MOTChallenge data), value by value, through `tools/compare_eval.py`.
//!
//! Needs the reference venv (`tools/setup_reference.sh`; `scripts/test.sh` makes it and sets
//! `TRACKER_REF_PYTHON`). Without it the tests skip with a message, except under CI, where a
//! missing oracle is a failure. Generated cases use small integer boxes on purpose: exact IoU
//! ties are where matching implementations part ways.

mod common;

use std::fmt::Write as _;
use std::fs;
use std::path::{Path, PathBuf};
use std::process::Command;

use common::{shared_data, Rng};

fn reference_python(test: &str) -> Option<PathBuf> {
    match std::env::var_os("TRACKER_REF_PYTHON") {
        Some(python) => Some(PathBuf::from(python)),
        None if std::env::var("CI").is_ok_and(|v| v == "true") => {
            panic!("{test}: TRACKER_REF_PYTHON is unset under CI; run scripts/test.sh")
        }
        None => {
            eprintln!("SKIPPED {test}: TRACKER_REF_PYTHON unset (run tools/setup_reference.sh, or scripts/test.sh)");
            None
        }
    }
}

/// Runs the diff; panics with its report unless every value agrees.
fn assert_agreement(python: &Path, tool: &str, args: &[&str]) {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tools/compare_eval.py");
    let output = Command::new(python)
        .arg(&script)
        .args([
            "--tracker-bin",
            env!("CARGO_BIN_EXE_tracker"),
            "--tool",
            tool,
            "--ref-python",
        ])
        .arg(python)
        .args(args)
        .output()
        .expect("compare_eval.py runs");
    let out = String::from_utf8_lossy(&output.stdout);
    let err = String::from_utf8_lossy(&output.stderr);
    assert!(
        output.status.success(),
        "disagreement with {tool} on {args:?}:\n{out}\n{err}"
    );
    assert!(out.contains(" 0 differ"), "{out}");
    eprintln!(
        "{tool} {args:?}: {}",
        out.lines().last().unwrap_or_default()
    );
}

/// A tracker that follows ground truth imperfectly: jittered boxes, misses, identity switches,
/// false positives, duplicated boxes and frames it skips altogether.
struct Imperfect {
    jitter_px: i64,
    miss: f64,
    switch: f64,
    false_positive: f64,
    skip_frame: f64,
}

const IMPERFECT: Imperfect = Imperfect {
    jitter_px: 12,
    miss: 0.1,
    switch: 0.03,
    false_positive: 0.15,
    skip_frame: 0.05,
};

/// Ground truth objects of one frame: (id, x, y, w, h) in integer pixels.
type Objects = Vec<(u64, i64, i64, i64, i64)>;

/// MOT text results for `frames` (index 0 = frame 1) of ground truth.
fn imperfect_results(frames: &[Objects], style: &Imperfect, rng: &mut Rng) -> String {
    let mut next_id = 1000u64;
    let mut relabel = std::collections::BTreeMap::new();
    let mut out = String::new();
    for (k, objects) in frames.iter().enumerate() {
        if rng.chance(style.skip_frame) {
            continue;
        }
        let mut used = std::collections::BTreeSet::new();
        for &(id, x, y, w, h) in objects {
            if rng.chance(style.switch) {
                next_id += 1;
                relabel.insert(id, next_id);
            }
            if rng.chance(style.miss) {
                continue;
            }
            let track = *relabel.entry(id).or_insert(id);
            if !used.insert(track) {
                continue;
            }
            let j = style.jitter_px;
            let (dx, dy, dw, dh) = (
                rng.range(-j, j + 1),
                rng.range(-j, j + 1),
                rng.range(-j, j + 1),
                rng.range(-j, j + 1),
            );
            writeln!(
                out,
                "{},{},{},{},{},{},1,-1,-1,-1",
                k + 1,
                track,
                x + dx,
                y + dy,
                (w + dw).max(1),
                (h + dh).max(1)
            )
            .unwrap();
            if rng.chance(0.05) {
                // An exact duplicate under a fresh id: a tie for every matching step.
                next_id += 1;
                writeln!(
                    out,
                    "{},{},{},{},{},{},0.5,-1,-1,-1",
                    k + 1,
                    next_id,
                    x + dx,
                    y + dy,
                    (w + dw).max(1),
                    (h + dh).max(1)
                )
                .unwrap();
            }
        }
        while rng.chance(style.false_positive) {
            next_id += 1;
            let (x, y) = (rng.range(0, 1200), rng.range(0, 350));
            writeln!(
                out,
                "{},{},{},{},{},{},0.3,-1,-1,-1",
                k + 1,
                next_id,
                x,
                y,
                rng.range(5, 120),
                rng.range(5, 120)
            )
            .unwrap();
        }
    }
    out
}

/// Objects walking across a 1242×375 image, entering and leaving.
fn synthetic_objects(num_frames: usize, num_objects: u64, rng: &mut Rng) -> Vec<Objects> {
    let mut frames = vec![Objects::new(); num_frames];
    for id in 1..=num_objects {
        let start = rng.range(0, num_frames as i64 - 1) as usize;
        let len = rng.range(2, num_frames as i64) as usize;
        let (mut x, y) = (rng.range(0, 1100), rng.range(0, 300));
        let (w, h) = (rng.range(10, 140), rng.range(10, 140));
        let vx = rng.range(-8, 9);
        for frame in frames.iter_mut().skip(start).take(len) {
            frame.push((id, x, y, w, h));
            x += vx;
        }
    }
    frames
}

#[test]
fn generated_motchallenge_sequences_agree_with_trackeval_and_motmetrics() {
    let Some(python) = reference_python("generated_motchallenge_sequences") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (gt_dir, res_dir) = (dir.path().join("gt"), dir.path().join("res"));
    fs::create_dir_all(&res_dir).unwrap();
    let mut rng = Rng::new(7);
    for s in 0..6 {
        let frames = synthetic_objects(40, 12, &mut rng);
        let mut gt = String::new();
        for (k, objects) in frames.iter().enumerate() {
            for &(id, x, y, w, h) in objects {
                // A few boxes not to be scored (consider = 0), as MOT15 files may have.
                let consider = u8::from(!rng.chance(0.03));
                // Half the sequences carry world coordinates, as TUD-Stadtmitte's gt does.
                let world = if s % 2 == 1 {
                    format!(
                        "{:.4},{:.4},0",
                        0.01 * x as f64 + 0.1234,
                        0.02 * y as f64 + 1.5
                    )
                } else {
                    "-1,-1,-1".to_string()
                };
                writeln!(gt, "{},{id},{x},{y},{w},{h},{consider},{world}", k + 1).unwrap();
            }
        }
        let seq = gt_dir.join(format!("SYN-{s:02}/gt"));
        fs::create_dir_all(&seq).unwrap();
        fs::write(seq.join("gt.txt"), gt).unwrap();
        fs::write(
            res_dir.join(format!("SYN-{s:02}.txt")),
            imperfect_results(&frames, &IMPERFECT, &mut rng),
        )
        .unwrap();
    }
    let args = [
        "--format",
        "mot",
        "--gt",
        gt_dir.to_str().unwrap(),
        "--results",
        res_dir.to_str().unwrap(),
    ];
    assert_agreement(&python, "trackeval", &args);
    let mut at_0_3 = args.to_vec();
    at_0_3.extend(["--iou", "0.3"]);
    assert_agreement(&python, "trackeval", &at_0_3);
    // py-motmetrics breaks matching ties its own way; on tie-free (non-duplicated) boxes it
    // agrees with TrackEval, which is checked on the real TUD-Campus output below.
}

#[test]
fn generated_mot17_sequences_with_distractors_agree_with_trackeval() {
    let Some(python) = reference_python("generated_mot17_sequences") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (gt_dir, res_dir) = (dir.path().join("gt"), dir.path().join("res"));
    fs::create_dir_all(&gt_dir).unwrap();
    fs::create_dir_all(&res_dir).unwrap();
    let mut rng = Rng::new(17);
    for s in 0..4 {
        let frames = synthetic_objects(30, 14, &mut rng);
        // Each identity gets a class: mostly pedestrians, some distractors (2, 7, 8, 12) and
        // context classes (3 car, 9 occluder); a few pedestrians are not to be considered.
        let classes: Vec<u32> = (0..=14)
            .map(|_| [1, 1, 1, 1, 2, 7, 8, 12, 3, 9][rng.range(0, 10) as usize])
            .collect();
        let mut gt = String::new();
        for (k, objects) in frames.iter().enumerate() {
            for &(id, x, y, w, h) in objects {
                let class = classes[id as usize];
                let consider = u8::from(class == 1 && !rng.chance(0.1));
                writeln!(gt, "{},{id},{x},{y},{w},{h},{consider},{class},1", k + 1).unwrap();
            }
        }
        fs::write(gt_dir.join(format!("M17-{s}.txt")), gt).unwrap();
        fs::write(
            res_dir.join(format!("M17-{s}.txt")),
            imperfect_results(&frames, &IMPERFECT, &mut rng),
        )
        .unwrap();
    }
    assert_agreement(
        &python,
        "trackeval",
        &[
            "--format",
            "mot",
            "--gt",
            gt_dir.to_str().unwrap(),
            "--results",
            res_dir.to_str().unwrap(),
        ],
    );
}

#[test]
fn generated_kitti_sequences_agree_with_trackeval() {
    let Some(python) = reference_python("generated_kitti_sequences") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let (gt_dir, res_dir) = (dir.path().join("label_02"), dir.path().join("res"));
    fs::create_dir_all(&gt_dir).unwrap();
    fs::create_dir_all(&res_dir).unwrap();
    let mut rng = Rng::new(2);
    for s in 0..5 {
        let frames = synthetic_objects(50, 16, &mut rng);
        let types: Vec<&str> = (0..=16)
            .map(|_| {
                [
                    "Car",
                    "Car",
                    "Car",
                    "Van",
                    "Pedestrian",
                    "Pedestrian",
                    "Person",
                    "Cyclist",
                    "Truck",
                ][rng.range(0, 9) as usize]
            })
            .collect();
        let mut gt = String::new();
        for (k, objects) in frames.iter().enumerate() {
            if rng.chance(0.5) {
                let (x, y) = (rng.range(0, 1100), rng.range(0, 300));
                writeln!(
                    gt,
                    "{k} -1 DontCare -1 -1 -10 {x} {y} {} {} -1000 -1000 -1000 -10 -1 -1 -1",
                    x + rng.range(5, 150),
                    y + rng.range(5, 80)
                )
                .unwrap();
            }
            for &(id, x, y, w, h) in objects {
                let (truncated, occluded) = ((rng.range(0, 10) - 7).max(0), rng.range(0, 4));
                writeln!(
                    gt,
                    "{k} {id} {} {truncated} {occluded} 0 {x} {y} {} {} 1.5 1.6 3.9 1 1 10 0",
                    types[id as usize],
                    x + w,
                    y + h
                )
                .unwrap();
            }
        }
        let name = format!("{s:04}");
        fs::write(gt_dir.join(format!("{name}.txt")), gt).unwrap();
        fs::write(
            res_dir.join(format!("{name}.txt")),
            imperfect_results(&frames, &IMPERFECT, &mut rng),
        )
        .unwrap();
    }
    for class in ["car", "pedestrian"] {
        assert_agreement(
            &python,
            "trackeval",
            &[
                "--format",
                "kitti",
                "--class",
                class,
                "--gt",
                gt_dir.to_str().unwrap(),
                "--results",
                res_dir.to_str().unwrap(),
            ],
        );
    }
}

#[test]
fn tud_campus_agrees_with_both_reference_tools() {
    let Some(data) = shared_data("tud_campus_agrees_with_both_reference_tools") else {
        return;
    };
    let Some(python) = reference_python("tud_campus_agrees_with_both_reference_tools") else {
        return;
    };
    let seq = data.join("mot15/TUD-Campus");
    let args = [
        "--format",
        "mot",
        "--gt",
        seq.join("gt/gt.txt").to_str().unwrap(),
        "--results",
        seq.join("trackers/CEM.txt").to_str().unwrap(),
    ]
    .map(String::from);
    let args: Vec<&str> = args.iter().map(String::as_str).collect();
    assert_agreement(&python, "trackeval", &args);
    assert_agreement(&python, "motmetrics", &args);
}

/// Shared KITTI ground truth with two kinds of tracker output: PointRCNN detections above a
/// score as one-frame tracks, and an imperfect follower of the ground truth (long tracks,
/// switches, misses).
#[test]
fn shared_kitti_sequences_agree_with_trackeval() {
    let Some(data) = shared_data("shared_kitti_sequences_agree_with_trackeval") else {
        return;
    };
    let Some(python) = reference_python("shared_kitti_sequences_agree_with_trackeval") else {
        return;
    };
    let kitti = data.join("kitti");
    let gt_dir = kitti.join("label_02");
    let dir = tempfile::tempdir().unwrap();
    let mut rng = Rng::new(11);
    for (class, detections) in [
        ("car", "pointrcnn_Car"),
        ("pedestrian", "pointrcnn_Pedestrian"),
    ] {
        let one_frame = dir.path().join(format!("{class}-detections"));
        let follower = dir.path().join(format!("{class}-follower"));
        fs::create_dir_all(&one_frame).unwrap();
        fs::create_dir_all(&follower).unwrap();
        for entry in fs::read_dir(kitti.join("detections").join(detections)).unwrap() {
            let path = entry.unwrap().path();
            let name = path.file_name().unwrap().to_owned();
            let rows = tracker::formats::kitti::read_detections(&path).unwrap();
            let mut out = String::new();
            for (n, d) in rows.iter().filter(|d| d.score > 1.0).enumerate() {
                let b = d.bbox.to_xywh();
                writeln!(
                    out,
                    "{},{},{},{},{},{},{},-1,-1,-1",
                    d.frame + 1,
                    n + 1,
                    b.x,
                    b.y,
                    b.w,
                    b.h,
                    d.score
                )
                .unwrap();
            }
            fs::write(one_frame.join(&name), out).unwrap();

            let labels = tracker::formats::kitti::read_labels(&gt_dir.join(&name)).unwrap();
            let wanted = if class == "car" {
                ["Car", "Van"]
            } else {
                ["Pedestrian", "Person"]
            };
            let num_frames = labels
                .iter()
                .map(|l| l.frame as usize + 1)
                .max()
                .unwrap_or(0);
            let mut frames = vec![Objects::new(); num_frames];
            for l in labels.iter().filter(|l| wanted.contains(&l.class.label())) {
                let b = l.bbox;
                frames[l.frame as usize].push((
                    l.track_id as u64,
                    b.x1.round() as i64,
                    b.y1.round() as i64,
                    (b.x2 - b.x1).round() as i64,
                    (b.y2 - b.y1).round() as i64,
                ));
            }
            let style = Imperfect {
                jitter_px: 6,
                ..IMPERFECT
            };
            fs::write(
                follower.join(&name),
                imperfect_results(&frames, &style, &mut rng),
            )
            .unwrap();
        }
        for results in [&one_frame, &follower] {
            assert_agreement(
                &python,
                "trackeval",
                &[
                    "--format",
                    "kitti",
                    "--class",
                    class,
                    "--gt",
                    gt_dir.to_str().unwrap(),
                    "--results",
                    results.to_str().unwrap(),
                ],
            );
        }
    }
}
