//! Identity metrics (IDF1, IDP, IDR; Ristani et al. 2016): one global one-to-one matching of
//! ground-truth identities to tracker identities that maximises the number of frames in which a
//! matched pair overlaps at IoU ≥ threshold, then IDTP/IDFP/IDFN over all frames.

use nalgebra::DMatrix;

use super::pairs::PairTable;
use super::prepare::EvalSequence;
use super::solve_max;
use crate::core::assignment::AssignmentSolver;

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
    // Frames in which each (gt id, tracker id) pair overlaps enough; not one-to-one per frame.
    let mut overlap_frames: PairTable<f64> = PairTable::new();
    let mut gt_total = 0.0f64;
    for frame in &seq.frames {
        for (r, &g) in frame.gt_ids.iter().enumerate() {
            for (c, &t) in frame.tracker_ids.iter().enumerate() {
                if frame.similarity[(r, c)] >= iou_threshold {
                    *overlap_frames.entry(g, t) += 1.0;
                }
            }
        }
        gt_total += frame.gt_ids.len() as f64;
    }
    let tracker_total = seq.num_tracker_dets as f64;

    // The reference solves a square (gt + tracker ids)² problem in which matching g to t costs
    // (frames of g − overlap) + (frames of t − overlap) and leaving either unmatched costs its
    // frames. Its optimum is Σ frames(gt) + Σ frames(tracker) − 2·(maximum total overlap of a
    // one-to-one matching), and IDFN, IDFP follow from that maximum alone, whichever optimal
    // matching is picked. So the same numbers come from a maximum-overlap matching restricted
    // to the ids that overlap at all: far smaller when trackers spawn many short tracks.
    let overlap = overlap_frames.into_sorted();
    let gts = dense_index(overlap.iter().map(|((g, _), _)| *g));
    let trackers = dense_index(overlap.iter().map(|((_, t), _)| *t));
    let mut weights = DMatrix::zeros(gts.len(), trackers.len());
    for ((g, t), frames) in &overlap {
        weights[(position(&gts, *g), position(&trackers, *t))] = *frames;
    }
    let mut pairs = Vec::new();
    solve_max(&mut AssignmentSolver::new(), &weights, &mut pairs);
    let idtp: f64 = pairs.iter().map(|&(r, c)| weights[(r, c)]).sum();
    IdentityCounts {
        idtp: idtp as u64,
        idfp: (tracker_total - idtp) as u64,
        idfn: (gt_total - idtp) as u64,
    }
}

/// Sorted distinct values.
fn dense_index(values: impl Iterator<Item = usize>) -> Vec<usize> {
    let mut v: Vec<usize> = values.collect();
    v.sort_unstable();
    v.dedup();
    v
}

fn position(sorted: &[usize], value: usize) -> usize {
    sorted.binary_search(&value).expect("value was indexed")
}
