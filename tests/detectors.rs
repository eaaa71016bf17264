//! The box detectors through ONNX Runtime: the shipped synthetic detector (contract, Monte-Carlo
//! on and off, seeded streams, precision and recall, covariance coverage), the contract check
//! on a model that breaks it, and the COCO CenterNet that `scripts/setup_centernet.sh` converts,
//! on real KITTI frames.

mod common;

use std::path::{Path, PathBuf};

use serde_json::Value;
use tracker::inference::boxes::{self, BoxDetections, BoxDetector, DetectOptions};
use tracker::inference::image;
use tracker::inference::model::ModelError;

fn root() -> &'static Path {
    Path::new(env!("CARGO_MANIFEST_DIR"))
}

fn rgb(path: &Path) -> ::image::RgbImage {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    image::decode_image(&bytes, 1 << 24).unwrap().to_rgb8()
}

fn detect(
    head: &mut boxes::BoxHead,
    img: &::image::RgbImage,
    options: &DetectOptions,
) -> BoxDetections {
    head.detect_rgb(
        img.width() as usize,
        img.height() as usize,
        img.as_raw(),
        options,
    )
    .unwrap()
}

fn synthetic() -> std::sync::Arc<BoxDetector> {
    BoxDetector::load(&boxes::resolve("synthetic"), 2).expect("the shipped box detector loads")
}

#[test]
fn synthetic_detector_samples_are_random_within_a_frame_and_repeat_across_runs() {
    let detector = synthetic();
    assert_eq!(detector.meta.classes, ["vehicle", "pedestrian"]);
    assert!(detector.meta.aleatoric);
    let img = rgb(&root().join("models/testdata/scene_1.png"));
    let mut head = detector.head().unwrap();
    let mc = DetectOptions {
        samples: 8,
        ..DetectOptions::default()
    };
    let found = detect(&mut head, &img, &mc);
    assert_eq!((found.width, found.height), (320, 240));
    assert!(!found.detections.is_empty());
    assert_eq!(found.samples.len(), 8);
    // The head samples the heatmap too (issue #19): a set holds the detections whose peak
    // passes in that sample, with the peak it had there; a detection's confidence is its
    // frequency over the sets.
    assert!(detector.meta.membership);
    let mut count = vec![0usize; found.detections.len()];
    for set in &found.samples {
        for b in set {
            count[b.detection] += 1;
            assert_eq!(b.class, found.detections[b.detection].class);
            assert!(b.score >= 0.3 && b.score <= 1.0, "{b:?}");
        }
    }
    for (d, &c) in found.detections.iter().zip(&count) {
        assert!(c >= 1, "{d:?}");
        assert_eq!(d.frequency, Some(c as f32 / 8.0));
        assert_eq!(d.score, c as f32 / 8.0);
        assert!(d.peak >= DetectOptions::default().candidates());
    }
    for d in &found.detections {
        assert!(d.box_xyxy[2] > d.box_xyxy[0] && d.box_xyxy[3] > d.box_xyxy[1]);
        for a in 0..4 {
            assert!(d.cov_xyxy[a * 4 + a] > 0.0, "{d:?}");
            for b in 0..4 {
                assert_eq!(d.cov_xyxy[a * 4 + b], d.cov_xyxy[b * 4 + a]);
            }
        }
    }
    // MC on: the passes differ (dropout survives ONNX Runtime's optimiser).
    assert_ne!(found.samples[0], found.samples[1]);
    // A fresh head repeats the same draws: a stream's samples are reproducible.
    let mut again = detector.head().unwrap();
    assert_eq!(detect(&mut again, &img, &mc), found);
    // MC off: one deterministic pass, bit for bit, whatever came before.
    let off = DetectOptions {
        samples: 0,
        ..DetectOptions::default()
    };
    let a = detect(&mut head, &img, &off);
    let b = detect(&mut again, &img, &off);
    assert!(a.samples.is_empty());
    assert_eq!(a, b);
    // Heatmap samples ignored: every set holds every deterministic peak >= min_score.
    let fixed = detect(
        &mut detector.head().unwrap(),
        &img,
        &DetectOptions {
            sample_membership: false,
            ..mc
        },
    );
    for set in &fixed.samples {
        assert_eq!(set.len(), fixed.detections.len());
    }
    assert!(fixed
        .detections
        .iter()
        .all(|d| d.frequency.is_none() && d.score == d.peak && d.peak >= 0.3));
    // MC off: the deterministic peaks at or above min_score, as before issue #19; MC on finds
    // them among its candidates, with the same peak.
    assert!(a
        .detections
        .iter()
        .all(|d| d.frequency.is_none() && d.score == d.peak));
    for d in found.detections.iter().filter(|d| d.peak >= 0.3) {
        assert!(
            a.detections
                .iter()
                .any(|o| o.class == d.class && o.peak == d.peak),
            "{d:?}"
        );
    }
}

struct Truth {
    kind: String,
    xyxy: [f64; 4],
}

/// Share of box `a` inside box `b`.
fn inside(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iy = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    ix * iy / ((a[2] - a[0]) * (a[3] - a[1]))
}

