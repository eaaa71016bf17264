//! The particle tracker's configuration: every parameter, its default, and the checks that make
//! a [`ParticleConfig`] valid (`docs/PARTICLE.md` explains the choices).

use std::fmt;

use serde::Deserialize;
use thiserror::Error;

use super::motion::{Motion, Outliers};
use crate::core::calibration::Calibration;

/// How each particle's detection set is drawn.
#[derive(Clone, Debug, PartialEq)]
pub enum SetMode {
    /// The paper's baseline: every particle gets the boxes whose calibrated probability is at
    /// least `probability`.
    Threshold { probability: f64 },
    /// Each box enters independently with its calibrated probability.
    Stochastic,
    /// As `Stochastic`, over the boxes of Monte-Carlo pass `i mod K` for particle `i`.
    MonteCarlo,
}

impl fmt::Display for SetMode {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            SetMode::Threshold { probability } => write!(f, "threshold {probability}"),
            SetMode::Stochastic => f.write_str("stochastic"),
            SetMode::MonteCarlo => f.write_str("mc"),
        }
    }
}

/// How particles with different detection sets are compared (see [`super::tracker`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Weighting {
    Joint,
    PerSet,
}

/// Which tracks make the output frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputFrame {
    /// The paper's: the objects of the heaviest cardinality bin.
    MapBin,
    /// Every object of any kept bin, judged by its existence over all particles (state from the
    /// heaviest bin holding it): three objects of existence 0.6 are all reported, where the
    /// heaviest bin (cardinality 2, weight 0.43) holds only two.
    Marginal,
}

/// How a box that reaches the image border (within a pixel) is read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CutBoxes {
    /// As if its edges were the object's.
    #[default]
    Measured,
    /// The edge on the border is censored: the object ends there or beyond
    /// ([`super::motion::Cut`]).
    Censored,
}

#[derive(Clone, Debug, PartialEq)]
pub struct ParticleConfig {
    /// N, particles per frame.
    pub particles: usize,
    pub detection_sets: SetMode,
    pub weighting: Weighting,
    pub output: OutputFrame,
    pub motion: Motion,
    /// How a box cut by the image border is measured.
    pub cut_boxes: CutBoxes,
    /// Raw detector score → P(box is real).
    pub calibration: Calibration,
    /// p_S, per frame.
    pub survival: f64,
    /// p_D.
    pub detection: f64,
    /// κ, expected clutter boxes per frame.
    pub clutter_per_frame: f64,
    /// Frames of memory of the online p_D and κ estimates ([`super::rates`]): each frame's
    /// counts are discounted by `1 − 1/m`; 0 keeps `detection` and `clutter_per_frame` fixed.
    pub rate_memory_frames: f64,
    /// Weight of `detection` and `clutter_per_frame` as the estimates' prior, in
    /// pseudo-observations (object-frames for p_D, frames for κ).
    pub rate_prior_weight: f64,
    /// Frames of memory of the online refinement of `calibration` ([`super::rates`]): boxes
    /// the filter explains by confirmed objects teach it which scores are real; 0 keeps the
    /// configured map.
    pub score_memory_frames: f64,
    /// Weight of the configured map as the refinement's prior, in boxes per log-odds bin.
    pub score_prior_weight: f64,
    /// β, expected new objects per frame.
    pub birth_per_frame: f64,
    /// Squared Mahalanobis distance beyond which a box cannot be an object's detection.
    pub gate_mahalanobis2: f64,
    /// Box position noise when the detector gives no covariance, fraction of the box's extent.
    pub measurement_std_position: f64,
    /// Box size noise likewise.
    pub measurement_std_size: f64,
    /// Share of boxes whose noise is `measurement_outlier_scale` times the above (heavy tails:
    /// [`Outliers`]); 0 is the plain Gaussian model. The gate stays that of the plain model.
    pub measurement_outlier_share: f64,
    pub measurement_outlier_scale: f64,
    /// Floor on the measurement noise, pixels.
    pub measurement_std_floor_px: f64,
    /// Acceleration noise of centre and size, fraction of the box extent per s².
    pub acceleration_std_position: f64,
    pub acceleration_std_size: f64,
    /// Prior standard deviation of a new object's rates, fraction of its size per s.
    pub birth_rate_std: f64,
    /// Tracks are reported at or above this existence probability…
    pub report_existence: f64,
    /// …when detected in one of the last `report_max_missed + 1` frames, "detected" meaning
    /// that at least `report_detected_share` of the weight holding the track associates it with
    /// a box (with stochastic sets a true box of probability p is in about p of the sets)…
    pub report_max_missed: u32,
    pub report_detected_share: f64,
    /// …and once detected in at least this many frames (the confirmation of SORT-like
    /// trackers; 1 reports a track as soon as it wins the output frame).
    pub report_min_hits: u32,
    /// An unreported component overlapping a reported track this much takes its label.
    pub label_iou: f64,
    /// How long a reported track's label outlives its last report, in seconds: a new track
    /// whose box overlaps (IoU ≥ `label_memory_iou`) the remembered track's predicted box takes
    /// its ID instead of a new one (0 turns the memory off).
    pub label_memory_s: f64,
    pub label_memory_iou: f64,
    /// A track's confidence score: the log-odds that it is a real object rather than a detector
    /// phantom, accumulated over frames as `score ← score_decay · score + share · logit(p̄) +
    /// (1 − share) · score_miss`, where `share` is the weight that associates it with a box and p̄
    /// the calibrated probability of its boxes (geometric mean in odds). With
    /// `report_min_score`, only tracks at or above it are reported (`None`: no such gate).
    pub report_min_score: Option<f64>,
    pub score_decay: f64,
    pub score_miss: f64,
    /// Cardinality bins kept for the next frame, at most.
    pub max_bins: usize,
    /// Bins lighter than this share of the total weight are dropped.
    pub min_bin_weight: f64,
}

