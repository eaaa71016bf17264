//! Small hand-computed scoring cases: every expected number here was worked out by hand from
//! the metric definitions (see the comment on each case), not copied from a run.

use std::path::Path;

use tracker::eval::report::Metrics;
use tracker::eval::rules::{self, EvalClass};
use tracker::eval::{score_sequence, SequenceScores};
use tracker::formats::{kitti, mot};

fn mot_scores(gt: &str, results: &str, iou: f64) -> SequenceScores {
    let gt = mot::parse_ground_truth(gt, Path::new("gt.txt")).unwrap();
    let results = mot::parse_results(results, Path::new("results.txt")).unwrap();
    let n = rules::mot_frame_count(&gt, &results, None);
    let (frames, unmatched) = rules::mot_frames(&gt, &results, n).unwrap();
    score_sequence(&frames, unmatched, iou, 1).unwrap()
}

fn mot(gt: &str, results: &str) -> Metrics {
    mot_scores(gt, results, 0.5).metrics()
}

fn kitti(labels: &str, results: &str, class: EvalClass) -> Metrics {
    let labels = kitti::parse_labels(labels, Path::new("0000.txt")).unwrap();
    let results = mot::parse_results(results, Path::new("results.txt")).unwrap();
    let n = rules::kitti_frame_count(&labels, &results);
    let (frames, unmatched) = rules::kitti_frames(&labels, &results, class, n).unwrap();
    score_sequence(&frames, unmatched, 0.5, 0)
        .unwrap()
        .metrics()
}

/// Counts as (tp, fp, fn, idsw, frag, mt, pt, ml).
fn counts(m: &Metrics) -> (u64, u64, u64, u64, u64, u64, u64, u64) {
    (m.tp, m.fp, m.fn_, m.idsw, m.frag, m.mt, m.pt, m.ml)
}

fn close(actual: f64, expected: f64) {
    assert!((actual - expected).abs() < 1e-12, "{actual} != {expected}");
}

/// One pedestrian at a fixed box in frames 1..=n (MOT15 layout).
fn one_person(frames: u32) -> String {
    (1..=frames)
        .map(|f| format!("{f},1,100,100,50,100,1,-1,-1,-1\n"))
        .collect()
}

#[test]
fn perfect_tracker_scores_one_everywhere() {
    let m = mot(&one_person(4), &one_person(4));
    assert_eq!(counts(&m), (4, 0, 0, 0, 0, 1, 0, 0));
    for v in [
        m.mota,
        m.motp,
        m.idf1,
        m.idp,
        m.idr,
        m.recall,
        m.precision,
        m.hota,
        m.deta,
        m.assa,
        m.loca,
    ] {
        close(v, 1.0);
    }
    assert_eq!((m.gt, m.gt_ids, m.frames), (4, 1, 4));
}

#[test]
fn identity_switch_halfway() {
    // Tracker id 1 for frames 1-2, id 2 for frames 3-4, boxes exact.
    let results =
        "1,1,100,100,50,100,1\n2,1,100,100,50,100,1\n3,2,100,100,50,100,1\n4,2,100,100,50,100,1\n";
    let m = mot(&one_person(4), results);
    // One switch, no fragmentation: MOTA = (4 - 0 - 1) / 4.
    assert_eq!(counts(&m), (4, 0, 0, 1, 0, 1, 0, 0));
    close(m.mota, 0.75);
    close(m.mismatch, 0.25);
    // Identity: gt 1 ↔ tracker 1 for 2 frames; IDTP 2, IDFP 2 (tracker 2), IDFN 2.
    close(m.idf1, 0.5);
    close(m.idp, 0.5);
    close(m.idr, 0.5);
    // HOTA: DetA 1 at every α; each tracker id shares 2 of the gt's 4 frames, so each match
    // has association IoU 2 / (4 + 2 - 2) = 0.5, AssA 0.5, HOTA √0.5.
    close(m.deta, 1.0);
    close(m.assa, 0.5);
    close(m.hota, 0.5f64.sqrt());
}

