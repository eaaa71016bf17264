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
//!
//! Each stage has its file: steps 1–2 [`super::cluster`]; 3 [`super::motion`]; 4
//! [`super::association`]; 5 [`super::particles`] (the hypotheses, their weights, the refit)
//! on the pixels of [`super::region`]; 6 [`super::lifecycle`]. What persists between steps is
//! [`OccupancyState`] ([`super::state`]); this file holds the settings, the step that runs the
//! stages in order, and the reports.

use thiserror::Error;

use super::association::Association;
use super::cluster::{cluster_runs, find_runs, Run};
use super::lifecycle::{births, prune};
use super::likelihood::{LogTables, Measurement, ModelError, PixelBox, PixelModel};
use super::map::OccupancyMap;
pub use super::motion::STATE;
use super::motion::{corners, pin_to_image, pixel_box, predict};
use super::normal::Ziggurat;
use super::particles::Particles;
use super::region::{
    cluster_bounds, extent, extent_box, guide_box, shared_guide_box, ClusterEvidence, PixelSet,
};
pub use super::state::{InvalidState, OccupancyState, TrackState};
use crate::core::calibration::{logit, sigmoid};
use crate::core::rng::Rng;

/// How far beyond its box, as a share of its width and height on each side, a track's
/// reported extent looks for the occupied pixels it explains ([`super::region::extent_box`]):
/// the likelihood's best box for an elliptical blob is the box inside it, about 1/√2 of its
/// width and height, so the blob's edge lies up to ≈ 21 % of the box's size beyond it.
const EXTENT_GROW: f64 = 0.25;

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
    /// How many independent pixels one frame's evidence about a track's existence counts as
    /// at most, per box hypothesis: each hypothesis' pixel log likelihood ratio is scaled by
    /// min(1, evidence_pixels / its area) in the existence test (`particles::capped_log_factor`).
    /// 0 leaves it unscaled (the paper's product over pixels).
    pub evidence_pixels: f64,
    /// Bound on |log likelihood ratio|, so that certainty can always be revised; at most
    /// [`MAX_LOG_ODDS`].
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
            evidence_pixels: 16.0,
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

/// The largest `max_log_odds`: existence 1 − 1.0e-9 and its complement are as close to 1 and 0
/// as [`crate::core::calibration::logit`] resolves, and within this bound the existence update
/// never reaches them.
pub const MAX_LOG_ODDS: f64 = 20.7;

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
        if !(self.evidence_pixels >= 0.0 && self.evidence_pixels.is_finite()) {
            return Err(ConfigError::Range {
                name: "evidence_pixels",
                expected: "zero or positive and finite",
                value: self.evidence_pixels,
            });
        }
        positive("acceleration_std_fraction", self.acceleration_std_fraction)?;
        positive("birth_rate_std_px_s", self.birth_rate_std_px_s)?;
        positive("position_floor_px", self.position_floor_px)?;
        positive("rate_floor_px_s", self.rate_floor_px_s)?;
        positive("min_size_px", self.min_size_px)?;
        positive("min_residual_side_px", self.min_residual_side_px)?;
        if self.max_log_odds > MAX_LOG_ODDS {
            return Err(ConfigError::Range {
                name: "max_log_odds",
                expected: "at most 20.7",
                value: self.max_log_odds,
            });
        }
        // A new track's odds lie within the bound like every other track's.
        if logit(self.birth_existence).abs() > self.max_log_odds {
            return Err(ConfigError::Range {
                name: "birth_existence",
                expected: "a probability whose log odds lie within ±max_log_odds",
                value: self.birth_existence,
            });
        }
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

/// What every stage of one step reads: the settings, the tables derived from them, and the map.
pub(super) struct StepContext<'a> {
    pub config: &'a OccupancyConfig,
    pub tables: &'a LogTables,
    pub normal: &'a Ziggurat,
    pub map: &'a OccupancyMap,
}

/// Reused per-frame buffers: they hold nothing from one step to the next, so they are not part
/// of the state.
#[derive(Debug, Default)]
struct Scratch {
    runs: Vec<Run>,
    particles: Particles,
    pixels: PixelSet,
    measurement: Measurement,
    /// The other tracks' predicted boxes, for the track being updated.
    others: Vec<PixelBox>,
    /// Occupied runs of a taken cluster that no track's box covers.
    residual: Vec<Run>,
    /// Per matched track of this step (by id), what can be seen of its object.
    extents: Vec<(u64, PixelBox)>,
}

