//! Online estimates of the detection probability p_D and the clutter rate κ, from the filter's
//! own association posterior (docs/PARTICLE.md, "Adaptive p_D and κ").
//!
//! Each frame, the normalised particles say, in expectation over the posterior, how much of the
//! weight holding each confirmed object (a key with an ID) detected it (`D`) and missed it
//! (`M`), and how many boxes of the detection sets no object explains (`U`). An unexplained box
//! is clutter or a birth in proportion κ : β (the birth draw of step 3), so its expected clutter
//! count is `U κ/(κ + β)` (Rao-Blackwellised over the draw); the boxes of a track that dies
//! without ever being reported are, in hindsight, clutter too and are added when it is
//! forgotten. (Counting every alive object instead let unconfirmed phantoms, born of clutter
//! and then missed, drag p̂_D down and κ̂ with it.) These are the expected sufficient statistics of a
//! Bernoulli detection model and a Poisson clutter count, so p_D has a conjugate Beta posterior
//! and κ a conjugate Gamma posterior:
//!
//! ```text
//! p_D ~ Beta(n₀ p_D⁰ + Σ λ^(k−t) D_t,  n₀ (1 − p_D⁰) + Σ λ^(k−t) M_t)
//! κ   ~ Gamma(n₀ κ⁰ + Σ λ^(k−t) C_t,   n₀ + Σ λ^(k−t))
//! ```
//!
//! with the configured `detection` and `clutter_per_frame` as the prior means (`n₀` =
//! `rate_prior_weight` pseudo-observations), and the data discounted by λ = 1 − 1/m per frame
//! (`rate_memory_frames` = m) so that a session whose detector or scene changes follows it. The
//! filter uses the posterior means in the next frame's weights (the estimate is causal: a frame
//! is weighed with what the frames before it said). This is one EM step per frame on the
//! filter's own posterior — the "robust" / adaptive multi-Bernoulli and PHD filters of Mahler,
//! Vo and Vo (IEEE TSP 2011, "CPHD filtering with unknown clutter rate and detection profile")
//! and Vo, Vo, Hoseinnezhad and Mahler (IEEE TSP 2013, "Robust multi-Bernoulli filtering")
//! estimate the same two quantities jointly with the states; a Beta distribution on p_D is their
//! model too.
//!
//! The discounted sums are the tracker's state (serde), so a restored session continues exactly.

use serde::{Deserialize, Serialize};

use super::config::ParticleConfig;

/// p̂_D is kept in this range: a model that is never (or always) detected cannot weigh a miss.
pub const DETECTION_RANGE: (f64, f64) = (0.02, 0.995);
/// κ̂ is kept at least this (a zero clutter rate would make every box an object's).
pub const MIN_CLUTTER: f64 = 1e-3;

/// One frame's expected counts under the posterior.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct FrameCounts {
    /// Confirmed objects that were associated with a box (weight).
    pub detected: f64,
    /// Confirmed objects that were not.
    pub missed: f64,
    /// Clutter boxes: the unexplained boxes' clutter share, plus the hits of tracks that died
    /// unreported.
    pub clutter: f64,
}

/// The discounted data sums of the two conjugate posteriors (the prior is added when read).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct RateEstimate {
    pub detected: f64,
    pub missed: f64,
    pub clutter: f64,
    pub frames: f64,
}

/// The rates a frame is weighed with.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rates {
    pub detection: f64,
    pub clutter_per_frame: f64,
}

impl RateEstimate {
    /// The posterior means (the configured values when estimation is off).
    pub fn rates(&self, c: &ParticleConfig) -> Rates {
        if c.rate_memory_frames == 0.0 {
            return Rates {
                detection: c.detection,
                clutter_per_frame: c.clutter_per_frame,
            };
        }
        let n0 = c.rate_prior_weight;
        let a = n0 * c.detection + self.detected;
        let b = n0 * (1.0 - c.detection) + self.missed;
        let detection = if a + b > 0.0 {
            a / (a + b)
        } else {
            c.detection
        };
        let shape = n0 * c.clutter_per_frame + self.clutter;
        let rate = n0 + self.frames;
        let clutter = if rate > 0.0 {
            shape / rate
        } else {
            c.clutter_per_frame
        };
        Rates {
            detection: detection.clamp(DETECTION_RANGE.0, DETECTION_RANGE.1),
            clutter_per_frame: clutter.max(MIN_CLUTTER),
        }
    }