#[test]
fn a_gap_with_other_tracker_output_fragments_the_track() {
    // Frame 3: the tracker reports only a far-away box (an FP), so the person is missed.
    let results = "1,1,100,100,50,100,1\n2,1,100,100,50,100,1\n3,9,500,500,50,100,1\n4,1,100,100,50,100,1\n5,1,100,100,50,100,1\n";
    let m = mot(&one_person(5), results);
    // Tracked 4 of 5 frames = 0.8, which is not > 0.8: partly tracked. Resumed once: 1 frag.
    assert_eq!(counts(&m), (4, 1, 1, 0, 1, 0, 1, 0));
    close(m.mota, (4.0 - 1.0) / 5.0);
}

#[test]
fn a_frame_with_no_tracker_output_at_all_does_not_fragment() {
    // TrackEval's convention (followed here for agreement): a frame without any tracker box
    // leaves "tracked last frame" untouched, so resuming in frame 4 is no fragmentation.
    let results =
        "1,1,100,100,50,100,1\n2,1,100,100,50,100,1\n4,1,100,100,50,100,1\n5,1,100,100,50,100,1\n";
    let m = mot(&one_person(5), results);
    assert_eq!(counts(&m), (4, 0, 1, 0, 0, 0, 1, 0));
}

#[test]
fn coverage_bands_for_mostly_partly_and_lost() {
    // Three people over 10 frames, tracked in 9, 2 and 1 frames: MT (0.9), PT (0.2), ML (0.1).
    let mut gt = String::new();
    let mut results = String::new();
    for f in 1..=10 {
        for (id, x, tracked) in [(1, 0, f <= 9), (2, 200, f <= 2), (3, 400, f == 1)] {
            gt.push_str(&format!("{f},{id},{x},0,50,100,1,-1,-1,-1\n"));
            if tracked {
                results.push_str(&format!("{f},{id},{x},0,50,100,1\n"));
            }
        }
    }
    let m = mot(&gt, &results);
    assert_eq!((m.mt, m.pt, m.ml, m.gt_ids), (1, 1, 1, 3));
    assert_eq!((m.tp, m.fn_), (12, 18));
}

#[test]
fn tracker_that_outputs_nothing() {
    let m = mot(&one_person(3), "");
    assert_eq!(counts(&m), (0, 0, 3, 0, 0, 0, 0, 1));
    for v in [m.mota, m.idf1, m.hota, m.recall, m.deta, m.assa] {
        close(v, 0.0);
    }
    close(m.miss, 1.0);
    close(m.loca, 1.0); // TrackEval reports LocA 1 when nothing is matched.
}

#[test]
fn frames_without_ground_truth_count_false_positives() {
    // Ground truth only in frame 1; the tracker keeps reporting the box in frames 2-3 and the
    // empty frame 4 in between costs nothing.
    let results =
        "1,1,100,100,50,100,1\n2,1,100,100,50,100,1\n3,1,100,100,50,100,1\n5,1,0,0,5,5,1\n";
    let m = mot(&one_person(1), results);
    assert_eq!(counts(&m), (1, 3, 0, 0, 0, 1, 0, 0));
    assert_eq!(m.frames, 5);
    close(m.mota, -2.0);
    close(m.fp_rate, 3.0);
}

#[test]
fn iou_threshold_decides_matches() {
    // Tracker box shifted by 20 px on a 50 px wide box: IoU = 30·100 / (2·5000 − 3000) = 3/7.
    let results = "1,1,120,100,50,100,1\n";
    let at_half = mot_scores(&one_person(1), results, 0.5).metrics();
    assert_eq!((at_half.tp, at_half.fp, at_half.fn_), (0, 1, 1));
    let at_0_4 = mot_scores(&one_person(1), results, 0.4).metrics();
    assert_eq!((at_0_4.tp, at_0_4.fp, at_0_4.fn_), (1, 0, 0));
    close(at_0_4.motp, 3.0 / 7.0);
    close(at_0_4.idf1, 1.0);
    // HOTA counts the match at α ≤ 3/7 only: α = 0.05 … 0.40 is 8 of 19 thresholds.
    close(at_0_4.deta, 8.0 / 19.0);
}