/// The occupancy tracker of one session and class.
#[derive(Debug)]
pub struct OccupancyTracker {
    config: OccupancyConfig,
    /// The pixel likelihood's tables and the normal sampler: fixed by `config`.
    tables: LogTables,
    normal: Ziggurat,
    /// Everything a step changes.
    state: OccupancyState,
    scratch: Scratch,
}

impl OccupancyTracker {
    pub fn new(config: OccupancyConfig) -> Result<Self, ConfigError> {
        config.validate()?;
        Ok(Self::with_state(config, OccupancyState::default()))
    }

    /// A tracker that continues from `state` (see [`OccupancyTracker::state`]).
    pub fn from_state(
        config: OccupancyConfig,
        state: OccupancyState,
    ) -> Result<Self, InvalidState> {
        config.validate()?;
        state.validate()?;
        Ok(Self::with_state(config, state))
    }

    fn with_state(config: OccupancyConfig, state: OccupancyState) -> Self {
        OccupancyTracker {
            tables: LogTables::new(&config.pixel),
            normal: Ziggurat::new(),
            config,
            state,
            scratch: Scratch::default(),
        }
    }

    pub fn config(&self) -> &OccupancyConfig {
        &self.config
    }

    /// What the tracker carries to the next step: with the caller's generator, all that
    /// [`OccupancyTracker::from_state`] needs to continue exactly.
    pub fn state(&self) -> &OccupancyState {
        &self.state
    }

    /// Advances by one map taken `dt_s` seconds after the previous one.
    pub fn step(&mut self, map: &OccupancyMap, dt_s: f64, rng: &mut Rng) -> OccupancyOutput {
        let (width, height) = (map.width(), map.height());
        let dt_s = if dt_s.is_finite() && dt_s > 0.0 {
            dt_s
        } else {
            0.0
        };
        let config = &self.config;
        let frame = StepContext {
            config,
            tables: &self.tables,
            normal: &self.normal,
            map,
        };
        let scratch = &mut self.scratch;
        let state = &mut self.state;

        find_runs(map.probabilities(), width, &mut scratch.runs);
        let clusters = cluster_runs(&scratch.runs, config.gap_px);
        for track in &mut state.tracks {
            predict(config, track, dt_s);
        }
        let association = Association::greedy(config, &state.tracks, &clusters);

        scratch.extents.clear();
        let predicted: Vec<PixelBox> = state.tracks.iter().map(|t| pixel_box(&t.mean)).collect();
        for (t, track) in state.tracks.iter_mut().enumerate() {
            let cluster = association.cluster_of[t];
            // The cluster guides the proposal when this track is the only one explaining it:
            // the part of the cluster's box within reach of the prediction (so that a neighbour
            // that joined the cluster far from the prediction does not pull the box over it,
            // while an object that shrank, grew or left a merged track's other half is found).
            scratch.others.clear();
            scratch.others.extend(
                predicted
                    .iter()
                    .enumerate()
                    .filter(|&(o, _)| o != t)
                    .map(|(_, b)| *b),
            );
            let guide = cluster.and_then(|c| {
                if association.users[c] == 1 {
                    guide_box(cluster_bounds(&clusters[c]), track)
                } else {
                    shared_guide_box(&clusters[c], track, &scratch.others)
                }
            });
            scratch.particles.draw(&frame, track, guide, rng);
            match cluster {
                Some(c) => {
                    let evidence = ClusterEvidence {
                        cluster: &clusters[c],
                        others: &scratch.others,
                        particles: extent(&scratch.particles.pixel_boxes),
                    };
                    scratch.pixels.cluster(&frame, track, evidence);
                }
                None => {
                    scratch
                        .pixels
                        .absence(&frame, track, extent(&scratch.particles.pixel_boxes))
                }
            }
            scratch.particles.score_and_refit(
                &frame,
                track,
                &scratch.pixels,
                &mut scratch.measurement,
                cluster.is_some(),
            );
            pin_to_image(track, width, height);
            if let Some(c) = cluster {
                if let Some(e) = extent_box(&clusters[c], track, &scratch.others, EXTENT_GROW) {
                    scratch.extents.push((track.id, e));
                }
            }
            track.age += 1;
        }

        births(
            config,
            state,
            &clusters,
            &association.taken,
            &mut scratch.residual,
        );
        prune(config, &mut state.tracks, width, height);
        OccupancyOutput {
            tracks: self.report(width, height),
        }
    }

