//! HOTA (Luiten et al., IJCV 2021) as TrackEval computes it, at the 19 localisation thresholds
//! α = 0.05, 0.10, …, 0.95: per frame a matching that maximises IoU weighted by each pair's
//! global alignment score, then detection accuracy (DetA), association accuracy (AssA) and
//! localisation accuracy (LocA) per α. The reported HOTA, DetA, AssA and LocA are the means over α.

use nalgebra::DMatrix;

use super::pairs::PairTable;
use super::prepare::EvalSequence;
use super::solve_max;
use crate::core::assignment::AssignmentSolver;
use crate::core::geometry::EPS;

pub const NUM_ALPHAS: usize = 19;

/// α_k = 0.05 + 0.05·k, computed as `numpy.arange(0.05, 0.99, 0.05)` does, so threshold
/// comparisons agree to the last bit.
pub fn alphas() -> [f64; NUM_ALPHAS] {
    std::array::from_fn(|k| 0.05 + k as f64 * 0.05)
}

/// Per-α counts and averages of one sequence, or of several combined.
#[derive(Clone, Debug, PartialEq)]
pub struct HotaCounts {
    pub tp: [f64; NUM_ALPHAS],
    pub fn_: [f64; NUM_ALPHAS],
    pub fp: [f64; NUM_ALPHAS],
    pub assa: [f64; NUM_ALPHAS],
    pub loca: [f64; NUM_ALPHAS],
}

impl Default for HotaCounts {
    fn default() -> Self {
        HotaCounts {
            tp: [0.0; NUM_ALPHAS],
            fn_: [0.0; NUM_ALPHAS],
            fp: [0.0; NUM_ALPHAS],
            assa: [0.0; NUM_ALPHAS],
            loca: [1.0; NUM_ALPHAS],
        }
    }
}

impl HotaCounts {
    pub fn deta(&self) -> [f64; NUM_ALPHAS] {
        std::array::from_fn(|a| self.tp[a] / (self.tp[a] + self.fn_[a] + self.fp[a]).max(1.0))
    }

    pub fn hota(&self) -> [f64; NUM_ALPHAS] {
        let deta = self.deta();
        std::array::from_fn(|a| (deta[a] * self.assa[a]).sqrt())
    }

    /// Sums the counts; AssA and LocA are averages weighted by each part's true positives.
    pub fn combine(parts: &[HotaCounts]) -> HotaCounts {
        let mut res = HotaCounts::default();
        for a in 0..NUM_ALPHAS {
            res.tp[a] = parts.iter().map(|p| p.tp[a]).sum();
            res.fn_[a] = parts.iter().map(|p| p.fn_[a]).sum();
            res.fp[a] = parts.iter().map(|p| p.fp[a]).sum();
            let assa_weighted: f64 = parts.iter().map(|p| p.assa[a] * p.tp[a]).sum();
            res.assa[a] = assa_weighted / res.tp[a].max(1.0);
            let loca_weighted: f64 = parts.iter().map(|p| p.loca[a] * p.tp[a]).sum();
            res.loca[a] = loca_weighted.max(1e-10) / res.tp[a].max(1e-10);
        }
        res
    }
}