#[test]
fn continuing_pair_wins_over_a_better_overlap() {
    // Frame 2: tracker 2 overlaps the person better than tracker 1, but tracker 1 was matched
    // in frame 1 and still overlaps ≥ 0.5, so CLEAR keeps it: no switch, tracker 2 is an FP.
    let gt = one_person(2);
    let results = "1,1,100,100,50,100,1\n2,1,105,100,50,100,1\n2,2,100,100,50,100,1\n";
    let m = mot(&gt, results);
    assert_eq!(counts(&m), (2, 1, 0, 0, 0, 1, 0, 0));
    close(m.motp, (1.0 + 45.0 / 55.0) / 2.0);
}

#[test]
fn switch_counted_against_the_last_matched_id_even_after_a_gap() {
    // Tracked by 1 in frame 1, missed in frame 2 (an FP elsewhere), tracked by 2 in frame 3.
    let results = "1,1,100,100,50,100,1\n2,1,600,100,50,100,1\n3,2,100,100,50,100,1\n";
    let m = mot(&one_person(3), results);
    assert_eq!(counts(&m), (2, 1, 1, 1, 1, 0, 1, 0));
}

#[test]
fn mot17_distractors_are_not_false_positives_but_context_is() {
    // Frame 1: a pedestrian (scored), a static person (class 7, distractor), a car (class 3,
    // context) and a pedestrian with consider = 0. The tracker covers all four boxes.
    let gt = "1,1,0,0,50,100,1,1,1\n1,2,100,0,50,100,0,7,1\n1,3,200,0,50,100,0,3,1\n1,4,300,0,50,100,0,1,1\n";
    let results = "1,1,0,0,50,100,1\n1,2,100,0,50,100,1\n1,3,200,0,50,100,1\n1,4,300,0,50,100,1\n";
    let m = mot(gt, results);
    // Only the distractor match is removed; the car and the unconsidered pedestrian are FPs.
    assert_eq!((m.tp, m.fp, m.fn_, m.gt, m.gt_ids), (1, 2, 0, 1, 1));
}

const KITTI_LABELS: &str = "\
0 -1 DontCare -1 -1 -10 600 100 700 200 -1 -1 -1 -1000 -1000 -1000 -10
0 1 Car 0 0 0 0 100 100 200 1 1 1 1 1 1 1
0 2 Van 0 0 0 200 100 300 200 1 1 1 1 1 1 1
0 3 Car 0 3 0 400 100 500 200 1 1 1 1 1 1 1
0 4 Car 1 0 0 800 100 900 200 1 1 1 1 1 1 1
0 5 Pedestrian 0 0 0 1000 100 1040 200 1 1 1 1 1 1 1
";

#[test]
fn kitti_rules_ignore_vans_occlusion_truncation_dontcare_and_small_boxes() {
    // Tracker boxes (frame = KITTI frame + 1): on the visible car (TP), the van, the occluded
    // car and the truncated car (all removed), inside DontCare (removed), a 25 px high box
    // (removed), a 26 px high box far from everything (FP), and on the pedestrian (an FP for
    // the car class: pedestrians play no part in car scoring).
    let results = "\
1,1,0,100,100,100,1
1,2,200,100,100,100,1
1,3,400,100,100,100,1
1,4,800,100,100,100,1
1,5,610,110,80,80,1
1,6,1100,0,30,25,1
1,7,1100,300,30,26,1
1,8,1000,100,40,100,1
";
    let m = kitti(KITTI_LABELS, results, EvalClass::Car);
    assert_eq!((m.tp, m.fp, m.fn_, m.gt, m.gt_ids), (1, 2, 0, 1, 1));
    // Without tracker output, only the visible car is a miss: the occluded and truncated
    // ones are not scored.
    let m = kitti(KITTI_LABELS, "", EvalClass::Car);
    assert_eq!((m.tp, m.fp, m.fn_, m.gt_ids), (0, 0, 1, 1));
    // The same boxes scored as pedestrians: one pedestrian matched, the rest FPs except the
    // DontCare and small ones.
    let m = kitti(KITTI_LABELS, results, EvalClass::Pedestrian);
    assert_eq!((m.tp, m.fp, m.fn_), (1, 5, 0));
}

