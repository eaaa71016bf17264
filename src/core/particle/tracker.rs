//! The particle tracker: one class's random-finite-set particle filter (`ALGORITHMS.md`,
//! Method A), pure and seeded.
//!
//! Per frame ([`ParticleTracker::step`]):
//!
//! 1. **P_k** is a few cardinality bins, each a weight and its components (one Gaussian per
//!    object, keyed). Each bin's components are predicted over the frame's time step once; the N
//!    particles are allotted to bins by systematic sampling of the bin weights.
//! 2. **Detection sets**: every particle draws its own Z_i ([`SetMode`]).
//! 3. **Death and birth** inside each particle: each of its bin's objects survives with p_S (an
//!    object whose predicted box has left the image dies); every detection left unassociated is
//!    clutter or a new object, drawn in proportion κ : β. The birth intensity β is a density over
//!    the whole (unit) measurement space, so a birth earns the prior density of its box, never the
//!    peak of its own Gaussian: no free evidence.
//! 4. **Weight**: the multi-object likelihood φ(Z_i | X_i) with p_D, Poisson clutter κ (uniform,
//!    density 1 in the normalised unit space of [`super::motion`]) and Gaussian boxes; the sum
//!    over associations runs cluster by cluster ([`super::clusters`]), exact in small clusters;
//!    the particle's association is then drawn from its exact posterior.
//! 5. **Output frame**: particles are binned by cardinality; the heaviest bin of cardinality C
//!    gives the output: each object key present in it gets the moment-matched Gaussian of the
//!    particles that hold it, and the C components of largest weight are kept.
//! 6. **P_{k+1}**: every bin of non-negligible weight keeps its weight and its C components.
//!
//! Choices where the paper is silent (each documented in `docs/PARTICLE.md`):
//! - *Rao-Blackwellised objects.* In a particle an object is its Gaussian, not a point drawn
//!   from it: the predicted Gaussian enters the likelihood through `S = P + R`, and an associated
//!   object carries its Kalman-updated Gaussian. This is the exact marginal of "draw a state,
//!   weight by g" and removes the variance of drawing 8-dimensional states with 50 particles. It
//!   also makes the prediction and the pair likelihoods shared work across the particles of a bin.
//! - *Labels by origin.* Every object carries a key from its birth (a detection box, or for
//!   Monte-Carlo sets the group of boxes of the passes that match it). Objects of one origin are
//!   identical Gaussians in every particle, so the weighted mixture the paper fits over unlabelled
//!   objects has exactly one component per origin: the fit is closed-form. A component that is not
//!   yet a reported track takes the key of a reported track it overlaps (IoU ≥ `label_iou`) — the
//!   paper's "close to a labelled object takes its label". Public IDs are handed out when a key is
//!   first reported and never reused.
//! - *Weighting* ([`Weighting`]): `joint` compares the likelihoods of the particles' different
//!   sets directly (the fixed-unit reading of `ALGORITHMS.md`); `per_set` divides each particle's
//!   likelihood by the evidence of its own set under the predicted P_k, the `p(Z_{1:k})` of the
//!   paper's equation (4), so that the sets are mixed by the detector's probabilities rather than
//!   by how well they fit.

use std::fmt;

use thiserror::Error;

use super::clusters::{ClusterSolver, Mask, PairTable, MAX_MEMBERS, NONE};
pub use super::motion::Motion;
pub use super::motion::Outliers;
use super::motion::{BoxState, Cut, Measurement, Moments, CX, CY, H, UNCUT, W};
use crate::core::association::log_add;
use crate::core::calibration::{logit, Calibration};
use crate::core::geometry::{iou, BoxCxcywh, BoxXywh, BoxXyxy};
use crate::core::rng::Rng;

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

/// How particles with different detection sets are compared (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Weighting {
    Joint,
    PerSet,
}

/// Which tracks make the output frame.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFrame {
    /// The paper's: the objects of the heaviest cardinality bin.
    MapBin,
    /// Every object of any kept bin, judged by its existence over all particles (state from the
    /// heaviest bin holding it): three objects of existence 0.6 are all reported, where the
    /// heaviest bin (cardinality 2, weight 0.43) holds only two.
    Marginal,
}

/// How a box that reaches the image border (within a pixel) is read.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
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
            report_min_score: None,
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

/// One detector box: pixels, the raw score, and optionally the detector's variance of
/// `[cx, cy, w, h]` in pixels².
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Detection {
    pub bbox: BoxCxcywh,
    pub score: f64,
    pub variance_px2: Option<[f64; 4]>,
}

/// A frame's detector output.
#[derive(Clone, Copy, Debug)]
pub enum Frame<'a> {
    /// One pass of the detector.
    Boxes(&'a [Detection]),
    /// K Monte-Carlo passes (mode [`SetMode::MonteCarlo`]; other modes read the first pass).
    Samples(&'a [Vec<Detection>]),
}

#[derive(Debug, Error, PartialEq)]
pub enum InputError {
    #[error("time step must be positive and finite, got {0}")]
    TimeStep(f64),
    #[error("pass {pass}, box {index}: {what}")]
    Box {
        pass: usize,
        index: usize,
        what: &'static str,
    },
    #[error("Monte-Carlo mode needs at least one pass")]
    NoPasses,
}

/// A reported track, in pixels.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackReport {
    /// Stable, never reused within the [`IdSource`] it came from.
    pub id: u64,
    pub bbox: BoxCxcywh,
    /// Variance of `[cx, cy, w, h]`, pixels².
    pub variance_px2: [f64; 4],
    /// Rates of `[cx, cy, w, h]`, pixels per second.
    pub velocity_px_s: [f64; 4],
    /// Share of the total particle weight whose particles hold this track.
    pub existence: f64,
    /// Frames since the object was born.
    pub age_frames: u32,
    /// Frames in which it was detected.
    pub hits: u32,
    /// Whether it was detected in this frame (in most of the weight holding it).
    pub detected: bool,
}

/// Public track IDs of a session: increasing, never reused; shared by the session's filters.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct IdSource {
    next: u64,
}

impl IdSource {
    pub fn new() -> Self {
        IdSource { next: 1 }
    }

    fn take(&mut self) -> u64 {
        let id = self.next.max(1);
        self.next = id + 1;
        id
    }
}

/// Counters of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct StepStats {
    /// Bins of P_k used this frame.
    pub prior_bins: usize,
    /// Cluster problems summed approximately.
    pub approximate_clusters: u64,
    /// Boxes beyond [`MAX_MEMBERS`] in a pass, dropped (least probable first).
    pub dropped_boxes: usize,
}

#[derive(Clone, Copy, Debug)]
struct Component {
    key: u64,
    state: BoxState,
}

#[derive(Clone, Debug)]
struct Bin {
    weight: f64,
    components: Vec<Component>,
}

#[derive(Clone, Copy, Debug)]
struct Meta {
    key: u64,
    id: Option<u64>,
    born_step: u64,
    hits: u32,
    missed: u32,
    /// Confidence score (log-odds, see `ParticleConfig::report_min_score`).
    score: f64,
}

/// A reported track's label, kept `label_memory_s` past its last report.
#[derive(Clone, Copy, Debug)]
struct Remembered {
    id: u64,
    /// Its state at the last report, predicted to the current frame.
    state: BoxState,
    /// Its box at the last report, in pixels, clipped to the image. A new track is matched
    /// against this box too: a young track's velocity, or a box cut by the border, can send the
    /// prediction far off, and an object that stopped while unseen is where it was last seen.
    last_px: BoxXyxy,
    /// Seconds since the last report.
    unseen_s: f64,
    born_step: u64,
    hits: u32,
    score: f64,
}

#[derive(Clone, Copy, Debug)]
struct Box {
    measurement: Measurement,
    probability: f64,
    /// Birth group (origin) within the frame.
    group: u32,
    pixels: BoxXywh,
}

