//! The occupancy network through ONNX Runtime (the library from the PyPI wheel, which
//! `scripts/test.sh` fetches): output shapes, Monte-Carlo on/off, variance propagation against
//! Monte-Carlo sampling, and a clear error when the runtime is missing.

mod common;

use std::path::{Path, PathBuf};

use tracker::inference::image;
use tracker::inference::occupancy::{self, OccupancyNet};

fn testdata(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("models/testdata")
        .join(name)
}

fn scene(n: u32) -> image::ImageTensor {
    let bytes = std::fs::read(testdata(&format!("scene_{n}.png"))).unwrap();
    image::decode(&bytes, 1 << 24).unwrap()
}

#[test]
fn shapes_and_monte_carlo_on_and_off() {
    let net = OccupancyNet::shipped(2).expect("the shipped occupancy network loads");
    let image = scene(1);
    assert_eq!((image.width, image.height), (320, 240));
    let p = net.propagate(&image).unwrap();
    assert_eq!((p.width, p.height), (320, 240));
    assert_eq!(p.logit_mean.len(), 320 * 240);
    assert!(p.logit_var.iter().all(|v| v.is_finite() && *v >= 0.0));
    let map = p.probability_map().unwrap();
    assert_eq!((map.width(), map.height()), (320, 240));

    // MC off: deterministic, bit for bit, and the mean logit of propagation.
    let off = net.monte_carlo(&image, 2, false).unwrap();
    assert_eq!(off[0], off[1]);
    let again = net.monte_carlo(&image, 1, false).unwrap();
    assert_eq!(again[0], off[0]);
    let max_gap = off[0]
        .iter()
        .zip(&p.logit_mean)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    assert!(
        max_gap < 1e-3,
        "MC-off logits vs propagated mean: {max_gap}"
    );
    // MC on: every sample differs (dropout is not optimised away).
    let on = net.monte_carlo(&image, 3, true).unwrap();
    assert_ne!(on[0], on[1]);
    assert_ne!(on[1], on[2]);
    assert_ne!(on[0], off[0]);
}

#[test]
fn variance_propagation_agrees_with_monte_carlo() {
    let net = OccupancyNet::shipped(2).unwrap();
    let image = scene(2);
    let p = net.propagate(&image).unwrap();
    let mc = net.monte_carlo_moments(&image, 1500, 100).unwrap();
    // Logit variance is exact by construction (dropout sits right before the linear head):
    // MC matches it on average and pixel by pixel.
    let ratio =
        mc.logit_var.iter().sum::<f64>() / p.logit_var.iter().map(|&v| f64::from(v)).sum::<f64>();
    assert!(
        (ratio - 1.0).abs() < 0.02,
        "MC / propagated logit variance {ratio}"
    );
    let log = |v: f64| (v + 1e-12).ln();
    let a: Vec<f64> = mc.logit_var.iter().map(|&v| log(v)).collect();
    let b: Vec<f64> = p.logit_var.iter().map(|&v| log(f64::from(v))).collect();
    let r_logit = occupancy::correlation(&a, &b);
    assert!(r_logit >= 0.95, "log logit-variance correlation {r_logit}");
    // Probability space, as the issue measures it.
    let r = occupancy::agreement(&p, &mc);
    assert!(r >= 0.9, "log probability-space variance correlation {r}");
}

#[test]
fn odd_sizes_are_padded_and_cropped() {
    let net = OccupancyNet::shipped(2).unwrap();
    let rgb: Vec<u8> = (0..101 * 37 * 3).map(|i| (i % 251) as u8).collect();
    let image = image::from_rgb8(101, 37, &rgb);
    assert_eq!((image.padded_width, image.padded_height), (112, 48));
    let p = net.propagate(&image).unwrap();
    assert_eq!(p.logit_mean.len(), 101 * 37);
}

#[test]
fn a_missing_runtime_or_model_is_a_clear_error() {
    let out = common::tracker()
        .args(["detect", "--model", "occupancy", "--image"])
        .arg(testdata("scene_1.png"))
        .env("ORT_DYLIB_PATH", "/nonexistent/libonnxruntime.so.1.31.1")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = common::stderr(&out);
    assert!(
        err.contains("tracker setup") && err.contains("/nonexistent"),
        "{err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let out = common::run(&[
        "detect",
        "--model",
        dir.path().to_str().unwrap(),
        "--image",
        testdata("scene_1.png").to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        common::stderr(&out).contains("occupancy_vp.onnx"),
        "{}",
        common::stderr(&out)
    );
}

