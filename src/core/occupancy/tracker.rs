//! The occupancy tracker: clusters of occupied pixels ↔ tracks, a particle update per track
//! scored by the pixel likelihood, and a likelihood-ratio existence test.
//!
//! Per frame (`step`):
//! 1. runs of occupied pixels (p ≥ 0.5); the 8-bit uncertainty u of a pixel is computed where a
//!    measurement needs it (the published uncertainty map is [`OccupancyMap::uncertainty_u8`]);
//! 2. clusters of occupied pixels ([`super::cluster`]);
//! 3. each track predicted with a constant-velocity model, its existence odds scaled by the
//!    survival probability;
//! 4. greedy association, best IoU first, of predicted boxes with cluster bounding boxes;
//! 5. a matched track draws `particles` boxes from its prediction, weighs each by the likelihood
//!    of its cluster (the occupied pixels plus a margin of unoccupied ones), refits its Gaussian
//!    to the weighted particles and multiplies its likelihood ratio by the mean weight over the
//!    no-object likelihood; an unmatched track does the same on the unoccupied pixels around its
//!    predicted box (evidence of absence) without moving;
//! 6. unmatched clusters large enough start tracks, and so do large, compact parts of matched
//!    clusters that no track's box explains (an object that appeared touching a tracked one);
//!    tracks whose existence falls below the kill level, or that duplicate a more certain
//!    track, end.
//!
//! Pixels near p = 0.5 have u ≈ 1 and likelihood ≈ ½ whatever the hypothesis, so they move the
//! likelihood ratio by almost nothing: an uncertain region neither confirms a new track nor kills
//! an existing one quickly, which is the point of the method.

// Index loops mirror the matrix and grid formulas they implement.
#![allow(clippy::needless_range_loop)]

use thiserror::Error;

use super::cluster::{cluster_runs, find_runs, Cluster, Run};
use super::likelihood::{LogTables, Measurement, ModelError, PixelBox, PixelModel, NOT_MEMBER};
use super::map::{extend_unoccupied_codes, pixel_codes, OccupancyMap};
use super::normal::Ziggurat;
use crate::core::logexp::{exp_nonpositive_in_place, softplus_difference_in_place};
use crate::core::rng::Rng;

/// State dimension: centre x, centre y, width, height (pixels) and their rates (pixels/s).
pub const STATE: usize = 8;
type Vector = [f64; STATE];
type Covariance = [[f64; STATE]; STATE];

/// Tracker parameters (see `configs/occupancy.toml` and `docs/OCCUPANCY.md`).
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyConfig {
    pub pixel: PixelModel,
    /// Unoccupied pixels a cluster may bridge.
    pub gap_px: u32,
    /// Unoccupied pixels around a cluster that belong to its measurement.
    pub margin_px: u32,
    /// Particles per track per frame.
    pub particles: usize,
    /// Smallest cluster that starts a track.
    pub min_birth_pixels: usize,
    /// Smallest IoU of a predicted box with a cluster's bounding box for an association.
    pub association_min_iou: f64,
    /// Existence probability of a new track.
    pub birth_existence: f64,
    /// Probability that a track survives one frame (applied to its existence before the update).
    pub survival: f64,
    /// Tracks below this existence probability end.
    pub kill_existence: f64,
    /// Tracks at or above this existence probability are reported.
    pub report_existence: f64,
    /// Bound on |log likelihood ratio|, so that certainty can always be revised.
    pub max_log_odds: f64,
    /// Acceleration noise of centre and size, as a fraction of the box size per s².
    pub acceleration_std_fraction: f64,
    /// Standard deviation of a new track's rates, pixels/s.
    pub birth_rate_std_px_s: f64,
    /// Floor on the standard deviation of position and size after an update, pixels.
    pub position_floor_px: f64,
    /// Floor on the standard deviation of rates after an update, pixels/s.
    pub rate_floor_px_s: f64,
    /// Of two tracks whose boxes overlap more than this IoU, the less certain ends.
    pub duplicate_iou: f64,
    /// Pixels around a predicted box scanned for evidence of absence.
    pub absence_margin_px: u32,
    /// A track ends when less than this share of its box lies inside the image.
    pub min_visible_fraction: f64,
    /// A track ends when its box is narrower or lower than this (pixels): what is left is not an
    /// object but a sliver the likelihood squeezed a box into.
    pub min_size_px: f64,
    /// A part of a taken cluster that no track's box covers starts a track when it has at least
    /// `min_birth_pixels` and is at least this many pixels across both ways.
    pub min_residual_side_px: f64,
}