/// Scratch that lives across frames so `step` does not allocate in steady state.
#[derive(Debug, Default)]
struct Scratch {
    passes: Vec<Vec<Box>>,
    pass_base: Vec<usize>,
    predicted: Vec<Component>,
    bin_base: Vec<usize>,
    bin_alive: Vec<Mask>,
    tables: Vec<PairTable>,
    solver: ClusterSolver,
    assigned: Vec<u32>,
    /// Birth grouping of Monte-Carlo passes: (IoU, box, pass-0 box) pairs, and which are taken.
    group_pairs: Vec<(f64, usize, usize)>,
    /// IDs held by the keys reported this frame.
    holding: Vec<u64>,
    taken_ref: Vec<bool>,
    grouped: Vec<bool>,
    // Per particle.
    log_weight: Vec<f64>,
    cardinality: Vec<u32>,
    entry_start: Vec<usize>,
    entries: Vec<u32>,
    evidence_cache: Vec<(usize, Mask, f64)>,
    // Posterior.
    slot_of_cardinality: Vec<usize>,
    slot_cardinality: Vec<u32>,
    slot_weight: Vec<f64>,
    source_weight: Vec<f64>,
    /// Per source, its index in `states` (`u32::MAX`: not computed yet); a dense scene has
    /// thousands of sources and few used, so the per-source slot is kept small.
    source_state: Vec<u32>,
    states: Vec<BoxState>,
    key_of_source: Vec<usize>,
    keys: Vec<u64>,
    key_moments: Vec<Moments>,
    key_detected: Vec<f64>,
    /// Per key, Σ weight · logit(probability of the associated box).
    key_logit: Vec<f64>,
    key_existence: Vec<f64>,
    key_detected_total: Vec<f64>,
    key_logit_total: Vec<f64>,
    reports: Vec<TrackReport>,
    // Output stage (kept across frames so that it does not allocate in steady state).
    order: Vec<usize>,
    kept: Vec<usize>,
    members: Vec<usize>,
    winner_detected: Vec<(u64, f64, f64)>,
    candidates: Vec<(Component, f64, f64)>,
    pending: Vec<(usize, usize, f64, bool)>,
    labelled: Vec<(u64, BoxCxcywh)>,
    /// Bins of the frame before last, whose component lists are reused.
    spare_bins: Vec<Bin>,
    spare_lists: Vec<Vec<Component>>,
}

/// One class's particle filter.
#[derive(Debug)]
pub struct ParticleTracker {
    config: ParticleConfig,
    /// Image size in pixels: the unit of the normalised space.
    width_px: f64,
    height_px: f64,
    bins: Vec<Bin>,
    meta: Vec<Meta>,
    memory: Vec<Remembered>,
    next_key: u64,
    steps: u64,
    last: StepStats,
    scratch: Scratch,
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

impl ParticleTracker {
    /// A filter for images of `width_px × height_px` (the normalised unit).
    pub fn new(config: ParticleConfig, width_px: f64, height_px: f64) -> Result<Self, ConfigError> {
        config.validate()?;
        for (name, v) in [("image width", width_px), ("image height", height_px)] {
            if !(v >= 1.0 && v.is_finite()) {
                return Err(ConfigError::Range {
                    name,
                    expected: "at least 1 pixel",
                    value: v,
                });
            }
        }
        Ok(ParticleTracker {
            config,
            width_px,
            height_px,
            bins: vec![Bin {
                weight: 1.0,
                components: Vec::new(),
            }],
            meta: Vec::new(),
            memory: Vec::new(),
            next_key: 0,
            steps: 0,
            last: StepStats::default(),
            scratch: Scratch::default(),
        })
    }

    pub fn config(&self) -> &ParticleConfig {
        &self.config
    }

    pub fn last_stats(&self) -> StepStats {
        self.last
    }

    /// Cardinality bins of P_{k+1} and their weights (for tests and diagnostics).
    pub fn bins(&self) -> Vec<(usize, f64)> {
        self.bins
            .iter()
            .map(|b| (b.components.len(), b.weight))
            .collect()
    }

    /// Normalised measurement of a pixel box.
    fn measurement(&self, d: &Detection) -> Measurement {
        let (sw, sh) = (self.width_px, self.height_px);
        let b = d.bbox;
        let z = [b.cx / sw, b.cy / sh, b.w / sw, b.h / sh];
        let c = &self.config;
        let floor = c.measurement_std_floor_px;
        let variance = match d.variance_px2 {
            Some(v) => [
                v[CX].max(floor * floor) / (sw * sw),
                v[CY].max(floor * floor) / (sh * sh),
                v[W].max(floor * floor) / (sw * sw),
                v[H].max(floor * floor) / (sh * sh),
            ],
            None => {
                let std = |fraction: f64, extent_px: f64, scale: f64| {
                    let s = (fraction * extent_px).max(floor) / scale;
                    s * s
                };
                [
                    std(c.measurement_std_position, b.w, sw),
                    std(c.measurement_std_position, b.h, sh),
                    std(c.measurement_std_size, b.w, sw),
                    std(c.measurement_std_size, b.h, sh),
                ]
            }
        };
        let cut = match c.cut_boxes {
            CutBoxes::Measured => UNCUT,
            CutBoxes::Censored => {
                let b = b.to_xywh().to_xyxy();
                let side =
                    |low: f64, high: f64, extent: f64| match (low <= 1.0, high >= extent - 1.0) {
                        (true, false) => Cut::Low,
                        (false, true) => Cut::High,
                        _ => Cut::None,
                    };
                [side(b.x1, b.x2, sw), side(b.y1, b.y2, sh)]
            }
        };
        Measurement { z, variance, cut }
    }

