//! Helpers shared by the integration tests.
#![allow(dead_code)]

pub mod net;
pub mod served;

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The `tracker` binary built for this test run.
pub fn tracker() -> Command {
    Command::new(env!("CARGO_BIN_EXE_tracker"))
}

pub fn run(args: &[&str]) -> Output {
    tracker().args(args).output().expect("tracker binary runs")
}

pub fn stdout(output: &Output) -> String {
    String::from_utf8_lossy(&output.stdout).into_owned()
}

pub fn stderr(output: &Output) -> String {
    String::from_utf8_lossy(&output.stderr).into_owned()
}

/// The public datasets shared beside the repository (`../shared/data`, or
/// `$TRACKER_SHARED_DATA`). `None`, with a message saying why the test is skipped, when absent:
/// those files are licensed for non-commercial use and never live in this repository.
pub fn shared_data(test: &str) -> Option<PathBuf> {
    let dir = std::env::var_os("TRACKER_SHARED_DATA")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data"));
    if dir.is_dir() {
        Some(dir)
    } else {
        eprintln!(
            "SKIPPED {test}: shared data not found at {} (set TRACKER_SHARED_DATA)",
            dir.display()
        );
        None
    }
}

/// A generated box scene's detections as a MOTChallenge `det.txt`.
pub fn mot_detections(scene: &tracker::synth::boxes::BoxScene) -> String {
    let mut det = Vec::new();
    tracker::formats::mot::write_detections(&mut det, &scene.mot_detections()).unwrap();
    String::from_utf8(det).unwrap()
}

/// `tracker synth occupancy` into `out`: 2 sequences of 40 maps, 400 × 200, 3 objects, seed 3.
pub fn synth_occupancy(out: &Path, noise: &str) {
    let o = run(&[
        "synth",
        "occupancy",
        "--output",
        out.to_str().unwrap(),
        "--sequences",
        "2",
        "--frames",
        "40",
        "--width",
        "400",
        "--height",
        "200",
        "--seed",
        "3",
        "--noise",
        noise,
        "--objects",
        "3",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

/// A generated MOTChallenge sequence `dir/scene`: det, gt and seqinfo.ini (10 Hz, 1242 × 375).
pub fn write_box_scene(dir: &Path, config: &tracker::synth::boxes::BoxSceneConfig, seed: u64) {
    use std::fs;
    let scene = tracker::synth::boxes::generate(config, seed);
    let seq = dir.join("scene");
    fs::create_dir_all(seq.join("det")).unwrap();
    fs::create_dir_all(seq.join("gt")).unwrap();
    fs::write(seq.join("det/det.txt"), mot_detections(&scene)).unwrap();
    let mut gt = Vec::new();
    tracker::formats::mot::write_ground_truth(&mut gt, &scene.ground_truth).unwrap();
    fs::write(seq.join("gt/gt.txt"), gt).unwrap();
    fs::write(
        seq.join("seqinfo.ini"),
        format!(
            "[Sequence]\nname=scene\nframeRate=10\nseqLength={}\nimWidth=1242\nimHeight=375\n",
            config.frames
        ),
    )
    .unwrap();
}

/// Parses `tracker eval --json` output.
pub fn eval_json(args: &[&str]) -> serde_json::Value {
    let mut full = vec!["eval"];
    full.extend_from_slice(args);
    full.push("--json");
    let output = run(&full);
    assert!(
        output.status.success(),
        "tracker eval failed: {}",
        stderr(&output)
    );
    serde_json::from_slice(&output.stdout).expect("eval --json prints JSON")
}

/// A small seeded generator (SplitMix64) so generated test data is the same on every run.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// Uniform integer in [lo, hi).
    pub fn range(&mut self, lo: i64, hi: i64) -> i64 {
        lo + (self.next_u64() % (hi - lo) as u64) as i64
    }

    pub fn chance(&mut self, p: f64) -> bool {
        self.unit() < p
    }
}
