//! Uncertainty-aware multi-object tracking: the library behind the `tracker` binary.
//!
//! Layout (see `ARCHITECTURE.md` for the invariants):
//!
//! - [`core`] — the pure tracking core: geometry, assignment, and the trackers. No I/O, no
//!   clock, no threads; time and seeded randomness are arguments.
//! - [`formats`] — readers and writers of MOTChallenge and KITTI files and their directory
//!   layouts. Strict: a bad line is an error with file, line and field.
//! - [`eval`] — CLEAR MOT, identity and HOTA metrics with the benchmarks' preprocessing, in
//!   agreement with TrackEval and py-motmetrics. Pure.
//! - [`inference`] — ONNX Runtime detectors (Monte-Carlo dropout, variance propagation).
//! - [`pipeline`] — the one path from a frame to tracks (detector, trackers, update) that
//!   replay and sessions share. Deterministic; no I/O.
//! - [`wire`] — the messages exchanged over Zenoh and HTTP (protobuf and JSON).
//! - [`service`] — sessions, Zenoh and HTTP.
//! - [`synth`] — seeded generators of test scenes (occupancy sequences with ground truth).
//! - [`cli`] — flags → validated configurations → commands.
//!
//! Scoring a sequence from memory:
//!
//! ```
//! use tracker::core::geometry::BoxXywh;
//! use tracker::eval::{rules, score_sequence};
//! use tracker::formats::mot;
//! use std::path::Path;
//!
//! let gt = mot::parse_ground_truth("1,1,10,10,20,40,1,-1,-1,-1\n2,1,12,10,20,40,1,-1,-1,-1\n", Path::new("gt.txt"))?;
//! let results = mot::parse_results("1,7,10,10,20,40,1\n", Path::new("results.txt"))?;
//! let n = rules::mot_frame_count(&gt, &results, None);
//! let (frames, unmatched) = rules::mot_frames(&gt, &results, n)?;
//! let m = score_sequence(&frames, unmatched, 0.5, 1)?.metrics();
//! assert_eq!((m.tp, m.fn_, m.fp, m.mota), (1, 1, 0, 0.5));
//! # Ok::<(), Box<dyn std::error::Error>>(())
//! ```

pub mod cli;
pub mod core;
pub mod eval;
pub mod formats;
pub mod inference;
pub mod pipeline;
pub mod service;
pub mod synth;
pub mod wire;
