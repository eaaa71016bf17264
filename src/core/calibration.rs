//! Score calibration: a map from a detector's raw score to P(the box is real).
//!
//! Detector scores are not probabilities (of PointRCNN boxes with sigmoid(score) in
//! [0.95, 0.99) about half are real), and the stochastic detection sets of the particle tracker
//! read the calibrated value as the chance that a box exists. Two fitted maps:
//! - **logistic** `σ(a·s + b)` (Platt scaling), fitted by Newton's method on the log-likelihood;
//! - **isotonic**: the monotone step function of best squared error (pool-adjacent-violators),
//!   read with linear interpolation between block ends and clamped outside the fitted range.
//!
//! Every map clamps its output to [`MIN_PROBABILITY`, `MAX_PROBABILITY`]: a box is never
//! certain to be real or certain to be false, so a tracker can always be surprised.

use thiserror::Error;

/// Floor and ceiling of every calibrated probability.
pub const MIN_PROBABILITY: f64 = 1e-3;
pub const MAX_PROBABILITY: f64 = 1.0 - 1e-3;

#[derive(Clone, Debug, PartialEq)]
pub enum Calibration {
    /// The score already is a probability.
    Identity,
    /// The score is a logit: P = σ(score).
    Sigmoid,
    /// P = σ(a·score + b).
    Logistic { a: f64, b: f64 },
    /// Piecewise-linear through `(scores[i], probabilities[i])`, scores ascending,
    /// probabilities non-decreasing; constant outside.
    Isotonic {
        scores: Vec<f64>,
        probabilities: Vec<f64>,
    },
}

/// log(p / (1 − p)), with p kept within [`LOGIT_CLAMP`, 1 − `LOGIT_CLAMP`] so 0 and 1 give
/// finite values. Computed in the precision of `p`: `f64` for scores and existence, `f32` for
/// map pixels (in `f32`, 1 − 1e-9 rounds to 1, so only the clamp at 0 acts there).
pub fn logit<P: Precision>(p: P) -> P {
    let p = p.clamp(P::LOGIT_LOW, P::LOGIT_HIGH);
    (p / (P::ONE - p)).ln()
}

/// How close to 0 or 1 [`logit`] lets a probability come.
pub const LOGIT_CLAMP: f64 = 1e-9;

/// The float types [`logit`] computes in (`f64` and `f32`).
pub trait Precision:
    Copy + PartialOrd + std::ops::Sub<Output = Self> + std::ops::Div<Output = Self>
{
    const ONE: Self;
    /// [`LOGIT_CLAMP`] and 1 − [`LOGIT_CLAMP`] in this precision.
    const LOGIT_LOW: Self;
    const LOGIT_HIGH: Self;
    fn clamp(self, low: Self, high: Self) -> Self;
    fn ln(self) -> Self;
}

impl Precision for f64 {
    const ONE: f64 = 1.0;
    const LOGIT_LOW: f64 = LOGIT_CLAMP;
    const LOGIT_HIGH: f64 = 1.0 - LOGIT_CLAMP;
    fn clamp(self, low: f64, high: f64) -> f64 {
        f64::clamp(self, low, high)
    }
    fn ln(self) -> f64 {
        f64::ln(self)
    }
}

impl Precision for f32 {
    const ONE: f32 = 1.0;
    const LOGIT_LOW: f32 = LOGIT_CLAMP as f32;
    const LOGIT_HIGH: f32 = 1.0 - LOGIT_CLAMP as f32;
    fn clamp(self, low: f32, high: f32) -> f32 {
        f32::clamp(self, low, high)
    }
    fn ln(self) -> f32 {
        f32::ln(self)
    }
}

/// The logistic function, without overflow at either end.
pub fn sigmoid(x: f64) -> f64 {
    if x >= 0.0 {
        1.0 / (1.0 + (-x).exp())
    } else {
        let e = x.exp();
        e / (1.0 + e)
    }
}