impl Default for ParticleConfig {
    fn default() -> Self {
        ParticleConfig {
            particles: 50,
            detection_sets: SetMode::Stochastic,
            weighting: Weighting::PerSet,
            output: OutputFrame::MapBin,
            motion: Motion::ConstantVelocity,
            cut_boxes: CutBoxes::Measured,
            calibration: Calibration::Sigmoid,
            survival: 0.99,
            detection: 0.9,
            clutter_per_frame: 1.0,
            rate_memory_frames: 0.0,
            rate_prior_weight: 10.0,
            score_memory_frames: 2000.0,
            score_prior_weight: 20.0,
            birth_per_frame: 0.2,
            gate_mahalanobis2: 25.0,
            measurement_std_position: 0.05,
            measurement_std_size: 0.08,
            measurement_outlier_share: 0.0,
            measurement_outlier_scale: 3.0,
            measurement_std_floor_px: 1.0,
            acceleration_std_position: 1.0,
            acceleration_std_size: 1.0,
            birth_rate_std: 1.0,
            report_existence: 0.5,
            report_max_missed: 0,
            report_detected_share: 0.5,
            report_min_hits: 1,
            label_iou: 0.5,
            label_memory_s: 1.0,
            label_memory_iou: 0.5,
            report_min_score: Some(0.0),
            score_decay: 0.8,
            score_miss: -1.0,
            max_bins: 8,
            min_bin_weight: 1e-4,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error("{name} must be {expected}, got {value}")]
    Range {
        name: &'static str,
        expected: &'static str,
        value: f64,
    },
}

impl ParticleConfig {
    /// Whether the calibration is refined online: `score_memory_frames` > 0 and sets drawn by
    /// probability (a fixed threshold on a map learnt from the boxes it lets through would never
    /// hear of the boxes it drops, so threshold sets keep the configured map).
    pub fn refines_scores(&self) -> bool {
        self.score_memory_frames > 0.0 && !matches!(self.detection_sets, SetMode::Threshold { .. })
    }

    /// The measurement's heavy tails (none at share 0).
    pub fn outliers(&self) -> Outliers {
        Outliers {
            share: self.measurement_outlier_share,
            scale: self.measurement_outlier_scale,
        }
    }

