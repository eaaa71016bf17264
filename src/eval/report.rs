//! The metric values users read: one flat record per sequence, as a table or as JSON.

use serde::Serialize;

use super::hota::NUM_ALPHAS;
use super::SequenceScores;

/// Metrics of one sequence or of a combined set. Fractions are in 0..1 (not percent).
///
/// `miss`, `mismatch` and `fp_rate` are the paper's columns (FN, IDSW and FP over the number of
/// ground-truth boxes); `motp` is the mean IoU of matched pairs (1 = perfect, TrackEval's
/// convention; py-motmetrics prints 1 − this).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Metrics {
    pub mota: f64,
    pub motp: f64,
    pub miss: f64,
    pub mismatch: f64,
    pub fp_rate: f64,
    pub idf1: f64,
    pub idp: f64,
    pub idr: f64,
    pub recall: f64,
    pub precision: f64,
    pub hota: f64,
    pub deta: f64,
    pub assa: f64,
    pub loca: f64,
    /// Ground-truth boxes scored (TP + FN).
    pub gt: u64,
    pub tp: u64,
    pub fp: u64,
    #[serde(rename = "fn")]
    pub fn_: u64,
    pub idsw: u64,
    pub frag: u64,
    pub mt: u64,
    pub pt: u64,
    pub ml: u64,
    /// Ground-truth identities scored.
    pub gt_ids: u64,
    pub frames: u64,
}

fn ratio(numerator: f64, denominator: f64) -> f64 {
    numerator / denominator.max(1.0)
}

fn mean(values: &[f64; NUM_ALPHAS]) -> f64 {
    values.iter().sum::<f64>() / NUM_ALPHAS as f64
}

impl Metrics {
    pub fn from_scores(s: &SequenceScores) -> Metrics {
        let c = &s.clear;
        let (tp, fp, fn_, idsw) = (c.tp as f64, c.fp as f64, c.fn_ as f64, c.idsw as f64);
        let gt = tp + fn_;
        let id = &s.identity;
        let (idtp, idfp, idfn) = (id.idtp as f64, id.idfp as f64, id.idfn as f64);
        // TrackEval reports MOTA 0 for a single sequence without ground truth (whatever its
        // false positives); a combined row uses the formula. Kept for agreement.
        let mota = if !s.combined && gt == 0.0 {
            0.0
        } else {
            ratio(tp - fp - idsw, gt)
        };
        Metrics {
            mota,
            motp: ratio(c.motp_sum, tp),
            miss: ratio(fn_, gt),
            mismatch: ratio(idsw, gt),
            fp_rate: ratio(fp, gt),
            idf1: ratio(idtp, idtp + 0.5 * idfp + 0.5 * idfn),
            idp: ratio(idtp, idtp + idfp),
            idr: ratio(idtp, idtp + idfn),
            recall: ratio(tp, gt),
            precision: ratio(tp, tp + fp),
            hota: mean(&s.hota.hota()),
            deta: mean(&s.hota.deta()),
            assa: mean(&s.hota.assa),
            loca: mean(&s.hota.loca),
            gt: c.tp + c.fn_,
            tp: c.tp,
            fp: c.fp,
            fn_: c.fn_,
            idsw: c.idsw,
            frag: c.frag,
            mt: c.mt,
            pt: c.pt,
            ml: c.ml,
            gt_ids: s.gt_ids,
            frames: s.frames,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct NamedMetrics {
    pub name: String,
    pub metrics: Metrics,
}

/// What `tracker eval --json` prints.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct EvalReport {
    pub sequences: Vec<NamedMetrics>,
    pub combined: Metrics,
}

const FRACTION_COLUMNS: [&str; 14] = [
    "HOTA", "DetA", "AssA", "LocA", "MOTA", "MOTP", "IDF1", "IDP", "IDR", "Rcll", "Prcn", "Miss",
    "Mism", "FPR",
];
const COUNT_COLUMNS: [&str; 10] = [
    "GT", "IDs", "MT", "PT", "ML", "FP", "FN", "IDSW", "Frag", "Frames",
];

impl EvalReport {
    /// A fixed-width table, one row per sequence and a `COMBINED` row; fractions with six
    /// decimals (the precision reference values are quoted with).
    pub fn table(&self) -> String {
        let name_width = self
            .sequences
            .iter()
            .map(|s| s.name.len())
            .chain([8])
            .max()
            .unwrap_or(8);
        let mut out = format!("{:<name_width$}", "sequence");
        for c in FRACTION_COLUMNS {
            out.push_str(&format!(" {c:>8}"));
        }
        for c in COUNT_COLUMNS {
            out.push_str(&format!(" {c:>6}"));
        }
        out.push('\n');
        let rows = self
            .sequences
            .iter()
            .map(|s| (s.name.as_str(), &s.metrics))
            .chain([("COMBINED", &self.combined)]);
        for (name, m) in rows {
            out.push_str(&format!("{name:<name_width$}"));
            for v in [
                m.hota,
                m.deta,
                m.assa,
                m.loca,
                m.mota,
                m.motp,
                m.idf1,
                m.idp,
                m.idr,
                m.recall,
                m.precision,
                m.miss,
                m.mismatch,
                m.fp_rate,
            ] {
                out.push_str(&format!(" {v:>8.6}"));
            }
            for v in [
                m.gt, m.gt_ids, m.mt, m.pt, m.ml, m.fp, m.fn_, m.idsw, m.frag, m.frames,
            ] {
                out.push_str(&format!(" {v:>6}"));
            }
            out.push('\n');
        }
        out
    }
}
