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
//!
//! The stages live in their own modules (`input`, `predict`, `particles`, `posterior`,
//! `output`, [`super::labels`]); this one holds the public types and runs the stages in order.
//! What carries over between frames is a [`ParticleState`] ([`ParticleTracker::state`],
//! [`ParticleTracker::from_state`]); everything else is scratch.

use serde::{Deserialize, Serialize};
use thiserror::Error;

pub use super::config::{ConfigError, CutBoxes, OutputFrame, ParticleConfig, SetMode, Weighting};
use super::input::FrameBoxes;
pub use super::labels::IdSource;
use super::labels::{ReportContext, Reporting};
pub use super::motion::{Motion, Outliers};
use super::output::gather_candidates;
use super::particles::{DrawContext, Particles, SourceIndex, WeightTerms};
use super::posterior::{Posterior, PosteriorContext};
use super::predict::Prior;
use super::rates::FrameCounts;
pub use super::rates::Rates;
use super::state::ImageSize;
pub use super::state::{ParticleState, StateFitError};
use crate::core::geometry::BoxCxcywh;
use crate::core::rng::Rng;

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

/// Counters of one frame.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct StepStats {
    /// Bins of P_k used this frame.
    pub prior_bins: usize,
    /// Cluster problems summed approximately.
    pub approximate_clusters: u64,
    /// Boxes beyond [`super::clusters::MAX_MEMBERS`] in a pass, dropped (least probable first).
    pub dropped_boxes: usize,
}

/// Buffers that live across frames so `step` does not allocate in steady state. None of them
/// carries information from one frame to the next: a tracker restored from its
/// [`ParticleState`] starts with them empty and steps as the one that wrote it.
#[derive(Debug, Default)]
struct Scratch {
    boxes: FrameBoxes,
    prior: Prior,
    particles: Particles,
    posterior: Posterior,
    reporting: Reporting,
    /// Per flat box, the weight of the particles whose set holds it and of those that explain
    /// it by a confirmed object (the score refinement's labels).
    real_share: Vec<f64>,
}

/// One class's particle filter: its configuration, its state between frames, its scratch.
#[derive(Debug)]
pub struct ParticleTracker {
    config: ParticleConfig,
    state: ParticleState,
    scratch: Scratch,
}

/// The image size, checked: the unit of the normalised space.
fn image_size(width_px: f64, height_px: f64) -> Result<ImageSize, ConfigError> {
    for (name, v) in [("image width", width_px), ("image height", height_px)] {
        if !(v >= 1.0 && v.is_finite()) {
            return Err(ConfigError::Range {
                name,
                expected: "at least 1 pixel",
                value: v,
            });
        }
    }
    Ok(ImageSize {
        width_px,
        height_px,
    })
}

impl ParticleTracker {
    /// A filter for images of `width_px × height_px` (the normalised unit).
    pub fn new(config: ParticleConfig, width_px: f64, height_px: f64) -> Result<Self, ConfigError> {
        config.validate()?;
        let image = image_size(width_px, height_px)?;
        Ok(ParticleTracker {
            config,
            state: ParticleState::new(image),
            scratch: Scratch::default(),
        })
    }

    /// A filter that continues from `state` (see [`ParticleTracker::state`]): it steps exactly
    /// as the tracker that wrote the state would have, given the same generator and ID source.
    /// The state must fit the config and the image size (an error says how it does not).
    pub fn from_state(
        config: ParticleConfig,
        width_px: f64,
        height_px: f64,
        state: ParticleState,
    ) -> Result<Self, StateFitError> {
        config.validate()?;
        let image = image_size(width_px, height_px)?;
        state.check_fits(&config, image)?;
        Ok(ParticleTracker {
            config,
            state,
            scratch: Scratch::default(),
        })
    }

    /// Everything that stepping changes, as data (serde); scratch buffers excepted.
    pub fn state(&self) -> &ParticleState {
        &self.state
    }

    pub fn config(&self) -> &ParticleConfig {
        &self.config
    }

    pub fn last_stats(&self) -> StepStats {
        self.state.last
    }

    /// The p_D and κ the next frame will be weighed with (the configured values, or their
    /// online estimates: `rate_memory_frames`).
    pub fn rates(&self) -> Rates {
        self.state.rates.rates(&self.config)
    }