fn iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let ix = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let iy = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = ix * iy;
    inter / ((a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter)
}

#[test]
fn synthetic_detector_finds_the_objects_and_its_covariance_covers_the_truth() {
    let dir = root().join("models/testdata/boxes");
    let truth: Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("truth.json")).unwrap()).unwrap();
    let detector = synthetic();
    let options = DetectOptions {
        samples: 30,
        ..DetectOptions::default()
    };
    let (mut tp, mut fp, mut fn_, mut ood_fp) = (0, 0, 0, 0);
    let (mut within_1, mut within_2, mut coords) = (0, 0, 0);
    for (name, objects) in truth.as_object().unwrap() {
        let objects: Vec<Truth> = objects
            .as_array()
            .unwrap()
            .iter()
            .map(|o| Truth {
                kind: o["kind"].as_str().unwrap().to_string(),
                xyxy: std::array::from_fn(|i| o["box"][i].as_f64().unwrap()),
            })
            .filter(|o| o.xyxy[2] - o.xyxy[0] >= 4.0 && o.xyxy[3] - o.xyxy[1] >= 4.0)
            .collect();
        let mut head = detector.head().unwrap();
        let found = detect(&mut head, &rgb(&dir.join(name)), &options);
        let mut used = vec![false; objects.len()];
        // The confidence is the frequency over the 30 samples: the same threshold as the peak's.
        for d in found
            .detections
            .iter()
            .filter(|d| d.score >= options.min_score)
        {
            let best = objects
                .iter()
                .enumerate()
                .filter(|(i, _)| !used[*i])
                .map(|(i, o)| (i, iou(&d.box_xyxy, &o.xyxy)))
                .filter(|(_, v)| *v >= 0.5)
                .max_by(|a, b| a.1.total_cmp(&b.1));
            match best {
                // Boxes on the held-out kind count neither way.
                Some((i, _)) if objects[i].kind == "aircraft" => used[i] = true,
                Some((i, _)) => {
                    used[i] = true;
                    tp += 1;
                    for a in 0..4 {
                        let z = (objects[i].xyxy[a] - d.box_xyxy[a]).abs()
                            / d.cov_xyxy[a * 4 + a].sqrt();
                        coords += 1;
                        within_1 += usize::from(z <= 1.0);
                        within_2 += usize::from(z <= 2.0);
                    }
                }
                // A box mostly inside an aircraft is the held-out kind's doing: counted apart.
                None if objects
                    .iter()
                    .any(|o| o.kind == "aircraft" && inside(&d.box_xyxy, &o.xyxy) >= 0.5) =>
                {
                    ood_fp += 1
                }
                None => fp += 1,
            }
        }
        fn_ += objects
            .iter()
            .zip(&used)
            .filter(|(o, u)| o.kind != "aircraft" && !**u)
            .count();
    }
    let precision = tp as f64 / (tp + fp) as f64;
    let recall = tp as f64 / (tp + fn_) as f64;
    let (c1, c2) = (
        within_1 as f64 / coords as f64,
        within_2 as f64 / coords as f64,
    );
    eprintln!(
        "tp {tp} fp {fp} fn {fn_} (and {ood_fp} boxes on aircraft): precision {precision:.3} recall {recall:.3}; \
         corners within 1σ {c1:.3}, 2σ {c2:.3} ({coords})"
    );
    assert!(precision >= 0.85, "precision {precision}");
    assert!(recall >= 0.85, "recall {recall}");
    // Nominal rates of a Gaussian: 68 % within 1σ, 95 % within 2σ.
    assert!((0.85..=0.99).contains(&c2), "within 2σ: {c2}");
    assert!((0.5..=0.85).contains(&c1), "within 1σ: {c1}");
}

#[test]
fn a_model_that_breaks_the_box_detector_contract_is_refused_clearly() {
    let dir = tempfile::tempdir().unwrap();
    let err = BoxDetector::load(dir.path(), 1).err().expect("no files");
    assert!(
        matches!(&err, ModelError::Load { path, .. } if path.ends_with("backbone.onnx")),
        "{err}"
    );
    // The occupancy network is a valid ONNX file with the wrong outputs for a box detector.
    let occupancy = root().join("models/occupancy/occupancy_vp.onnx");
    std::fs::copy(&occupancy, dir.path().join("backbone.onnx")).unwrap();
    std::fs::copy(&occupancy, dir.path().join("box_head.onnx")).unwrap();
    let err = BoxDetector::load(dir.path(), 1).err().expect("wrong graph");
    let text = err.to_string();
    assert!(matches!(err, ModelError::Contract { .. }), "{text}");
    assert!(
        text.contains("heatmap") || text.contains("logit_mean"),
        "{text}"
    );
    // A real backbone with an occupancy graph as its head: the head's inputs are named.
    std::fs::copy(
        boxes::resolve("synthetic").join("backbone.onnx"),
        dir.path().join("backbone.onnx"),
    )
    .unwrap();
    let text = BoxDetector::load(dir.path(), 1).err().unwrap().to_string();
    assert!(
        text.contains("box_head.onnx") && text.contains("features"),
        "{text}"
    );
}