    /// Checks and normalises the frame's boxes into `scratch.passes`; assigns birth groups.
    fn prepare(&mut self, frame: Frame<'_>) -> Result<(), InputError> {
        let available = match frame {
            Frame::Boxes(_) => 1,
            Frame::Samples(s) => s.len(),
        };
        let pass_count = match self.config.detection_sets {
            SetMode::MonteCarlo => {
                if available == 0 {
                    return Err(InputError::NoPasses);
                }
                available
            }
            _ => available.min(1),
        };
        let pass = |p: usize| -> &[Detection] {
            match frame {
                Frame::Boxes(b) => b,
                Frame::Samples(s) => &s[p],
            }
        };
        for p in 0..pass_count {
            for (index, d) in pass(p).iter().enumerate() {
                let b = d.bbox;
                let what = if ![b.cx, b.cy, b.w, b.h].iter().all(|v| v.is_finite()) {
                    Some("box is not finite")
                } else if b.w <= 0.0 || b.h <= 0.0 {
                    Some("box width and height must be positive")
                } else if d.score.is_nan() {
                    Some("score is NaN")
                } else if d
                    .variance_px2
                    .is_some_and(|v| !v.iter().all(|x| x.is_finite() && *x >= 0.0))
                {
                    Some("variance must be finite and non-negative")
                } else {
                    None
                };
                if let Some(what) = what {
                    return Err(InputError::Box {
                        pass: p,
                        index,
                        what,
                    });
                }
            }
        }
        let mut passes_out = std::mem::take(&mut self.scratch.passes);
        passes_out.resize_with(pass_count, Vec::new);
        passes_out.truncate(pass_count);
        let mut dropped = 0;
        for (p, out) in passes_out.iter_mut().enumerate() {
            out.clear();
            for d in pass(p) {
                let probability = self.config.calibration.probability(d.score);
                if let SetMode::Threshold { probability: tau } = self.config.detection_sets {
                    if probability < tau {
                        continue;
                    }
                }
                out.push(Box {
                    measurement: self.measurement(d),
                    probability,
                    group: 0,
                    pixels: d.bbox.to_xywh(),
                });
            }
            if out.len() > MAX_MEMBERS {
                // Keep the most probable boxes (stable order among equals).
                out.sort_by(|a, b| b.probability.total_cmp(&a.probability));
                dropped += out.len() - MAX_MEMBERS;
                out.truncate(MAX_MEMBERS);
            }
        }
        // Birth groups: pass 0's boxes are groups 0..m0; a later pass's box joins the group of
        // the pass-0 box it overlaps most (IoU ≥ 0.5, one-to-one, greedy), else a new group.
        let mut groups = 0u32;
        if let Some(first) = passes_out.first_mut() {
            for (k, b) in first.iter_mut().enumerate() {
                b.group = k as u32;
            }
            groups = first.len() as u32;
        }
        for p in 1..passes_out.len() {
            let (head, tail) = passes_out.split_at_mut(p);
            let reference = &head[0];
            let pass = &mut tail[0];
            let candidates = &mut self.scratch.group_pairs;
            candidates.clear();
            for (k, b) in pass.iter().enumerate() {
                for (r, a) in reference.iter().enumerate() {
                    let o = iou(&b.pixels.to_xyxy(), &a.pixels.to_xyxy());
                    if o >= 0.5 {
                        candidates.push((o, k, r));
                    }
                }
            }
            // A total order (pairs are distinct), so the unstable sort, which does not allocate,
            // gives the same order as a stable one.
            candidates.sort_unstable_by(|a, b| {
                b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2))
            });
            let taken_ref = &mut self.scratch.taken_ref;
            taken_ref.clear();
            taken_ref.resize(reference.len(), false);
            let grouped = &mut self.scratch.grouped;
            grouped.clear();
            grouped.resize(pass.len(), false);
            for &(_, k, r) in candidates.iter() {
                if !taken_ref[r] && !grouped[k] {
                    taken_ref[r] = true;
                    grouped[k] = true;
                    pass[k].group = reference[r].group;
                }
            }
            for (k, b) in pass.iter_mut().enumerate() {
                if !grouped[k] {
                    b.group = groups;
                    groups += 1;
                }
            }
        }
        self.scratch.passes = passes_out;
        self.last.dropped_boxes = dropped;
        Ok(())
    }

    /// Where each pass's boxes start in the flat box index; the total number of boxes.
    fn index_passes(&mut self) -> usize {
        let s = &mut self.scratch;
        s.pass_base.clear();
        let mut total_boxes = 0;
        for pass in &s.passes {
            s.pass_base.push(total_boxes);
            total_boxes += pass.len();
        }
        total_boxes
    }

    /// Step 1: predicts the remembered tracks and each bin's components over `dt_s`, and marks
    /// which components are still in the image (the others die).
    fn predict(&mut self, dt_s: f64) {
        let c = &self.config;
        let s = &mut self.scratch;
        s.predicted.clear();
        s.bin_base.clear();
        s.bin_alive.clear();
        let accel = [c.acceleration_std_position, c.acceleration_std_size];
        let min_size = [1.0 / self.width_px, 1.0 / self.height_px];
        for m in &mut self.memory {
            m.state.predict(dt_s, accel, min_size, c.motion);
            m.unseen_s += dt_s;
        }
        self.memory.retain(|m| m.unseen_s <= c.label_memory_s);
        for bin in &self.bins {
            s.bin_base.push(s.predicted.len());
            let mut alive: Mask = 0;
            for (k, comp) in bin.components.iter().take(MAX_MEMBERS).enumerate() {
                let mut state = comp.state;
                state.predict(dt_s, accel, min_size, c.motion);
                let (cx, cy) = (state.axes[CX].position, state.axes[CY].position);
                let (w, h) = (state.axes[W].position, state.axes[H].position);
                let inside = cx + w / 2.0 > 0.0
                    && cx - w / 2.0 < 1.0
                    && cy + h / 2.0 > 0.0
                    && cy - h / 2.0 < 1.0;
                if inside {
                    alive |= 1 << k;
                }
                s.predicted.push(Component {
                    key: comp.key,
                    state,
                });
            }
            s.bin_alive.push(alive);
        }
        s.bin_base.push(s.predicted.len());
    }

    /// Step 2: the pair tables per (bin, pass), with the ratios of the particles' own
    /// likelihood (offset 0) and of the evidence with survival marginalised (offset 1).
    fn build_pair_tables(&mut self, terms: &WeightTerms) {
        let c = &self.config;
        let s = &mut self.scratch;
        let k_passes = s.passes.len().max(1);
        let outliers = c.outliers();
        s.tables
            .resize_with(self.bins.len() * k_passes, PairTable::default);
        for b in 0..self.bins.len() {
            let comps = &s.predicted[s.bin_base[b]..s.bin_base[b + 1]];
            for p in 0..k_passes {
                let boxes: &[Box] = s.passes.get(p).map_or(&[], |v| v.as_slice());
                s.tables[b * k_passes + p].rebuild(
                    comps.len(),
                    boxes.len(),
                    &terms.offsets,
                    |i, j| {
                        comps[i].state.gated_log_likelihood(
                            &boxes[j].measurement,
                            c.gate_mahalanobis2,
                            outliers,
                        )
                    },
                );
            }
        }
    }

    /// Steps 3–4: N particles, their bins by systematic sampling of the bin weights; in each,
    /// survivals, a detection set, an association drawn from its exact posterior, and births
    /// from the boxes left over. Writes the particles' log-weights and sources.
    fn draw_particles(&mut self, rng: &mut Rng, terms: &WeightTerms, per_component: usize) {
        let c = &self.config;
        let s = &mut self.scratch;
        let k_passes = s.passes.len().max(1);
        let n = c.particles;
        s.log_weight.clear();
        s.cardinality.clear();
        s.entry_start.clear();
        s.entries.clear();
        s.evidence_cache.clear();
        let total_bin_weight: f64 = self.bins.iter().map(|b| b.weight).sum();
        let start = rng.uniform() / n as f64;
        let mut bin = 0;
        let mut cumulative = self.bins[0].weight / total_bin_weight;
        let birth_base = s.predicted.len() * per_component;
        for i in 0..n {
            let target = start + i as f64 / n as f64;
            while target >= cumulative && bin + 1 < self.bins.len() {
                bin += 1;
                cumulative += self.bins[bin].weight / total_bin_weight;
            }
            let b = bin;
            let p = if matches!(c.detection_sets, SetMode::MonteCarlo) {
                i % k_passes
            } else {
                0
            };
            let boxes: &[Box] = s.passes.get(p).map_or(&[], |v| v.as_slice());
            let base = s.bin_base[b];
            let count = s.bin_base[b + 1] - base;
            // Survival.
            let mut alive: Mask = 0;
            for k in 0..count {
                if s.bin_alive[b] >> k & 1 == 1 && (c.survival >= 1.0 || rng.chance(c.survival)) {
                    alive |= 1 << k;
                }
            }
            // Detection set.
            let mut included: Mask = 0;
            for (j, bx) in boxes.iter().enumerate() {
                let keep = match c.detection_sets {
                    SetMode::Threshold { .. } => true,
                    SetMode::Stochastic | SetMode::MonteCarlo => rng.chance(bx.probability),
                };
                if keep {
                    included |= 1 << j;
                }
            }
            let alive_count = alive.count_ones() as f64;
            let included_count = included.count_ones() as f64;
            s.assigned.clear();
            s.assigned.resize(count, NONE);
            let table = &s.tables[b * k_passes + p];
            let mut uniform = || rng.uniform();
            let log_sum = s.solver.log_sum(
                table,
                alive,
                included,
                0,
                Some((&mut uniform, &mut s.assigned)),
            );
            let mut log_w =
                alive_count * terms.ln_miss + included_count * terms.ln_unassociated + log_sum;
            if c.weighting == Weighting::PerSet {
                let cached = s
                    .evidence_cache
                    .iter()
                    .find(|e| e.0 == p && e.1 == included)
                    .map(|e| e.2);
                let evidence = match cached {
                    Some(v) => v,
                    None => {
                        let mut total = f64::NEG_INFINITY;
                        for (bb, prior) in self.bins.iter().enumerate() {
                            let table = &s.tables[bb * k_passes + p];
                            let all = s.bin_alive[bb];
                            let log_l = all.count_ones() as f64 * terms.ln_miss_eff
                                + included_count * terms.ln_unassociated
                                + s.solver.log_sum(table, all, included, 1, None);
                            total = log_add(total, (prior.weight / total_bin_weight).ln() + log_l);
                        }
                        s.evidence_cache.push((p, included, total));
                        total
                    }
                };
                log_w -= evidence;
            }
            // Record the particle's objects as sources.
            s.entry_start.push(s.entries.len());
            let mut used: Mask = 0;
            for k in 0..count {
                if alive >> k & 1 == 1 {
                    let j = s.assigned[k];
                    let source = (base + k) * per_component
                        + if j == NONE {
                            0
                        } else {
                            used |= 1 << j;
                            1 + s.pass_base[p] + j as usize
                        };
                    s.entries.push(source as u32);
                }
            }
            let unassociated = included & !used;
            for j in 0..boxes.len() {
                if unassociated >> j & 1 == 1 && rng.chance(terms.birth_share) {
                    s.entries.push((birth_base + s.pass_base[p] + j) as u32);
                }
            }
            s.cardinality
                .push((s.entries.len() - s.entry_start[i]) as u32);
            s.log_weight.push(log_w);
        }
        s.entry_start.push(s.entries.len());
    }

    /// One frame: `dt_s` seconds after the previous one. Returns the reported tracks.
    pub fn step(
        &mut self,
        dt_s: f64,
        frame: Frame<'_>,
        rng: &mut Rng,
        ids: &mut IdSource,
    ) -> Result<&[TrackReport], InputError> {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return Err(InputError::TimeStep(dt_s));
        }
        self.prepare(frame)?;
        self.last.prior_bins = self.bins.len();
        let approximate_before = self.scratch.solver.approximate;
        // Sources of the posterior: per bin and component, "missed" or one of the boxes of any
        // pass; then births, one per box.
        let total_boxes = self.index_passes();
        let per_component = 1 + total_boxes;
        // 1. Predict each bin's components; objects whose box left the image die.
        self.predict(dt_s);
        // 2. Pair tables per (bin, pass).
        let terms = WeightTerms::of(&self.config);
        self.build_pair_tables(&terms);
        // 3–4. Particles: their bins, detection sets, survivals, associations and births.
        self.draw_particles(rng, &terms, per_component);
        self.last.approximate_clusters = self.scratch.solver.approximate - approximate_before;
        normalise(&mut self.scratch.log_weight);
        let birth_base = self.scratch.predicted.len() * per_component;
        let index = SourceIndex {
            per_component,
            birth_base,
            count: birth_base + total_boxes,
        };
        // 5. Posterior bins by cardinality: each particle's weight to its sources.
        let slots = self.weigh_sources(index);
        // Keys: the prior components' keys, then one per birth group.
        let group_count = self.assign_keys(index);
        let mut new_bins = self.posterior_bins(index, slots);
        // Existence over all particles (and, for the marginal output, detection and box odds).
        self.existence(index, slots);

        // 6. Output frame: metadata, labels, reports.
        self.gather_candidates(&new_bins);
        self.report_candidates(ids);
        self.relabel(&mut new_bins);
        // Forget keys held by no bin.
        self.meta.retain(|m| {
            new_bins
                .iter()
                .any(|b| b.components.iter().any(|c| c.key == m.key))
        });
        let total: f64 = new_bins.iter().map(|b| b.weight).sum();
        for b in &mut new_bins {
            b.weight /= total;
        }
        self.scratch.spare_bins = std::mem::replace(&mut self.bins, new_bins);
        self.next_key += group_count;
        self.steps += 1;
        Ok(&self.scratch.reports)
    }

    /// Sums the particles' weights per cardinality slot (the posterior bins) and per slot and
    /// source; returns the number of slots.
    fn weigh_sources(&mut self, index: SourceIndex) -> usize {
        let s = &mut self.scratch;
        let sources = index.count;
        let weights = &s.log_weight;
        let max_card = s.cardinality.iter().copied().max().unwrap_or(0) as usize;
        s.slot_of_cardinality.clear();
        s.slot_of_cardinality.resize(max_card + 1, usize::MAX);
        s.slot_cardinality.clear();
        s.slot_weight.clear();
        for (i, &card) in s.cardinality.iter().enumerate() {
            let slot = &mut s.slot_of_cardinality[card as usize];
            if *slot == usize::MAX {
                *slot = s.slot_cardinality.len();
                s.slot_cardinality.push(card);
                s.slot_weight.push(0.0);
            }
            s.slot_weight[*slot] += weights[i];
        }
        let slots = s.slot_cardinality.len();
        s.source_weight.clear();
        s.source_weight.resize(slots * sources, 0.0);
        for (i, &w) in weights.iter().enumerate() {
            let slot = s.slot_of_cardinality[s.cardinality[i] as usize];
            for &src in &s.entries[s.entry_start[i]..s.entry_start[i + 1]] {
                s.source_weight[slot * sources + src as usize] += w;
            }
        }

        slots
    }

    /// Gives every source its key's index (`scratch.keys`, `key_of_source`) and clears the
    /// per-key and per-source tables; returns the number of birth groups (new keys).
    fn assign_keys(&mut self, index: SourceIndex) -> u64 {
        let s = &mut self.scratch;
        let group_count = s
            .passes
            .iter()
            .flat_map(|p| p.iter().map(|b| b.group + 1))
            .max()
            .unwrap_or(0) as u64;
        s.keys.clear();
        s.key_of_source.clear();
        s.key_of_source.resize(index.count, usize::MAX);
        let key_index = |keys: &mut Vec<u64>, key: u64| match keys.iter().position(|&k| k == key) {
            Some(i) => i,
            None => {
                keys.push(key);
                keys.len() - 1
            }
        };
        for (ci, comp) in s.predicted.iter().enumerate() {
            let k = key_index(&mut s.keys, comp.key);
            for src in ci * index.per_component..(ci + 1) * index.per_component {
                s.key_of_source[src] = k;
            }
        }
        for (p, pass) in s.passes.iter().enumerate() {
            for (j, b) in pass.iter().enumerate() {
                let k = key_index(&mut s.keys, self.next_key + b.group as u64);
                s.key_of_source[index.birth_base + s.pass_base[p] + j] = k;
            }
        }
        let key_count = s.keys.len();
        s.source_state.clear();
        s.source_state.resize(index.count, u32::MAX);
        s.states.clear();
        s.key_existence.clear();
        s.key_existence.resize(key_count, 0.0);
        s.key_detected_total.clear();
        s.key_detected_total.resize(key_count, 0.0);
        s.key_logit_total.clear();
        s.key_logit_total.resize(key_count, 0.0);

        group_count
    }

    /// The bins of P_{k+1}: the kept cardinality slots, each key's moment-matched Gaussian over
    /// the particles of the slot holding it; and, for the heaviest slot, each key's detected
    /// share and mean box logit (`scratch.winner_detected`).
    fn posterior_bins(&mut self, index: SourceIndex, slots: usize) -> Vec<Bin> {
        let c = &self.config;
        let outliers = c.outliers();
        let s = &mut self.scratch;
        let key_count = s.keys.len();
        // Which slots survive: heaviest first, at most max_bins, above the floor.
        let mut order = std::mem::take(&mut s.order);
        order.clear();
        order.extend(0..slots);
        order.sort_by(|&a, &b| {
            s.slot_weight[b]
                .total_cmp(&s.slot_weight[a])
                .then(s.slot_cardinality[a].cmp(&s.slot_cardinality[b]))
        });
        let winner = order[0];
        let mut kept = std::mem::take(&mut s.kept);
        kept.clear();
        kept.extend(
            order
                .iter()
                .copied()
                .take(c.max_bins)
                .filter(|&slot| slot == winner || s.slot_weight[slot] >= c.min_bin_weight),
        );
        s.order = order;

        let mut new_bins = std::mem::take(&mut s.spare_bins);
        let mut spare_lists = std::mem::take(&mut s.spare_lists);
        for bin in new_bins.drain(..) {
            spare_lists.push(bin.components);
        }
        // (key, detected share, mean logit of the associated boxes' probabilities).
        let mut winner_detected = std::mem::take(&mut s.winner_detected);
        winner_detected.clear();
        let mut members = std::mem::take(&mut s.members);
        for &slot in &kept {
            s.key_moments.clear();
            s.key_moments.resize(key_count, Moments::default());
            s.key_detected.clear();
            s.key_detected.resize(key_count, 0.0);
            s.key_logit.clear();
            s.key_logit.resize(key_count, 0.0);
            for src in 0..index.count {
                let w = s.source_weight[slot * index.count + src];
                if w <= 0.0 {
                    continue;
                }
                if s.source_state[src] == u32::MAX {
                    s.source_state[src] = s.states.len() as u32;
                    s.states.push(if src < index.birth_base {
                        let (ci, rest) = (src / index.per_component, src % index.per_component);
                        let mut state = s.predicted[ci].state;
                        if rest > 0 {
                            let (p, j) = locate(&s.pass_base, rest - 1);
                            state.update_with(&s.passes[p][j].measurement, outliers);
                        }
                        state
                    } else {
                        let (p, j) = locate(&s.pass_base, src - index.birth_base);
                        BoxState::born(&s.passes[p][j].measurement, c.birth_rate_std)
                    });
                }
                let k = s.key_of_source[src];
                s.key_moments[k].add(w, &s.states[s.source_state[src] as usize]);
                if let Some(flat) = index.flat_box(src) {
                    s.key_detected[k] += w;
                    if slot == winner {
                        let (p, j) = locate(&s.pass_base, flat);
                        s.key_logit[k] += w * logit(s.passes[p][j].probability);
                    }
                }
            }
            let card = s.slot_cardinality[slot] as usize;
            members.clear();
            members.extend((0..key_count).filter(|&k| s.key_moments[k].weight > 0.0));
            members.sort_by(|&a, &b| {
                s.key_moments[b]
                    .weight
                    .total_cmp(&s.key_moments[a].weight)
                    .then(s.keys[a].cmp(&s.keys[b]))
            });
            members.truncate(card);
            let mut components = spare_lists.pop().unwrap_or_default();
            components.clear();
            for &k in &members {
                if let Some(state) = s.key_moments[k].gaussian() {
                    components.push(Component {
                        key: s.keys[k],
                        state,
                    });
                }
                if slot == winner {
                    let detected = s.key_detected[k];
                    let mean_logit = if detected > 0.0 {
                        s.key_logit[k] / detected
                    } else {
                        0.0
                    };
                    winner_detected.push((
                        s.keys[k],
                        detected / s.key_moments[k].weight,
                        mean_logit,
                    ));
                }
            }
            new_bins.push(Bin {
                weight: s.slot_weight[slot],
                components,
            });
        }
        s.members = members;
        s.kept = kept;
        s.spare_lists = spare_lists;
        s.winner_detected = winner_detected;
        new_bins
    }

    /// Each key's existence over all particles (and, for the marginal output, its detected
    /// weight and box logits).
    fn existence(&mut self, index: SourceIndex, slots: usize) {
        let c = &self.config;
        let s = &mut self.scratch;
        let marginal = c.output == OutputFrame::Marginal;
        for slot in 0..slots {
            for src in 0..index.count {
                let w = s.source_weight[slot * index.count + src];
                if w <= 0.0 {
                    continue;
                }
                let k = s.key_of_source[src];
                s.key_existence[k] += w;
                let flat = index.flat_box(src);
                if let (true, Some(flat)) = (marginal, flat) {
                    let (p, j) = locate(&s.pass_base, flat);
                    s.key_detected_total[k] += w;
                    s.key_logit_total[k] += w * logit(s.passes[p][j].probability);
                }
            }
        }
    }

    /// The output frame's candidates (`scratch.candidates`): each a component, its detected
    /// share and the mean logit of its boxes' probabilities. With `map_bin` the heaviest bin's
    /// components, with `marginal` every key of any kept bin (its Gaussian from the heaviest bin
    /// holding it), judged over all particles.
    fn gather_candidates(&mut self, new_bins: &[Bin]) {
        let c = &self.config;
        let s = &mut self.scratch;
        let mut candidates = std::mem::take(&mut s.candidates);
        candidates.clear();
        match c.output {
            OutputFrame::MapBin => {
                for comp in &new_bins[0].components {
                    let (share, mean_logit) = s
                        .winner_detected
                        .iter()
                        .find(|d| d.0 == comp.key)
                        .map_or((0.0, 0.0), |d| (d.1, d.2));
                    candidates.push((*comp, share, mean_logit));
                }
            }
            OutputFrame::Marginal => {
                for comp in new_bins.iter().flat_map(|b| &b.components) {
                    if candidates.iter().any(|(o, _, _)| o.key == comp.key) {
                        continue;
                    }
                    let k = s.keys.iter().position(|&k| k == comp.key).expect("a key");
                    let detected = s.key_detected_total[k];
                    let share = detected / s.key_existence[k];
                    let mean_logit = if detected > 0.0 {
                        s.key_logit_total[k] / detected
                    } else {
                        0.0
                    };
                    candidates.push((*comp, share, mean_logit));
                }
            }
        }
        s.candidates = candidates;
    }

    /// Reports the candidates that pass the report gates (`scratch.reports`, by ID), giving each
    /// an ID: its own, a remembered track's it takes the place of, or a new one from `ids`; and
    /// remembers every reported track.
    fn report_candidates(&mut self, ids: &mut IdSource) {
        let c = &self.config;
        let s = &mut self.scratch;
        let steps = self.steps;
        let mut reports = std::mem::take(&mut s.reports);
        reports.clear();
        let candidates = std::mem::take(&mut s.candidates);
        let existence_of = |key: u64| {
            s.keys
                .iter()
                .position(|&k| k == key)
                .map_or(0.0, |k| s.key_existence[k].min(1.0))
        };
        // Tracks that already have an ID are reported first, so that a new track can take over
        // the ID of a remembered one that is not reported this frame.
        let mut pending = std::mem::take(&mut s.pending);
        pending.clear();
        for (ci, &(comp, detected_share, mean_logit)) in candidates.iter().enumerate() {
            let detected = detected_share >= c.report_detected_share;
            let mi = match self.meta.iter().position(|m| m.key == comp.key) {
                Some(i) => i,
                None => {
                    self.meta.push(Meta {
                        key: comp.key,
                        id: None,
                        born_step: steps,
                        hits: 0,
                        missed: 0,
                        score: 0.0,
                    });
                    self.meta.len() - 1
                }
            };
            let meta = &mut self.meta[mi];
            if detected {
                meta.hits += 1;
                meta.missed = 0;
            } else {
                meta.missed += 1;
            }
            meta.score = c.score_decay * meta.score
                + detected_share * mean_logit
                + (1.0 - detected_share) * c.score_miss;
            let scored = c.report_min_score.is_none_or(|m| meta.score >= m);
            let existence = existence_of(comp.key);
            // Once reported, a track stays confirmed: min_hits gates only its start.
            let confirmed = meta.id.is_some() || meta.hits >= c.report_min_hits;
            if existence >= c.report_existence
                && meta.missed <= c.report_max_missed
                && confirmed
                && scored
            {
                pending.push((ci, mi, existence, detected));
            }
        }
        pending.sort_by_key(|&(_, mi, _, _)| self.meta[mi].id.is_none());
        // The IDs that keys reported this frame hold already: not to be handed to another.
        let mut holding = std::mem::take(&mut s.holding);
        holding.clear();
        holding.extend(pending.iter().filter_map(|&(_, mi, _, _)| self.meta[mi].id));
        for &(ci, mi, existence, detected) in &pending {
            let comp = &candidates[ci].0;
            let (sw, sh) = (self.width_px, self.height_px);
            let own = pixels(&comp.state, sw, sh).to_xywh().to_xyxy();
            // The remembered track this one takes the place of, if any, among those `eligible`.
            let heir = |memory: &[Remembered], eligible: &dyn Fn(&Remembered) -> bool| {
                memory
                    .iter()
                    .enumerate()
                    .filter(|(_, m)| eligible(m) && !holding.contains(&m.id))
                    // Only the part of the predicted box inside the image can be seen: a near
                    // car leaving through a border shows a shrinking part of a growing box.
                    .map(|(i, m)| {
                        let visible = pixels(&m.state, sw, sh)
                            .to_xywh()
                            .to_xyxy()
                            .clipped_to(sw, sh);
                        (i, m, visible)
                    })
                    // An object whose visible part is less than half what was last seen of it
                    // has left: its ID must not pass to the next car that reaches the same
                    // border.
                    .filter(|(_, m, visible)| visible.area() >= 0.5 * m.last_px.area())
                    .map(|(i, m, visible)| (iou(&own, &visible).max(iou(&own, &m.last_px)), i))
                    .filter(|(o, _)| *o >= c.label_memory_iou)
                    .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
                    .map(|(_, i)| i)
            };
            let successor = match self.meta[mi].id {
                // A new track: any remembered one not reported this frame.
                None => heir(&self.memory, &|m| m.unseen_s > 0.0),
                // A key that comes back where a track reported more recently is not reported
                // now: two keys of one object, the heaviest bin switching between them. The
                // track keeps the ID it was reported under last.
                Some(own_id) => {
                    let own_unseen_s = self
                        .memory
                        .iter()
                        .find(|m| m.id == own_id)
                        .map_or(f64::INFINITY, |m| m.unseen_s);
                    heir(&self.memory, &|m| {
                        m.unseen_s > 0.0 && m.unseen_s < own_unseen_s
                    })
                }
            };
            match successor {
                Some(i) => {
                    let m = self.memory[i];
                    // The key that held the ID gives it up; it may take it back later.
                    for other in self.meta.iter_mut().filter(|o| o.id == Some(m.id)) {
                        other.id = None;
                    }
                    let meta = &mut self.meta[mi];
                    if let Some(given_up) = meta.id {
                        holding.retain(|&h| h != given_up);
                    }
                    meta.born_step = meta.born_step.min(m.born_step);
                    meta.hits += m.hits;
                    meta.score = meta.score.max(m.score);
                    meta.id = Some(m.id);
                    holding.push(m.id);
                }
                None if self.meta[mi].id.is_none() => {
                    let id = ids.take();
                    self.meta[mi].id = Some(id);
                    holding.push(id);
                }
                None => {}
            }
            let meta = &self.meta[mi];
            let id = meta.id.expect("assigned above");
            reports.push(report(
                id,
                &comp.state,
                existence,
                meta,
                steps,
                detected,
                self.width_px,
                self.height_px,
            ));
            let remembered = Remembered {
                id,
                state: comp.state,
                last_px: own.clipped_to(sw, sh),
                unseen_s: 0.0,
                born_step: meta.born_step,
                hits: meta.hits,
                score: meta.score,
            };
            match self.memory.iter_mut().find(|m| m.id == id) {
                Some(m) => *m = remembered,
                None => self.memory.push(remembered),
            }
        }
        reports.sort_by_key(|r| r.id);
        s.candidates = candidates;
        s.pending = pending;
        s.holding = holding;
        s.reports = reports;
    }

    /// Labels for the bins not reported from: an unreported component overlapping a labelled
    /// track takes its key (the paper's "a sampled object close to a labelled object takes its
    /// label").
    fn relabel(&mut self, new_bins: &mut [Bin]) {
        let c = &self.config;
        let s = &mut self.scratch;
        let candidates = &s.candidates;
        let marginal = c.output == OutputFrame::Marginal;
        // Labels for the other bins: an unreported component overlapping a labelled track.
        let mut labelled = std::mem::take(&mut s.labelled);
        labelled.clear();
        labelled.extend(
            candidates
                .iter()
                .filter(|(comp, _, _)| {
                    self.meta
                        .iter()
                        .any(|m| m.key == comp.key && m.id.is_some())
                })
                .map(|(comp, _, _)| (comp.key, pixels(&comp.state, self.width_px, self.height_px))),
        );
        let first_relabelled = if marginal { 0 } else { 1 };
        for bin in new_bins.iter_mut().skip(first_relabelled) {
            for k in 0..bin.components.len() {
                let key = bin.components[k].key;
                if self.meta.iter().any(|m| m.key == key && m.id.is_some()) {
                    continue;
                }
                let own = pixels(&bin.components[k].state, self.width_px, self.height_px)
                    .to_xywh()
                    .to_xyxy();
                let best = labelled
                    .iter()
                    .filter(|(lk, _)| !bin.components.iter().any(|o| o.key == *lk))
                    .map(|(lk, b)| (iou(&own, &b.to_xywh().to_xyxy()), *lk))
                    .filter(|(o, _)| *o >= c.label_iou)
                    .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)));
                if let Some((_, lk)) = best {
                    bin.components[k].key = lk;
                }
            }
        }
        s.labelled = labelled;
    }
}