impl Calibration {
    /// P(box is real) for a raw score.
    pub fn probability(&self, score: f64) -> f64 {
        let p = match self {
            Calibration::Identity => score,
            Calibration::Sigmoid => sigmoid(score),
            Calibration::Logistic { a, b } => sigmoid(a * score + b),
            Calibration::Isotonic {
                scores,
                probabilities,
            } => interpolate(scores, probabilities, score),
        };
        if p.is_nan() {
            return MIN_PROBABILITY;
        }
        p.clamp(MIN_PROBABILITY, MAX_PROBABILITY)
    }
}

fn interpolate(xs: &[f64], ys: &[f64], x: f64) -> f64 {
    match (xs.first(), xs.last()) {
        (Some(&first), Some(&last)) => {
            if x <= first {
                return ys[0];
            }
            if x >= last {
                return ys[ys.len() - 1];
            }
            // First index with xs[i] > x; 1 ≤ i < len here.
            let i = xs.partition_point(|&v| v <= x);
            let (x0, x1, y0, y1) = (xs[i - 1], xs[i], ys[i - 1], ys[i]);
            if x1 == x0 {
                y1
            } else {
                y0 + (y1 - y0) * (x - x0) / (x1 - x0)
            }
        }
        _ => 0.5,
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum CalibrationError {
    #[error("no labelled boxes to fit on")]
    Empty,
    #[error(
        "all {0} labelled boxes have the same label: a calibration needs both real and false boxes"
    )]
    OneClass(usize),
    #[error("a score is not finite")]
    NonFinite,
}

fn check(samples: &[(f64, bool)]) -> Result<(), CalibrationError> {
    if samples.is_empty() {
        return Err(CalibrationError::Empty);
    }
    if samples.iter().any(|(s, _)| !s.is_finite()) {
        return Err(CalibrationError::NonFinite);
    }
    let positives = samples.iter().filter(|(_, y)| *y).count();
    if positives == 0 || positives == samples.len() {
        return Err(CalibrationError::OneClass(samples.len()));
    }
    Ok(())
}

/// Ridge on the standardised slope and intercept: keeps Newton finite on separable data.
const LOGISTIC_RIDGE: f64 = 1e-6;

/// Fits `σ(a·s + b)` by maximum likelihood (Newton–Raphson on standardised scores).
pub fn fit_logistic(samples: &[(f64, bool)]) -> Result<Calibration, CalibrationError> {
    check(samples)?;
    let n = samples.len() as f64;
    let mean = samples.iter().map(|(s, _)| s).sum::<f64>() / n;
    let var = samples.iter().map(|(s, _)| (s - mean).powi(2)).sum::<f64>() / n;
    let scale = if var > 0.0 { var.sqrt() } else { 1.0 };
    // Model on z = (s − mean) / scale: P = σ(w·z + c).
    let (mut w, mut c) = (0.0f64, 0.0f64);
    for _ in 0..100 {
        let (mut gw, mut gc, mut hww, mut hwc, mut hcc) = (0.0, 0.0, 0.0, 0.0, 0.0);
        for &(s, y) in samples {
            let z = (s - mean) / scale;
            let p = sigmoid(w * z + c);
            let r = f64::from(u8::from(y)) - p;
            let q = p * (1.0 - p);
            gw += r * z;
            gc += r;
            hww += q * z * z;
            hwc += q * z;
            hcc += q;
        }
        gw -= LOGISTIC_RIDGE * w;
        gc -= LOGISTIC_RIDGE * c;
        hww += LOGISTIC_RIDGE;
        hcc += LOGISTIC_RIDGE;
        let det = hww * hcc - hwc * hwc;
        if det.is_nan() || det <= 0.0 {
            break;
        }
        let dw = (hcc * gw - hwc * gc) / det;
        let dc = (hww * gc - hwc * gw) / det;
        w += dw;
        c += dc;
        if dw.abs() < 1e-12 && dc.abs() < 1e-12 {
            break;
        }
    }
    Ok(Calibration::Logistic {
        a: w / scale,
        b: c - w * mean / scale,
    })
}