#[test]
fn combined_row_sums_counts_and_weights_hota() {
    let a = mot_scores(&one_person(4), &one_person(4), 0.5);
    let switch =
        "1,1,100,100,50,100,1\n2,1,100,100,50,100,1\n3,2,100,100,50,100,1\n4,2,100,100,50,100,1\n";
    let b = mot_scores(&one_person(4), switch, 0.5);
    let m = SequenceScores::combine(&[a, b]).metrics();
    assert_eq!((m.tp, m.idsw, m.gt, m.gt_ids, m.frames), (8, 1, 8, 2, 8));
    close(m.mota, 7.0 / 8.0);
    close(m.idf1, 6.0 / 8.0);
    // AssA weighted by TP: (1·4 + 0.5·4) / 8.
    close(m.assa, 0.75);
    close(m.hota, 0.75f64.sqrt());
}

#[test]
fn sequence_without_ground_truth_reports_mota_zero_but_combined_uses_the_formula() {
    // TrackEval's convention: a sequence with no ground truth has MOTA 0 whatever its FPs; the
    // combined row still subtracts them.
    let empty = mot_scores("", "1,1,0,0,10,10,1\n2,1,0,0,10,10,1\n", 0.5);
    let m = empty.metrics();
    assert_eq!((m.fp, m.gt), (2, 0));
    close(m.mota, 0.0);
    let perfect = mot_scores(&one_person(2), &one_person(2), 0.5);
    let m = SequenceScores::combine(&[empty, perfect]).metrics();
    close(m.mota, (2.0 - 2.0) / 2.0);
    close(m.precision, 0.5);
}

mod properties {
    use super::*;
    use proptest::prelude::*;

    /// Rows `frame,id,x,y,w,h` on a small grid, so overlaps and exact ties are frequent.
    fn rows(max_frames: u32) -> impl Strategy<Value = String> {
        proptest::collection::vec(
            (1..=max_frames, 1u64..6, 0u32..6, 0u32..3, 1u32..4, 1u32..4),
            0..40,
        )
        .prop_map(|rows| {
            let mut seen = std::collections::BTreeSet::new();
            rows.into_iter()
                .filter(|(f, id, ..)| seen.insert((*f, *id)))
                .map(|(f, id, x, y, w, h)| {
                    format!(
                        "{f},{id},{},{},{},{},1,-1,-1,-1\n",
                        x * 10,
                        y * 10,
                        w * 10,
                        h * 10
                    )
                })
                .collect()
        })
    }

    proptest! {
        #[test]
        fn metrics_are_consistent_on_any_input(gt in rows(6), results in rows(6)) {
            let m = mot(&gt, &results);
            for v in [m.motp, m.idf1, m.idp, m.idr, m.recall, m.precision, m.hota, m.deta, m.assa, m.loca, m.miss, m.mismatch] {
                prop_assert!(v.is_finite() && (0.0..=1.0).contains(&v), "{m:?}");
            }
            prop_assert!(m.mota.is_finite() && m.mota <= 1.0);
            prop_assert_eq!(m.tp + m.fn_, m.gt);
            prop_assert_eq!(m.mt + m.pt + m.ml, m.gt_ids);
            prop_assert!(m.idsw <= m.tp);
            prop_assert!(m.hota <= m.deta.max(m.assa) + 1e-12);
            let boxes = results.lines().count() as u64;
            prop_assert_eq!(m.tp + m.fp, boxes);
        }
    }
}
