//! Which boxes of a detector (or tracker) are real: the labels score calibration is fitted on.
//!
//! A box is labelled under the benchmark's own rules: boxes that preprocessing removes (matched
//! to a distractor, or unmatched and too small or in an ignore region) get no label; each frame's
//! optimal one-to-one matching at IoU ≥ threshold against scored ground truth then marks the
//! matched boxes true and the rest false.

use super::prepare::EvalSequence;
use super::solve_max;
use crate::core::assignment::AssignmentSolver;
use crate::core::geometry::EPS;

/// `(original box id, is a true positive)` for every box that preprocessing kept, in frame order.
pub fn label_boxes(seq: &EvalSequence, iou_threshold: f64) -> Vec<(u64, bool)> {
    let mut labels = Vec::with_capacity(seq.num_tracker_dets);
    let mut solver = AssignmentSolver::new();
    let mut pairs = Vec::new();
    for frame in &seq.frames {
        let (rows, cols) = (frame.gt_ids.len(), frame.tracker_ids.len());
        let score = frame
            .similarity
            .map(|s| if s < iou_threshold - EPS { 0.0 } else { s });
        let mut matched = vec![false; cols];
        if rows > 0 && cols > 0 {
            solve_max(&mut solver, &score, &mut pairs);
            for &(r, c) in &pairs {
                if score[(r, c)] > EPS {
                    matched[c] = true;
                }
            }
        }
        for (c, &t) in frame.tracker_ids.iter().enumerate() {
            labels.push((seq.tracker_raw_ids[t], matched[c]));
        }
    }
    labels
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::geometry::BoxXyxy;
    use crate::eval::prepare::{prepare, FrameInput, GtBox, GtRole, TrackerBox, UnmatchedRules};

    fn bx(x1: f64, x2: f64) -> BoxXyxy {
        BoxXyxy {
            x1,
            y1: 0.0,
            x2,
            y2: 100.0,
        }
    }

    #[test]
    fn one_box_per_object_is_true_and_duplicates_distractors_and_small_boxes_are_handled() {
        let frame = FrameInput {
            gt: vec![
                GtBox {
                    id: 1,
                    bbox: bx(0.0, 50.0),
                    role: GtRole::Scored,
                },
                GtBox {
                    id: 2,
                    bbox: bx(200.0, 250.0),
                    role: GtRole::Distractor,
                },
            ],
            tracker: vec![
                TrackerBox {
                    id: 10,
                    bbox: bx(0.0, 50.0),
                }, // true
                TrackerBox {
                    id: 11,
                    bbox: bx(2.0, 52.0),
                }, // duplicate of the same object: false
                TrackerBox {
                    id: 12,
                    bbox: bx(200.0, 250.0),
                }, // on a distractor: no label
                TrackerBox {
                    id: 13,
                    bbox: bx(500.0, 550.0),
                }, // nothing there: false
                TrackerBox {
                    id: 14,
                    bbox: BoxXyxy {
                        x1: 700.0,
                        y1: 0.0,
                        x2: 720.0,
                        y2: 20.0,
                    },
                }, // too small: no label
            ],
            ignore_regions: vec![],
        };
        let seq = prepare(&[frame], UnmatchedRules::KITTI, 0).unwrap();
        assert_eq!(
            label_boxes(&seq, 0.5),
            vec![(10, true), (11, false), (13, false)]
        );
    }
}
