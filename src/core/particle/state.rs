//! What the particle tracker carries from one frame to the next, as data: P_k (its cardinality
//! bins and their components), the tracks' metadata and label memory, the key counter, the frame
//! counter and the last frame's counters. Scratch buffers are not part of it (see
//! `super::tracker::Scratch`): a tracker read back from a [`ParticleState`] rebuilds them empty
//! and steps exactly as the one that wrote it.
//!
//! The random generator and the [`super::labels::IdSource`] are arguments of
//! [`super::tracker::ParticleTracker::step`], owned by the caller (one ID source serves all the
//! filters of a session); both are serde types of their own, saved beside this state.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::config::{ConfigError, ParticleConfig};
use super::labels::Labels;
use super::motion::BoxState;
use super::rates::{RateEstimate, ScoreRefinement};
use super::tracker::StepStats;

/// One object of a cardinality bin: its origin key and its Gaussian.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Component {
    pub key: u64,
    pub state: BoxState,
}

/// One cardinality bin of P_k: its share of the weight and its objects.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct Bin {
    pub weight: f64,
    pub components: Vec<Component>,
}

/// The image size in pixels: the unit of the normalised space the state is written in.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub(super) struct ImageSize {
    pub width_px: f64,
    pub height_px: f64,
}

impl ImageSize {
    /// One pixel along each axis, in normalised units.
    pub fn pixel(&self) -> [f64; 2] {
        [1.0 / self.width_px, 1.0 / self.height_px]
    }
}

/// A particle tracker's state between frames (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParticleState {
    pub(super) image: ImageSize,
    /// P_k: at most `max_bins` bins, weights summing to 1.
    pub(super) bins: Vec<Bin>,
    /// Per key held by some bin, its ID (once reported), age, hits, misses and score; the
    /// reported tracks' labels, kept `label_memory_s` past their last report.
    pub(super) labels: Labels,
    /// The first key of the next frame's births (keys are never reused).
    pub(super) next_key: u64,
    /// Frames stepped.
    pub(super) steps: u64,
    pub(super) last: StepStats,
    /// The discounted counts behind the online p_D and κ (zero when estimation is off; absent
    /// from states written before it existed).
    #[serde(default)]
    pub(super) rates: RateEstimate,
    /// The online refinement of the score calibration (empty when off; absent from states
    /// written before it existed).
    #[serde(default)]
    pub(super) scores: ScoreRefinement,
}

impl ParticleState {
    /// The state of a tracker that has seen no frame: one empty bin.
    pub(super) fn new(image: ImageSize) -> Self {
        ParticleState {
            image,
            bins: vec![Bin {
                weight: 1.0,
                components: Vec::new(),
            }],
            labels: Labels::default(),
            next_key: 0,
            steps: 0,
            last: StepStats::default(),
            rates: RateEstimate::default(),
            scores: ScoreRefinement::default(),
        }
    }

    /// Frames stepped.
    pub fn steps(&self) -> u64 {
        self.steps
    }

    /// Checks that the state can be stepped under `config` for images of `image`: the
    /// invariants that stepping keeps (so a state written by a tracker of the same image size
    /// and `max_bins` passes), checked before a state read from outside is used. The numbers
    /// themselves are not judged: any finite or infinite Gaussian steps without a panic.
    pub(super) fn check_fits(
        &self,
        config: &ParticleConfig,
        image: ImageSize,
    ) -> Result<(), StateFitError> {
        if self.image != image {
            return Err(StateFitError::ImageSize {
                state: [self.image.width_px, self.image.height_px],
                tracker: [image.width_px, image.height_px],
            });
        }
        if self.bins.is_empty() || self.bins.len() > config.max_bins {
            return Err(StateFitError::BinCount {
                bins: self.bins.len(),
                max_bins: config.max_bins,
            });
        }
        let total: f64 = self.bins.iter().map(|b| b.weight).sum();
        let weights_ok = self
            .bins
            .iter()
            .all(|b| b.weight >= 0.0 && b.weight.is_finite());
        if !(weights_ok && total > 0.0 && total.is_finite()) {
            return Err(StateFitError::BinWeights);
        }
        for (bin, b) in self.bins.iter().enumerate() {
            for (k, c) in b.components.iter().enumerate() {
                let what = if c.key >= self.next_key {
                    Some("its key was never handed out")
                } else if b.components[..k].iter().any(|o| o.key == c.key) {
                    Some("its key is held twice in the bin")
                } else {
                    None
                };
                if let Some(what) = what {
                    return Err(StateFitError::Component {
                        bin,
                        component: k,
                        what,
                    });
                }
            }
        }
        let (tracks, memory) = (&self.labels.tracks, &self.labels.memory);
        for (i, t) in tracks.iter().enumerate() {
            if tracks[..i].iter().any(|o| o.key == t.key) || t.key >= self.next_key {
                return Err(StateFitError::Track { key: t.key });
            }
        }
        for (i, m) in memory.iter().enumerate() {
            let unique = !memory[..i].iter().any(|o| o.id == m.id);
            if !(unique && m.unseen_s >= 0.0 && m.unseen_s.is_finite()) {
                return Err(StateFitError::Memory { id: m.id });
            }
        }
        if !(self.rates.is_valid() && self.scores.is_valid()) {
            return Err(StateFitError::Rates);
        }
        Ok(())
    }
}

/// Why a tracker cannot be made from a state.
#[derive(Debug, Error, PartialEq)]
pub enum StateFitError {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error(
        "the state is of {}×{} px images, the tracker of {}×{} px",
        state[0],
        state[1],
        tracker[0],
        tracker[1]
    )]
    ImageSize { state: [f64; 2], tracker: [f64; 2] },
    #[error(
        "the state holds {bins} cardinality bins; max_bins = {max_bins} allows 1 to {max_bins}"
    )]
    BinCount { bins: usize, max_bins: usize },
    #[error("the state's bin weights are not finite non-negative shares of a positive total")]
    BinWeights,
    #[error("the state's bin {bin}, component {component}: {what}")]
    Component {
        bin: usize,
        component: usize,
        what: &'static str,
    },
    #[error("the state's track of key {key} is held twice or its key was never handed out")]
    Track { key: u64 },
    #[error("the state remembers ID {id} twice or for a time that is not finite and non-negative")]
    Memory { id: u64 },
    #[error("the state's p_D and clutter counts are not finite and non-negative")]
    Rates,
}