/// Fits the non-decreasing map of least squared error (pool adjacent violators).
pub fn fit_isotonic(samples: &[(f64, bool)]) -> Result<Calibration, CalibrationError> {
    check(samples)?;
    let mut sorted: Vec<(f64, f64)> = samples
        .iter()
        .map(|&(s, y)| (s, f64::from(u8::from(y))))
        .collect();
    sorted.sort_by(|a, b| a.0.total_cmp(&b.0));
    // Blocks of (lowest score, highest score, sum of labels, count); equal scores share a block.
    let mut blocks: Vec<(f64, f64, f64, f64)> = Vec::new();
    for (s, y) in sorted {
        match blocks.last_mut() {
            Some(last) if last.1 == s => {
                last.2 += y;
                last.3 += 1.0;
            }
            _ => blocks.push((s, s, y, 1.0)),
        }
        while blocks.len() >= 2 {
            let k = blocks.len();
            let (prev, last) = (blocks[k - 2], blocks[k - 1]);
            if prev.2 / prev.3 < last.2 / last.3 {
                break;
            }
            blocks[k - 2] = (prev.0, last.1, prev.2 + last.2, prev.3 + last.3);
            blocks.pop();
        }
    }
    let mut scores = Vec::with_capacity(blocks.len() * 2);
    let mut probabilities = Vec::with_capacity(blocks.len() * 2);
    for (lo, hi, sum, count) in blocks {
        let p = sum / count;
        scores.push(lo);
        probabilities.push(p);
        if hi > lo {
            scores.push(hi);
            probabilities.push(p);
        }
    }
    Ok(Calibration::Isotonic {
        scores,
        probabilities,
    })
}

/// How well probabilities match outcomes, on some labelled boxes.
#[derive(Clone, Debug, PartialEq)]
pub struct Reliability {
    pub boxes: usize,
    pub positives: usize,
    /// Mean negative log-likelihood of the labels (nats).
    pub log_loss: f64,
    /// Mean squared error of the probabilities.
    pub brier: f64,
    /// Expected calibration error over ten equal-width probability bins.
    pub ece: f64,
    /// Per bin `[k/10, (k+1)/10)`: (boxes, mean probability, fraction real).
    pub bins: Vec<(usize, f64, f64)>,
}

pub const RELIABILITY_BINS: usize = 10;

