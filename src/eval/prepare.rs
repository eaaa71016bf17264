//! Turning one sequence's ground truth and tracker boxes into what the metrics score.
//!
//! This is the benchmarks' preprocessing, as TrackEval's `MotChallenge2DBox` and `Kitti2DBox`
//! perform it, frame by frame:
//! 1. IoU of every ground-truth box with every tracker box.
//! 2. A one-to-one matching at IoU ≥ 0.5 (always 0.5, whatever the scoring threshold, as in the
//!    reference tools); a tracker box matched to a [`GtRole::Distractor`] is removed.
//! 3. Unmatched tracker boxes are removed when the rules say so: too low (KITTI: height ≤ 25 px)
//!    or more than half inside an ignore region (KITTI `DontCare`).
//! 4. Only [`GtRole::Scored`] ground truth is kept.
//!
//! Identities are then renumbered `0..n` in ascending order of their original ids, which fixes
//! the order in which the matching steps meet them (and so how ties resolve).

use std::collections::BTreeSet;

use nalgebra::DMatrix;
use thiserror::Error;

use crate::core::assignment::{AssignmentError, AssignmentSolver};
use crate::core::geometry::{intersection_over_area, iou, BoxXyxy, EPS};

/// The IoU at which preprocessing pairs tracker boxes with ground truth.
pub const PREPROCESSING_IOU: f64 = 0.5;

/// What a ground-truth box is for.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum GtRole {
    /// Scored: a miss is a false negative.
    Scored,
    /// Not scored, and a tracker box matched to it is removed (neither TP nor FP): KITTI vans
    /// for cars, occluded or truncated objects, MOT16/17 distractor classes.
    Distractor,
    /// Takes part in the preprocessing matching (so it can shield a tracker box from the
    /// unmatched rules) but is neither scored nor removes anything: MOT17 boxes with
    /// `consider = 0`, non-pedestrian classes that are not distractors.
    MatchOnly,
}

#[derive(Clone, Debug, PartialEq)]
pub struct GtBox {
    pub id: u64,
    pub bbox: BoxXyxy,
    pub role: GtRole,
}

#[derive(Clone, Debug, PartialEq)]
pub struct TrackerBox {
    pub id: u64,
    pub bbox: BoxXyxy,
}

/// Everything known about one frame, boxes in file order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct FrameInput {
    pub gt: Vec<GtBox>,
    pub tracker: Vec<TrackerBox>,
    /// Regions in which unmatched tracker boxes are not counted (KITTI `DontCare`).
    pub ignore_regions: Vec<BoxXyxy>,
}

/// Rules for unmatched tracker boxes.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UnmatchedRules {
    /// Remove unmatched tracker boxes whose height is at most this many pixels (KITTI: 25).
    pub max_removed_height_px: Option<f64>,
    /// Remove unmatched tracker boxes lying more than half inside an ignore region.
    pub use_ignore_regions: bool,
}

impl UnmatchedRules {
    /// The KITTI devkit's rules.
    pub const KITTI: UnmatchedRules = UnmatchedRules {
        max_removed_height_px: Some(25.0),
        use_ignore_regions: true,
    };
    /// MOTChallenge: unmatched tracker boxes always count.
    pub const NONE: UnmatchedRules = UnmatchedRules {
        max_removed_height_px: None,
        use_ignore_regions: false,
    };
}

/// The fraction of a tracker box that must lie in an ignore region for it to be dropped.
const IGNORE_REGION_IOA: f64 = 0.5;

/// One frame after preprocessing: dense ids and the IoU of every kept pair.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalFrame {
    pub gt_ids: Vec<usize>,
    pub tracker_ids: Vec<usize>,
    /// `gt_ids.len() × tracker_ids.len()` IoU.
    pub similarity: DMatrix<f64>,
}

/// One sequence ready to score.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalSequence {
    pub frames: Vec<EvalFrame>,
    pub num_gt_ids: usize,
    pub num_tracker_ids: usize,
    pub num_gt_dets: usize,
    pub num_tracker_dets: usize,
    /// Original id of each dense tracker id.
    pub tracker_raw_ids: Vec<u64>,
}

