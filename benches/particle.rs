//! Particle-mode speed against the Rust trackers people use: `cargo bench --bench particle`.
//!
//! Each benchmark runs one tracker over a whole sequence (tracker only: inputs are parsed
//! before timing), so divan's items/s is frames per second. Two inputs:
//! - `kitti_car`: the PointRCNN car detections of the shared KITTI sequences 0006 0008 0010 0012
//!   0013 (≈ 5 boxes a frame), read from `../shared/data` (skipped with a note when absent);
//! - `dense30`: a generated scene with 30 objects in view, clutter and misses
//!   (`tracker::synth::boxes`, seed 1 — the scene is defined by the committed generator), run
//!   three times with tracker seeds 0, 1 and 2.
//!
//! Trackers: the particle tracker (N = 50, stochastic sets, the shipped KITTI config when it
//! exists), its threshold baseline, and `trackforge` 0.5.1's SORT and OC-SORT with the
//! parameters of `FINDINGS.md` (sigmoid-score thresholds 0.5 and 0.7).

use std::path::Path;

use divan::counter::ItemsCount;
use divan::{black_box, Bencher};
use tracker::core::geometry::BoxCxcywh;
use tracker::core::particle::tracker::{
    Detection, Frame, IdSource, ParticleConfig, ParticleTracker,
};
use tracker::core::rng::Rng;
use tracker::formats::kitti::{self, KittiClass};
use tracker::formats::particle::{self, ParticleSettings, Variant};
use tracker::synth::boxes::{generate, BoxSceneConfig};

fn main() {
    divan::main();
}

const KITTI_DEV: [&str; 5] = ["0006", "0008", "0010", "0012", "0013"];

/// Frames of the KITTI dev sequences, one Vec per sequence (empty when the data is absent).
fn kitti_car() -> Vec<Vec<Vec<Detection>>> {
    let dir =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti/detections/pointrcnn_Car");
    if !dir.is_dir() {
        eprintln!(
            "note: {} is absent: the kitti_car benchmarks measure nothing",
            dir.display()
        );
        return Vec::new();
    }
    KITTI_DEV
        .iter()
        .map(|seq| {
            let dets = kitti::read_detections(&dir.join(format!("{seq}.txt")))
                .expect("shared detections parse");
            let last = dets.iter().map(|d| d.frame).max().unwrap_or(0) as usize;
            let mut frames = vec![Vec::new(); last + 1];
            for d in dets {
                let bbox = d.bbox.to_xywh();
                if d.class == KittiClass::Car && bbox.w > 0.0 && bbox.h > 0.0 {
                    frames[d.frame as usize].push(Detection {
                        bbox: BoxCxcywh::from_xywh(bbox),
                        score: d.score,
                        variance_px2: None,
                    });
                }
            }
            frames
        })
        .collect()
}

fn dense30() -> Vec<Vec<Vec<Detection>>> {
    let config = BoxSceneConfig {
        frames: 300,
        objects: 30,
        clutter_per_frame: 3.0,
        ..BoxSceneConfig::default()
    };
    // Three runs over the scene, tracker seeds 0, 1 and 2: a particle filter's cost follows its
    // trajectory (how many of its association problems are too large to sum exactly), which
    // its seed changes: up to 30 % between single runs.
    vec![generate(&config, 1).frames; 3]
}

fn settings(variant: Variant) -> ParticleSettings {
    let shipped = Path::new(env!("CARGO_MANIFEST_DIR")).join("configs/kitti_pointrcnn.toml");
    if shipped.is_file() {
        particle::read(&shipped, variant).expect("shipped config is valid")
    } else {
        particle::defaults(variant)
    }
}

fn frames_of(sequences: &[Vec<Vec<Detection>>]) -> usize {
    sequences.iter().map(Vec::len).sum()
}

fn run_particle(bencher: Bencher, sequences: &[Vec<Vec<Detection>>], config: ParticleConfig) {
    bencher
        .counter(ItemsCount::new(frames_of(sequences)))
        .bench_local(|| {
            let mut reported = 0;
            for (k, frames) in sequences.iter().enumerate() {
                let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
                let mut rng = Rng::seed_from_u64(k as u64);
                let mut ids = IdSource::new();
                for f in frames {
                    reported += t
                        .step(0.1, Frame::Boxes(black_box(f)), &mut rng, &mut ids)
                        .unwrap()
                        .len();
                }
            }
            reported
        });
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// trackforge's per-frame input, per sequence.
type TrackforgeFrames = Vec<Vec<Vec<([f32; 4], f32, i64)>>>;

/// trackforge's input: `(tlwh, score, class)` for boxes with sigmoid(score) ≥ threshold.
fn trackforge_frames(sequences: &[Vec<Vec<Detection>>], threshold: f64) -> TrackforgeFrames {
    sequences
        .iter()
        .map(|frames| {
            frames
                .iter()
                .map(|f| {
                    f.iter()
                        .filter(|d| sigmoid(d.score) >= threshold)
                        .map(|d| {
                            let b = d.bbox.to_xywh();
                            (
                                [b.x as f32, b.y as f32, b.w as f32, b.h as f32],
                                sigmoid(d.score) as f32,
                                0,
                            )
                        })
                        .collect()
                })
                .collect()
        })
        .collect()
}

fn inputs(name: &str) -> Vec<Vec<Vec<Detection>>> {
    match name {
        "kitti_car" => kitti_car(),
        _ => dense30(),
    }
}

const SCENES: [&str; 2] = ["kitti_car", "dense30"];

#[divan::bench(args = SCENES)]
fn particle_n50(bencher: Bencher, scene: &str) {
    let mut config = settings(Variant::Particle).tracker;
    config.particles = 50;
    run_particle(bencher, &inputs(scene), config);
}

#[divan::bench(args = SCENES)]
fn baseline_n50(bencher: Bencher, scene: &str) {
    let mut config = settings(Variant::Baseline).tracker;
    config.particles = 50;
    run_particle(bencher, &inputs(scene), config);
}

#[divan::bench(args = SCENES)]
fn trackforge_sort(bencher: Bencher, scene: &str) {
    let seqs = trackforge_frames(&inputs(scene), 0.5);
    let frames: usize = seqs.iter().map(Vec::len).sum();
    bencher.counter(ItemsCount::new(frames)).bench_local(|| {
        let mut reported = 0;
        for frames in &seqs {
            let mut t = trackforge::trackers::sort::Sort::new(1, 3, 0.3);
            for f in frames {
                reported += t.update(black_box(f.clone())).len();
            }
        }
        reported
    });
}

#[divan::bench(args = SCENES)]
fn trackforge_ocsort(bencher: Bencher, scene: &str) {
    let seqs = trackforge_frames(&inputs(scene), 0.7);
    let frames: usize = seqs.iter().map(Vec::len).sum();
    bencher.counter(ItemsCount::new(frames)).bench_local(|| {
        let mut reported = 0;
        for frames in &seqs {
            let mut t = trackforge::trackers::ocsort::OcSort::new(30, 3, 0.3, 3, 0.2);
            for f in frames {
                reported += t.update(black_box(f.clone())).len();
            }
        }
        reported
    });
}
