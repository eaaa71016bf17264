//! What an occupancy tracker carries from one map to the next, as data: its tracks (box and
//! rate Gaussian, existence log odds, age) and its id source. Nothing else changes as the
//! tracker steps: the likelihood tables and the normal sampler follow from the configuration,
//! and the per-frame buffers hold nothing between steps. The random generator is the
//! caller's (every step takes it), and serialises itself ([`crate::core::rng::Rng`]).
//!
//! A state written with [`crate::formats::state::encode`] and read back into
//! [`super::tracker::OccupancyTracker::from_state`] continues exactly as the tracker it came
//! from: same reports, bit for bit.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use super::cluster::Cluster;
use super::motion::{Covariance, Vector, STATE};
use super::tracker::{ConfigError, OccupancyConfig};
use crate::core::calibration::logit;

/// One track.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrackState {
    /// Stable id, unique within the tracker's life.
    pub(super) id: u64,
    /// Box centre and size (pixels) and their rates (pixels/s).
    pub(super) mean: Vector,
    pub(super) cov: Covariance,
    /// Log likelihood ratio of existence (log odds).
    pub(super) log_odds: f64,
    /// Frames since the track started.
    pub(super) age: u32,
}

impl TrackState {
    /// A track on a cluster: its bounding box, at rest, with the birth existence.
    pub(super) fn born(config: &OccupancyConfig, cluster: &Cluster, id: u64) -> Self {
        let (x1, y1, x2, y2) = (
            f64::from(cluster.x1),
            f64::from(cluster.y1),
            f64::from(cluster.x2),
            f64::from(cluster.y2),
        );
        let (w, h) = (x2 - x1, y2 - y1);
        let mut cov = Covariance::zeros();
        let position = [0.1 * w, 0.1 * h, 0.1 * w, 0.1 * h];
        for (i, s) in position.iter().enumerate() {
            cov[(i, i)] = s.max(config.position_floor_px).powi(2);
            cov[(i + 4, i + 4)] = config.birth_rate_std_px_s.powi(2);
        }
        TrackState {
            id,
            mean: Vector::from([(x1 + x2) / 2.0, (y1 + y2) / 2.0, w, h, 0.0, 0.0, 0.0, 0.0]),
            cov,
            log_odds: logit(config.birth_existence),
            age: 0,
        }
    }

    pub fn id(&self) -> u64 {
        self.id
    }

    /// Box centre x, centre y, width, height (pixels), then their rates (pixels/s).
    pub fn mean(&self) -> &Vector {
        &self.mean
    }

    pub fn covariance(&self) -> &Covariance {
        &self.cov
    }

    /// Log odds of existence.
    pub fn log_odds(&self) -> f64 {
        self.log_odds
    }

    /// Frames since the track started.
    pub fn age(&self) -> u32 {
        self.age
    }
}

/// Everything an occupancy tracker's step changes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OccupancyState {
    /// Live tracks, in the order association breaks ties by.
    pub(super) tracks: Vec<TrackState>,
    /// The id the next track gets; ids are never handed out twice.
    pub(super) next_id: u64,
}

impl Default for OccupancyState {
    /// No tracks; ids from 1.
    fn default() -> Self {
        OccupancyState {
            tracks: Vec::new(),
            next_id: 1,
        }
    }
}

/// Why a state cannot be a tracker's.
#[derive(Debug, Error, PartialEq)]
pub enum InvalidState {
    #[error(transparent)]
    Config(#[from] ConfigError),
    #[error("next track id must be from 1 to 2^64 − 2, got {0}")]
    NextId(u64),
    #[error("track id {id} was not handed out yet (ids run from 1 below the next id {next_id})")]
    IdNotIssued { id: u64, next_id: u64 },
    #[error("track id {0} appears twice")]
    DuplicateId(u64),
    #[error("track {0} has a non-finite mean, covariance or existence")]
    NonFinite(u64),
    #[error("track {0} has a negative variance")]
    NegativeVariance(u64),
}

impl OccupancyState {
    /// Live tracks, reported or not.
    pub fn tracks(&self) -> &[TrackState] {
        &self.tracks
    }

    /// The id the next new track gets.
    pub fn next_id(&self) -> u64 {
        self.next_id
    }

    /// Checks what a tracker relies on: ids issued once each, finite numbers, variances not
    /// negative. (Whether a track would have survived is the next step's business.)
    pub fn validate(&self) -> Result<(), InvalidState> {
        if self.next_id == 0 || self.next_id == u64::MAX {
            return Err(InvalidState::NextId(self.next_id));
        }
        let mut ids: Vec<u64> = Vec::with_capacity(self.tracks.len());
        for t in &self.tracks {
            if t.id == 0 || t.id >= self.next_id {
                return Err(InvalidState::IdNotIssued {
                    id: t.id,
                    next_id: self.next_id,
                });
            }
            let finite = t.log_odds.is_finite()
                && t.mean.iter().all(|v| v.is_finite())
                && t.cov.iter().all(|v| v.is_finite());
            if !finite {
                return Err(InvalidState::NonFinite(t.id));
            }
            if (0..STATE).any(|i| t.cov[(i, i)] < 0.0) {
                return Err(InvalidState::NegativeVariance(t.id));
            }
            ids.push(t.id);
        }
        ids.sort_unstable();
        if let Some(pair) = ids.windows(2).find(|pair| pair[0] == pair[1]) {
            return Err(InvalidState::DuplicateId(pair[0]));
        }
        Ok(())
    }

    /// Starts a track on `cluster` with the next id.
    pub(super) fn birth(&mut self, config: &OccupancyConfig, cluster: &Cluster) {
        let id = self.next_id;
        self.next_id += 1;
        self.tracks.push(TrackState::born(config, cluster, id));
    }
}