#[derive(Debug, Error, PartialEq)]
pub enum PrepareError {
    /// Two ground-truth boxes of one frame share an id.
    #[error("ground truth has id {id} more than once in frame {frame}")]
    DuplicateGtId { frame: usize, id: u64 },
    /// Two tracker boxes of one frame share an id: a tracker must not do that.
    #[error("tracker output has id {id} more than once in frame {frame}")]
    DuplicateTrackerId { frame: usize, id: u64 },
    #[error(transparent)]
    Assignment(#[from] AssignmentError),
}

/// Preprocesses a sequence; `frames[k]` is the k-th timestep (`frame_base + k` is its number
/// as written in the files, used in error messages).
pub fn prepare(
    frames: &[FrameInput],
    rules: UnmatchedRules,
    frame_base: usize,
) -> Result<EvalSequence, PrepareError> {
    let mut solver = AssignmentSolver::new();
    let mut pairs = Vec::new();
    let mut out = Vec::with_capacity(frames.len());
    let mut kept_gt_raw: Vec<Vec<u64>> = Vec::with_capacity(frames.len());
    let mut kept_tracker_raw: Vec<Vec<u64>> = Vec::with_capacity(frames.len());
    for (k, frame) in frames.iter().enumerate() {
        let frame_number = frame_base + k;
        if let Some(id) = first_duplicate(frame.gt.iter().map(|g| g.id)) {
            return Err(PrepareError::DuplicateGtId {
                frame: frame_number,
                id,
            });
        }
        if let Some(id) = first_duplicate(frame.tracker.iter().map(|t| t.id)) {
            return Err(PrepareError::DuplicateTrackerId {
                frame: frame_number,
                id,
            });
        }
        let similarity = DMatrix::from_fn(frame.gt.len(), frame.tracker.len(), |g, t| {
            iou(&frame.gt[g].bbox, &frame.tracker[t].bbox)
        });

        let mut keep_tracker = vec![true; frame.tracker.len()];
        let mut matched_tracker = vec![false; frame.tracker.len()];
        if !frame.gt.is_empty() && !frame.tracker.is_empty() {
            let cost: Vec<f64> = super::row_major(&similarity)
                .map(|s| {
                    if s < PREPROCESSING_IOU - EPS {
                        -0.0
                    } else {
                        -s
                    }
                })
                .collect();
            solver.solve(frame.gt.len(), frame.tracker.len(), &cost, &mut pairs)?;
            for &(g, t) in &pairs {
                if -cost[g * frame.tracker.len() + t] > EPS {
                    matched_tracker[t] = true;
                    if frame.gt[g].role == GtRole::Distractor {
                        keep_tracker[t] = false;
                    }
                }
            }
        }
        for (t, tracker_box) in frame.tracker.iter().enumerate() {
            if matched_tracker[t] {
                continue;
            }
            let too_low = rules
                .max_removed_height_px
                .is_some_and(|h| tracker_box.bbox.height() <= h + EPS);
            let ignored = rules.use_ignore_regions
                && frame.ignore_regions.iter().any(|r| {
                    intersection_over_area(&tracker_box.bbox, r) > IGNORE_REGION_IOA + EPS
                });
            if too_low || ignored {
                keep_tracker[t] = false;
            }
        }

        let gt_rows: Vec<usize> = (0..frame.gt.len())
            .filter(|&g| frame.gt[g].role == GtRole::Scored)
            .collect();
        let tracker_cols: Vec<usize> = (0..frame.tracker.len())
            .filter(|&t| keep_tracker[t])
            .collect();
        kept_gt_raw.push(gt_rows.iter().map(|&g| frame.gt[g].id).collect());
        kept_tracker_raw.push(tracker_cols.iter().map(|&t| frame.tracker[t].id).collect());
        out.push(DMatrix::from_fn(
            gt_rows.len(),
            tracker_cols.len(),
            |r, c| similarity[(gt_rows[r], tracker_cols[c])],
        ));
    }

    let gt_map = dense_ids(&kept_gt_raw);
    let tracker_map = dense_ids(&kept_tracker_raw);
    let num_gt_dets = kept_gt_raw.iter().map(Vec::len).sum();
    let num_tracker_dets = kept_tracker_raw.iter().map(Vec::len).sum();
    let frames = out
        .into_iter()
        .zip(kept_gt_raw.iter().zip(&kept_tracker_raw))
        .map(|(similarity, (gt, tracker))| EvalFrame {
            gt_ids: gt.iter().map(|id| dense(&gt_map, *id)).collect(),
            tracker_ids: tracker.iter().map(|id| dense(&tracker_map, *id)).collect(),
            similarity,
        })
        .collect();
    Ok(EvalSequence {
        frames,
        num_gt_ids: gt_map.len(),
        num_tracker_ids: tracker_map.len(),
        num_gt_dets,
        num_tracker_dets,
        tracker_raw_ids: tracker_map,
    })
}

fn first_duplicate(ids: impl Iterator<Item = u64>) -> Option<u64> {
    let mut seen = BTreeSet::new();
    ids.into_iter().find(|&id| !seen.insert(id))
}

/// Sorted distinct ids; an id's dense number is its position.
fn dense_ids(per_frame: &[Vec<u64>]) -> Vec<u64> {
    let set: BTreeSet<u64> = per_frame.iter().flatten().copied().collect();
    set.into_iter().collect()
}

fn dense(sorted: &[u64], id: u64) -> usize {
    sorted
        .binary_search(&id)
        .expect("id was collected from the same frames")
}

#[cfg(test)]
mod tests {
    use super::*;

    fn bx(x1: f64, y1: f64, x2: f64, y2: f64) -> BoxXyxy {
        BoxXyxy { x1, y1, x2, y2 }
    }

    fn gt(id: u64, b: BoxXyxy, role: GtRole) -> GtBox {
        GtBox { id, bbox: b, role }
    }