/// How a frame's posterior sources are numbered: per predicted component, `per_component`
/// sources ("missed", then each box of any pass), then from `birth_base` one birth per box;
/// `count` in all.
#[derive(Clone, Copy, Debug)]
struct SourceIndex {
    per_component: usize,
    birth_base: usize,
    count: usize,
}

impl SourceIndex {
    /// The flat box index (over all passes) that source `src` associates with its object, if
    /// any: "missed" sources have none.
    fn flat_box(&self, src: usize) -> Option<usize> {
        if src >= self.birth_base {
            Some(src - self.birth_base)
        } else {
            (src % self.per_component).checked_sub(1)
        }
    }
}

/// The per-frame constants of the particle weights (docs/PARTICLE.md, step 4).
struct WeightTerms {
    /// `ln(κ + β)`: a box that no object explains.
    ln_unassociated: f64,
    /// `ln(1 − p_D)`: an object that is not detected.
    ln_miss: f64,
    /// `ln(1 − p_S p_D)`: the same with survival marginalised (the per-set evidence).
    ln_miss_eff: f64,
    /// The pair tables' offsets `ln p_D − ln(1 − p_D) − ln(κ + β)`, and the same with `p_S p_D`.
    offsets: [f64; 2],
    /// `β / (κ + β)`: the share of unassociated boxes that are births.
    birth_share: f64,
}