    /// Adds one frame's expected counts, discounting the earlier ones.
    pub fn observe(&mut self, c: &ParticleConfig, counts: FrameCounts) {
        if c.rate_memory_frames == 0.0 {
            return;
        }
        let keep = 1.0 - 1.0 / c.rate_memory_frames.max(1.0);
        self.detected = keep * self.detected + counts.detected;
        self.missed = keep * self.missed + counts.missed;
        self.clutter = keep * self.clutter + counts.clutter;
        self.frames = keep * self.frames + 1.0;
    }

    /// Whether every sum is finite and non-negative (a state read from outside).
    pub fn is_valid(&self) -> bool {
        [self.detected, self.missed, self.clutter, self.frames]
            .iter()
            .all(|v| v.is_finite() && *v >= 0.0)
    }
}

/// Bins of the configured calibration's log-odds `u` for the score refinement: `u < −8`, one
/// per unit from −8 to 8, `u ≥ 8`.
pub const SCORE_BINS: usize = 18;

fn score_bin(u: f64) -> usize {
    ((u + 8.0).floor() + 1.0).clamp(0.0, (SCORE_BINS - 1) as f64) as usize
}

/// The online refinement of the score calibration: per bin of the configured map's log-odds,
/// the discounted soft counts of boxes the filter explained by a confirmed object (`real`) and
/// by clutter (`other`), each box weighed at most once, conditioned on its being in the
/// particles' sets (the box of a birth or of an unconfirmed object counts for neither). Read as the mean of a Beta posterior per bin whose prior is the configured
/// map with weight `score_prior_weight` (docs/PARTICLE.md, "Adaptive calibration"): with no
/// data, the configured map itself (the identity refinement).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ScoreRefinement {
    /// Empty until the first frame observed.
    pub real: Vec<f64>,
    pub other: Vec<f64>,
}

impl ScoreRefinement {
    /// P(box is real) for a box whose configured calibration gives `p0` (log-odds `u`).
    pub fn probability(&self, c: &ParticleConfig, p0: f64, u: f64) -> f64 {
        if !c.refines_scores() || self.real.is_empty() {
            return p0;
        }
        let b = score_bin(u);
        let n0 = c.score_prior_weight;
        let total = n0 + self.real[b] + self.other[b];
        if total > 0.0 {
            (n0 * p0 + self.real[b]) / total
        } else {
            p0
        }
    }

    /// Discounts the counts by a frame and adds this frame's boxes: `(u, real, clutter)` each,
    /// the shares of the weight holding the box that explain it by a confirmed object and by
    /// clutter (the rest — births, unconfirmed objects — teach nothing yet).
    pub fn observe(&mut self, c: &ParticleConfig, boxes: impl Iterator<Item = (f64, f64, f64)>) {
        if !c.refines_scores() {
            return;
        }
        if self.real.is_empty() {
            self.real = vec![0.0; SCORE_BINS];
            self.other = vec![0.0; SCORE_BINS];
        }
        let keep = 1.0 - 1.0 / c.score_memory_frames.max(1.0);
        for v in self.real.iter_mut().chain(self.other.iter_mut()) {
            *v *= keep;
        }
        for (u, real, clutter) in boxes {
            let b = score_bin(u);
            self.real[b] += real;
            self.other[b] += clutter;
        }
    }

    /// Whether the state is usable: no bins or all of them, finite and non-negative.
    pub fn is_valid(&self) -> bool {
        let sizes = matches!(
            (self.real.len(), self.other.len()),
            (0, 0) | (SCORE_BINS, SCORE_BINS)
        );
        sizes
            && self
                .real
                .iter()
                .chain(&self.other)
                .all(|v| v.is_finite() && *v >= 0.0)
    }
}