    /// Confirmed tracks, boxes clipped to the image (what can be seen of the object).
    fn report(&self, width: usize, height: usize) -> Vec<TrackReport> {
        self.state
            .tracks
            .iter()
            .filter(|t| sigmoid(t.log_odds) >= self.config.report_existence)
            .map(|t| {
                let mut box_covariance = [[0.0; 4]; 4];
                for (i, row) in box_covariance.iter_mut().enumerate() {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v = t.cov[(i, j)];
                    }
                }
                let b = match self.scratch.extents.iter().find(|(id, _)| *id == t.id) {
                    Some((_, e)) => crate::core::geometry::BoxXyxy {
                        x1: e.x1 as f64,
                        y1: e.y1 as f64,
                        x2: e.x2 as f64,
                        y2: e.y2 as f64,
                    },
                    None => corners(&t.mean),
                };
                let (x1, x2) = (b.x1.clamp(0.0, width as f64), b.x2.clamp(0.0, width as f64));
                let (y1, y2) = (
                    b.y1.clamp(0.0, height as f64),
                    b.y2.clamp(0.0, height as f64),
                );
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
        self.state
            .tracks
            .iter()
            .map(|t| (t.id, sigmoid(t.log_odds)))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::geometry::BoxXyxy;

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
            let b_iou = iou_with(track_b, b);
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

    /// A 240 × 120 map: background p = 0.03, and each (cx, cy, rx, ry, p) an ellipse of p.
    fn ellipses(objects: &[(f64, f64, f64, f64, f32)]) -> OccupancyMap {
        let (w, h) = (240usize, 120usize);
        let mut p = vec![0.03f32; w * h];
        for &(cx, cy, rx, ry, level) in objects {
            for y in 0..h {
                for x in 0..w {
                    let (dx, dy) = ((x as f64 + 0.5 - cx) / rx, (y as f64 + 0.5 - cy) / ry);
                    if dx * dx + dy * dy <= 1.0 {
                        p[y * w + x] = p[y * w + x].max(level);
                    }
                }
            }
        }
        OccupancyMap::new(w, h, p).unwrap()
    }

    fn iou_with(track: &TrackReport, (x1, y1, x2, y2): (f64, f64, f64, f64)) -> f64 {
        crate::core::geometry::iou(
            &BoxXyxy {
                x1: track.cx - track.w / 2.0,
                y1: track.cy - track.h / 2.0,
                x2: track.cx + track.w / 2.0,
                y2: track.cy + track.h / 2.0,
            },
            &BoxXyxy { x1, y1, x2, y2 },
        )
    }

    #[test]
    fn one_uncertain_frame_neither_ends_a_track_nor_changes_its_id() {
        // A large object (4,700 pixels) whose pixels fall to p ≈ 0.47 for one frame: the
        // network is unsure, not sure it is gone. Counted pixel by pixel, that frame is
        // hundreds of nats of evidence of absence; counted as `evidence_pixels`, a few.
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(8);
        let object =
            |k: usize, level: f32| ellipses(&[(60.0 + 2.0 * k as f64, 60.0, 50.0, 30.0, level)]);
        let mut id = None;
        for k in 0..30 {
            let level = if k == 12 || k == 20 { 0.47 } else { 0.9 };
            let out = t.step(&object(k, level), 0.1, &mut rng);
            if k >= 2 {
                assert_eq!(out.tracks.len(), 1, "frame {k}: {:?}", out.tracks);
                let track = &out.tracks[0];
                assert_eq!(*id.get_or_insert(track.id), track.id, "frame {k}");
                // Lowered a little by the uncertain frame (from logit(0.98) by about 2 nats),
                // and back up on the next one.
                let floor = if level < 0.5 { 0.6 } else { 0.9 };
                assert!(track.existence > floor, "frame {k}: {}", track.existence);
            }
        }
    }

    #[test]
    fn the_reported_box_of_a_round_blob_is_its_extent() {
        // The likelihood's best box for an ellipse lies inside it (it pays for the empty
        // corners); the reported box is the extent of the pixels the track explains, even for
        // a weak object (p = 0.6, u = 0.8).
        for level in [0.9f32, 0.65] {
            let mut t = tracker();
            let mut rng = Rng::seed_from_u64(9);
            for k in 0..12 {
                let cx = 80.0 + 3.0 * k as f64;
                let out = t.step(&ellipses(&[(cx, 60.0, 40.0, 25.0, level)]), 0.1, &mut rng);
                // A weak object's frames are weak evidence: it is confirmed a few frames late.
                if k >= 6 {
                    assert_eq!(
                        out.tracks.len(),
                        1,
                        "p {level}, frame {k}: {:?}",
                        out.tracks
                    );
                    let bounds = (cx - 40.0, 35.0, cx + 40.0, 85.0);
                    let iou = iou_with(&out.tracks[0], bounds);
                    assert!(
                        iou > 0.85,
                        "p {level}, frame {k}: IoU {iou} {:?}",
                        out.tracks
                    );
                }
            }
        }
    }

    #[test]
    fn an_object_entering_through_the_border_is_tracked_by_what_is_in_view() {
        // Entering from the left at 6 px a frame: the part in view grows. The pixels say
        // nothing of the part outside, and the box must not drift into it.
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(10);
        for k in 0..25 {
            let right = 12.0 + 6.0 * k as f64;
            let out = t.step(
                &scene(&[(right - 60.0, 40.0, right, 80.0)], &[]),
                0.1,
                &mut rng,
            );
            if k >= 3 {
                assert_eq!(out.tracks.len(), 1, "frame {k}: {:?}", out.tracks);
                let seen = ((right - 60.0).max(0.0), 40.0, right, 80.0);
                let iou = iou_with(&out.tracks[0], seen);
                assert!(iou > 0.75, "frame {k}: IoU {iou} {:?}", out.tracks);
            }
        }
    }

    #[test]
    fn two_objects_whose_blobs_merge_and_split_keep_their_ids() {
        // Two ellipses on paths that meet: for several frames they form one cluster. Each
        // track explains its own part (the pixels nearer its prediction); neither is ended
        // nor reborn, and after they part each id is on the object it started on.
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(11);
        let at = |k: usize| (40.0 + 7.0 * k as f64, 200.0 - 7.0 * k as f64);
        let mut ids = None;
        for k in 0..24 {
            let (a, b) = at(k);
            let out = t.step(
                &ellipses(&[(a, 55.0, 24.0, 16.0, 0.9), (b, 65.0, 24.0, 16.0, 0.9)]),
                0.1,
                &mut rng,
            );
            if k < 3 {
                continue;
            }
            assert_eq!(out.tracks.len(), 2, "frame {k}: {:?}", out.tracks);
            let nearest = |x: f64| {
                out.tracks
                    .iter()
                    .min_by(|p, q| (p.cx - x).abs().total_cmp(&(q.cx - x).abs()))
                    .unwrap()
                    .id
            };
            let now = (nearest(a), nearest(b));
            let first = *ids.get_or_insert(now);
            if (a - b).abs() > 40.0 {
                assert_eq!(now, first, "frame {k}: {:?}", out.tracks);
            }
        }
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
        // One frame of a certain object: at most `evidence_pixels` readings' worth, ≈ +21 nats.
        let seen = t.existence()[0].1;
        assert!(seen > 0.99, "{seen}");
        t.step(&scene(&[], &[]), 0.1, &mut rng);
        let missed = t.existence().first().map_or(0.0, |e| e.1);
        assert!(missed < seen);
    }

    /// Every number of a step's reports, as bits.
    fn bits(out: &OccupancyOutput) -> Vec<(u64, u32, Vec<u64>)> {
        out.tracks
            .iter()
            .map(|t| {
                let mut v = vec![t.cx, t.cy, t.w, t.h, t.vx, t.vy, t.existence];
                v.extend(t.box_covariance.iter().flatten());
                (t.id, t.age, v.iter().map(|x| x.to_bits()).collect())
            })
            .collect()
    }

    #[test]
    fn a_state_written_and_read_back_continues_exactly() {
        use crate::formats::state::{decode, encode};
        use crate::synth::occupancy::{generate_sequence, SynthConfig};
        let scene = generate_sequence(
            &SynthConfig {
                frames: 40,
                width: 240,
                height: 120,
                noise: 0.3,
                seed: 5,
                objects: 3,
            },
            0,
        );
        let config = OccupancyConfig {
            particles: 100,
            min_birth_pixels: 30,
            ..OccupancyConfig::default()
        };
        let mut first = OccupancyTracker::new(config.clone()).unwrap();
        let mut rng = Rng::seed_from_u64(9);
        let split = 15;
        for map in &scene.maps[..split] {
            first.step(map, 0.1, &mut rng);
        }
        assert!(
            !first.state().tracks().is_empty(),
            "{:?}",
            first.existence()
        );
        // The state and the caller's generator, written and read back.
        let bytes = encode(&(first.state(), &rng)).unwrap();
        let (state, mut rng_read): (OccupancyState, Rng) = decode(&bytes).unwrap();
        assert_eq!(encode(&(&state, &rng_read)).unwrap(), bytes);
        let mut second = OccupancyTracker::from_state(config, state).unwrap();
        let mut reported = 0;
        for map in &scene.maps[split..] {
            let a = first.step(map, 0.1, &mut rng);
            let b = second.step(map, 0.1, &mut rng_read);
            assert_eq!(bits(&a), bits(&b));
            reported += a.tracks.len();
        }
        assert!(reported > 0);
        assert_eq!(
            encode(&(first.state(), &rng)).unwrap(),
            encode(&(second.state(), &rng_read)).unwrap()
        );
    }

    #[test]
    fn states_a_tracker_could_not_have_are_refused() {
        let mut t = tracker();
        let mut rng = Rng::seed_from_u64(3);
        t.step(&scene(&[(40.0, 40.0, 80.0, 80.0)], &[]), 0.1, &mut rng);
        let good = t.state().clone();
        assert_eq!(good.tracks().len(), 1);
        let config = t.config().clone();
        let refused = |edit: &dyn Fn(&mut OccupancyState)| {
            let mut state = good.clone();
            edit(&mut state);
            OccupancyTracker::from_state(config.clone(), state).unwrap_err()
        };
        assert_eq!(
            refused(&|s| s.next_id = 1),
            InvalidState::IdNotIssued { id: 1, next_id: 1 }
        );
        assert_eq!(refused(&|s| s.next_id = 0), InvalidState::NextId(0));
        assert_eq!(
            refused(&|s| {
                let copy = s.tracks[0].clone();
                s.tracks.push(copy);
            }),
            InvalidState::DuplicateId(1)
        );
        assert_eq!(
            refused(&|s| s.tracks[0].cov[(2, 3)] = f64::NAN),
            InvalidState::NonFinite(1)
        );
        assert_eq!(
            refused(&|s| s.tracks[0].cov[(5, 5)] = -1.0),
            InvalidState::NegativeVariance(1)
        );
        let bad_config = OccupancyConfig {
            particles: 0,
            ..config.clone()
        };
        assert!(matches!(
            OccupancyTracker::from_state(bad_config, good.clone()),
            Err(InvalidState::Config(_))
        ));
        assert!(OccupancyTracker::from_state(config, good).is_ok());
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
        // Log odds beyond what the shared logit resolves, and a birth outside the bound.
        assert!(OccupancyTracker::new(OccupancyConfig {
            max_log_odds: 25.0,
            ..Default::default()
        })
        .is_err());
        assert!(OccupancyTracker::new(OccupancyConfig {
            birth_existence: 1e-12,
            ..Default::default()
        })
        .is_err());
        assert!(OccupancyTracker::new(OccupancyConfig {
            max_log_odds: MAX_LOG_ODDS,
            ..Default::default()
        })
        .is_ok());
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
            for &dt in &dts[..frames] {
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
                let out = tracker.step(&map, dt, &mut rng);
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