    pub fn validate(&self) -> Result<(), ConfigError> {
        let check = |name, value: f64, ok: bool, expected| {
            if ok && !value.is_nan() {
                Ok(())
            } else {
                Err(ConfigError::Range {
                    name,
                    expected,
                    value,
                })
            }
        };
        let n = self.particles as f64;
        check(
            "particles",
            n,
            (1.0..=100_000.0).contains(&n),
            "in 1..=100000",
        )?;
        if let SetMode::Threshold { probability } = self.detection_sets {
            check(
                "threshold",
                probability,
                (0.0..=1.0).contains(&probability),
                "in [0, 1]",
            )?;
        }
        let s = self.survival;
        check("survival", s, s > 0.0 && s <= 1.0, "in (0, 1]")?;
        let d = self.detection;
        check("detection", d, d > 0.0 && d < 1.0, "in (0, 1)")?;
        let positive =
            |name, v: f64| check(name, v, v > 0.0 && v.is_finite(), "positive and finite");
        positive("clutter_per_frame", self.clutter_per_frame)?;
        positive("birth_per_frame", self.birth_per_frame)?;
        let m = self.rate_memory_frames;
        check(
            "rate_memory_frames",
            m,
            m == 0.0 || (1.0..=1e9).contains(&m),
            "0 (fixed rates) or in [1, 1e9]",
        )?;
        let m = self.score_memory_frames;
        check(
            "score_memory_frames",
            m,
            m == 0.0 || (1.0..=1e9).contains(&m),
            "0 (the configured map) or in [1, 1e9]",
        )?;
        let n0 = self.score_prior_weight;
        check(
            "score_prior_weight",
            n0,
            n0 >= 0.0 && n0.is_finite(),
            "non-negative and finite",
        )?;
        let n0 = self.rate_prior_weight;
        check(
            "rate_prior_weight",
            n0,
            n0 >= 0.0 && n0.is_finite(),
            "non-negative and finite",
        )?;
        positive("gate_mahalanobis2", self.gate_mahalanobis2)?;
        positive("measurement_std_position", self.measurement_std_position)?;
        positive("measurement_std_size", self.measurement_std_size)?;
        positive("measurement_std_floor_px", self.measurement_std_floor_px)?;
        let share = self.measurement_outlier_share;
        check(
            "measurement_outlier_share",
            share,
            (0.0..1.0).contains(&share),
            "in [0, 1)",
        )?;
        let scale = self.measurement_outlier_scale;
        check(
            "measurement_outlier_scale",
            scale,
            scale >= 1.0 && scale.is_finite(),
            "at least 1 and finite",
        )?;
        let non_negative = |name, v: f64| {
            check(
                name,
                v,
                v >= 0.0 && v.is_finite(),
                "non-negative and finite",
            )
        };
        non_negative("acceleration_std_position", self.acceleration_std_position)?;
        non_negative("acceleration_std_size", self.acceleration_std_size)?;
        positive("birth_rate_std", self.birth_rate_std)?;
        let r = self.report_existence;
        check("report_existence", r, (0.0..=1.0).contains(&r), "in [0, 1]")?;
        let d = self.report_detected_share;
        check("report_detected_share", d, d > 0.0 && d <= 1.0, "in (0, 1]")?;
        let l = self.label_iou;
        check("label_iou", l, l > 0.0 && l <= 1.0, "in (0, 1]")?;
        non_negative("label_memory_s", self.label_memory_s)?;
        let l = self.label_memory_iou;
        check("label_memory_iou", l, l > 0.0 && l <= 1.0, "in (0, 1]")?;
        let d = self.score_decay;
        check("score_decay", d, (0.0..1.0).contains(&d), "in [0, 1)")?;
        check(
            "score_miss",
            self.score_miss,
            self.score_miss.is_finite(),
            "finite",
        )?;
        if let Some(m) = self.report_min_score {
            check("report_min_score", m, m.is_finite(), "finite")?;
        }
        let b = self.max_bins as f64;
        check("max_bins", b, b >= 1.0, "at least 1")?;
        let w = self.min_bin_weight;
        check("min_bin_weight", w, (0.0..1.0).contains(&w), "in [0, 1)")?;
        Ok(())
    }
}