    fn tr(id: u64, b: BoxXyxy) -> TrackerBox {
        TrackerBox { id, bbox: b }
    }

    #[test]
    fn distractor_matches_remove_the_tracker_box() {
        let frame = FrameInput {
            gt: vec![
                gt(1, bx(0.0, 0.0, 10.0, 100.0), GtRole::Scored),
                gt(2, bx(50.0, 0.0, 60.0, 100.0), GtRole::Distractor),
            ],
            tracker: vec![
                tr(7, bx(50.0, 0.0, 60.0, 100.0)),
                tr(8, bx(0.0, 0.0, 10.0, 100.0)),
            ],
            ignore_regions: vec![],
        };
        let seq = prepare(&[frame], UnmatchedRules::NONE, 1).unwrap();
        assert_eq!(seq.frames[0].gt_ids, vec![0]);
        assert_eq!(seq.frames[0].tracker_ids, vec![0]);
        assert_eq!(seq.frames[0].similarity[(0, 0)], 1.0);
        assert_eq!((seq.num_gt_ids, seq.num_tracker_ids), (1, 1));
    }

    #[test]
    fn kitti_rules_drop_low_and_ignored_unmatched_boxes_only() {
        let frame = FrameInput {
            gt: vec![gt(1, bx(0.0, 0.0, 20.0, 20.0), GtRole::Scored)],
            tracker: vec![
                tr(1, bx(0.0, 0.0, 20.0, 20.0)),    // matched though 20 px high: kept
                tr(2, bx(100.0, 0.0, 120.0, 25.0)), // unmatched, exactly 25 px: dropped
                tr(3, bx(100.0, 0.0, 120.0, 26.0)), // unmatched, 26 px: kept (an FP)
                tr(4, bx(300.0, 0.0, 340.0, 100.0)), // 75 % inside the DontCare region: dropped
                tr(5, bx(200.0, 0.0, 400.0, 100.0)), // 45 % inside: kept
            ],
            ignore_regions: vec![bx(310.0, 0.0, 500.0, 100.0)],
        };
        let seq = prepare(std::slice::from_ref(&frame), UnmatchedRules::KITTI, 0).unwrap();
        assert_eq!(seq.frames[0].tracker_ids, vec![0, 1, 2]);
        assert_eq!(seq.num_tracker_dets, 3);
        // The same frame under MOTChallenge rules keeps everything.
        let seq = prepare(&[frame], UnmatchedRules::NONE, 0).unwrap();
        assert_eq!(seq.num_tracker_dets, 5);
    }

    #[test]
    fn match_only_ground_truth_shields_but_is_not_scored() {
        let frame = FrameInput {
            gt: vec![gt(4, bx(0.0, 0.0, 10.0, 10.0), GtRole::MatchOnly)],
            tracker: vec![tr(1, bx(0.0, 0.0, 10.0, 10.0))],
            ignore_regions: vec![],
        };
        let seq = prepare(&[frame], UnmatchedRules::KITTI, 0).unwrap();
        assert!(seq.frames[0].gt_ids.is_empty());
        assert_eq!(seq.frames[0].tracker_ids, vec![0]);
    }

    #[test]
    fn ids_are_renumbered_in_ascending_order() {
        let frames = vec![
            FrameInput {
                gt: vec![gt(30, bx(0.0, 0.0, 1.0, 1.0), GtRole::Scored)],
                tracker: vec![tr(9, bx(0.0, 0.0, 1.0, 1.0))],
                ignore_regions: vec![],
            },
            FrameInput {
                gt: vec![gt(5, bx(0.0, 0.0, 1.0, 1.0), GtRole::Scored)],
                tracker: vec![tr(2, bx(0.0, 0.0, 1.0, 1.0))],
                ignore_regions: vec![],
            },
        ];
        let seq = prepare(&frames, UnmatchedRules::NONE, 1).unwrap();
        assert_eq!(seq.frames[0].gt_ids, vec![1]);
        assert_eq!(seq.frames[1].gt_ids, vec![0]);
        assert_eq!(seq.frames[0].tracker_ids, vec![1]);
    }

    #[test]
    fn duplicate_ids_in_a_frame_are_errors() {
        let b = bx(0.0, 0.0, 1.0, 1.0);
        let frames = vec![
            FrameInput::default(),
            FrameInput {
                gt: vec![],
                tracker: vec![tr(3, b), tr(3, b)],
                ignore_regions: vec![],
            },
        ];
        assert_eq!(
            prepare(&frames, UnmatchedRules::NONE, 1),
            Err(PrepareError::DuplicateTrackerId { frame: 2, id: 3 })
        );
        let frames = vec![FrameInput {
            gt: vec![gt(1, b, GtRole::Scored), gt(1, b, GtRole::Distractor)],
            tracker: vec![],
            ignore_regions: vec![],
        }];
        assert_eq!(
            prepare(&frames, UnmatchedRules::NONE, 0),
            Err(PrepareError::DuplicateGtId { frame: 0, id: 1 })
        );
    }
}