pub fn reliability(calibration: &Calibration, samples: &[(f64, bool)]) -> Reliability {
    let mut bins = vec![(0usize, 0.0f64, 0.0f64); RELIABILITY_BINS];
    let (mut log_loss, mut brier) = (0.0, 0.0);
    for &(s, y) in samples {
        let p = calibration.probability(s);
        let t = f64::from(u8::from(y));
        log_loss -= if y { p.ln() } else { (1.0 - p).ln() };
        brier += (p - t).powi(2);
        let k = ((p * RELIABILITY_BINS as f64) as usize).min(RELIABILITY_BINS - 1);
        bins[k].0 += 1;
        bins[k].1 += p;
        bins[k].2 += t;
    }
    let n = samples.len().max(1) as f64;
    let mut ece = 0.0;
    for bin in &mut bins {
        if bin.0 > 0 {
            bin.1 /= bin.0 as f64;
            bin.2 /= bin.0 as f64;
            ece += bin.0 as f64 / n * (bin.1 - bin.2).abs();
        }
    }
    Reliability {
        boxes: samples.len(),
        positives: samples.iter().filter(|(_, y)| *y).count(),
        log_loss: log_loss / n,
        brier: brier / n,
        ece,
        bins,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// Scores whose true P(real) is σ(2s − 1), drawn deterministically.
    fn logistic_samples(n: usize) -> Vec<(f64, bool)> {
        let mut state = 12345u64;
        (0..n)
            .map(|i| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (state >> 11) as f64 / (1u64 << 53) as f64;
                let s = -3.0 + 6.0 * (i as f64 / n as f64);
                (s, u < sigmoid(2.0 * s - 1.0))
            })
            .collect()
    }

    #[test]
    fn logistic_fit_recovers_the_generating_map() {
        let Calibration::Logistic { a, b } = fit_logistic(&logistic_samples(20_000)).unwrap()
        else {
            panic!("logistic fit returns a logistic map")
        };
        assert!(
            (a - 2.0).abs() < 0.1 && (b + 1.0).abs() < 0.1,
            "a {a} b {b}"
        );
    }

    #[test]
    fn isotonic_fit_pools_violators() {
        let samples = [
            (1.0, false),
            (2.0, true),
            (3.0, false),
            (4.0, true),
            (5.0, true),
        ];
        let Calibration::Isotonic {
            scores,
            probabilities,
        } = fit_isotonic(&samples).unwrap()
        else {
            panic!()
        };
        assert_eq!(scores, vec![1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(probabilities, vec![0.0, 0.5, 0.5, 1.0, 1.0]);
        let c = fit_isotonic(&samples).unwrap();
        assert_eq!(c.probability(2.5), 0.5);
        assert_eq!(c.probability(3.5), 0.75);
        assert_eq!(c.probability(-10.0), MIN_PROBABILITY);
        assert_eq!(c.probability(10.0), MAX_PROBABILITY);
    }

    #[test]
    fn fitted_maps_beat_the_raw_sigmoid_on_overconfident_scores() {
        // Scores that say σ(s) but are real with probability σ(s / 3): over-confident.
        let samples: Vec<(f64, bool)> = logistic_samples(20_000)
            .into_iter()
            .enumerate()
            .map(|(i, (s, _))| (3.0 * s, (i * 7919 % 1000) as f64 / 1000.0 < sigmoid(s)))
            .collect();
        let raw = reliability(&Calibration::Sigmoid, &samples);
        for fitted in [
            fit_logistic(&samples).unwrap(),
            fit_isotonic(&samples).unwrap(),
        ] {
            let r = reliability(&fitted, &samples);
            assert!(
                r.log_loss < raw.log_loss && r.ece < raw.ece,
                "{r:?} vs {raw:?}"
            );
            assert!(r.ece < 0.02, "{r:?}");
        }
    }

    #[test]
    fn degenerate_inputs_are_errors() {
        assert_eq!(fit_logistic(&[]), Err(CalibrationError::Empty));
        assert_eq!(
            fit_isotonic(&[(1.0, true), (2.0, true)]),
            Err(CalibrationError::OneClass(2))
        );
        assert_eq!(
            fit_logistic(&[(f64::NAN, true), (1.0, false)]),
            Err(CalibrationError::NonFinite)
        );
    }

    #[test]
    fn separable_data_gives_a_finite_steep_logistic() {
        let samples: Vec<(f64, bool)> = (0..100).map(|i| (i as f64, i >= 50)).collect();
        let c = fit_logistic(&samples).unwrap();
        let Calibration::Logistic { a, b } = c else {
            panic!()
        };
        assert!(a.is_finite() && b.is_finite() && a > 0.0);
        assert!(c.probability(10.0) < 0.01 && c.probability(90.0) > 0.99);
    }

    proptest! {
        #[test]
        fn maps_are_monotone_and_bounded(samples in proptest::collection::vec((-20.0f64..20.0, any::<bool>()), 2..60),
                                         probes in proptest::collection::vec(-50.0f64..50.0, 2..20)) {
            let mut probes = probes;
            probes.sort_by(f64::total_cmp);
            for fit in [fit_logistic(&samples), fit_isotonic(&samples)] {
                let Ok(c) = fit else { continue };
                let ps: Vec<f64> = probes.iter().map(|&s| c.probability(s)).collect();
                for w in ps.windows(2) {
                    // Logistic slopes may be negative on adversarial labels; isotonic never is.
                    if matches!(c, Calibration::Isotonic { .. }) {
                        prop_assert!(w[0] <= w[1]);
                    }
                }
                for p in ps {
                    prop_assert!((MIN_PROBABILITY..=MAX_PROBABILITY).contains(&p));
                }
            }
        }
    }
}
