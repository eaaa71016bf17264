//! The one path from a frame to tracks: frame input → detector (camera frames) → trackers →
//! track update. `tracker replay` (every format) and the service's sessions both run a
//! [`Pipeline`], so "a session is a replay" holds by construction: the same frames, settings,
//! name and seed give the same updates, bit for bit, from files or over the network.
//!
//! Synchronous and deterministic: no clock, no I/O, no threads. Time is the frames'
//! timestamps; randomness is the seeded generators the pipeline makes from its seed and name
//! ([`crate::core::rng::sequence_seed`]). Detectors are loaded by the shells (files, ONNX
//! Runtime) and handed in as a [`camera::Camera`]; running one is deterministic compute.

pub mod camera;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::core::occupancy::tracker::{self as occupancy, OccupancyState, OccupancyTracker};
use crate::core::particle::tracker::{
    self as particle, Detection, Frame, IdSource, InputError, ParticleState, ParticleTracker,
};
use crate::core::rng::{sequence_seed, Rng};
use crate::core::score_fit::{ScoreFitCheck, ScoreMisfit};
use crate::formats::config::OccupancySettings;
use crate::formats::mot::MotTrackBox;
use crate::formats::particle::{ParticleSettings, Variant};
use crate::wire::convert::{self, FrameContent, FrameInput};
use crate::wire::message::{Mode, TrackUpdate, UncertaintyMap};

use camera::Camera;

/// A pipeline's tracker settings, validated.
#[derive(Clone, Debug, PartialEq)]
pub enum TrackerSettings {
    Particle {
        settings: Box<ParticleSettings>,
        variant: Variant,
        /// Class of boxes that name none.
        default_class: String,
    },
    Occupancy(OccupancySettings),
}

impl TrackerSettings {
    pub fn mode(&self) -> Mode {
        match self {
            TrackerSettings::Particle { .. } => Mode::Particle,
            TrackerSettings::Occupancy(_) => Mode::Occupancy,
        }
    }

    pub fn default_class(&self) -> &str {
        match self {
            TrackerSettings::Particle { default_class, .. } => default_class,
            TrackerSettings::Occupancy(_) => "object",
        }
    }

    /// The calibration a particle pipeline maps scores with, as its config names it
    /// ([`ParticleSettings::calibration_name`]); empty for occupancy.
    pub fn calibration_name(&self) -> String {
        match self {
            TrackerSettings::Particle { settings, .. } => settings.calibration_name(),
            TrackerSettings::Occupancy(_) => String::new(),
        }
    }
}

/// Settings no tracker can run with (an image size below a pixel, say).
#[derive(Debug, Error)]
pub enum ConfigError {
    #[error(transparent)]
    Particle(#[from] particle::ConfigError),
    #[error(transparent)]
    Occupancy(#[from] occupancy::ConfigError),
}

/// Why a validated frame still cannot be taken. A refused frame changes nothing.
#[derive(Debug, Error)]
pub enum StepError {
    #[error("this frame brings class \"{class}\", but a session holds at most {limit} classes")]
    TooManyClasses { class: String, limit: usize },
    #[error(
        "map is {width} × {height}, but this session's maps are {first_width} × {first_height}"
    )]
    MapSize {
        width: usize,
        height: usize,
        first_width: usize,
        first_height: usize,
    },
    #[error("tracker refused the frame: {0}")]
    Input(#[from] InputError),
    #[error("a camera frame, but no detector is attached")]
    NoDetector,
    #[error("detector: {0}")]
    Detector(String),
    #[error("frame of a {got} payload in a {mode:?} pipeline")]
    WrongMode { got: &'static str, mode: Mode },
}

impl StepError {
    pub fn code(&self) -> crate::wire::error::ErrorCode {
        use crate::wire::error::ErrorCode;
        match self {
            StepError::TooManyClasses { .. } => ErrorCode::TooManyClasses,
            StepError::MapSize { .. } => ErrorCode::MapSizeChanged,
            StepError::Input(_) => ErrorCode::InvalidDetection,
            StepError::NoDetector | StepError::Detector(_) | StepError::WrongMode { .. } => {
                ErrorCode::NoDetector
            }
        }
    }
}

/// What a frame produces.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutput {
    pub update: TrackUpdate,
    pub uncertainty: Option<UncertaintyMap>,
    /// Set once, on the frame after which (almost) no box the pipeline has seen could start a
    /// track: the calibration or threshold does not fit the detector's scores.
    pub score_misfit: Option<ScoreMisfit>,
    /// Boxes of this frame left out for having no area.
    pub skipped_boxes: usize,
}

/// One class's particle filter and its generator.
struct ClassFilter {
    class: String,
    tracker: ParticleTracker,
    rng: Rng,
}

enum Trackers {
    Particle {
        settings: Box<ParticleSettings>,
        filters: Vec<ClassFilter>,
        ids: IdSource,
        max_classes: usize,
        /// Every class's boxes against the config's start level ([`ScoreFitCheck`]).
        score_fit: ScoreFitCheck,
    },
    Occupancy {
        tracker: Box<OccupancyTracker>,
        rng: Rng,
        size: Option<(usize, usize)>,
    },
}

/// The pipeline's own counters.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct Counters {
    /// Frames that went through the trackers.
    pub frames: u64,
    /// Boxes left out for having no area, over those frames.
    pub skipped_boxes: u64,
}

