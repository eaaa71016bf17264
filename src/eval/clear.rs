//! CLEAR MOT metrics (Bernardin & Stiefelhagen 2008) as TrackEval computes them: per frame, an
//! optimal matching at IoU ≥ threshold that prefers continuing last frame's pairs (a bonus of
//! 1000 on those pairs), identity switches against the last tracker id ever matched to each
//! ground-truth id, fragmentations as restarts of tracking, MT/PT/ML at 80 % / 20 % coverage.
//!
//! One quirk kept for agreement: in a frame with ground truth but no tracker boxes, the
//! "matched last frame" memory is not cleared, so a gap with no tracker output at all neither
//! fragments a track nor loses its continuation bonus.

use nalgebra::DMatrix;

use super::prepare::EvalSequence;
use super::solve_max;
use crate::core::assignment::AssignmentSolver;
use crate::core::geometry::EPS;

/// Bonus on the score of a pair that was matched in the previous frame: larger than any IoU
/// sum, so continuing pairs win whenever they qualify.
const CONTINUATION_BONUS: f64 = 1000.0;

#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ClearCounts {
    pub tp: u64,
    pub fn_: u64,
    pub fp: u64,
    pub idsw: u64,
    pub frag: u64,
    pub mt: u64,
    pub pt: u64,
    pub ml: u64,
    /// Sum of the IoU of matched pairs (MOTP = this / tp).
    pub motp_sum: f64,
}

impl ClearCounts {
    pub fn combine(parts: &[ClearCounts]) -> ClearCounts {
        parts
            .iter()
            .fold(ClearCounts::default(), |a, b| ClearCounts {
                tp: a.tp + b.tp,
                fn_: a.fn_ + b.fn_,
                fp: a.fp + b.fp,
                idsw: a.idsw + b.idsw,
                frag: a.frag + b.frag,
                mt: a.mt + b.mt,
                pt: a.pt + b.pt,
                ml: a.ml + b.ml,
                motp_sum: a.motp_sum + b.motp_sum,
            })
    }
}

pub fn evaluate(seq: &EvalSequence, iou_threshold: f64) -> ClearCounts {
    let mut res = ClearCounts::default();
    if seq.num_tracker_dets == 0 {
        res.fn_ = seq.num_gt_dets as u64;
        res.ml = seq.num_gt_ids as u64;
        return res;
    }
    if seq.num_gt_dets == 0 {
        res.fp = seq.num_tracker_dets as u64;
        return res;
    }

    let n = seq.num_gt_ids;
    let mut gt_frames = vec![0u64; n];
    let mut gt_matched_frames = vec![0u64; n];
    let mut gt_track_starts = vec![0u64; n];
    // Last tracker id ever matched to each ground-truth id (for switches) and the one matched
    // in the previous scored frame (for the continuation bonus and fragmentations).
    let mut last_tracker: Vec<Option<usize>> = vec![None; n];
    let mut previous_frame_tracker: Vec<Option<usize>> = vec![None; n];

    let mut solver = AssignmentSolver::new();
    let mut pairs = Vec::new();
    for frame in &seq.frames {
        if frame.gt_ids.is_empty() {
            res.fp += frame.tracker_ids.len() as u64;
            continue;
        }
        if frame.tracker_ids.is_empty() {
            res.fn_ += frame.gt_ids.len() as u64;
            for &g in &frame.gt_ids {
                gt_frames[g] += 1;
            }
            continue;
        }
        let score = DMatrix::from_fn(frame.gt_ids.len(), frame.tracker_ids.len(), |r, c| {
            let similarity = frame.similarity[(r, c)];
            let continuing = previous_frame_tracker[frame.gt_ids[r]] == Some(frame.tracker_ids[c]);
            if similarity < iou_threshold - EPS {
                0.0
            } else {
                CONTINUATION_BONUS * f64::from(u8::from(continuing)) + similarity
            }
        });
        solve_max(&mut solver, &score, &mut pairs);
        pairs.retain(|&(r, c)| score[(r, c)] > EPS);

        for &g in &frame.gt_ids {
            gt_frames[g] += 1;
        }
        let was_tracked: Vec<bool> = previous_frame_tracker.iter().map(Option::is_some).collect();
        previous_frame_tracker.fill(None);
        for &(r, c) in &pairs {
            let g = frame.gt_ids[r];
            let t = frame.tracker_ids[c];
            if last_tracker[g].is_some_and(|last| last != t) {
                res.idsw += 1;
            }
            gt_matched_frames[g] += 1;
            last_tracker[g] = Some(t);
            previous_frame_tracker[g] = Some(t);
            if !was_tracked[g] {
                gt_track_starts[g] += 1;
            }
            res.motp_sum += frame.similarity[(r, c)];
        }
        let matches = pairs.len() as u64;
        res.tp += matches;
        res.fn_ += frame.gt_ids.len() as u64 - matches;
        res.fp += frame.tracker_ids.len() as u64 - matches;
    }

    for g in 0..n {
        if gt_frames[g] == 0 {
            continue;
        }
        let ratio = gt_matched_frames[g] as f64 / gt_frames[g] as f64;
        if ratio > 0.8 {
            res.mt += 1;
        } else if ratio >= 0.2 {
            res.pt += 1;
        }
    }
    res.ml = n as u64 - res.mt - res.pt;
    res.frag = gt_track_starts.iter().map(|&s| s.saturating_sub(1)).sum();
    res
}
