//! Scoring speed: `cargo bench --bench eval`.
//!
//! A generated KITTI-sized sequence (1,000 frames, ≈ 10 objects a frame, a tracker with misses,
//! switches and false positives), the assignment solver at the sizes the trackers meet, and,
//! when `../shared/data` is present, the 15 shared KITTI sequences scored against their own
//! detections as one-frame tracks (the worst case for identity and HOTA bookkeeping).

use std::path::Path;

use divan::{black_box, Bencher};
use tracker::core::assignment::AssignmentSolver;
use tracker::core::geometry::BoxXyxy;
use tracker::eval::prepare::{FrameInput, GtBox, GtRole, TrackerBox, UnmatchedRules};
use tracker::eval::score_sequence;

fn main() {
    divan::main();
}

/// Deterministic pseudo-random numbers (SplitMix64) for the generated scene.
struct Rng(u64);

impl Rng {
    fn unit(&mut self) -> f64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
    }
}

fn generated_sequence(frames: usize, objects: usize) -> Vec<FrameInput> {
    let mut rng = Rng(42);
    let tracks: Vec<(usize, usize, f64, f64, f64)> = (0..objects * frames / 100)
        .map(|_| {
            let start = (rng.unit() * frames as f64) as usize;
            let len = 20 + (rng.unit() * 180.0) as usize;
            (
                start,
                len,
                rng.unit() * 1100.0,
                150.0 + rng.unit() * 150.0,
                rng.unit() * 6.0 - 3.0,
            )
        })
        .collect();
    let mut next_id = 10_000u64;
    (0..frames)
        .map(|k| {
            let mut frame = FrameInput::default();
            for (id, &(start, len, x0, y, vx)) in tracks.iter().enumerate() {
                if k < start || k >= start + len {
                    continue;
                }
                let x = x0 + vx * (k - start) as f64;
                let bbox = BoxXyxy {
                    x1: x,
                    y1: y,
                    x2: x + 80.0,
                    y2: y + 50.0,
                };
                frame.gt.push(GtBox {
                    id: id as u64,
                    bbox,
                    role: GtRole::Scored,
                });
                if rng.unit() < 0.9 {
                    let jitter = rng.unit() * 8.0 - 4.0;
                    let tracker_id = if rng.unit() < 0.01 {
                        next_id += 1;
                        next_id
                    } else {
                        id as u64
                    };
                    let b = BoxXyxy {
                        x1: x + jitter,
                        y1: y,
                        x2: x + 80.0 + jitter,
                        y2: y + 50.0,
                    };
                    frame.tracker.push(TrackerBox {
                        id: tracker_id,
                        bbox: b,
                    });
                }
            }
            if rng.unit() < 0.3 {
                next_id += 1;
                let x = rng.unit() * 1100.0;
                frame.tracker.push(TrackerBox {
                    id: next_id,
                    bbox: BoxXyxy {
                        x1: x,
                        y1: 100.0,
                        x2: x + 40.0,
                        y2: 140.0,
                    },
                });
            }
            frame
        })
        .collect()
}

#[divan::bench(args = [1000])]
fn score_generated_sequence(bencher: Bencher, frames: usize) {
    let sequence = generated_sequence(frames, 10);
    bencher
        .counter(divan::counter::ItemsCount::new(frames))
        .bench(|| score_sequence(black_box(&sequence), UnmatchedRules::KITTI, 0.5, 0).unwrap());
}

#[divan::bench(args = [5, 20, 100])]
fn assignment_square(bencher: Bencher, n: usize) {
    let mut rng = Rng(n as u64);
    let cost: Vec<f64> = (0..n * n).map(|_| rng.unit()).collect();
    let mut solver = AssignmentSolver::new();
    let mut pairs = Vec::new();
    bencher.bench_local(|| {
        solver.solve(n, n, black_box(&cost), &mut pairs).unwrap();
        pairs.len()
    });
}

#[divan::bench(sample_count = 10)]
fn score_shared_kitti_one_frame_tracks(bencher: Bencher) {
    let data = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/kitti");
    if !data.is_dir() {
        eprintln!(
            "SKIPPED score_shared_kitti_one_frame_tracks: {} not found",
            data.display()
        );
        return;
    }
    let mut sequences = Vec::new();
    for entry in std::fs::read_dir(data.join("detections/pointrcnn_Car")).unwrap() {
        let path = entry.unwrap().path();
        let detections = tracker::formats::kitti::read_detections(&path).unwrap();
        let labels = tracker::formats::kitti::read_labels(
            &data.join("label_02").join(path.file_name().unwrap()),
        )
        .unwrap();
        let results: Vec<_> = detections
            .iter()
            .filter(|d| d.score > 0.0)
            .enumerate()
            .map(|(n, d)| tracker::formats::mot::MotTrackBox {
                frame: d.frame + 1,
                id: n as u64,
                bbox: d.bbox.to_xywh(),
                score: d.score,
            })
            .collect();
        let n = tracker::eval::rules::kitti_frame_count(&labels, &results);
        let (frames, _rules) = tracker::eval::rules::kitti_frames(
            &labels,
            &results,
            tracker::eval::rules::EvalClass::Car,
            n,
        )
        .unwrap();
        sequences.push(frames);
    }
    let total: usize = sequences.iter().map(Vec::len).sum();
    bencher
        .counter(divan::counter::ItemsCount::new(total))
        .bench(|| {
            sequences
                .iter()
                .map(|frames| {
                    score_sequence(frames, UnmatchedRules::KITTI, 0.5, 0)
                        .unwrap()
                        .clear
                        .tp
                })
                .sum::<u64>()
        });
}