impl WeightTerms {
    fn of(c: &ParticleConfig) -> Self {
        let ln_unassociated = (c.clutter_per_frame + c.birth_per_frame).ln();
        let ln_miss = (1.0 - c.detection).ln();
        let offset = c.detection.ln() - ln_miss - ln_unassociated;
        let pd_eff = c.survival * c.detection;
        let ln_miss_eff = (1.0 - pd_eff).ln();
        let offset_eff = pd_eff.ln() - ln_miss_eff - ln_unassociated;
        WeightTerms {
            ln_unassociated,
            ln_miss,
            ln_miss_eff,
            offsets: [offset, offset_eff],
            birth_share: c.birth_per_frame / (c.clutter_per_frame + c.birth_per_frame),
        }
    }
}

/// Log-weights to normalised weights (all equal when none is finite).
fn normalise(log_weights: &mut [f64]) {
    let max = log_weights
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    let mut sum = 0.0;
    for w in log_weights.iter_mut() {
        *w = if max.is_finite() {
            (*w - max).exp()
        } else {
            1.0
        };
        sum += *w;
    }
    for w in log_weights.iter_mut() {
        *w /= sum;
    }
}

/// A state's box in pixels, for an image of `sw × sh` pixels.
fn pixels(state: &BoxState, sw: f64, sh: f64) -> BoxCxcywh {
    BoxCxcywh {
        cx: state.axes[CX].position * sw,
        cy: state.axes[CY].position * sh,
        w: state.axes[W].position * sw,
        h: state.axes[H].position * sh,
    }
}