/// Everything a pipeline carries from one frame to the next, as data: each tracker's state,
/// its generator's position, the id source, the score-fit tally, the time of the last frame
/// and the counters. Not in it: the settings (the caller keeps them and hands them back to
/// [`Pipeline::from_state`]) and an attached detector (made again by the shell; a box head's
/// dropout generators then restart, so Monte-Carlo passes of camera frames after a restore
/// differ from those of an uninterrupted run).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct PipelineState {
    pub name: String,
    pub seed: u64,
    pub last_timestamp_ns: Option<u64>,
    pub counters: Counters,
    pub trackers: TrackersState,
}

/// The trackers' part of a [`PipelineState`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum TrackersState {
    Particle {
        /// One filter per class, in the order they appeared (the order they step in).
        filters: Vec<FilterState>,
        ids: IdSource,
        score_fit: ScoreFitCheck,
    },
    Occupancy {
        tracker: OccupancyState,
        rng: Rng,
        /// The size of the pipeline's maps, once it has seen one.
        size: Option<(usize, usize)>,
    },
}

/// One class's particle filter as data.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct FilterState {
    pub class: String,
    pub tracker: ParticleState,
    pub rng: Rng,
}

/// A state that does not fit the settings it is read back with.
#[derive(Debug, Error)]
pub enum StateError {
    #[error("the state is of a {state:?} pipeline, the settings are for {settings:?}")]
    Mode { state: Mode, settings: Mode },
    #[error("the state holds {classes} classes, more than the {limit} allowed")]
    TooManyClasses { classes: usize, limit: usize },
    #[error("class \"{class}\": {source}")]
    Particle {
        class: String,
        #[source]
        source: particle::StateFitError,
    },
    #[error(transparent)]
    Occupancy(#[from] occupancy::InvalidState),
    #[error(transparent)]
    Config(#[from] ConfigError),
}

/// One sequence's (or session's) path from frames to tracks.
pub struct Pipeline {
    name: String,
    seed: u64,
    trackers: Trackers,
    last_timestamp_ns: Option<u64>,
    counters: Counters,
    camera: Option<Camera>,
}

impl Pipeline {
    /// The pipeline of sequence or session `name`. A particle pipeline holds one filter per
    /// class (at most `max_classes`), made when the class first appears; the first class's
    /// filter draws from `sequence_seed(seed, name)`, later ones mix in their class name.
    pub fn new(
        name: &str,
        seed: u64,
        settings: &TrackerSettings,
        max_classes: usize,
    ) -> Result<Self, ConfigError> {
        let trackers = match settings {
            TrackerSettings::Particle { settings, .. } => {
                // Each class's filter is made when the class first appears: check now.
                new_filter(settings)?;
                Trackers::Particle {
                    score_fit: ScoreFitCheck::new(&settings.tracker),
                    settings: settings.clone(),
                    filters: Vec::new(),
                    ids: IdSource::new(),
                    max_classes,
                }
            }
            TrackerSettings::Occupancy(o) => Trackers::Occupancy {
                tracker: Box::new(OccupancyTracker::new(o.tracker.clone())?),
                rng: Rng::seed_from_u64(sequence_seed(seed, name)),
                size: None,
            },
        };
        Ok(Pipeline {
            name: name.to_string(),
            seed,
            trackers,
            last_timestamp_ns: None,
            counters: Counters::default(),
            camera: None,
        })
    }

    pub fn name(&self) -> &str {
        &self.name
    }

    pub fn counters(&self) -> Counters {
        self.counters
    }

    /// The pipeline's state, to write down ([`crate::formats::state::encode`]) and read back
    /// with [`Pipeline::from_state`].
    pub fn state(&self) -> PipelineState {
        let trackers = match &self.trackers {
            Trackers::Particle {
                filters,
                ids,
                score_fit,
                ..
            } => TrackersState::Particle {
                filters: filters
                    .iter()
                    .map(|f| FilterState {
                        class: f.class.clone(),
                        tracker: f.tracker.state().clone(),
                        rng: f.rng.clone(),
                    })
                    .collect(),
                ids: ids.clone(),
                score_fit: score_fit.clone(),
            },
            Trackers::Occupancy { tracker, rng, size } => TrackersState::Occupancy {
                tracker: tracker.state().clone(),
                rng: rng.clone(),
                size: *size,
            },
        };
        PipelineState {
            name: self.name.clone(),
            seed: self.seed,
            last_timestamp_ns: self.last_timestamp_ns,
            counters: self.counters,
            trackers,
        }
    }

    /// A pipeline that continues exactly where the one that wrote `state` was, under the same
    /// `settings` (checked to fit: mode, image size, bin count, …). Attach its detector again.
    pub fn from_state(
        settings: &TrackerSettings,
        max_classes: usize,
        state: PipelineState,
    ) -> Result<Self, StateError> {
        let mode_of_state = match &state.trackers {
            TrackersState::Particle { .. } => Mode::Particle,
            TrackersState::Occupancy { .. } => Mode::Occupancy,
        };
        let trackers = match (settings, state.trackers) {
            (
                TrackerSettings::Particle { settings, .. },
                TrackersState::Particle {
                    filters,
                    ids,
                    score_fit,
                },
            ) => {
                new_filter(settings).map_err(ConfigError::from)?;
                if filters.len() > max_classes {
                    return Err(StateError::TooManyClasses {
                        classes: filters.len(),
                        limit: max_classes,
                    });
                }
                let filters = filters
                    .into_iter()
                    .map(|f| {
                        let tracker = ParticleTracker::from_state(
                            settings.tracker.clone(),
                            settings.image_width_px,
                            settings.image_height_px,
                            f.tracker,
                        )
                        .map_err(|source| StateError::Particle {
                            class: f.class.clone(),
                            source,
                        })?;
                        Ok(ClassFilter {
                            class: f.class,
                            tracker,
                            rng: f.rng,
                        })
                    })
                    .collect::<Result<Vec<_>, StateError>>()?;
                Trackers::Particle {
                    settings: settings.clone(),
                    filters,
                    ids,
                    max_classes,
                    score_fit,
                }
            }
            (TrackerSettings::Occupancy(o), TrackersState::Occupancy { tracker, rng, size }) => {
                Trackers::Occupancy {
                    tracker: Box::new(OccupancyTracker::from_state(o.tracker.clone(), tracker)?),
                    rng,
                    size,
                }
            }
            (settings, _) => {
                return Err(StateError::Mode {
                    state: mode_of_state,
                    settings: settings.mode(),
                })
            }
        };
        Ok(Pipeline {
            name: state.name,
            seed: state.seed,
            trackers,
            last_timestamp_ns: state.last_timestamp_ns,
            counters: state.counters,
            camera: None,
        })
    }

    /// Attaches the detector camera frames go through (loaded by the shell).
    pub fn attach_camera(&mut self, camera: Camera) {
        self.camera = Some(camera);
    }

    pub fn has_camera(&self) -> bool {
        self.camera.is_some()
    }

    /// Whether, over every frame so far, the config leaves (almost) every box unable to start
    /// a track (particle pipelines; `None` otherwise).
    pub fn score_fit_verdict(&self) -> Option<ScoreMisfit> {
        match &self.trackers {
            Trackers::Particle { score_fit, .. } => score_fit.verdict(),
            Trackers::Occupancy { .. } => None,
        }
    }

    /// The detector stage: a camera frame becomes what the trackers take (boxes or a map);
    /// any other frame passes as it is. On error the frame is unchanged.
    pub fn detect(&mut self, frame: &mut FrameInput) -> Result<(), StepError> {
        let FrameContent::Camera { width, height, rgb } = &frame.content else {
            return Ok(());
        };
        let camera = self.camera.as_mut().ok_or(StepError::NoDetector)?;
        let (content, skipped) = camera.run(*width, *height, rgb)?;
        frame.content = content;
        frame.skipped_boxes += skipped;
        Ok(())
    }

    /// Both stages: [`Pipeline::detect`], then [`Pipeline::track`].
    pub fn step(&mut self, mut frame: FrameInput) -> Result<StepOutput, StepError> {
        self.detect(&mut frame)?;
        self.track(&frame)
    }

    /// The tracker stage: steps every tracker with one frame (after [`Pipeline::detect`]).
    /// The frame's timestamp must not be before the previous one's (the shells check it); the
    /// time step is the timestamps' difference (the first frame: the config's frame interval
    /// for particle trackers, 0 for occupancy). On error nothing has changed.
    pub fn track(&mut self, frame: &FrameInput) -> Result<StepOutput, StepError> {
        let dt_s = self
            .last_timestamp_ns
            .map(|t| frame.timestamp_ns.saturating_sub(t) as f64 / 1e9);
        let mut update = TrackUpdate {
            session: self.name.clone(),
            sequence: frame.sequence,
            timestamp_ns: frame.timestamp_ns,
            mode: self.mode(),
            tracks: Vec::new(),
        };
        let mut uncertainty = None;
        let mut score_misfit = None;
        match (&mut self.trackers, &frame.content) {
            (
                Trackers::Particle {
                    settings,
                    filters,
                    ids,
                    max_classes,
                    score_fit,
                },
                FrameContent::Boxes(_) | FrameContent::Samples(_),
            ) => {
                let classes: Vec<&String> = match &frame.content {
                    FrameContent::Boxes(b) => b.keys().collect(),
                    FrameContent::Samples(s) => s.keys().collect(),
                    FrameContent::Occupancy(_) | FrameContent::Camera { .. } => Vec::new(),
                };
                let new: Vec<&String> = classes
                    .into_iter()
                    .filter(|c| !filters.iter().any(|f| &f.class == *c))
                    .collect();
                if let Some(class) = new.get(max_classes.saturating_sub(filters.len())) {
                    return Err(StepError::TooManyClasses {
                        class: class.to_string(),
                        limit: *max_classes,
                    });
                }
                // New classes' filters join only once the frame is taken. The filters' inputs
                // were checked whole at the door, and what a filter can still refuse (the
                // time step, a frame without passes) the first one refuses before any changes.
                let mut joining: Vec<ClassFilter> = Vec::new();
                for class in new {
                    let base = sequence_seed(self.seed, &self.name);
                    let seed = if filters.is_empty() && joining.is_empty() {
                        base
                    } else {
                        sequence_seed(base, class)
                    };
                    joining.push(ClassFilter {
                        class: class.clone(),
                        tracker: new_filter(settings)
                            .expect("settings were checked when the pipeline was made"),
                        rng: Rng::seed_from_u64(seed),
                    });
                }
                let dt_s = dt_s.unwrap_or(settings.frame_interval_s);
                let passes = match &frame.content {
                    FrameContent::Samples(s) => s.values().next().map_or(0, Vec::len),
                    _ => 0,
                };
                let no_passes: Vec<Vec<Detection>> = vec![Vec::new(); passes];
                for f in filters.iter_mut().chain(joining.iter_mut()) {
                    let input = match &frame.content {
                        FrameContent::Boxes(b) => {
                            Frame::Boxes(b.get(&f.class).map_or(&[][..], Vec::as_slice))
                        }
                        FrameContent::Samples(s) => {
                            Frame::Samples(s.get(&f.class).unwrap_or(&no_passes))
                        }
                        FrameContent::Occupancy(_) | FrameContent::Camera { .. } => {
                            unreachable!("matched above")
                        }
                    };
                    for t in f.tracker.step(dt_s, input, &mut f.rng, ids)? {
                        update
                            .tracks
                            .push(convert::particle_track(&self.name, &f.class, t));
                    }
                }
                filters.append(&mut joining);
                let calibration = &settings.tracker.calibration;
                let score = |d: &Detection| d.score;
                score_misfit = match &frame.content {
                    FrameContent::Boxes(b) => {
                        score_fit.observe_scores(calibration, b.values().flatten().map(score))
                    }
                    FrameContent::Samples(s) => score_fit
                        .observe_scores(calibration, s.values().flatten().flatten().map(score)),
                    FrameContent::Occupancy(_) | FrameContent::Camera { .. } => None,
                };
            }
            (Trackers::Occupancy { tracker, rng, size }, FrameContent::Occupancy(map)) => {
                let (w, h) = (map.width(), map.height());
                let (first_width, first_height) = size.unwrap_or((w, h));
                if (w, h) != (first_width, first_height) {
                    return Err(StepError::MapSize {
                        width: w,
                        height: h,
                        first_width,
                        first_height,
                    });
                }
                *size = Some((w, h));
                let out = tracker.step(map, dt_s.unwrap_or(0.0), rng);
                update.tracks = out
                    .tracks
                    .iter()
                    .map(|t| convert::occupancy_track(&self.name, t))
                    .collect();
                uncertainty = Some(UncertaintyMap {
                    session: self.name.clone(),
                    sequence: frame.sequence,
                    timestamp_ns: frame.timestamp_ns,
                    width: w as u32,
                    height: h as u32,
                    u8: map.uncertainty_u8(),
                });
            }
            (_, FrameContent::Camera { .. }) => return Err(StepError::NoDetector),
            (_, content) => {
                return Err(StepError::WrongMode {
                    got: content_name(content),
                    mode: self.mode(),
                })
            }
        }
        self.last_timestamp_ns = Some(frame.timestamp_ns);
        self.counters.frames += 1;
        self.counters.skipped_boxes += frame.skipped_boxes as u64;
        Ok(StepOutput {
            update,
            uncertainty,
            score_misfit,
            skipped_boxes: frame.skipped_boxes,
        })
    }

    fn mode(&self) -> Mode {
        match self.trackers {
            Trackers::Particle { .. } => Mode::Particle,
            Trackers::Occupancy { .. } => Mode::Occupancy,
        }
    }
}

fn new_filter(settings: &ParticleSettings) -> Result<ParticleTracker, particle::ConfigError> {
    ParticleTracker::new(
        settings.tracker.clone(),
        settings.image_width_px,
        settings.image_height_px,
    )
}

fn content_name(content: &FrameContent) -> &'static str {
    match content {
        FrameContent::Boxes(_) => "detections",
        FrameContent::Samples(_) => "samples",
        FrameContent::Occupancy(_) => "occupancy map",
        FrameContent::Camera { .. } => "camera image",
    }
}

/// Frame `index` of a recorded sequence whose first frame is `first` and whose frames are
/// `frame_interval_s` apart, as a client streaming it would send it: numbered from 1
/// (`index − first + 1`) and stamped `(index − first) × round(interval × 10⁹)` ns.
pub fn recorded_frame(
    index: u32,
    first: u32,
    frame_interval_s: f64,
    content: FrameContent,
) -> FrameInput {
    let offset = index.saturating_sub(first);
    FrameInput {
        sequence: u64::from(offset) + 1,
        timestamp_ns: u64::from(offset) * (frame_interval_s * 1e9).round() as u64,
        content,
        skipped_boxes: 0,
    }
}

/// Recorded detections of one class in output frame `frame` (1-based) as the pipeline's input
/// ([`recorded_frame`]): boxes without area are left out and counted (detectors emit a few; no
/// tracker can use them as a measurement). The class is named even when the frame has no box
/// of it, so its filter exists (and steps) from the first frame on.
pub fn boxes_frame(
    frame: u32,
    frame_interval_s: f64,
    class: &str,
    mut detections: Vec<Detection>,
) -> FrameInput {
    let before = detections.len();
    detections.retain(|d| d.bbox.has_area());
    let skipped_boxes = before - detections.len();
    let content = FrameContent::Boxes([(class.to_string(), detections)].into());
    FrameInput {
        skipped_boxes,
        ..recorded_frame(frame, 1, frame_interval_s, content)
    }
}

/// A decoded camera image as a frame's content.
pub fn camera_content(rgb: ::image::RgbImage) -> FrameContent {
    FrameContent::Camera {
        width: rgb.width() as usize,
        height: rgb.height() as usize,
        rgb: rgb.into_raw(),
    }
}

/// An update's tracks as MOT rows of output frame `frame` (boxes converted by the one
/// centre → corner expression, [`convert::track_box`]).
pub fn mot_rows(update: &TrackUpdate, frame: u32) -> impl Iterator<Item = MotTrackBox> + '_ {
    update.tracks.iter().map(move |t| MotTrackBox {
        frame,
        id: t.id,
        bbox: convert::track_box(t),
        score: t.existence_probability,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    use crate::core::geometry::BoxCxcywh;

    fn particle_settings() -> TrackerSettings {
        TrackerSettings::Particle {
            settings: Box::new(crate::formats::particle::defaults(Variant::Particle)),
            variant: Variant::Particle,
            default_class: "car".into(),
        }
    }

    fn boxes(sequence: u64, by_class: &[(&str, f64)]) -> FrameInput {
        let mut map: BTreeMap<String, Vec<Detection>> = BTreeMap::new();
        for (class, x) in by_class {
            map.entry(class.to_string()).or_default().push(Detection {
                bbox: BoxCxcywh {
                    cx: *x,
                    cy: 100.0,
                    w: 60.0,
                    h: 40.0,
                },
                score: 5.0,
                variance_px2: None,
            });
        }
        FrameInput {
            sequence,
            timestamp_ns: sequence * 100_000_000,
            content: FrameContent::Boxes(map),
            skipped_boxes: 0,
        }
    }

    #[test]
    fn classes_get_their_own_filters_and_share_ids() {
        let mut p = Pipeline::new("s", 0, &particle_settings(), 4).unwrap();
        let mut last = None;
        for k in 1..=6 {
            let out = p
                .step(boxes(
                    k,
                    &[("car", 100.0 + 5.0 * k as f64), ("pedestrian", 600.0)],
                ))
                .unwrap();
            last = Some(out.update);
        }
        let update = last.unwrap();
        let mut classes: Vec<_> = update.tracks.iter().map(|t| t.class_id.as_str()).collect();
        classes.sort();
        assert_eq!(classes, ["car", "pedestrian"]);
        assert_ne!(update.tracks[0].id, update.tracks[1].id);
        assert_eq!(p.counters().frames, 6);
    }

    #[test]
    fn a_refused_frame_changes_nothing() {
        let settings = particle_settings();
        let mut p = Pipeline::new("s", 0, &settings, 1).unwrap();
        let mut twin = Pipeline::new("s", 0, &settings, 1).unwrap();
        for k in 1..=3 {
            p.step(boxes(k, &[("car", 100.0)])).unwrap();
            twin.step(boxes(k, &[("car", 100.0)])).unwrap();
        }
        let err = p
            .step(boxes(4, &[("car", 100.0), ("bus", 300.0)]))
            .unwrap_err();
        assert_eq!(err.code(), "too_many_classes");
        let camera = FrameInput {
            sequence: 4,
            timestamp_ns: 400_000_000,
            content: FrameContent::Camera {
                width: 2,
                height: 2,
                rgb: vec![0; 12],
            },
            skipped_boxes: 0,
        };
        assert!(matches!(p.step(camera), Err(StepError::NoDetector)));
        assert_eq!(
            p.step(boxes(5, &[("car", 100.0)])).unwrap(),
            twin.step(boxes(5, &[("car", 100.0)])).unwrap()
        );
        assert_eq!(p.counters(), twin.counters());
    }

    #[test]
    fn recorded_frames_drop_boxes_without_area_and_keep_their_class() {
        let d = |w: f64| Detection {
            bbox: BoxCxcywh {
                cx: 10.0,
                cy: 10.0,
                w,
                h: 5.0,
            },
            score: 1.0,
            variance_px2: None,
        };
        let f = boxes_frame(1, 0.1, "car", vec![d(4.0), d(0.0)]);
        assert_eq!(f.skipped_boxes, 1);
        let empty = boxes_frame(2, 0.1, "car", Vec::new());
        assert_eq!((empty.sequence, empty.timestamp_ns), (2, 100_000_000));
        let FrameContent::Boxes(by_class) = empty.content else {
            panic!()
        };
        assert_eq!(by_class.keys().collect::<Vec<_>>(), ["car"]);
        let third = recorded_frame(7, 5, 0.1, FrameContent::Boxes(BTreeMap::new()));
        assert_eq!((third.sequence, third.timestamp_ns), (3, 200_000_000));
    }
    /// Runs `frames` through `fresh()`; after `cut` frames its state is written and read back
    /// into a second pipeline; both go on over the rest and must agree on every output.
    fn continues_exactly(
        settings: &TrackerSettings,
        frames: &[FrameInput],
        cut: usize,
    ) -> Vec<StepOutput> {
        let mut original = Pipeline::new("seq", 9, settings, 4).unwrap();
        let mut outputs = Vec::new();
        for f in &frames[..cut] {
            outputs.push(original.step(f.clone()).unwrap());
        }
        let bytes = crate::formats::state::encode(&original.state()).unwrap();
        let state: PipelineState = crate::formats::state::decode(&bytes).unwrap();
        assert_eq!(state, original.state());
        let mut restored = Pipeline::from_state(settings, 4, state).unwrap();
        for f in &frames[cut..] {
            let a = original.step(f.clone()).unwrap();
            let b = restored.step(f.clone()).unwrap();
            assert_eq!(a, b, "frame {}", f.sequence);
            outputs.push(a);
        }
        assert_eq!(
            crate::formats::state::encode(&original.state()).unwrap(),
            crate::formats::state::encode(&restored.state()).unwrap()
        );
        assert_eq!(original.counters(), restored.counters());
        outputs
    }

    /// A generated box scene, its detections split over two classes (cars left of x = 600).
    fn two_class_frames(passes: usize) -> Vec<FrameInput> {
        let scene = crate::synth::boxes::generate(
            &crate::synth::boxes::BoxSceneConfig {
                frames: 40,
                objects: 5,
                ..Default::default()
            },
            2,
        );
        let mut rng = Rng::seed_from_u64(5);
        let split = |boxes: &[Detection]| {
            let mut by_class: BTreeMap<String, Vec<Detection>> = BTreeMap::new();
            for class in ["car", "pedestrian"] {
                by_class.insert(class.into(), Vec::new());
            }
            for d in boxes {
                let class = if d.bbox.cx < 600.0 {
                    "car"
                } else {
                    "pedestrian"
                };
                by_class.get_mut(class).unwrap().push(*d);
            }
            by_class
        };
        (1..)
            .zip(&scene.frames)
            .map(|(k, frame)| {
                let boxes: Vec<Detection> = frame
                    .iter()
                    .map(|d| Detection {
                        bbox: BoxCxcywh::from_xywh(d.bbox.to_xywh()),
                        score: d.score,
                        variance_px2: None,
                    })
                    .collect();
                let content = if passes == 0 {
                    FrameContent::Boxes(split(&boxes))
                } else {
                    // Monte-Carlo passes: each box jittered a little, per pass.
                    let mut by_class: BTreeMap<String, Vec<Vec<Detection>>> = BTreeMap::new();
                    for _ in 0..passes {
                        let jittered: Vec<Detection> = boxes
                            .iter()
                            .map(|d| {
                                let mut d = *d;
                                d.bbox.cx += rng.normal();
                                d.bbox.cy += rng.normal();
                                d
                            })
                            .collect();
                        for (class, pass) in split(&jittered) {
                            by_class.entry(class).or_default().push(pass);
                        }
                    }
                    FrameContent::Samples(by_class)
                };
                recorded_frame(k, 1, 0.1, content)
            })
            .collect()
    }

    fn particle_variant(variant: Variant, sets: Option<&str>) -> TrackerSettings {
        let mut settings = crate::formats::particle::defaults(variant);
        if let Some(sets) = sets {
            let text = format!("[particle]\ndetection_sets = \"{sets}\"\n");
            settings = crate::formats::particle::parse(
                &text,
                std::path::Path::new("t.toml"),
                Variant::Particle,
            )
            .unwrap();
        }
        TrackerSettings::Particle {
            settings: Box::new(settings),
            variant,
            default_class: "car".into(),
        }
    }

    #[test]
    fn a_particle_pipeline_read_back_from_its_state_continues_exactly() {
        for (variant, sets, passes) in [
            (Variant::Particle, None, 0),
            (Variant::Particle, Some("threshold"), 0),
            (Variant::Particle, Some("mc"), 4),
            (Variant::Baseline, None, 0),
        ] {
            let settings = particle_variant(variant, sets);
            let frames = two_class_frames(passes);
            for cut in [1, 17] {
                let out = continues_exactly(&settings, &frames, cut);
                assert!(
                    out.iter().any(|o| o.update.tracks.len() >= 2),
                    "{variant:?} {sets:?}: tracks of both classes"
                );
            }
        }
    }

    #[test]
    fn an_occupancy_pipeline_read_back_from_its_state_continues_exactly() {
        let settings = TrackerSettings::Occupancy(OccupancySettings::default());
        let scene = crate::synth::occupancy::generate_sequence(
            &crate::synth::occupancy::SynthConfig {
                frames: 24,
                width: 320,
                height: 160,
                noise: 0.1,
                seed: 4,
                objects: 3,
            },
            0,
        );
        let frames: Vec<FrameInput> = (1..)
            .zip(scene.maps)
            .map(|(k, map)| recorded_frame(k, 1, 0.1, FrameContent::Occupancy(map)))
            .collect();
        let out = continues_exactly(&settings, &frames, 10);
        assert!(out.iter().any(|o| !o.update.tracks.is_empty()));
        assert!(out.iter().all(|o| o.uncertainty.is_some()));
    }

    #[test]
    fn a_state_that_does_not_fit_its_settings_is_refused() {
        let particle = particle_variant(Variant::Particle, None);
        let mut p = Pipeline::new("s", 0, &particle, 4).unwrap();
        p.step(boxes(1, &[("car", 100.0), ("bus", 300.0)])).unwrap();
        let occupancy = TrackerSettings::Occupancy(OccupancySettings::default());
        assert!(matches!(
            Pipeline::from_state(&occupancy, 4, p.state()),
            Err(StateError::Mode { .. })
        ));
        assert!(matches!(
            Pipeline::from_state(&particle, 1, p.state()),
            Err(StateError::TooManyClasses {
                classes: 2,
                limit: 1
            })
        ));
        let TrackerSettings::Particle { settings, .. } = &particle else {
            unreachable!()
        };
        let mut wider = settings.as_ref().clone();
        wider.image_width_px *= 2.0;
        let wider = TrackerSettings::Particle {
            settings: Box::new(wider),
            variant: Variant::Particle,
            default_class: "car".into(),
        };
        assert!(matches!(
            Pipeline::from_state(&wider, 4, p.state()),
            Err(StateError::Particle { .. })
        ));
    }
}
