//! Identity metrics (IDF1, IDP, IDR; Ristani et al. 2016): one global one-to-one matching of
//! ground-truth identities to tracker identities that maximises the number of frames in which a
//! matched pair overlaps at IoU ≥ threshold, then IDTP/IDFP/IDFN over all frames.

use super::prepare::EvalSequence;
use crate::core::assignment::AssignmentSolver;
use crate::core::matrix::Matrix;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct IdentityCounts {
    pub idtp: u64,
    pub idfp: u64,
    pub idfn: u64,
}

impl IdentityCounts {
    pub fn combine(parts: &[IdentityCounts]) -> IdentityCounts {
        parts
            .iter()
            .fold(IdentityCounts::default(), |a, b| IdentityCounts {
                idtp: a.idtp + b.idtp,
                idfp: a.idfp + b.idfp,
                idfn: a.idfn + b.idfn,
            })
    }
}

/// Cost standing for "this pair is impossible" in the identity matching, as in the reference.
const FORBIDDEN: f64 = 1e10;

pub fn evaluate(seq: &EvalSequence, iou_threshold: f64) -> IdentityCounts {
    if seq.num_tracker_dets == 0 {
        return IdentityCounts {
            idfn: seq.num_gt_dets as u64,
            ..Default::default()
        };
    }
    if seq.num_gt_dets == 0 {
        return IdentityCounts {
            idfp: seq.num_tracker_dets as u64,
            ..Default::default()
        };
    }
    let (ng, nt) = (seq.num_gt_ids, seq.num_tracker_ids);
    // Frames in which each (gt id, tracker id) pair overlaps enough; not one-to-one per frame.
    let mut overlap_frames = Matrix::zeros(ng, nt);
    let mut gt_frames = vec![0.0f64; ng];
    let mut tracker_frames = vec![0.0f64; nt];
    for frame in &seq.frames {
        for (r, &g) in frame.gt_ids.iter().enumerate() {
            for (c, &t) in frame.tracker_ids.iter().enumerate() {
                if frame.similarity.get(r, c) >= iou_threshold {
                    overlap_frames.add(g, t, 1.0);
                }
            }
        }
        for &g in &frame.gt_ids {
            gt_frames[g] += 1.0;
        }
        for &t in &frame.tracker_ids {
            tracker_frames[t] += 1.0;
        }
    }

    // Square (ng + nt) problem: row g < ng is a gt id, column t < nt a tracker id; row ng + t is
    // "tracker id t unmatched", column nt + g "gt id g unmatched".
    let size = ng + nt;
    let mut fn_cost = Matrix::zeros(size, size);
    let mut fp_cost = Matrix::zeros(size, size);
    for r in ng..size {
        for c in 0..nt {
            fp_cost.set(r, c, FORBIDDEN);
        }
    }
    for r in 0..ng {
        for c in nt..size {
            fn_cost.set(r, c, FORBIDDEN);
        }
    }
    for g in 0..ng {
        for t in 0..nt {
            fn_cost.set(g, t, gt_frames[g]);
        }
        fn_cost.set(g, nt + g, gt_frames[g]);
    }
    for t in 0..nt {
        for g in 0..ng {
            fp_cost.set(g, t, tracker_frames[t]);
        }
        fp_cost.set(ng + t, t, tracker_frames[t]);
    }
    for g in 0..ng {
        for t in 0..nt {
            fn_cost.add(g, t, -overlap_frames.get(g, t));
            fp_cost.add(g, t, -overlap_frames.get(g, t));
        }
    }
    let total: Vec<f64> = fn_cost
        .as_slice()
        .iter()
        .zip(fp_cost.as_slice())
        .map(|(a, b)| a + b)
        .collect();
    let mut pairs = Vec::new();
    AssignmentSolver::new()
        .solve(size, size, &total, &mut pairs)
        .expect("identity costs are finite counts");
    let idfn: f64 = pairs.iter().map(|&(r, c)| fn_cost.get(r, c)).sum();
    let idfp: f64 = pairs.iter().map(|&(r, c)| fp_cost.get(r, c)).sum();
    let gt_total: f64 = gt_frames.iter().sum();
    IdentityCounts {
        idtp: (gt_total - idfn) as u64,
        idfp: idfp as u64,
        idfn: idfn as u64,
    }
}
