//! Scoring tracker output against ground truth: CLEAR MOT, identity (IDF1) and HOTA metrics,
//! with the MOTChallenge and KITTI preprocessing rules.
//!
//! Pure: callers turn files into [`prepare::FrameInput`]s (see [`rules`]); this module never
//! touches the file system. The numbers agree with TrackEval (and, where the two agree, with
//! py-motmetrics and the MOTChallenge devkit); `docs/EVALUATION.md` lists each convention and
//! `tools/compare_eval.py` checks the agreement.
//!
//! ```
//! use tracker::core::geometry::BoxXyxy;
//! use tracker::eval::prepare::{FrameInput, GtBox, GtRole, TrackerBox, UnmatchedRules};
//!
//! let b = BoxXyxy { x1: 0.0, y1: 0.0, x2: 10.0, y2: 20.0 };
//! let frame = FrameInput {
//!     gt: vec![GtBox { id: 1, bbox: b, role: GtRole::Scored }],
//!     tracker: vec![TrackerBox { id: 5, bbox: b }],
//!     ignore_regions: vec![],
//! };
//! let scores = tracker::eval::score_sequence(&[frame], UnmatchedRules::NONE, 0.5, 1).unwrap();
//! let metrics = scores.metrics();
//! assert_eq!((metrics.mota, metrics.idf1, metrics.hota), (1.0, 1.0, 1.0));
//! ```

pub mod clear;
pub mod hota;
pub mod identity;
pub mod labels;
mod pairs;
pub mod prepare;
pub mod report;
pub mod rules;

use nalgebra::DMatrix;

use crate::core::assignment::AssignmentSolver;
use clear::ClearCounts;
use hota::HotaCounts;
use identity::IdentityCounts;
use prepare::{FrameInput, PrepareError, UnmatchedRules};
pub use report::Metrics;

/// Everything measured on one sequence (or several, combined), from which [`Metrics`] follow.
#[derive(Clone, Debug, PartialEq)]
pub struct SequenceScores {
    pub clear: ClearCounts,
    pub identity: IdentityCounts,
    pub hota: HotaCounts,
    /// Ground-truth identities scored.
    pub gt_ids: u64,
    /// Frames (timesteps) in the sequence.
    pub frames: u64,
    /// True for a row made by [`SequenceScores::combine`].
    pub combined: bool,
}

impl SequenceScores {
    /// Combines sequences the way the benchmarks report a "combined" row: counts summed, HOTA's
    /// association and localisation averaged with true-positive weights.
    pub fn combine(parts: &[SequenceScores]) -> SequenceScores {
        let clear: Vec<_> = parts.iter().map(|p| p.clear).collect();
        let identity: Vec<_> = parts.iter().map(|p| p.identity).collect();
        let hota: Vec<_> = parts.iter().map(|p| p.hota.clone()).collect();
        SequenceScores {
            clear: ClearCounts::combine(&clear),
            identity: IdentityCounts::combine(&identity),
            hota: HotaCounts::combine(&hota),
            gt_ids: parts.iter().map(|p| p.gt_ids).sum(),
            frames: parts.iter().map(|p| p.frames).sum(),
            combined: true,
        }
    }

    pub fn metrics(&self) -> Metrics {
        Metrics::from_scores(self)
    }
}

/// Preprocesses and scores one sequence. `frames[k]` is timestep k, numbered `frame_base + k`
/// in the files (for error messages); `iou_threshold` applies to CLEAR and identity matching.
pub fn score_sequence(
    frames: &[FrameInput],
    rules: UnmatchedRules,
    iou_threshold: f64,
    frame_base: usize,
) -> Result<SequenceScores, PrepareError> {
    let seq = prepare::prepare(frames, rules, frame_base)?;
    Ok(SequenceScores {
        clear: clear::evaluate(&seq, iou_threshold),
        identity: identity::evaluate(&seq, iou_threshold),
        hota: hota::evaluate(&seq),
        gt_ids: seq.num_gt_ids as u64,
        frames: frames.len() as u64,
        combined: false,
    })
}

/// Maximum-score matching of a score matrix (scores are IoU-derived: finite by construction).
fn solve_max(solver: &mut AssignmentSolver, score: &DMatrix<f64>, pairs: &mut Vec<(usize, usize)>) {
    let cost: Vec<f64> = row_major(score).map(|s| -s).collect();
    solver
        .solve(score.nrows(), score.ncols(), &cost, pairs)
        .expect("scores built from IoUs are finite");
}

/// The entries of `m` row by row (the order the assignment solver reads; nalgebra stores
/// columns).
fn row_major(m: &DMatrix<f64>) -> impl Iterator<Item = f64> + '_ {
    (0..m.nrows()).flat_map(move |r| (0..m.ncols()).map(move |c| m[(r, c)]))
}