impl Default for OccupancyConfig {
    fn default() -> Self {
        OccupancyConfig {
            pixel: PixelModel::default(),
            gap_px: 2,
            margin_px: 3,
            particles: 500,
            min_birth_pixels: 50,
            association_min_iou: 0.1,
            birth_existence: 0.1,
            survival: 0.98,
            kill_existence: 0.005,
            report_existence: 0.5,
            max_log_odds: 20.0,
            acceleration_std_fraction: 0.25,
            birth_rate_std_px_s: 150.0,
            position_floor_px: 1.0,
            rate_floor_px_s: 3.0,
            duplicate_iou: 0.6,
            absence_margin_px: 3,
            min_visible_fraction: 0.3,
            min_size_px: 4.0,
            min_residual_side_px: 16.0,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum ConfigError {
    #[error(transparent)]
    Pixel(#[from] ModelError),
    #[error("{name} must be {expected}, got {value}")]
    Range {
        name: &'static str,
        expected: &'static str,
        value: f64,
    },
}

impl OccupancyConfig {
    pub fn validate(&self) -> Result<(), ConfigError> {
        self.pixel.validate()?;
        let probability = |name, value: f64, lo_open: bool| {
            let ok = if lo_open {
                value > 0.0 && value < 1.0
            } else {
                (0.0..=1.0).contains(&value)
            };
            if ok {
                Ok(())
            } else {
                Err(ConfigError::Range {
                    name,
                    expected: if lo_open { "in (0, 1)" } else { "in [0, 1]" },
                    value,
                })
            }
        };
        probability("birth_existence", self.birth_existence, true)?;
        probability("survival", self.survival, false)?;
        probability("kill_existence", self.kill_existence, true)?;
        probability("report_existence", self.report_existence, false)?;
        probability("association_min_iou", self.association_min_iou, false)?;
        probability("duplicate_iou", self.duplicate_iou, false)?;
        probability("min_visible_fraction", self.min_visible_fraction, false)?;
        let positive = |name, value: f64| {
            if value > 0.0 && value.is_finite() {
                Ok(())
            } else {
                Err(ConfigError::Range {
                    name,
                    expected: "positive and finite",
                    value,
                })
            }
        };
        positive("particles", self.particles as f64)?;
        positive("max_log_odds", self.max_log_odds)?;
        positive("acceleration_std_fraction", self.acceleration_std_fraction)?;
        positive("birth_rate_std_px_s", self.birth_rate_std_px_s)?;
        positive("position_floor_px", self.position_floor_px)?;
        positive("rate_floor_px_s", self.rate_floor_px_s)?;
        positive("min_size_px", self.min_size_px)?;
        positive("min_residual_side_px", self.min_residual_side_px)?;
        if self.particles > 100_000 {
            return Err(ConfigError::Range {
                name: "particles",
                expected: "at most 100000",
                value: self.particles as f64,
            });
        }
        if self.gap_px > 64 || self.margin_px > 64 || self.absence_margin_px > 64 {
            return Err(ConfigError::Range {
                name: "gap_px, margin_px, absence_margin_px",
                expected: "at most 64",
                value: 65.0,
            });
        }
        Ok(())
    }
}

/// One reported track.
#[derive(Clone, Debug, PartialEq)]
pub struct TrackReport {
    /// Stable id, unique within the tracker's life.
    pub id: u64,
    /// Box centre and size, pixels.
    pub cx: f64,
    pub cy: f64,
    pub w: f64,
    pub h: f64,
    /// Covariance of (cx, cy, w, h), pixels², row-major.
    pub box_covariance: [[f64; 4]; 4],
    /// Velocity of the centre, pixels/s.
    pub vx: f64,
    pub vy: f64,
    pub existence: f64,
    /// Frames since the track started.
    pub age: u32,
}

/// What one step produces.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyOutput {
    pub tracks: Vec<TrackReport>,
}

#[derive(Clone, Debug, PartialEq)]
struct Track {
    id: u64,
    mean: Vector,
    cov: Covariance,
    log_odds: f64,
    age: u32,
}

fn logit(p: f64) -> f64 {
    (p / (1.0 - p)).ln()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// Lower-triangular Cholesky factor, with diagonal jitter when rounding made `a` indefinite.
fn cholesky(a: &Covariance) -> Covariance {
    let mut jitter = 0.0;
    // Jitter up to 1e11 covers any finite covariance; a non-finite one gets a unit factor (the
    // track is then ended by `prune`, which drops tracks with non-finite state).
    for _ in 0..21 {
        let mut l = [[0.0; STATE]; STATE];
        let mut ok = true;
        'outer: for i in 0..STATE {
            for j in 0..=i {
                let mut sum = a[i][j] + if i == j { jitter } else { 0.0 };
                for k in 0..j {
                    sum -= l[i][k] * l[j][k];
                }
                if i == j {
                    if sum <= 0.0 || !sum.is_finite() {
                        ok = false;
                        break 'outer;
                    }
                    l[i][i] = sum.sqrt();
                } else {
                    l[i][j] = sum / l[j][j];
                }
            }
        }
        if ok {
            return l;
        }
        jitter = if jitter == 0.0 { 1e-9 } else { jitter * 10.0 };
    }
    let mut identity = [[0.0; STATE]; STATE];
    for (i, row) in identity.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    identity
}

fn box_iou(a: (f64, f64, f64, f64), b: (f64, f64, f64, f64)) -> f64 {
    let (ax1, ay1, ax2, ay2) = a;
    let (bx1, by1, bx2, by2) = b;
    let iw = (ax2.min(bx2) - ax1.max(bx1)).max(0.0);
    let ih = (ay2.min(by2) - ay1.max(by1)).max(0.0);
    let inter = iw * ih;
    let union = (ax2 - ax1) * (ay2 - ay1) + (bx2 - bx1) * (by2 - by1) - inter;
    if union > 0.0 {
        inter / union
    } else {
        0.0
    }
}

fn corners(mean: &Vector) -> (f64, f64, f64, f64) {
    (
        mean[0] - mean[2] / 2.0,
        mean[1] - mean[3] / 2.0,
        mean[0] + mean[2] / 2.0,
        mean[1] + mean[3] / 2.0,
    )
}

/// Reused per-frame buffers.
#[derive(Debug, Default)]
struct Scratch {
    runs: Vec<Run>,
    /// Box hypotheses (cx, cy, w, h) of the update in progress.
    particles: Vec<[f64; 4]>,
    /// The same, snapped to pixels.
    boxes: Vec<PixelBox>,
    gains: Vec<f64>,
    /// Per guided hypothesis, log guide density − log prior density (see `draw_particles`).
    deltas: Vec<f64>,
    /// A measurement region's codes, `NOT_MEMBER` outside the pixel set.
    local_codes: Vec<u16>,
    measurement: Measurement,
    /// Occupied runs of a taken cluster that no track's box covers.
    residual: Vec<Run>,
}

/// The occupancy tracker of one session and class.
#[derive(Debug)]
pub struct OccupancyTracker {
    config: OccupancyConfig,
    tables: LogTables,
    normal: Ziggurat,
    tracks: Vec<Track>,
    next_id: u64,
    scratch: Scratch,
}

impl OccupancyTracker {
    pub fn new(config: OccupancyConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(OccupancyTracker {
            tables: LogTables::new(&config.pixel),
            normal: Ziggurat::new(),
            config,
            tracks: Vec::new(),
            next_id: 1,
            scratch: Scratch::default(),
        })
    }

    pub fn config(&self) -> &OccupancyConfig {
        &self.config
    }

    /// Advances by one map taken `dt_s` seconds after the previous one.
    pub fn step(&mut self, map: &OccupancyMap, dt_s: f64, rng: &mut Rng) -> OccupancyOutput {
        let (width, height) = (map.width(), map.height());
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        let mut scratch = std::mem::take(&mut self.scratch);
        let probability = map.probabilities();
        find_runs(probability, width, &mut scratch.runs);
        let clusters = cluster_runs(&scratch.runs, self.config.gap_px);

        for track in &mut self.tracks {
            predict(&self.config, track, dt_s);
        }

        // Greedy association, best IoU first; ties by track then cluster order.
        let mut candidates: Vec<(f64, usize, usize)> = Vec::new();
        for (t, track) in self.tracks.iter().enumerate() {
            let predicted = corners(&track.mean);
            for (c, cluster) in clusters.iter().enumerate() {
                let cb = (
                    f64::from(cluster.x1),
                    f64::from(cluster.y1),
                    f64::from(cluster.x2),
                    f64::from(cluster.y2),
                );
                let iou = box_iou(predicted, cb);
                if iou >= self.config.association_min_iou && iou > 0.0 {
                    candidates.push((iou, t, c));
                }
            }
        }
        candidates.sort_by(|a, b| b.0.total_cmp(&a.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
        let mut cluster_of: Vec<Option<usize>> = vec![None; self.tracks.len()];
        let mut cluster_taken = vec![false; clusters.len()];
        for &(_, t, c) in &candidates {
            if cluster_of[t].is_none() && !cluster_taken[c] {
                cluster_of[t] = Some(c);
                cluster_taken[c] = true;
            }
        }
        // A track left without a cluster of its own whose prediction overlaps a taken one
        // shares it: objects that touch or occlude each other form one cluster, and each of
        // their tracks then explains its own part of it (the other part is far from its box and
        // scores as "no object", at no cost). Shared clusters do not guide the proposal.
        for &(_, t, c) in &candidates {
            if cluster_of[t].is_none() {
                cluster_of[t] = Some(c);
            }
        }

        let mut users = vec![0usize; clusters.len()];
        for c in cluster_of.iter().flatten() {
            users[*c] += 1;
        }
        let predicted: Vec<PixelBox> = self
            .tracks
            .iter()
            .map(|t| PixelBox::snap(t.mean[0], t.mean[1], t.mean[2], t.mean[3]))
            .collect();
        let mut others: Vec<PixelBox> = Vec::new();
        let mut measurement = std::mem::take(&mut scratch.measurement);
        for (t, track) in self.tracks.iter_mut().enumerate() {
            others.clear();
            others.extend(
                predicted
                    .iter()
                    .enumerate()
                    .filter(|&(o, _)| o != t)
                    .map(|(_, b)| *b),
            );
            // The cluster guides the proposal when this track is the only one explaining it:
            // the part of the cluster's box within reach of the prediction (so that a neighbour
            // that joined the cluster far from the prediction does not pull the box over it,
            // while an object that shrank, grew or left a merged track's other half is found).
            let guide = cluster_of[t]
                .filter(|&c| users[c] == 1)
                .and_then(|c| guide_box(&clusters[c], track));
            let l = draw_particles(&self.config, track, guide, &self.normal, rng, &mut scratch);
            let region = match cluster_of[t] {
                Some(c) => cluster_measurement(
                    &self.tables,
                    &self.config,
                    track,
                    &clusters[c],
                    probability,
                    width,
                    height,
                    &mut scratch.local_codes,
                    &others,
                    particle_extent(&scratch.boxes),
                ),
                None => absence_measurement(
                    &self.config,
                    track,
                    probability,
                    width,
                    height,
                    &mut scratch.local_codes,
                ),
            };
            let matched = cluster_of[t].is_some();
            let codes = std::mem::take(&mut scratch.local_codes);
            score_and_refit(
                &self.config,
                &self.tables,
                track,
                &mut measurement,
                region,
                &codes,
                matched,
                &l,
                &mut scratch,
            );
            scratch.local_codes = codes;
            track.age += 1;
        }
        scratch.measurement = measurement;

        // Births from the part of a taken cluster that no track's updated box explains: an
        // object that appeared touching a tracked one joined its cluster. Boxes are grown by the
        // gap a cluster bridges and by their uncertainty; the left-over part must be at least
        // `min_residual_side_px` across both ways and compact: the slivers a box lagging its
        // object leaves are thinner or ragged. (Looking for these parts before the updates,
        // around the predicted boxes, started more tracks on such slivers.)
        let covering: Vec<PixelBox> = self
            .tracks
            .iter()
            .map(|t| {
                let grow = |i: usize| f64::from(self.config.gap_px) + t.cov[i][i].sqrt();
                PixelBox::snap(
                    t.mean[0],
                    t.mean[1],
                    t.mean[2] + 2.0 * (grow(0) + grow(2) / 2.0),
                    t.mean[3] + 2.0 * (grow(1) + grow(3) / 2.0),
                )
            })
            .collect();
        let mut residual_births = Vec::new();
        for (c, cluster) in clusters.iter().enumerate() {
            if !cluster_taken[c] || cluster.pixels < self.config.min_birth_pixels {
                continue;
            }
            residual_runs(cluster, &covering, &mut scratch.residual);
            for part in cluster_runs(&scratch.residual, self.config.gap_px) {
                let side = f64::from((part.x2 - part.x1).min(part.y2 - part.y1));
                let area = f64::from(part.x2 - part.x1) * f64::from(part.y2 - part.y1);
                if part.pixels >= self.config.min_birth_pixels
                    && side >= self.config.min_residual_side_px
                    && part.pixels as f64 >= RESIDUAL_MIN_FILL * area
                {
                    residual_births.push(part);
                }
            }
        }
        for part in &residual_births {
            let track = self.birth(part);
            self.tracks.push(track);
        }
        for (c, cluster) in clusters.iter().enumerate() {
            if !cluster_taken[c] && cluster.pixels >= self.config.min_birth_pixels {
                let track = self.birth(cluster);
                self.tracks.push(track);
            }
        }

        self.prune(width, height);
        self.scratch = scratch;
        OccupancyOutput {
            tracks: self.report(width, height),
        }
    }

    fn birth(&mut self, cluster: &Cluster) -> Track {
        let (x1, y1, x2, y2) = (
            f64::from(cluster.x1),
            f64::from(cluster.y1),
            f64::from(cluster.x2),
            f64::from(cluster.y2),
        );
        let (w, h) = (x2 - x1, y2 - y1);
        let mut cov = [[0.0; STATE]; STATE];
        let position = [0.1 * w, 0.1 * h, 0.1 * w, 0.1 * h];
        for (i, s) in position.iter().enumerate() {
            cov[i][i] = s.max(self.config.position_floor_px).powi(2);
            cov[i + 4][i + 4] = self.config.birth_rate_std_px_s.powi(2);
        }
        let id = self.next_id;
        self.next_id += 1;
        Track {
            id,
            mean: [(x1 + x2) / 2.0, (y1 + y2) / 2.0, w, h, 0.0, 0.0, 0.0, 0.0],
            cov,
            log_odds: logit(self.config.birth_existence),
            age: 0,
        }
    }

    fn prune(&mut self, width: usize, height: usize) {
        let kill = logit(self.config.kill_existence);
        let min_visible = self.config.min_visible_fraction;
        let min_size = self.config.min_size_px;
        // A track whose box has (mostly) left the image can no longer be observed: it ends.
        self.tracks.retain(|t| {
            t.log_odds >= kill
                && t.mean.iter().all(|v| v.is_finite())
                && t.cov.iter().flatten().all(|v| v.is_finite())
                && visible_fraction(&t.mean, width, height) >= min_visible
                && t.mean[2] >= min_size
                && t.mean[3] >= min_size
        });
        // Duplicates: the more certain (then the older) track stays.
        let mut order: Vec<usize> = (0..self.tracks.len()).collect();
        order.sort_by(|&a, &b| {
            let (ta, tb) = (&self.tracks[a], &self.tracks[b]);
            tb.log_odds.total_cmp(&ta.log_odds).then(ta.id.cmp(&tb.id))
        });
        let mut keep = vec![true; self.tracks.len()];
        for (i, &a) in order.iter().enumerate() {
            if !keep[a] {
                continue;
            }
            for &b in &order[i + 1..] {
                if keep[b]
                    && box_iou(corners(&self.tracks[a].mean), corners(&self.tracks[b].mean))
                        > self.config.duplicate_iou
                {
                    keep[b] = false;
                }
            }
        }
        let mut k = 0;
        self.tracks.retain(|_| {
            k += 1;
            keep[k - 1]
        });
    }

    /// Confirmed tracks, boxes clipped to the image (what can be seen of the object).
    fn report(&self, width: usize, height: usize) -> Vec<TrackReport> {
        self.tracks
            .iter()
            .filter(|t| sigmoid(t.log_odds) >= self.config.report_existence)
            .map(|t| {
                let mut box_covariance = [[0.0; 4]; 4];
                for (i, row) in box_covariance.iter_mut().enumerate() {
                    row.copy_from_slice(&t.cov[i][..4]);
                }
                let (x1, y1, x2, y2) = corners(&t.mean);
                let (x1, x2) = (x1.clamp(0.0, width as f64), x2.clamp(0.0, width as f64));
                let (y1, y2) = (y1.clamp(0.0, height as f64), y2.clamp(0.0, height as f64));
                TrackReport {
                    id: t.id,
                    cx: (x1 + x2) / 2.0,
                    cy: (y1 + y2) / 2.0,
                    w: x2 - x1,
                    h: y2 - y1,
                    box_covariance,
                    vx: t.mean[4],
                    vy: t.mean[5],
                    existence: sigmoid(t.log_odds),
                    age: t.age,
                }
            })
            .collect()
    }

    /// Every live track, reported or not (for tests and diagnostics): (id, existence).
    pub fn existence(&self) -> Vec<(u64, f64)> {
        self.tracks
            .iter()
            .map(|t| (t.id, sigmoid(t.log_odds)))
            .collect()
    }
}

/// Share of a box's area inside the image.
fn visible_fraction(mean: &Vector, width: usize, height: usize) -> f64 {
    let (x1, y1, x2, y2) = corners(mean);
    let area = (x2 - x1) * (y2 - y1);
    let visible = (x2.min(width as f64) - x1.max(0.0)).max(0.0)
        * (y2.min(height as f64) - y1.max(0.0)).max(0.0);
    if area > 0.0 {
        visible / area
    } else {
        0.0
    }
}

fn predict(config: &OccupancyConfig, track: &mut Track, dt: f64) {
    let m = &mut track.mean;
    for i in 0..4 {
        m[i] += dt * m[i + 4];
    }
    m[2] = m[2].max(1.0);
    m[3] = m[3].max(1.0);
    // P ← F P Fᵀ with F = [[I, dt·I], [0, I]].
    let p = track.cov;
    let mut fp = p;
    for i in 0..4 {
        for j in 0..STATE {
            fp[i][j] = p[i][j] + dt * p[i + 4][j];
        }
    }
    let mut fpf = fp;
    for i in 0..STATE {
        for j in 0..4 {
            fpf[i][j] = fp[i][j] + dt * fp[i][j + 4];
        }
    }
    // Discrete white-noise acceleration, scaled by the box size.
    let size = (m[2] * m[3]).sqrt();
    let q = (config.acceleration_std_fraction * size).powi(2);
    for i in 0..4 {
        fpf[i][i] += q * dt.powi(4) / 4.0;
        fpf[i][i + 4] += q * dt.powi(3) / 2.0;
        fpf[i + 4][i] += q * dt.powi(3) / 2.0;
        fpf[i + 4][i + 4] += q * dt * dt;
    }
    track.cov = fpf;
    let p_exist = config.survival * sigmoid(track.log_odds);
    track.log_odds = logit(p_exist.clamp(1e-300, 1.0 - 1e-16)).max(-config.max_log_odds);
}

/// A left-over part of a cluster starts a track only if it fills at least this share of its
/// bounding box: what a box lagging behind its object (or an occluded object's track) leaves
/// is an L-shaped or ragged strip, an object that joined the cluster is compact.
const RESIDUAL_MIN_FILL: f64 = 0.6;

/// The runs of `cluster` outside every one of `boxes`, in raster order.
fn residual_runs(cluster: &Cluster, boxes: &[PixelBox], out: &mut Vec<Run>) {
    out.clear();
    let mut cuts: Vec<(i64, i64)> = Vec::new();
    for run in &cluster.runs {
        let y = i64::from(run.y);
        cuts.clear();
        cuts.extend(
            boxes
                .iter()
                .filter(|b| b.y1 <= y && y < b.y2)
                .map(|b| (b.x1, b.x2)),
        );
        cuts.sort_unstable();
        let mut x = i64::from(run.x1);
        let end = i64::from(run.x2);
        for &(a, b) in &cuts {
            if a > x {
                let stop = a.min(end);
                if stop > x {
                    out.push(Run {
                        y: run.y,
                        x1: x as u32,
                        x2: stop as u32,
                    });
                }
            }
            x = x.max(b);
            if x >= end {
                break;
            }
        }
        if x < end {
            out.push(Run {
                y: run.y,
                x1: x as u32,
                x2: end as u32,
            });
        }
    }
}

/// The smallest box holding every one of `boxes` (None for none).
fn particle_extent(boxes: &[PixelBox]) -> Option<PixelBox> {
    let first = *boxes.first()?;
    Some(boxes.iter().fold(first, |e, b| PixelBox {
        x1: e.x1.min(b.x1),
        y1: e.y1.min(b.y1),
        x2: e.x2.max(b.x2),
        y2: e.y2.max(b.y2),
    }))
}

/// A measurement's region of the image, half-open pixel ranges from (x0, y0).
#[derive(Clone, Copy, Debug)]
struct Region {
    x0: i64,
    y0: i64,
    width: usize,
    height: usize,
}

/// How far, in standard deviations, particle boxes are expected to reach from the prediction.
const REACH_SIGMAS: f64 = 3.0;

/// A matched track's measurement: the occupied pixels of its cluster, and every unoccupied
/// pixel of the region the hypotheses can touch — the cluster's box and the predicted box
/// (grown by three standard deviations), both grown by the margin and the likelihood's rings.
/// Occupied pixels of other clusters are not part of it. Covering the whole reach matters: a
/// box that spreads over empty pixels must pay for them wherever it spreads.
#[allow(clippy::too_many_arguments)]
fn cluster_measurement(
    tables: &LogTables,
    config: &OccupancyConfig,
    track: &Track,
    cluster: &Cluster,
    probability: &[f32],
    width: usize,
    height: usize,
    local: &mut Vec<u16>,
    others: &[PixelBox],
    particles: Option<PixelBox>,
) -> Region {
    let grow = i64::from(config.margin_px) + tables.rings() as i64;
    let sd = |i: usize| track.cov[i][i].sqrt();
    let (px1, py1, px2, py2) = corners(&track.mean);
    let reach_x = REACH_SIGMAS * (sd(0) + sd(2) / 2.0);
    let reach_y = REACH_SIGMAS * (sd(1) + sd(3) / 2.0);
    let x0 =
        (i64::from(cluster.x1).min((px1 - reach_x).floor() as i64) - grow).clamp(0, width as i64);
    let y0 =
        (i64::from(cluster.y1).min((py1 - reach_y).floor() as i64) - grow).clamp(0, height as i64);
    let x1 =
        (i64::from(cluster.x2).max((px2 + reach_x).ceil() as i64) + grow).clamp(0, width as i64);
    let y1 =
        (i64::from(cluster.y2).max((py2 + reach_y).ceil() as i64) + grow).clamp(0, height as i64);
    // Every hypothesis drawn, grown by the rings, lies inside too: each box pays for every
    // pixel it spreads over (and is scored on the tables' unclamped fast path).
    let rings = tables.rings() as i64;
    let (x0, y0, x1, y1) = match particles {
        Some(p) => (
            x0.min(p.x1 - rings).clamp(0, width as i64),
            y0.min(p.y1 - rings).clamp(0, height as i64),
            x1.max(p.x2 + rings).clamp(0, width as i64),
            y1.max(p.y2 + rings).clamp(0, height as i64),
        ),
        None => (x0, y0, x1, y1),
    };
    let (rw, rh) = ((x1 - x0) as usize, (y1 - y0) as usize);
    // The region's unoccupied pixels (the occupied ones of other clusters are left out)...
    unoccupied_codes(probability, width, x0, y0, rw, rh, local);
    // ... and the cluster's own occupied pixels: after this, the codes of 256..512 in the
    // region are exactly the cluster's pixels.
    for run in &cluster.runs {
        let (y, a, b) = (run.y as usize, run.x1 as usize, run.x2 as usize);
        let at = (y - y0 as usize) * rw + (a - x0 as usize);
        pixel_codes(
            &probability[y * width + a..y * width + b],
            &mut local[at..at + b - a],
        );
    }
    // Occupied pixels inside another track's predicted box (and not inside this one's) are
    // that track's to explain: without this, a box grows over a touching neighbour, whose
    // pixels read as evidence for any box that covers them.
    let own = PixelBox::snap(track.mean[0], track.mean[1], track.mean[2], track.mean[3]);
    for other in others {
        let (ax, bx) = (
            (other.x1 - x0).clamp(0, rw as i64) as usize,
            (other.x2 - x0).clamp(0, rw as i64) as usize,
        );
        let (ay, by) = (
            (other.y1 - y0).clamp(0, rh as i64) as usize,
            (other.y2 - y0).clamp(0, rh as i64) as usize,
        );
        for ry in ay..by {
            for rx in ax..bx {
                let (x, y) = (x0 + rx as i64, y0 + ry as i64);
                let inside_own = x >= own.x1 && x < own.x2 && y >= own.y1 && y < own.y2;
                let c = &mut local[ry * rw + rx];
                if (256..NOT_MEMBER).contains(c) && !inside_own {
                    *c = NOT_MEMBER;
                }
            }
        }
    }
    Region {
        x0,
        y0,
        width: rw,
        height: rh,
    }
}

// `extend_unoccupied_codes` leaves occupied pixels out with 512.
const _: () = assert!(NOT_MEMBER == 512);

/// The codes of the image rectangle `x0..x0+rw, y0..y0+rh` into `out` (row-major), with
/// [`NOT_MEMBER`] for its occupied pixels. One pass, written without branches so that it
/// vectorises; `out` is written, not first cleared.
fn unoccupied_codes(
    probability: &[f32],
    width: usize,
    x0: i64,
    y0: i64,
    rw: usize,
    rh: usize,
    out: &mut Vec<u16>,
) {
    out.clear();
    out.reserve(rw * rh);
    let row_start = |ry: usize| (y0 as usize + ry) * width + x0 as usize;
    for ry in 0..rh {
        if ry + PREFETCH_ROWS < rh {
            prefetch(&probability[row_start(ry + PREFETCH_ROWS)..][..rw]);
        }
        extend_unoccupied_codes(&probability[row_start(ry)..][..rw], out);
    }
}

/// How many rows ahead [`unoccupied_codes`] asks for the map's cache lines: a region's rows
/// lie a map row apart, too far for the hardware prefetchers, and the map has usually left
/// the cache since the pass that found its runs.
const PREFETCH_ROWS: usize = 8;

/// Asks the CPU to bring the cache lines of `values` into the cache (a hint only: no effect
/// on any result).
#[inline]
fn prefetch(values: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        const PER_LINE: usize = 64 / std::mem::size_of::<f32>();
        for chunk in values.chunks(PER_LINE) {
            // SAFETY: SSE is part of x86-64, and a prefetch reads nothing (any address is
            // allowed; these are inside `values`).
            unsafe { _mm_prefetch::<_MM_HINT_T0>(chunk.as_ptr().cast()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}

/// The unoccupied pixels around a track's predicted box: evidence that it is not there.
#[allow(clippy::too_many_arguments)]
fn absence_measurement(
    config: &OccupancyConfig,
    track: &Track,
    probability: &[f32],
    width: usize,
    height: usize,
    local: &mut Vec<u16>,
) -> Region {
    let b = PixelBox::snap(track.mean[0], track.mean[1], track.mean[2], track.mean[3]);
    let m = i64::from(config.absence_margin_px);
    let x0 = (b.x1 - m).clamp(0, width as i64);
    let y0 = (b.y1 - m).clamp(0, height as i64);
    let x1 = (b.x2 + m).clamp(0, width as i64);
    let y1 = (b.y2 + m).clamp(0, height as i64);
    let (rw, rh) = ((x1 - x0) as usize, (y1 - y0) as usize);
    unoccupied_codes(probability, width, x0, y0, rw, rh, local);
    Region {
        x0,
        y0,
        width: rw,
        height: rh,
    }
}

/// The guide of a track's proposal: its cluster's bounding box, cut to the reach of the
/// prediction (the predicted box grown by [`REACH_SIGMAS`] standard deviations of its edges),
/// as (cx, cy, w, h); None when they do not meet.
fn guide_box(c: &Cluster, track: &Track) -> Option<[f64; 4]> {
    let sd = |i: usize| track.cov[i][i].sqrt();
    let (px1, py1, px2, py2) = corners(&track.mean);
    let reach_x = REACH_SIGMAS * (sd(0) + sd(2) / 2.0);
    let reach_y = REACH_SIGMAS * (sd(1) + sd(3) / 2.0);
    let x1 = f64::from(c.x1).max(px1 - reach_x);
    let y1 = f64::from(c.y1).max(py1 - reach_y);
    let x2 = f64::from(c.x2).min(px2 + reach_x);
    let y2 = f64::from(c.y2).min(py2 + reach_y);
    (x2 - x1 >= 1.0 && y2 - y1 >= 1.0).then(|| [(x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1])
}

/// The motion prior is heavy-tailed: with probability ε a box does not
/// follow the constant-velocity model but lands anywhere within about [`JUMP_SPREAD`] of its
/// size around the prediction (a track that spanned two objects that parted, an object whose
/// visible part changed faster than the model expects). Only guided particles reach there;
/// unguided ones lie near the prediction, where the jump's density is negligible. The refit
/// stays the Gaussian one (treating a jump as a restart of the rates made tracks worse).
/// ε = 0.02: ln(ε / (1 − ε)) and ln(1 − ε).
const JUMP_LOG_ODDS: f64 = -3.891_820_298_110_627;
const JUMP_LN_STAY: f64 = -0.020_202_707_317_519_466;
/// Standard deviation of the jump component, as a share of the box's width or height.
const JUMP_SPREAD: f64 = 0.5;

/// Spread of the cluster-guided half of the proposal, relative to the box's width (for the
/// centre's x and the width) or height (centre's y, height), plus 1 px.
const GUIDE_SPREAD: f64 = 0.05;

/// log N(x; mean, L Lᵀ) up to the constant shared by every particle of one update.
/// `l_inv_diag` holds 1 / l[i][i].
fn log_gauss4(
    x: &[f64; 4],
    mean: &[f64; 4],
    l: &[[f64; 4]; 4],
    l_inv_diag: &[f64; 4],
    log_det_l: f64,
) -> f64 {
    let mut y = [0.0; 4];
    let mut q = 0.0;
    for i in 0..4 {
        let mut r = x[i] - mean[i];
        for j in 0..i {
            r -= l[i][j] * y[j];
        }
        y[i] = r * l_inv_diag[i];
        q += y[i] * y[i];
    }
    -0.5 * q - log_det_l
}

/// out = mean + L z, L lower triangular.
#[inline]
fn lower_times(out: &mut [f64; 4], mean: &[f64; 4], l: &[[f64; 4]; 4], z: &[f64; 4]) {
    for i in 0..4 {
        let mut v = mean[i];
        for j in 0..=i {
            v += l[i][j] * z[j];
        }
        out[i] = v;
    }
}

// Particle update of one track.
//
// The likelihood depends on the box (cx, cy, w, h) only, so particles are drawn in box space
// from the predicted box marginal, and the posterior of the rates follows from the prior's
// Gaussian conditional p(rates | box), which the pixels do not change: with the weighted
// particles' box mean m and covariance S, and K = P_xb P_bb⁻¹,
// mean = x̂ + K (m − b̂), cov = P − K P_bx + K S Kᵀ. (Refitting all eight dimensions to the
// particles directly would read the rates off the one or two particles a sharp likelihood
// keeps, which is noise.)

/// First half of the particle update: draws the box hypotheses into `scratch` (`particles`,
/// their snapped `boxes`, and in `gains` log prior − log proposal) and returns the Cholesky
/// factor of the predicted box covariance.
fn draw_particles(
    config: &OccupancyConfig,
    track: &Track,
    guide: Option<[f64; 4]>,
    zig: &Ziggurat,
    rng: &mut Rng,
    scratch: &mut Scratch,
) -> [[f64; 4]; 4] {
    let n = config.particles;
    let mut p_bb = [[0.0; 4]; 4];
    for (i, row) in p_bb.iter_mut().enumerate() {
        row.copy_from_slice(&track.cov[i][..4]);
    }
    let l = cholesky4(&p_bb);
    let log_det_l: f64 = (0..4).map(|i| l[i][i].ln()).sum();
    // The proposal: the prediction, and — when a cluster was associated — half the particles
    // around the cluster's box too, so that an object that moved further than the prediction
    // expects is still found. Importance weights (likelihood × prior / proposal) keep the
    // estimate of the posterior and of the likelihood ratio unbiased.
    // Relative to the box's size in every dimension (the centre's spread follows the box's
    // extent along its axis, not its distance from the image origin).
    let guide_sd = guide.map(|g| {
        let (sw, sh) = (
            GUIDE_SPREAD * g[2].abs() + 1.0,
            GUIDE_SPREAD * g[3].abs() + 1.0,
        );
        [sw, sh, sw, sh]
    });
    // Per-update constants of the two proposal densities (log N up to the shared constant).
    let l_inv_diag = [1.0 / l[0][0], 1.0 / l[1][1], 1.0 / l[2][2], 1.0 / l[3][3]];
    let guide_inv_sd = guide_sd.map(|sd| sd.map(|v| 1.0 / v));
    let log_det_guide: f64 = guide_sd.map_or(0.0, |sd| sd.iter().map(|v| v.ln()).sum());
    let prior_mean = [track.mean[0], track.mean[1], track.mean[2], track.mean[3]];
    scratch.particles.clear();
    scratch.gains.clear();
    scratch.deltas.clear();
    scratch.boxes.clear();
    // The jump component of the prior: centred on the prediction, each edge free to move by
    // about JUMP_SPREAD of the box's size.
    let jump_sd = {
        let (w, h) = (track.mean[2].abs(), track.mean[3].abs());
        let sizes = [w, h, w, h];
        let mut sd = [0.0; 4];
        for i in 0..4 {
            sd[i] = (p_bb[i][i] + (JUMP_SPREAD * sizes[i]).powi(2)).sqrt();
        }
        sd
    };
    let jump_inv_sd = jump_sd.map(|v| 1.0 / v);
    let log_det_jump: f64 = jump_sd.iter().map(|v| v.ln()).sum();
    for k in 0..n {
        let z = [
            zig.sample(rng),
            zig.sample(rng),
            zig.sample(rng),
            zig.sample(rng),
        ];
        let z2 = z[0] * z[0] + z[1] * z[1] + z[2] * z[2] + z[3] * z[3];
        let mut b4 = [0.0; 4];
        // log prior − log proposal, with the proposal the even mixture of prior and guide.
        // The density of the component a particle was drawn from is −|z|²/2 − log det; the
        // other is a triangular (prior) or diagonal (guide) solve.
        // Unguided: every particle is near the prediction, where the jump's density is
        // negligible, and the prior is (1 − ε) times the proposal.
        let mut log_ratio = JUMP_LN_STAY;
        match (guide, guide_sd, guide_inv_sd) {
            (Some(g), Some(sd), Some(inv)) => {
                let (log_prior, log_guide);
                if k % 2 == 1 {
                    for i in 0..4 {
                        b4[i] = g[i] + sd[i] * z[i];
                    }
                    log_guide = -0.5 * z2 - log_det_guide;
                    log_prior = log_gauss4(&b4, &prior_mean, &l, &l_inv_diag, log_det_l);
                } else {
                    lower_times(&mut b4, &prior_mean, &l, &z);
                    log_prior = -0.5 * z2 - log_det_l;
                    let mut q = 0.0;
                    for i in 0..4 {
                        let y = (b4[i] - g[i]) * inv[i];
                        q += y * y;
                    }
                    log_guide = -0.5 * q - log_det_guide;
                }
                // The prior is the mixture (1 − ε) N(prediction) + ε N(jump): with
                // d = ln ε + log_jump − ln(1 − ε) − log_prior,
                // log prior = ln(1 − ε) + log_prior + ln(1 + e^d); and the proposal
                // log(½ e^log_prior + ½ e^log_guide) = log_prior − ln 2 + ln(1 + e^δ), with
                // δ = log_guide − log_prior. The log ratio is then ln(1 − ε) + ln 2 +
                // softplus(d) − softplus(δ), computed for all particles at once below.
                let mut q = 0.0;
                for i in 0..4 {
                    let y = (b4[i] - prior_mean[i]) * jump_inv_sd[i];
                    q += y * y;
                }
                log_ratio = JUMP_LOG_ODDS + (-0.5 * q - log_det_jump) - log_prior;
                scratch.deltas.push(log_guide - log_prior);
            }
            _ => lower_times(&mut b4, &prior_mean, &l, &z),
        }
        scratch
            .boxes
            .push(PixelBox::snap(b4[0], b4[1], b4[2].max(1.0), b4[3].max(1.0)));
        scratch.gains.push(log_ratio);
        scratch.particles.push(b4);
    }
    if guide.is_some() {
        softplus_difference_in_place(
            JUMP_LN_STAY + std::f64::consts::LN_2,
            &mut scratch.gains,
            &scratch.deltas,
        );
    }
    l
}

/// Second half: scores the hypotheses drawn by [`draw_particles`] on the measurement (the
/// hypotheses are known before the pixels are looked at, so the tables keep only what scoring
/// them reads), updates the likelihood ratio and, if `refit`, the track's Gaussian.
#[allow(clippy::too_many_arguments)]
fn score_and_refit(
    config: &OccupancyConfig,
    tables: &LogTables,
    track: &mut Track,
    measurement: &mut Measurement,
    region: Region,
    codes: &[u16],
    refit: bool,
    l: &[[f64; 4]; 4],
    scratch: &mut Scratch,
) {
    let n = config.particles;
    measurement.build_for(
        tables,
        region.x0,
        region.y0,
        region.width,
        region.height,
        codes,
        &scratch.boxes,
    );
    for (g, b) in scratch.gains.iter_mut().zip(&scratch.boxes) {
        *g += measurement.gain(b);
    }
    let max_gain = scratch
        .gains
        .iter()
        .copied()
        .fold(f64::NEG_INFINITY, f64::max);
    // Turn the log-weights into weights in place (the gains are not needed after this).
    for g in &mut scratch.gains {
        *g -= max_gain;
    }
    exp_nonpositive_in_place(&mut scratch.gains);
    let weights = &scratch.gains;
    let weight_sum: f64 = weights.iter().sum();
    // Log of the mean weight over the no-object likelihood: the likelihood-ratio factor.
    let log_factor = max_gain + (weight_sum / n as f64).ln();
    if log_factor.is_finite() {
        track.log_odds =
            (track.log_odds + log_factor).clamp(-config.max_log_odds, config.max_log_odds);
    }
    if !refit || weight_sum.is_nan() || weight_sum <= 0.0 {
        return;
    }
    let mut m = [0.0; 4];
    for (x, w) in scratch.particles.iter().zip(weights) {
        for i in 0..4 {
            m[i] += w * x[i];
        }
    }
    for v in &mut m {
        *v /= weight_sum;
    }
    let mut s = [[0.0; 4]; 4];
    for (x, w) in scratch.particles.iter().zip(weights) {
        for i in 0..4 {
            for j in 0..=i {
                s[i][j] += w * (x[i] - m[i]) * (x[j] - m[j]);
            }
        }
    }
    for i in 0..4 {
        for j in 0..=i {
            s[i][j] /= weight_sum;
            s[j][i] = s[i][j];
        }
        s[i][i] = s[i][i].max(config.position_floor_px.powi(2));
    }
    // K = P_xb P_bb⁻¹, one column of P_bx at a time through the Cholesky factor.
    let mut k = [[0.0; 4]; STATE];
    for (r, row) in k.iter_mut().enumerate() {
        let p_rb = [
            track.cov[r][0],
            track.cov[r][1],
            track.cov[r][2],
            track.cov[r][3],
        ];
        *row = solve4(l, &p_rb);
    }
    let innovation = [
        m[0] - track.mean[0],
        m[1] - track.mean[1],
        m[2] - track.mean[2],
        m[3] - track.mean[3],
    ];
    let mut mean = track.mean;
    for r in 0..STATE {
        mean[r] += (0..4).map(|j| k[r][j] * innovation[j]).sum::<f64>();
    }
    // cov = P − K P_bx + K S Kᵀ.
    let mut cov = track.cov;
    for r in 0..STATE {
        for c in 0..STATE {
            let kp: f64 = (0..4).map(|j| k[r][j] * track.cov[j][c]).sum();
            let ksk: f64 = (0..4)
                .map(|a| k[r][a] * (0..4).map(|b| s[a][b] * k[c][b]).sum::<f64>())
                .sum();
            cov[r][c] = track.cov[r][c] - kp + ksk;
        }
    }
    for r in 0..STATE {
        for c in 0..r {
            let v = 0.5 * (cov[r][c] + cov[c][r]);
            cov[r][c] = v;
            cov[c][r] = v;
        }
    }
    for i in 4..STATE {
        cov[i][i] = cov[i][i].max(config.rate_floor_px_s.powi(2));
    }
    mean[2] = mean[2].max(1.0);
    mean[3] = mean[3].max(1.0);
    track.mean = mean;
    track.cov = cov;
}

/// Cholesky factor of a 4 × 4 covariance (with jitter if rounding made it indefinite).
fn cholesky4(a: &[[f64; 4]; 4]) -> [[f64; 4]; 4] {
    let mut full = [[0.0; STATE]; STATE];
    for i in 0..STATE {
        full[i][i] = 1.0;
    }
    for i in 0..4 {
        full[i][..4].copy_from_slice(&a[i]);
    }
    let l = cholesky(&full);
    let mut out = [[0.0; 4]; 4];
    for i in 0..4 {
        out[i].copy_from_slice(&l[i][..4]);
    }
    out
}

/// Solves (L Lᵀ) x = b.
fn solve4(l: &[[f64; 4]; 4], b: &[f64; 4]) -> [f64; 4] {
    let mut y = [0.0; 4];
    for i in 0..4 {
        y[i] = (b[i] - (0..i).map(|j| l[i][j] * y[j]).sum::<f64>()) / l[i][i];
    }
    let mut x = [0.0; 4];
    for i in (0..4).rev() {
        x[i] = (y[i] - (i + 1..4).map(|j| l[j][i] * x[j]).sum::<f64>()) / l[i][i];
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 200 × 120 map: background p = 0.05, the given boxes at p = 0.95, and optional patches
    /// of p in [0.45, 0.55] (uncertain).
    fn scene(
        boxes: &[(f64, f64, f64, f64)],
        uncertain: &[(usize, usize, usize, usize)],
    ) -> OccupancyMap {
        let (w, h) = (200usize, 120usize);
        let mut p = vec![0.05f32; w * h];
        for &(x1, y1, x2, y2) in boxes {
            for y in (y1.max(0.0) as usize)..(y2.min(h as f64) as usize) {
                for x in (x1.max(0.0) as usize)..(x2.min(w as f64) as usize) {
                    p[y * w + x] = 0.95;
                }
            }
        }
        let mut rng = Rng::seed_from_u64(boxes.len() as u64 * 31 + uncertain.len() as u64);
        for &(x1, y1, x2, y2) in uncertain {
            for y in y1..y2 {
                for x in x1..x2 {
                    p[y * w + x] = rng.uniform_in(0.45, 0.55) as f32;
                }
            }
        }
        OccupancyMap::new(w, h, p).unwrap()
    }

    fn tracker() -> OccupancyTracker {
        OccupancyTracker::new(OccupancyConfig {
            particles: 200,
            ..OccupancyConfig::default()
        })
        .unwrap()
    }

    #[test]
    fn follows_a_moving_box_with_one_id() {
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(1);
        let mut ids = std::collections::BTreeSet::new();
        for k in 0..30 {
            let x = 20.0 + 3.0 * k as f64;
            let out = t.step(&scene(&[(x, 40.0, x + 30.0, 70.0)], &[]), 0.1, &mut rng);
            if k >= 3 {
                assert_eq!(out.tracks.len(), 1, "frame {k}: {:?}", out.tracks);
                let track = &out.tracks[0];
                ids.insert(track.id);
                assert!(
                    (track.cx - (x + 15.0)).abs() < 2.0,
                    "frame {k}: cx {} vs {}",
                    track.cx,
                    x + 15.0
                );
                // The σ = 1 px footprint makes the best box about a pixel smaller on each side
                // than a sharp-edged object (docs/OCCUPANCY.md).
                if k >= 8 {
                    assert!(
                        (track.w - 28.0).abs() < 3.0 && (track.h - 28.0).abs() < 3.0,
                        "frame {k}: w {} h {}",
                        track.w,
                        track.h
                    );
                }
            }
            if k >= 15 {
                let track = &out.tracks[0];
                assert!((track.vx - 30.0).abs() < 15.0, "frame {k}: vx {}", track.vx);
            }
        }
        assert_eq!(ids.len(), 1);
    }

    #[test]
    fn an_object_that_appears_touching_a_tracked_one_gets_its_own_track() {
        // A is tracked alone; then B appears flush against its right side, so the two form one
        // cluster from B's first frame on. B must get a track of its own (from the part of the
        // cluster A's box does not explain), and A's track must stay on A. (A's box still
        // overhangs B: docs/OCCUPANCY.md, known limits.)
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(4);
        let a = (40.0, 40.0, 80.0, 80.0);
        for _ in 0..6 {
            t.step(&scene(&[a], &[]), 0.1, &mut rng);
        }
        let a_id = t.step(&scene(&[a], &[]), 0.1, &mut rng).tracks[0].id;
        let b = (80.0, 45.0, 112.0, 75.0);
        let inside = |track: &TrackReport, (x1, y1, x2, y2): (f64, f64, f64, f64)| {
            (x1..x2).contains(&track.cx) && (y1..y2).contains(&track.cy)
        };
        for k in 0..6 {
            let out = t.step(&scene(&[a, b], &[]), 0.1, &mut rng);
            if k == 0 {
                continue;
            }
            assert_eq!(out.tracks.len(), 2, "frame {k}: {:?}", out.tracks);
            let track_a = out
                .tracks
                .iter()
                .find(|x| x.id == a_id)
                .expect("A keeps its id");
            let track_b = out.tracks.iter().find(|x| x.id != a_id).unwrap();
            assert!(inside(track_a, a), "frame {k}: A {track_a:?}");
            assert!(inside(track_b, b), "frame {k}: B {track_b:?}");
            let (bx1, by1, bx2, by2) = b;
            let b_iou = box_iou(
                (
                    track_b.cx - track_b.w / 2.0,
                    track_b.cy - track_b.h / 2.0,
                    track_b.cx + track_b.w / 2.0,
                    track_b.cy + track_b.h / 2.0,
                ),
                (bx1, by1, bx2, by2),
            );
            assert!(b_iou > 0.4, "frame {k}: B IoU {b_iou}");
        }
    }

    #[test]
    fn an_uncertain_region_confirms_nothing_and_kills_slowly() {
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(2);
        // A 40 × 40 patch of p = 0.5 for 20 frames: tracks may start there, none is reported.
        for _ in 0..20 {
            let out = t.step(&scene(&[], &[(100, 30, 140, 70)]), 0.1, &mut rng);
            assert!(out.tracks.is_empty(), "{:?}", out.tracks);
        }
        // A confirmed track whose object turns uncertain keeps being reported for a while.
        let mut t = tracker();
        for _ in 0..10 {
            t.step(&scene(&[(40.0, 40.0, 80.0, 80.0)], &[]), 0.1, &mut rng);
        }
        let mut reported = 0;
        for _ in 0..10 {
            // The network loses confidence over and around the object.
            let out = t.step(&scene(&[], &[(32, 32, 88, 88)]), 0.1, &mut rng);
            reported += usize::from(!out.tracks.is_empty());
        }
        assert!(
            reported >= 8,
            "reported in {reported} of 10 uncertain frames"
        );
        // The same object simply vanishing (certain background) ends it fast.
        let mut t = tracker();
        for _ in 0..10 {
            t.step(&scene(&[(40.0, 40.0, 80.0, 80.0)], &[]), 0.1, &mut rng);
        }
        let out = t.step(&scene(&[], &[]), 0.1, &mut rng);
        let out2 = t.step(&scene(&[], &[]), 0.1, &mut rng);
        assert!(out.tracks.is_empty() || out2.tracks.is_empty());
    }

    #[test]
    fn same_inputs_and_seed_give_identical_tracks() {
        let run = |seed| {
            let mut t = tracker();
            let mut rng = Rng::seed_from_u64(seed);
            (0..10)
                .map(|k| {
                    let x = 10.0 + 5.0 * k as f64;
                    t.step(
                        &scene(
                            &[(x, 20.0, x + 25.0, 50.0), (150.0, 60.0, 180.0, 100.0)],
                            &[],
                        ),
                        0.1,
                        &mut rng,
                    )
                    .tracks
                })
                .collect::<Vec<_>>()
        };
        assert_eq!(run(5), run(5));
        assert_ne!(run(5), run(6));
    }

    #[test]
    fn existence_ratio_rises_on_evidence_and_falls_on_absence() {
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(3);
        t.step(&scene(&[(40.0, 40.0, 80.0, 80.0)], &[]), 0.1, &mut rng);
        let born = t.existence()[0].1;
        assert!(
            (born - t.config().birth_existence).abs() < 1e-12,
            "a birth is not its own evidence"
        );
        t.step(&scene(&[(40.0, 40.0, 80.0, 80.0)], &[]), 0.1, &mut rng);
        let seen = t.existence()[0].1;
        assert!(seen > 0.99, "{seen}");
        t.step(&scene(&[], &[]), 0.1, &mut rng);
        let missed = t.existence().first().map_or(0.0, |e| e.1);
        assert!(missed < seen);
    }

    #[test]
    fn a_non_finite_covariance_cannot_hang_the_factorisation() {
        let mut a = [[0.0; STATE]; STATE];
        a[3][3] = f64::NAN;
        let l = cholesky(&a);
        assert!(l.iter().flatten().all(|v| v.is_finite()));
    }

    #[test]
    fn invalid_configs_are_rejected() {
        assert!(OccupancyTracker::new(OccupancyConfig {
            particles: 0,
            ..Default::default()
        })
        .is_err());
        assert!(OccupancyTracker::new(OccupancyConfig {
            survival: 1.5,
            ..Default::default()
        })
        .is_err());
        let pixel = PixelModel {
            p_true_positive: 0.1,
            ..PixelModel::default()
        };
        assert!(OccupancyTracker::new(OccupancyConfig {
            pixel,
            ..Default::default()
        })
        .is_err());
    }
}

#[cfg(test)]
mod properties {
    use super::*;
    use crate::core::rng::Rng;
    use proptest::prelude::{any, prop_assert, prop_oneof, proptest, Just, ProptestConfig};

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]
        /// Whatever the maps and time steps: finite outputs, existence in [0, 1], ids unique in a
        /// frame and never handed out twice.
        #[test]
        fn outputs_stay_sane_on_arbitrary_maps(seed in any::<u64>(), frames in 1usize..8,
                                               dts in proptest::collection::vec(prop_oneof![Just(0.0), 0.001f64..2.0, Just(1e6)], 8)) {
            let mut scene = Rng::seed_from_u64(seed);
            let (w, h) = (40 + scene.below(60) as usize, 30 + scene.below(40) as usize);
            let config = OccupancyConfig { particles: 40, min_birth_pixels: 5, ..OccupancyConfig::default() };
            let mut tracker = OccupancyTracker::new(config).unwrap();
            let mut rng = Rng::seed_from_u64(seed ^ 1);
            let mut seen_ids = std::collections::BTreeSet::new();
            let mut last_max_id = 0;
            for k in 0..frames {
                // Random blobs of high, low and uncertain probability over a noisy background.
                let mut p: Vec<f32> = (0..w * h).map(|_| scene.uniform() as f32 * 0.3).collect();
                for _ in 0..scene.below(4) {
                    let (x0, y0) = (scene.below(w as u64) as usize, scene.below(h as u64) as usize);
                    let (bw, bh) = (1 + scene.below(20) as usize, 1 + scene.below(15) as usize);
                    let value = [0.95f32, 0.5, 0.55, 1.0][scene.below(4) as usize];
                    for y in y0..(y0 + bh).min(h) {
                        for x in x0..(x0 + bw).min(w) {
                            p[y * w + x] = value;
                        }
                    }
                }
                let map = OccupancyMap::new(w, h, p).unwrap();
                let out = tracker.step(&map, dts[k], &mut rng);
                let mut ids = std::collections::BTreeSet::new();
                for t in &out.tracks {
                    prop_assert!(ids.insert(t.id), "id {} twice in one frame", t.id);
                    prop_assert!((0.0..=1.0).contains(&t.existence));
                    for v in [t.cx, t.cy, t.w, t.h, t.vx, t.vy] {
                        prop_assert!(v.is_finite());
                    }
                    prop_assert!(t.box_covariance.iter().flatten().all(|v| v.is_finite()));
                    prop_assert!(t.w >= 0.0 && t.h >= 0.0);
                }
                for (id, existence) in tracker.existence() {
                    prop_assert!((0.0..=1.0).contains(&existence));
                    if !seen_ids.contains(&id) {
                        prop_assert!(id > last_max_id, "id {id} reused");
                        seen_ids.insert(id);
                        last_max_id = last_max_id.max(id);
                    }
                }
            }
        }
    }
}