pub fn evaluate(seq: &EvalSequence) -> HotaCounts {
    let mut res = HotaCounts::default();
    if seq.num_tracker_dets == 0 {
        res.fn_ = [seq.num_gt_dets as f64; NUM_ALPHAS];
        return res;
    }
    if seq.num_gt_dets == 0 {
        res.fp = [seq.num_tracker_dets as f64; NUM_ALPHAS];
        return res;
    }
    let (ng, nt) = (seq.num_gt_ids, seq.num_tracker_ids);

    // Soft co-occurrence of each identity pair, normalised per frame by how much each box
    // overlaps everything else.
    let mut pairs_table: PairTable<PairStats> = PairTable::new();
    let mut gt_frames = vec![0.0f64; ng];
    let mut tracker_frames = vec![0.0f64; nt];
    let mut column_sums = Vec::new();
    let mut row = Vec::new();
    for frame in &seq.frames {
        let sim = &frame.similarity;
        column_sums.clear();
        column_sums.resize(sim.ncols(), 0.0);
        for r in 0..sim.nrows() {
            for (c, sum) in column_sums.iter_mut().enumerate() {
                *sum += sim[(r, c)];
            }
        }
        for (r, &g) in frame.gt_ids.iter().enumerate() {
            row.clear();
            row.extend(sim.row(r).iter());
            let row_sum = numpy_sum(&row);
            for (c, &t) in frame.tracker_ids.iter().enumerate() {
                let s = sim[(r, c)];
                let denominator = column_sums[c] + row_sum - s;
                // Pairs that never overlap add exactly 0 and need no entry.
                if denominator > EPS && s != 0.0 {
                    pairs_table.entry(g, t).potential += s / denominator;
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
    let alignment = |table: &PairTable<PairStats>, g: usize, t: usize| {
        let p = table.get(g, t).map_or(0.0, |stats| stats.potential);
        p / (gt_frames[g] + tracker_frames[t] - p)
    };

    let alphas = alphas();
    let mut loca_sum = [0.0f64; NUM_ALPHAS];
    let mut solver = AssignmentSolver::new();
    let mut pairs = Vec::new();
    for frame in &seq.frames {
        let (rows, cols) = (frame.gt_ids.len(), frame.tracker_ids.len());
        if rows == 0 || cols == 0 {
            for a in 0..NUM_ALPHAS {
                res.fp[a] += cols as f64;
                res.fn_[a] += rows as f64;
            }
            continue;
        }
        let score = DMatrix::from_fn(rows, cols, |r, c| {
            alignment(&pairs_table, frame.gt_ids[r], frame.tracker_ids[c])
                * frame.similarity[(r, c)]
        });
        solve_max(&mut solver, &score, &mut pairs);
        for (a, &alpha) in alphas.iter().enumerate() {
            let mut matched = 0usize;
            for &(r, c) in &pairs {
                let s = frame.similarity[(r, c)];
                if s >= alpha - EPS {
                    matched += 1;
                    loca_sum[a] += s;
                    pairs_table
                        .entry(frame.gt_ids[r], frame.tracker_ids[c])
                        .matches[a] += 1.0;
                }
            }
            res.tp[a] += matched as f64;
            res.fn_[a] += (rows - matched) as f64;
            res.fp[a] += (cols - matched) as f64;
        }
    }

    let mut weighted = [0.0f64; NUM_ALPHAS];
    for ((g, t), stats) in pairs_table.into_sorted() {
        for (a, &count) in stats.matches.iter().enumerate() {
            if count > 0.0 {
                weighted[a] += count * count / (gt_frames[g] + tracker_frames[t] - count).max(1.0);
            }
        }
    }
    for a in 0..NUM_ALPHAS {
        res.assa[a] = weighted[a] / res.tp[a].max(1.0);
        res.loca[a] = loca_sum[a].max(1e-10) / res.tp[a].max(1e-10);
    }
    res
}

/// What HOTA accumulates per identity pair.
#[derive(Clone, Debug, Default)]
struct PairStats {
    /// Σ over frames of the pair's share of its boxes' overlaps.
    potential: f64,
    /// Frames in which the pair was matched, per α.
    matches: [f64; NUM_ALPHAS],
}

/// Sum in the order `numpy.sum` uses for a contiguous row (pairwise, eight accumulators past
/// seven elements), so that per-frame normalisers match the reference bit for bit.
fn numpy_sum(values: &[f64]) -> f64 {
    const BLOCK: usize = 128;
    let n = values.len();
    if n < 8 {
        let mut res = -0.0;
        for &v in values {
            res += v;
        }
        res
    } else if n <= BLOCK {
        let mut r = [0.0f64; 8];
        r.copy_from_slice(&values[..8]);
        let mut i = 8;
        while i < n - n % 8 {
            for (j, acc) in r.iter_mut().enumerate() {
                *acc += values[i + j];
            }
            i += 8;
        }
        let mut res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for &v in &values[i..] {
            res += v;
        }
        res
    } else {
        let half = (n / 2) - (n / 2) % 8;
        numpy_sum(&values[..half]) + numpy_sum(&values[half..])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alphas_match_numpy_arange() {
        let a = alphas();
        assert_eq!(a[0], 0.05);
        assert_eq!(a[2], 0.15000000000000002);
        assert_eq!(a[18], 0.9500000000000001);
    }

    #[test]
    fn numpy_sum_is_a_sum() {
        for n in [0usize, 1, 7, 8, 9, 17, 130, 300] {
            let values: Vec<f64> = (0..n).map(|i| i as f64 * 0.5).collect();
            let expected: f64 = values.iter().sum();
            assert!((numpy_sum(&values) - expected).abs() < 1e-9, "{n}");
        }
    }
}