    /// Cardinality bins of P_{k+1} and their weights (for tests and diagnostics).
    pub fn bins(&self) -> Vec<BinSummary> {
        self.state
            .bins
            .iter()
            .map(|b| BinSummary {
                cardinality: b.components.len(),
                weight: b.weight,
            })
            .collect()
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
        let (config, state, s) = (&self.config, &mut self.state, &mut self.scratch);
        let image = state.image;
        state.last.dropped_boxes = s.boxes.prepare(frame, config, image, &state.scores)?;
        state.last.prior_bins = state.bins.len();
        let approximate_before = s.particles.solver.approximate;
        // 1. Predict the remembered tracks and each bin's components; objects whose box left
        // the image die.
        state.labels.predict_memory(config, image, dt_s);
        s.prior.predict(&state.bins, config, image, dt_s);
        // Sources of the posterior: per bin and component, "missed" or one of the boxes of any
        // pass; then births, one per box.
        let index = SourceIndex::of(s.prior.predicted.len(), s.boxes.total());
        // 2. Pair tables per (bin, pass).
        let terms = WeightTerms::of(config, state.rates.rates(config));
        s.prior.build_tables(&s.boxes, config, &terms);
        // 3–4. Particles: their bins, detection sets, survivals, associations and births.
        let draw = DrawContext {
            config,
            terms: &terms,
            bins: &state.bins,
            prior: &s.prior,
            boxes: &s.boxes,
            index,
        };
        s.particles.draw(&draw, rng);
        state.last.approximate_clusters = s.particles.solver.approximate - approximate_before;
        s.particles.normalise();
        // 5. Posterior bins by cardinality: each particle's weight to its sources; keys (the
        // prior components' keys, then one per birth group); existence over all particles.
        let posterior = PosteriorContext {
            config,
            index,
            prior: &s.prior,
            boxes: &s.boxes,
            particles: &s.particles,
            next_key: state.next_key,
        };
        let slots = s.posterior.weigh_sources(&posterior);
        s.posterior.assign_keys(&posterior);
        let mut new_bins = s.posterior.bins(&posterior, slots);
        s.posterior.existence(&posterior, slots);

        // 6. Output frame: metadata, labels, reports.
        gather_candidates(&mut s.reporting.candidates, config, &new_bins, &s.posterior);
        let report = ReportContext {
            config,
            image,
            steps: state.steps,
            posterior: &s.posterior,
        };
        state.labels.report(&mut s.reporting, &report, ids);
        state
            .labels
            .relabel(&mut s.reporting, config, image, &mut new_bins);
        let phantom_hits = state.labels.forget_unheld(&new_bins);
        // p_D and κ learnt from this frame's posterior, for the next frame.
        if config.rate_memory_frames > 0.0 {
            let counts = frame_counts(
                &s.posterior,
                &state.labels,
                s.particles.unexplained() * (1.0 - terms.birth_share),
                phantom_hits,
            );
            state.rates.observe(config, counts);
        }
        if config.refines_scores() {
            observe_scores(
                &mut s.real_share,
                &s.particles,
                &s.posterior,
                &s.boxes,
                index,
                &state.labels,
            );
            let (boxes, share) = (&s.boxes, &s.real_share);
            state.scores.observe(
                config,
                (0..boxes.total()).filter(|&j| share[3 * j] > 0.0).map(|j| {
                    let held = share[3 * j];
                    let u = boxes.flat(j).base_logit;
                    (u, share[3 * j + 1] / held, share[3 * j + 2] / held)
                }),
            );
        }
        let total: f64 = new_bins.iter().map(|b| b.weight).sum();
        for b in &mut new_bins {
            b.weight /= total;
        }
        s.posterior.spare_bins = std::mem::replace(&mut state.bins, new_bins);
        state.next_key += s.boxes.group_count();
        state.steps += 1;
        Ok(&s.reporting.reports)
    }
}

/// The frame's expected counts for the online p_D and κ ([`super::rates`]): detections and
/// misses of the confirmed objects (keys with an ID), over the weight that holds each; clutter,
/// the unexplained boxes' clutter share plus the hits of tracks that died unreported.
fn frame_counts(
    posterior: &Posterior,
    labels: &super::labels::Labels,
    unexplained_clutter: f64,
    phantom_hits: u32,
) -> FrameCounts {
    let mut counts = FrameCounts {
        clutter: unexplained_clutter + f64::from(phantom_hits),
        ..FrameCounts::default()
    };
    for (k, &key) in posterior.keys.iter().enumerate() {
        if labels.is_confirmed(key) {
            let held = posterior.key_existence[k];
            let detected = posterior.key_detected_total[k].min(held);
            counts.detected += detected;
            counts.missed += held - detected;
        }
    }
    counts
}

/// Per flat box `j`, `out[3j]`: the weight of the particles whose set holds it; `out[3j + 1]`:
/// of those, the weight that associates it with a confirmed object (a key with an ID);
/// `out[3j + 2]`: the weight that leaves it to clutter (neither associated nor a birth). The
/// box of a birth or of an unconfirmed object is neither (undecided).
fn observe_scores(
    out: &mut Vec<f64>,
    particles: &Particles,
    posterior: &Posterior,
    boxes: &FrameBoxes,
    index: SourceIndex,
    labels: &super::labels::Labels,
) {
    out.clear();
    out.resize(3 * boxes.total(), 0.0);
    // Per key: whether it is confirmed (has an ID). An unconfirmed key's boxes are undecided:
    // calling them false would let the score gate, which reads the refined map, teach the map
    // (measured: on MOT15 TUD-Campus the map then fell in 5 of 10 seeds until nothing was
    // reported).
    let confirmed: Vec<bool> = posterior
        .keys
        .iter()
        .map(|&k| labels.is_confirmed(k))
        .collect();
    for (i, &(p, included)) in particles.sets.iter().enumerate() {
        let w = particles.weight[i];
        let base = boxes.pass_base.get(p).copied().unwrap_or(0);
        let mut explained: super::clusters::Mask = 0;
        for &src in particles.sources(i) {
            let src = src as usize;
            if let Some(flat) = index.flat_box(src) {
                // A birth's box, real or not, is undecided too.
                if src < index.birth_base && confirmed[posterior.key_of(src)] {
                    out[3 * flat + 1] += w;
                }
                explained |= 1 << (flat - base);
            }
        }
        for j in 0..boxes.pass(p).len() {
            if included >> j & 1 == 1 {
                out[3 * (base + j)] += w;
                if explained >> j & 1 == 0 {
                    out[3 * (base + j) + 2] += w;
                }
            }
        }
    }
}

/// A cardinality bin of P_{k+1}: how many objects, and its weight.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BinSummary {
    pub cardinality: usize,
    pub weight: f64,
}