#[test]
fn detect_writes_maps_and_reports_agreement() {
    let dir = tempfile::tempdir().unwrap();
    let u = dir.path().join("u.png");
    let out = common::run(&[
        "detect",
        "--model",
        "occupancy",
        "--image",
        testdata("scene_1.png").to_str().unwrap(),
        "--samples",
        "200",
        "--uncertainty",
        u.to_str().unwrap(),
        "--json",
    ]);
    assert!(out.status.success(), "{}", common::stderr(&out));
    let report: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(report["width"], 320);
    let occupied = report["occupied_fraction"].as_f64().unwrap();
    assert!(occupied > 0.005 && occupied < 0.5, "{report}");
    assert!(
        report["monte_carlo"]["agreement"].as_f64().unwrap() > 0.7,
        "{report}"
    );
    let map = tracker::formats::occupancy::read_png(&u).unwrap();
    assert_eq!((map.width(), map.height()), (320, 240));
}

#[test]
fn replay_runs_camera_sequences_through_the_network_deterministically() {
    let dir = tempfile::tempdir().unwrap();
    let seq = dir.path().join("cams/road");
    std::fs::create_dir_all(&seq).unwrap();
    for k in 0..4 {
        std::fs::copy(testdata("scene_1.png"), seq.join(format!("{k:06}.png"))).unwrap();
    }
    let run = |out: &str| {
        let out = dir.path().join(out);
        let o = common::run(&[
            "replay",
            "--input",
            dir.path().join("cams").to_str().unwrap(),
            "--format",
            "images",
            "--tracker",
            "occupancy",
            "--output",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", common::stderr(&o));
        std::fs::read_to_string(out.join("road.txt")).unwrap()
    };
    let first = run("a");
    assert!(!first.is_empty(), "the scene's objects become tracks");
    assert_eq!(first, run("b"));
    // The same frames through the synthetic box detector into the particle tracker, with
    // Monte-Carlo sets: seeded dropout makes the replay repeat too.
    let particle = |out: &str| {
        let out = dir.path().join(out);
        let o = common::run(&[
            "replay",
            "--input",
            dir.path().join("cams").to_str().unwrap(),
            "--format",
            "images",
            "--tracker",
            "particle",
            "--config",
            concat!(env!("CARGO_MANIFEST_DIR"), "/configs/camera_synthetic.toml"),
            "--output",
            out.to_str().unwrap(),
            "--json",
        ]);
        assert!(o.status.success(), "{}", common::stderr(&o));
        let figures: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
        assert_eq!(figures["total"]["frames"], 4);
        assert!(figures["total"]["detector_seconds"].as_f64().unwrap() > 0.0);
        std::fs::read_to_string(out.join("road.txt")).unwrap()
    };
    let tracks = particle("c");
    assert!(!tracks.is_empty(), "the scene's objects become tracks");
    assert_eq!(tracks, particle("d"));
    let o = common::run(&[
        "replay",
        "--input",
        dir.path().join("cams").to_str().unwrap(),
        "--format",
        "images",
        "--tracker",
        "particle",
        "--detector",
        dir.path().to_str().unwrap(),
        "--output",
        dir.path().join("e").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(
        common::stderr(&o).contains("backbone.onnx not found"),
        "{}",
        common::stderr(&o)
    );
}

#[test]
fn a_downscaled_network_pass_gives_a_full_size_map_of_blocks() {
    let net = OccupancyNet::shipped(1).unwrap();
    let bytes = std::fs::read(testdata("scene_3.png")).unwrap();
    let rgb = image::decode_image(&bytes, 1 << 24).unwrap().to_rgb8();
    let (w, h) = (rgb.width() as usize, rgb.height() as usize);
    let full = net.camera_map(w, h, rgb.as_raw(), 1).unwrap();
    let half = net.camera_map(w, h, rgb.as_raw(), 2).unwrap();
    assert_eq!((half.width(), half.height()), (w, h));
    // Every 2 × 2 block holds one value.
    let p = half.probabilities();
    for y in (0..h).step_by(2) {
        for x in (0..w).step_by(2) {
            assert_eq!(p[y * w + x], p[(y + 1) * w + x + 1]);
        }
    }
    // The two agree on what is occupied for most pixels (the scene's objects are large).
    let agree = full
        .probabilities()
        .iter()
        .zip(p)
        .filter(|(a, b)| (**a >= 0.5) == (**b >= 0.5))
        .count();
    assert!(agree as f64 / (w * h) as f64 > 0.95, "{agree} of {}", w * h);
}