#[test]
fn detect_prints_boxes_covariances_samples_and_an_overlay() {
    let dir = tempfile::tempdir().unwrap();
    let overlay = dir.path().join("overlay.png");
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_tracker"))
        .args([
            "detect",
            "--model",
            "synthetic",
            "--samples",
            "5",
            "--json",
            "--image",
        ])
        .arg(root().join("models/testdata/scene_2.png"))
        .arg("--overlay")
        .arg(&overlay)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(
        (v["width"].as_u64(), v["height"].as_u64()),
        (Some(320), Some(240))
    );
    let detections = v["detections"].as_array().unwrap();
    assert!(!detections.is_empty());
    for d in detections {
        assert!(["vehicle", "pedestrian"].contains(&d["class"].as_str().unwrap()));
        assert_eq!(d["box"].as_array().unwrap().len(), 4);
        assert_eq!(d["cov"].as_array().unwrap().len(), 16);
    }
    let samples = v["samples"].as_array().unwrap();
    assert_eq!(samples.len(), 5);
    // Sets hold the detections that pass in them; every detection's frequency is printed.
    assert!(samples[0].as_array().unwrap().len() <= detections.len());
    assert!(samples[0][0].get("cov").is_none());
    for d in detections {
        let f = d["frequency"].as_f64().unwrap();
        assert!(f > 0.0 && f <= 1.0 && d["score"].as_f64() == Some(f), "{d}");
    }
    let drawn = ::image::open(&overlay).unwrap();
    assert_eq!((drawn.width(), drawn.height()), (320, 240));
}

fn kitti_frame(data: &Path, seq: &str, frame: &str) -> PathBuf {
    data.join("kitti/images/training")
        .join(seq)
        .join(format!("{frame}.png"))
}

#[test]
fn centernet_coco_finds_cars_and_people_in_kitti_frames() {
    let Some(data) = common::shared_data("centernet_coco_finds_cars_and_people_in_kitti_frames")
    else {
        return;
    };
    let dir = boxes::installed("centernet-coco").unwrap_or_else(|e| {
        panic!("{e}: scripts/test.sh runs scripts/setup_centernet.sh before the tests")
    });
    let detector = BoxDetector::load(&dir, 2).unwrap();
    assert_eq!(detector.meta.classes.len(), 80);
    assert_eq!(detector.meta.classes[0], "person");
    assert_eq!(detector.meta.classes[2], "car");
    let mut head = detector.head().unwrap();
    let options = DetectOptions {
        samples: 10,
        ..DetectOptions::default()
    };
    let count = |found: &BoxDetections, class: &str| {
        found
            .detections
            .iter()
            .filter(|d| detector.meta.classes[d.class] == class)
            .count()
    };
    // 0001/000010: two parked cars close by (left at x ≈ 170–350, right at x ≈ 780–1010)
    // and a row of distant ones.
    let found = detect(
        &mut head,
        &rgb(&kitti_frame(&data, "0001", "000010")),
        &options,
    );
    assert_eq!((found.width, found.height), (1242, 375));
    assert!(count(&found, "car") >= 6, "{:?}", found.detections);
    for (x1, x2) in [(167.0, 351.0), (779.0, 1011.0)] {
        assert!(
            found.detections.iter().any(|d| {
                detector.meta.classes[d.class] == "car"
                    && iou(&d.box_xyxy, &[x1, 200.0, x2, 310.0]) >= 0.4
            }),
            "no car near x {x1}–{x2}: {:?}",
            found.detections
        );
    }
    // Sequence 0016 has pedestrians.
    let people: usize = ["000002", "000007", "000012"]
        .iter()
        .map(|f| {
            count(
                &detect(&mut head, &rgb(&kitti_frame(&data, "0016", f)), &options),
                "person",
            )
        })
        .sum();
    assert!(people >= 6, "{people} people in three frames of 0016");
}

#[test]
fn a_downscaled_pass_finds_large_objects_and_reports_them_in_image_pixels() {
    // scene_3 is 640 × 480: its objects are twice the training size, so the detector sees it
    // shrunk twice; its boxes and covariances come back in the frame's pixels.
    let detector = synthetic();
    let mut head = detector.head().unwrap();
    let img = rgb(&root().join("models/testdata/scene_3.png"));
    let options = DetectOptions {
        samples: 10,
        downscale: 2,
        ..DetectOptions::default()
    };
    let found = detect(&mut head, &img, &options);
    assert_eq!((found.width, found.height), (640, 480));
    for truth in [[325.0, 209.0, 345.0, 276.0], [27.0, 332.0, 65.0, 456.0]] {
        assert!(
            found
                .detections
                .iter()
                .any(|d| d.class == 1 && iou(&d.box_xyxy, &truth) >= 0.5),
            "no pedestrian at {truth:?}: {:?}",
            found.detections
        );
    }
    for set in &found.samples {
        for b in set {
            assert!(b.box_xyxy[2] <= 700.0 && b.box_xyxy[3] <= 520.0);
        }
    }
}