#[allow(clippy::too_many_arguments)]
fn report(
    id: u64,
    state: &BoxState,
    existence: f64,
    meta: &Meta,
    steps: u64,
    detected: bool,
    sw: f64,
    sh: f64,
) -> TrackReport {
    {
        let scale = [sw, sh, sw, sh];
        let mut variance_px2 = [0.0; 4];
        let mut velocity_px_s = [0.0; 4];
        for a in 0..4 {
            variance_px2[a] = state.axes[a].pp * scale[a] * scale[a];
            velocity_px_s[a] = state.axes[a].rate * scale[a];
        }
        TrackReport {
            id,
            bbox: pixels(state, sw, sh),
            variance_px2,
            velocity_px_s,
            existence,
            age_frames: (steps - meta.born_step.min(steps)) as u32 + 1,
            hits: meta.hits,
            detected,
        }
    }
}

/// (pass, box) of a flat box index.
fn locate(pass_base: &[usize], flat: usize) -> (usize, usize) {
    let p = pass_base.partition_point(|&b| b <= flat) - 1;
    (p, flat - pass_base[p])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::synth::boxes::{generate, BoxSceneConfig};

    fn detection(x: f64, y: f64, w: f64, h: f64, score: f64) -> Detection {
        Detection {
            bbox: BoxCxcywh::from_xywh(BoxXywh { x, y, w, h }),
            score,
            variance_px2: None,
        }
    }

    fn run(config: &ParticleConfig, frames: &[Vec<Detection>], seed: u64) -> Vec<Vec<TrackReport>> {
        let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
        let mut rng = Rng::seed_from_u64(seed);
        let mut ids = IdSource::new();
        frames
            .iter()
            .map(|f| {
                t.step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                    .unwrap()
                    .to_vec()
            })
            .collect()
    }

    /// [`modes`] with p_S and p_D under which four misses in a row kill an object in every
    /// particle (the label memory's tests).
    fn forgetting_modes() -> Vec<ParticleConfig> {
        modes()
            .into_iter()
            .map(|config| ParticleConfig {
                survival: 0.9,
                detection: 0.98,
                ..config
            })
            .collect()
    }

    fn modes() -> Vec<ParticleConfig> {
        let base = ParticleConfig::default();
        vec![
            ParticleConfig {
                detection_sets: SetMode::Threshold { probability: 0.7 },
                ..base.clone()
            },
            ParticleConfig {
                weighting: Weighting::Joint,
                ..base.clone()
            },
            base,
        ]
    }

    #[test]
    fn same_inputs_and_seed_give_identical_tracks() {
        let scene = generate(
            &BoxSceneConfig {
                frames: 60,
                ..BoxSceneConfig::default()
            },
            5,
        );
        for config in modes() {
            let a = run(&config, &scene.frames, 9);
            assert_eq!(
                a,
                run(&config, &scene.frames, 9),
                "{:?}",
                config.detection_sets
            );
            assert!(
                a.iter().map(Vec::len).sum::<usize>() > 100,
                "the scene is tracked"
            );
        }
    }

    #[test]
    fn weights_ids_and_existence_stay_sane_on_dense_noisy_scenes() {
        for seed in 0..4 {
            let scene = generate(
                &BoxSceneConfig {
                    frames: 40,
                    objects: 30,
                    clutter_per_frame: 4.0,
                    miss: 0.2,
                    ..BoxSceneConfig::default()
                },
                seed,
            );
            for config in modes() {
                let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
                let mut rng = Rng::seed_from_u64(seed);
                let mut ids = IdSource::new();
                let mut first_seen: Vec<u64> = Vec::new();
                for f in &scene.frames {
                    let out = t
                        .step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                        .unwrap()
                        .to_vec();
                    let mut frame_ids: Vec<u64> = out.iter().map(|r| r.id).collect();
                    frame_ids.sort();
                    frame_ids.dedup();
                    assert_eq!(frame_ids.len(), out.len(), "IDs are unique within a frame");
                    for r in &out {
                        assert!((0.0..=1.0).contains(&r.existence), "{r:?}");
                        assert!(r.existence >= config.report_existence);
                        let b = r.bbox;
                        let all = [b.cx, b.cy, b.w, b.h]
                            .into_iter()
                            .chain(r.variance_px2)
                            .chain(r.velocity_px_s);
                        assert!(all.into_iter().all(f64::is_finite), "{r:?}");
                        assert!(r.variance_px2.iter().all(|&v| v >= 0.0));
                        if !first_seen.contains(&r.id) {
                            // A new ID is larger than every ID handed out before it.
                            assert!(
                                first_seen.iter().all(|&old| old < r.id),
                                "ID {} reused or out of order",
                                r.id
                            );
                            first_seen.push(r.id);
                        }
                    }
                    let bins = t.bins();
                    assert!(bins.len() <= config.max_bins);
                    let total: f64 = bins.iter().map(|b| b.1).sum();
                    assert!(
                        (total - 1.0).abs() < 1e-9,
                        "bin weights are normalised: {total}"
                    );
                    assert!(bins.iter().all(|b| b.1.is_finite() && b.1 >= 0.0));
                }
            }
        }
    }

    /// One car crossing the image, detected with a high score except for frames 11–14; a
    /// false box with a middling score appears once, far from it.
    fn occlusion_scene() -> Vec<Vec<Detection>> {
        (0..30)
            .map(|k| {
                let mut f = Vec::new();
                if !(10..14).contains(&k) {
                    f.push(detection(100.0 + 8.0 * k as f64, 180.0, 80.0, 50.0, 4.0));
                }
                if k == 20 {
                    f.push(detection(900.0, 150.0, 60.0, 40.0, 0.5));
                }
                f
            })
            .collect()
    }

    #[test]
    fn a_missed_object_keeps_its_id_and_a_one_frame_false_box_is_no_track() {
        let frames = occlusion_scene();
        for config in modes() {
            // p_S and p_D under which four misses in a row leave the object probably alive.
            let config = ParticleConfig {
                report_max_missed: 10,
                survival: 0.999,
                detection: 0.7,
                ..config
            };
            let out = run(&config, &frames, 1);
            let ids: Vec<u64> = out.iter().flatten().map(|r| r.id).collect();
            let mut distinct = ids.clone();
            distinct.sort();
            distinct.dedup();
            assert_eq!(
                distinct.len(),
                1,
                "{:?}: one track, one ID: {out:?}",
                config.detection_sets
            );
            assert!(
                out[9].len() == 1 && out[15].len() == 1,
                "tracked before and after the gap"
            );
            assert!(
                out.iter().flatten().all(|r| r.bbox.to_xywh().x < 800.0),
                "the false box is never reported"
            );
        }
    }

    fn distinct_ids(out: &[Vec<TrackReport>]) -> Vec<u64> {
        let mut ids: Vec<u64> = out.iter().flatten().map(|r| r.id).collect();
        ids.sort();
        ids.dedup();
        ids
    }

    #[test]
    fn an_object_lost_by_every_particle_gets_its_id_back_within_label_memory() {
        let frames = occlusion_scene();
        for config in forgetting_modes() {
            let forgetful = ParticleConfig {
                label_memory_s: 0.0,
                ..config.clone()
            };
            let out = run(&forgetful, &frames, 1);
            assert!(
                out[12].is_empty(),
                "{:?}: lost in the gap",
                config.detection_sets
            );
            assert_eq!(
                distinct_ids(&out).len(),
                2,
                "without memory: a new ID after the gap"
            );
            let out = run(&config, &frames, 1);
            assert_eq!(out[15].len(), 1, "tracked again after the gap");
            assert_eq!(
                distinct_ids(&out).len(),
                1,
                "{:?}: one ID: {out:?}",
                config.detection_sets
            );
            assert!(
                out[15][0].age_frames > 10,
                "the age runs on from the first track"
            );
            // The memory has a limit: a longer gap gives a new ID.
            let short = ParticleConfig {
                label_memory_s: 0.25,
                ..config.clone()
            };
            assert_eq!(distinct_ids(&run(&short, &frames, 1)).len(), 2);
        }
    }

    #[test]
    fn an_object_that_stops_while_unseen_gets_its_id_back_where_it_was_last_seen() {
        // 20 px a frame, unseen for frames 10–13, then standing where it was last seen: its
        // predicted box has moved on by 100 px (no overlap), its last box has not.
        let frames: Vec<Vec<Detection>> = (0..20)
            .map(|k| match k {
                0..10 => vec![detection(100.0 + 20.0 * k as f64, 180.0, 80.0, 50.0, 4.0)],
                10..14 => Vec::new(),
                _ => vec![detection(280.0, 180.0, 80.0, 50.0, 4.0)],
            })
            .collect();
        for config in forgetting_modes() {
            let out = run(&config, &frames, 2);
            assert!(out[12].is_empty(), "lost in the gap: {out:?}");
            assert_eq!(out[16].len(), 1, "tracked again: {out:?}");
            assert_eq!(
                distinct_ids(&out),
                vec![1],
                "{:?}: {out:?}",
                config.detection_sets
            );
        }
    }

    #[test]
    fn a_near_car_that_leaves_through_the_border_keeps_its_id_after_a_gap() {
        // A car 2 m to the left, 10 m ahead, coming closer at 2.5 m/s, through a pinhole
        // (f = 700 px): it grows and drifts out of the left border. Unseen in frames 27–30,
        // while it starts to leave, it comes back as the last half, then 37 %, 25 % and 13 % of
        // its box: its predicted box has mostly left the image, but what is visible of it is
        // more than was last seen.
        let frames: Vec<Vec<Detection>> = (0..35)
            .map(|k| {
                let depth_m = 10.0 - 0.25 * k as f64;
                let (cx, w) = (621.0 - 700.0 * 2.0 / depth_m, 700.0 * 1.8 / depth_m);
                let h = 420.0 / depth_m;
                let (x1, x2) = ((cx - w / 2.0).max(0.0), (cx + w / 2.0).min(1242.0));
                let (y1, y2) = ((187.5 - h / 2.0).max(0.0), (187.5 + h / 2.0).min(375.0));
                match k {
                    27..31 => Vec::new(),
                    _ => vec![detection(x1, y1, x2 - x1, y2 - y1, 4.0)],
                }
            })
            .collect();
        for config in forgetting_modes() {
            let config = ParticleConfig {
                motion: Motion::Perspective,
                ..config
            };
            let out = run(&config, &frames, 2);
            assert!(out[30].is_empty(), "lost in the gap: {out:?}");
            assert!(
                out[32..].iter().any(|f| f.len() == 1),
                "tracked again: {out:?}"
            );
            assert_eq!(
                distinct_ids(&out),
                vec![1],
                "{:?}: {out:?}",
                config.detection_sets
            );
        }
    }

    #[test]
    fn a_box_on_the_border_is_censored_on_that_side_only() {
        let config = ParticleConfig {
            cut_boxes: CutBoxes::Censored,
            ..ParticleConfig::default()
        };
        let t = ParticleTracker::new(config, 1242.0, 375.0).unwrap();
        let cut = |x: f64, y: f64, w: f64, h: f64| t.measurement(&detection(x, y, w, h, 1.0)).cut;
        assert_eq!(cut(300.0, 100.0, 80.0, 50.0), UNCUT);
        assert_eq!(cut(0.0, 100.0, 80.0, 50.0), [Cut::Low, Cut::None]);
        assert_eq!(cut(1142.0, 200.0, 100.0, 175.0), [Cut::High, Cut::High]);
        assert_eq!(cut(300.0, 0.5, 80.0, 50.0), [Cut::None, Cut::Low]);
        // Wider than the image: both x edges on the border, taken as measured.
        assert_eq!(cut(0.0, 100.0, 1242.0, 50.0), UNCUT);
        let measured = ParticleTracker::new(ParticleConfig::default(), 1242.0, 375.0).unwrap();
        assert_eq!(
            measured
                .measurement(&detection(0.0, 100.0, 80.0, 50.0, 1.0))
                .cut,
            UNCUT
        );
    }

    #[test]
    fn a_car_that_passes_out_of_the_image_keeps_its_id_and_its_whole_box_when_censored() {
        // A car 2 m to the left, 10 m ahead, coming closer at 2.5 m/s, through a pinhole
        // (f = 700 px): from frame 27 on its box reaches past the left border, and the detector
        // sees a shrinking part of a growing box (the last frame: 108 of 840 px).
        let visible_width = |k: usize| {
            let depth_m = 10.0 - 0.25 * k as f64;
            let (cx, w) = (621.0 - 700.0 * 2.0 / depth_m, 700.0 * 1.8 / depth_m);
            let h = 420.0 / depth_m;
            let (x1, x2) = ((cx - w / 2.0).max(0.0), (cx + w / 2.0).min(1242.0));
            let (y1, y2) = ((187.5 - h / 2.0).max(0.0), (187.5 + h / 2.0).min(375.0));
            (detection(x1, y1, x2 - x1, y2 - y1, 4.0), w)
        };
        let frames: Vec<Vec<Detection>> = (0..35).map(|k| vec![visible_width(k).0]).collect();
        for config in modes() {
            let censored = ParticleConfig {
                motion: Motion::Perspective,
                cut_boxes: CutBoxes::Censored,
                ..config.clone()
            };
            let out = run(&censored, &frames, 3);
            assert_eq!(
                distinct_ids(&out),
                vec![1],
                "{:?}: {out:?}",
                config.detection_sets
            );
            // The unseen edge is not measured, so the width no longer follows the car's growth
            // (the constant-velocity prediction of a cut pair), but it stays that of the whole
            // car when it reached the border, however little of it is seen.
            let reached = visible_width(27).1;
            for (k, reports) in out.iter().enumerate().skip(30) {
                let seen = visible_width(k).0.bbox.w;
                let track = reports.first().expect("reported");
                assert!(
                    track.bbox.w > reached && track.bbox.w > 1.4 * seen,
                    "frame {k}: width {}, {reached} px when it reached the border, {seen} seen",
                    track.bbox.w,
                );
            }
            // Measured as they are, the boxes make a car that shrinks.
            let out = run(
                &ParticleConfig {
                    motion: Motion::Perspective,
                    ..config
                },
                &frames,
                3,
            );
            let last = out[34].first().map_or(0.0, |t| t.bbox.w);
            assert!(last < 1.5 * visible_width(34).0.bbox.w, "{last}");
        }
    }

    #[test]
    fn a_key_that_comes_back_takes_the_id_reported_in_its_place() {
        // A near car cut by the image border: the detector's box top jumps by 50 px from frame
        // to frame, far beyond the measurement noise, so each shape gets a key of its own and
        // the heaviest bin switches between the two.
        // For two frames the detector gives both boxes, and both are reported.
        let frames: Vec<Vec<Detection>> = (0..30)
            .map(|k| {
                let x = 1000.0 + 2.0 * k as f64;
                let w = 242.0 - 2.0 * k as f64;
                let tall = detection(x, 126.0, w, 249.0, 6.0);
                let short = detection(x, 180.0, w, 195.0, 6.0);
                match k {
                    0..6 => vec![short],
                    6..10 => vec![short, tall],
                    _ if (k / 2) % 2 == 1 => vec![tall],
                    _ => vec![short],
                }
            })
            .collect();
        for config in modes() {
            let config = ParticleConfig {
                measurement_std_position: 0.01,
                measurement_std_size: 0.02,
                acceleration_std_position: 0.5,
                acceleration_std_size: 0.5,
                ..config
            };
            let out = run(&config, &frames, 4);
            // Both shapes are followed, a key each, one at a time after the double frames.
            assert!(out[10..].iter().all(|f| f.len() == 1), "{out:?}");
            let top = |k: usize| out[k][0].bbox.to_xywh().y;
            assert!(top(11) < 130.0 && top(12) > 175.0, "{out:?}");
            // When the short key comes back (frame 12), the track keeps the ID it was
            // reported under in frame 11, the tall key's, not the short key's own from before.
            assert_eq!(
                out[12][0].id, out[11][0].id,
                "{:?}: {out:?}",
                config.detection_sets
            );
        }
    }

    #[test]
    fn an_object_that_left_the_image_does_not_pass_its_id_to_the_next_one_there() {
        // A car leaves through the left border; half a second later another enters there.
        let frames: Vec<Vec<Detection>> = (0..16)
            .map(|k| match k {
                0..6 => vec![detection(150.0 - 30.0 * k as f64, 180.0, 80.0, 50.0, 4.0)],
                6..10 => Vec::new(),
                _ => vec![detection(0.0, 182.0, 75.0, 50.0, 4.0)],
            })
            .collect();
        for config in forgetting_modes() {
            let config = ParticleConfig {
                label_memory_s: 2.0,
                ..config
            };
            let out = run(&config, &frames, 2);
            assert_eq!(out[12].len(), 1, "the second car is tracked: {out:?}");
            assert_eq!(
                distinct_ids(&out).len(),
                2,
                "{:?}: two cars, two IDs: {out:?}",
                config.detection_sets
            );
        }
    }

    #[test]
    fn report_min_score_holds_back_tracks_of_improbable_boxes() {
        // Two steady objects: boxes of logit 4 (p = 0.98) and of logit -1 (p = 0.27).
        let frames: Vec<Vec<Detection>> = (0..30)
            .map(|k| {
                let x = 100.0 + 5.0 * k as f64;
                vec![
                    detection(x, 180.0, 80.0, 50.0, 4.0),
                    detection(x + 500.0, 150.0, 60.0, 40.0, -1.0),
                ]
            })
            .collect();
        let config = ParticleConfig {
            weighting: Weighting::Joint,
            ..ParticleConfig::default()
        };
        let out = run(&config, &frames, 3);
        assert_eq!(
            out[29].len(),
            2,
            "without the gate both are tracked: {:?}",
            out[29]
        );
        let gated = ParticleConfig {
            report_min_score: Some(0.0),
            ..config
        };
        let out = run(&gated, &frames, 3);
        assert!(
            out[5..]
                .iter()
                .all(|f| f.len() == 1 && f[0].bbox.cx < 700.0),
            "{out:?}"
        );
    }

    #[test]
    fn the_marginal_output_reports_objects_the_heaviest_bin_leaves_out() {
        // Four steady objects whose boxes are real with probability 0.5 and, if real, found
        // with p_D = 0.98: each exists in about half the weight, so the heaviest cardinality bin
        // holds only two or three of them.
        let frames: Vec<Vec<Detection>> = (0..20)
            .map(|_| {
                (0..4)
                    .map(|i| detection(100.0 + 250.0 * i as f64, 150.0, 80.0, 50.0, 0.0))
                    .collect()
            })
            .collect();
        let map_bin = ParticleConfig {
            particles: 200,
            detection: 0.98,
            report_existence: 0.4,
            report_detected_share: 0.3,
            label_memory_s: 0.0,
            ..ParticleConfig::default()
        };
        let marginal = ParticleConfig {
            output: OutputFrame::Marginal,
            ..map_bin.clone()
        };
        let mean = |out: &[Vec<TrackReport>]| {
            out[5..].iter().map(|f| f.len()).sum::<usize>() as f64 / 15.0
        };
        for seed in 1..4 {
            let (a, b) = (run(&map_bin, &frames, seed), run(&marginal, &frames, seed));
            assert!(mean(&a) < 3.5, "heaviest bin: {}", mean(&a));
            assert!(
                mean(&b) > mean(&a) + 0.5,
                "marginal {} vs bin {}",
                mean(&b),
                mean(&a)
            );
        }
    }

    #[test]
    fn coasting_tracks_are_reported_only_within_report_max_missed() {
        let frames = occlusion_scene();
        let config = ParticleConfig {
            report_max_missed: 1,
            survival: 0.999,
            detection: 0.7,
            ..ParticleConfig::default()
        };
        let out = run(&config, &frames, 1);
        assert_eq!(out[10].len(), 1, "first missed frame: still reported");
        assert!(!out[10][0].detected);
        assert!(
            out[11].is_empty() && out[13].is_empty(),
            "later missed frames: not reported"
        );
        assert_eq!(out[14].len(), 1);
        assert!(out[14][0].detected && out[14][0].age_frames > 10);
    }

    #[test]
    fn bad_boxes_are_rejected_and_leave_the_tracker_as_it_was() {
        let frames = occlusion_scene();
        let config = ParticleConfig::default();
        let bad_frames = [
            vec![detection(10.0, 10.0, -5.0, 10.0, 1.0)],
            vec![detection(10.0, 10.0, 5.0, 10.0, f64::NAN)],
            vec![detection(f64::INFINITY, 10.0, 5.0, 10.0, 1.0)],
            vec![Detection {
                variance_px2: Some([1.0, -1.0, 1.0, 1.0]),
                ..detection(10.0, 10.0, 5.0, 10.0, 1.0)
            }],
        ];
        for bad in &bad_frames {
            let mut t = ParticleTracker::new(config.clone(), 1242.0, 375.0).unwrap();
            let mut rng = Rng::seed_from_u64(1);
            let mut ids = IdSource::new();
            let mut out = Vec::new();
            for (k, f) in frames.iter().enumerate() {
                if k == 5 {
                    let err = t
                        .step(0.1, Frame::Boxes(bad), &mut rng, &mut ids)
                        .unwrap_err();
                    assert!(matches!(err, InputError::Box { index: 0, .. }), "{err}");
                }
                out.push(
                    t.step(0.1, Frame::Boxes(f), &mut rng, &mut ids)
                        .unwrap()
                        .to_vec(),
                );
            }
            assert_eq!(
                out,
                run(&config, &frames, 1),
                "a rejected frame changes nothing"
            );
        }
        let mut t = ParticleTracker::new(config, 1242.0, 375.0).unwrap();
        let err = t.step(
            0.0,
            Frame::Boxes(&[]),
            &mut Rng::seed_from_u64(1),
            &mut IdSource::new(),
        );
        assert_eq!(err.unwrap_err(), InputError::TimeStep(0.0));
    }

    #[test]
    fn invalid_configs_say_which_value() {
        let bad = ParticleConfig {
            detection: 1.0,
            ..ParticleConfig::default()
        };
        let err = ParticleTracker::new(bad, 100.0, 100.0)
            .unwrap_err()
            .to_string();
        assert!(err.contains("detection"), "{err}");
        assert!(ParticleTracker::new(ParticleConfig::default(), 0.0, 100.0).is_err());
    }

    #[test]
    fn monte_carlo_passes_of_one_object_give_one_track() {
        // Five passes, each a jittered copy of the same box: the births of all passes share an
        // origin, so one track results.
        let frames: Vec<Vec<Vec<Detection>>> = (0..15)
            .map(|k| {
                (0..5)
                    .map(|p| {
                        vec![detection(
                            200.0 + 5.0 * k as f64 + p as f64,
                            150.0 - p as f64,
                            90.0,
                            60.0,
                            3.0,
                        )]
                    })
                    .collect()
            })
            .collect();
        let config = ParticleConfig {
            detection_sets: SetMode::MonteCarlo,
            ..ParticleConfig::default()
        };
        let mut t = ParticleTracker::new(config, 1242.0, 375.0).unwrap();
        let mut rng = Rng::seed_from_u64(2);
        let mut ids = IdSource::new();
        let mut seen = Vec::new();
        for f in &frames {
            for r in t.step(0.1, Frame::Samples(f), &mut rng, &mut ids).unwrap() {
                seen.push(r.id);
            }
        }
        seen.dedup();
        assert_eq!(seen.len(), 1, "{seen:?}");
        let err = t
            .step(0.1, Frame::Samples(&[]), &mut rng, &mut ids)
            .unwrap_err();
        assert_eq!(err, InputError::NoPasses);
    }
}
