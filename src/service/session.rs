//! One session's trackers: validated frames in, track updates (and uncertainty maps) out.
//!
//! Synchronous and deterministic: no clock, no I/O; the same frames, settings and seed give the
//! same updates as `tracker replay` writes. A session seeds its filter the way `replay` seeds a
//! sequence of the same name, so a session named like a sequence reproduces its replay.

use std::path::Path;

use thiserror::Error;

use crate::core::occupancy::tracker::OccupancyTracker;
use crate::core::particle::tracker::{Detection, Frame, IdSource, InputError, ParticleTracker};
use crate::core::rng::{sequence_seed, Rng};
use crate::core::score_fit::{ScoreFitCheck, ScoreMisfit};
use crate::formats::config::{self as occupancy_config, ConfigFileError, OccupancySettings};
use crate::formats::particle::{self, ParticleFileError, ParticleSettings, Variant};
use crate::wire::convert::{self, FrameContent, FrameInput};
use crate::wire::message::{Mode, TrackUpdate, UncertaintyMap};

/// A session's tracker settings, validated.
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

    /// The calibration a particle session maps scores with, as its config names it
    /// ([`ParticleSettings::calibration_name`]); empty for occupancy sessions.
    pub fn calibration_name(&self) -> String {
        match self {
            TrackerSettings::Particle { settings, .. } => settings.calibration_name(),
            TrackerSettings::Occupancy(_) => String::new(),
        }
    }
}

#[derive(Debug, Error)]
pub enum SettingsError {
    #[error("config: {0}")]
    Json(String),
    #[error("config: calibration \"{0}\" must be \"sigmoid\", \"identity\" or a file name relative to the service's config folder, without \"..\"")]
    CalibrationPath(String),
    #[error("config: variant must be \"particle\" or \"baseline\", got {0}")]
    Variant(String),
    #[error("config: default_class must be a non-empty string of at most 64 bytes")]
    DefaultClass,
    #[error("config: {0}")]
    Detector(String),
    #[error("config: {0}")]
    Particle(#[from] ParticleFileError),
    #[error("config: {0}")]
    Occupancy(#[from] ConfigFileError),
}

/// Settings from a session's JSON config: the keys of the tracker config file's section for the
/// mode, plus `variant` and `default_class` for particle sessions. Calibration files are read
/// relative to `base_dir` (the service's config folder).
pub fn settings_from_json(
    mode: Mode,
    config: &serde_json::Map<String, serde_json::Value>,
    base_dir: &Path,
    fallback_class: &str,
) -> Result<TrackerSettings, SettingsError> {
    let mut section = config.clone();
    let label = base_dir.join("<session config>");
    match mode {
        Mode::Particle => {
            let variant = match section.remove("variant") {
                None => Variant::Particle,
                Some(serde_json::Value::String(v)) if v == "particle" => Variant::Particle,
                Some(serde_json::Value::String(v)) if v == "baseline" => Variant::Baseline,
                Some(other) => return Err(SettingsError::Variant(other.to_string())),
            };
            let default_class = match section.remove("default_class") {
                None => fallback_class.to_string(),
                Some(serde_json::Value::String(c)) if !c.is_empty() && c.len() <= 64 => c,
                Some(_) => return Err(SettingsError::DefaultClass),
            };
            if let Some(c) = section.get("calibration") {
                let text = c.as_str().unwrap_or_default();
                let path = Path::new(text);
                if path.is_absolute()
                    || path
                        .components()
                        .any(|c| matches!(c, std::path::Component::ParentDir))
                {
                    return Err(SettingsError::CalibrationPath(text.to_string()));
                }
            }
            // Over the network a detector is named, never a path; a named one must be there.
            if let Some(name) = section
                .get("detector")
                .and_then(|d| d.as_object())
                .and_then(|d| d.get("name"))
            {
                let name = name.as_str().unwrap_or_default();
                if !crate::inference::boxes::NAMED.contains(&name) {
                    return Err(SettingsError::Detector(format!(
                        "detector.name must be one of {:?}, got {name:?}",
                        crate::inference::boxes::NAMED
                    )));
                }
                crate::inference::boxes::installed(name).map_err(SettingsError::Detector)?;
            }
            let text = toml_section(variant.section(), section)?;
            Ok(TrackerSettings::Particle {
                settings: Box::new(particle::parse(&text, &label, variant)?),
                variant,
                default_class,
            })
        }
        Mode::Occupancy => {
            let text = toml_section("occupancy", section)?;
            Ok(TrackerSettings::Occupancy(
                occupancy_config::parse_occupancy(&text, &label)?,
            ))
        }
    }
}

fn toml_section(
    name: &str,
    section: serde_json::Map<String, serde_json::Value>,
) -> Result<String, SettingsError> {
    let value = toml::Value::try_from(serde_json::Value::Object(section))
        .map_err(|e| SettingsError::Json(e.to_string()))?;
    let mut file = toml::Table::new();
    file.insert(name.to_string(), value);
    toml::to_string(&file).map_err(|e| SettingsError::Json(e.to_string()))
}

/// Why a validated frame still cannot be taken.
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
    #[error("a camera frame reached the tracker without going through a detector")]
    Unprepared,
}

impl StepError {
    pub fn code(&self) -> crate::wire::error::ErrorCode {
        use crate::wire::error::ErrorCode;
        match self {
            StepError::TooManyClasses { .. } => ErrorCode::TooManyClasses,
            StepError::MapSize { .. } => ErrorCode::MapSizeChanged,
            StepError::Input(_) => ErrorCode::InvalidDetection,
            StepError::Unprepared => ErrorCode::NoDetector,
        }
    }
}

/// What a frame produces.
#[derive(Clone, Debug, PartialEq)]
pub struct StepOutput {
    pub update: TrackUpdate,
    pub uncertainty: Option<UncertaintyMap>,
    /// Set once, on the frame after which (almost) no box the session has seen could start a
    /// track: the calibration or threshold does not fit the detector's scores.
    pub score_misfit: Option<ScoreMisfit>,
}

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

/// A session's tracker state.
pub struct SessionTrackers {
    id: String,
    seed: u64,
    trackers: Trackers,
    last_timestamp_ns: Option<u64>,
}

impl SessionTrackers {
    /// Trackers for session `id`. A particle session holds one filter per class (at most
    /// `max_classes`), created when the class first appears.
    pub fn new(
        id: &str,
        seed: u64,
        settings: &TrackerSettings,
        max_classes: usize,
    ) -> Result<Self, crate::core::occupancy::tracker::ConfigError> {
        let trackers = match settings {
            TrackerSettings::Particle { settings, .. } => Trackers::Particle {
                score_fit: ScoreFitCheck::new(&settings.tracker),
                settings: settings.clone(),
                filters: Vec::new(),
                ids: IdSource::new(),
                max_classes,
            },
            TrackerSettings::Occupancy(o) => Trackers::Occupancy {
                tracker: Box::new(OccupancyTracker::new(o.tracker.clone())?),
                rng: Rng::seed_from_u64(sequence_seed(seed, id)),
                size: None,
            },
        };
        Ok(SessionTrackers {
            id: id.to_string(),
            seed,
            trackers,
            last_timestamp_ns: None,
        })
    }

    /// Steps every tracker with one frame. The frame's timestamp must be after the previous
    /// one's (the session queue checks it). On error nothing has changed.
    pub fn step(&mut self, frame: &FrameInput) -> Result<StepOutput, StepError> {
        let dt_s = self
            .last_timestamp_ns
            .map(|t| frame.timestamp_ns.saturating_sub(t) as f64 / 1e9);
        let mut update = TrackUpdate {
            session: self.id.clone(),
            sequence: frame.sequence,
            timestamp_ns: frame.timestamp_ns,
            mode: Mode::Particle,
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
                for class in new {
                    // The first class draws as `replay` draws for a sequence named like the
                    // session; later ones mix in their class name.
                    let base = sequence_seed(self.seed, &self.id);
                    let seed = if filters.is_empty() {
                        base
                    } else {
                        sequence_seed(base, class)
                    };
                    filters.push(ClassFilter {
                        class: class.clone(),
                        tracker: ParticleTracker::new(
                            settings.tracker.clone(),
                            settings.image_width_px,
                            settings.image_height_px,
                        )
                        .expect("settings were validated when the session was made"),
                        rng: Rng::seed_from_u64(seed),
                    });
                }
                let dt_s = dt_s.unwrap_or(settings.frame_interval_s);
                let passes = match &frame.content {
                    FrameContent::Samples(s) => s.values().next().map_or(0, Vec::len),
                    _ => 0,
                };
                let no_passes: Vec<Vec<Detection>> = vec![Vec::new(); passes];
                for f in filters.iter_mut() {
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
                            .push(convert::particle_track(&self.id, &f.class, t));
                    }
                }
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
                let (first_width, first_height) = *size.get_or_insert((w, h));
                if (w, h) != (first_width, first_height) {
                    return Err(StepError::MapSize {
                        width: w,
                        height: h,
                        first_width,
                        first_height,
                    });
                }
                update.mode = Mode::Occupancy;
                let out = tracker.step(map, dt_s.unwrap_or(0.0), rng);
                update.tracks = out
                    .tracks
                    .iter()
                    .map(|t| convert::occupancy_track(&self.id, t))
                    .collect();
                uncertainty = Some(UncertaintyMap {
                    session: self.id.clone(),
                    sequence: frame.sequence,
                    timestamp_ns: frame.timestamp_ns,
                    width: w as u32,
                    height: h as u32,
                    u8: map.uncertainty_u8(),
                });
            }
            // Frames are converted for the session's own mode, and camera frames become maps
            // (the worker runs the network) before they get here.
            _ => return Err(StepError::Unprepared),
        }
        self.last_timestamp_ns = Some(frame.timestamp_ns);
        Ok(StepOutput {
            update,
            uncertainty,
            score_misfit,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    use crate::core::geometry::BoxCxcywh;

    fn particle_settings() -> TrackerSettings {
        settings_from_json(
            Mode::Particle,
            &serde_json::Map::new(),
            Path::new("."),
            "car",
        )
        .unwrap()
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
    fn json_config_reads_like_the_config_file_section() {
        let config: serde_json::Map<String, serde_json::Value> = serde_json::from_str(
            r#"{"variant": "baseline", "threshold": 0.5, "particles": 20, "default_class": "pedestrian"}"#,
        )
        .unwrap();
        let TrackerSettings::Particle {
            settings,
            variant,
            default_class,
        } = settings_from_json(Mode::Particle, &config, Path::new("."), "car").unwrap()
        else {
            panic!()
        };
        assert_eq!(variant, Variant::Baseline);
        assert_eq!(default_class, "pedestrian");
        assert_eq!(settings.tracker.particles, 20);
        let bad = |text: &str, mode| {
            let config = serde_json::from_str(text).unwrap();
            settings_from_json(mode, &config, Path::new("."), "car")
                .unwrap_err()
                .to_string()
        };
        assert!(bad(r#"{"survival": 2}"#, Mode::Particle).contains("survival"));
        assert!(bad(r#"{"no_such_key": 1}"#, Mode::Particle).contains("no_such_key"));
        assert!(bad(r#"{"calibration": "../../etc/x"}"#, Mode::Particle).contains("calibration"));
        assert!(bad(r#"{"variant": 3}"#, Mode::Particle).contains("variant"));
        assert!(bad(r#"{"gap_px": -1}"#, Mode::Occupancy).contains("gap_px"));
    }

    #[test]
    fn classes_get_their_own_filters_and_share_ids() {
        let settings = particle_settings();
        let mut s = SessionTrackers::new("s", 0, &settings, 4).unwrap();
        let mut last = None;
        for k in 1..=6 {
            let out = s
                .step(&boxes(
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
    }

    #[test]
    fn a_frame_over_the_class_limit_changes_nothing() {
        let settings = particle_settings();
        let mut s = SessionTrackers::new("s", 0, &settings, 1).unwrap();
        let mut twin = SessionTrackers::new("s", 0, &settings, 1).unwrap();
        for k in 1..=3 {
            s.step(&boxes(k, &[("car", 100.0)])).unwrap();
            twin.step(&boxes(k, &[("car", 100.0)])).unwrap();
        }
        let err = s
            .step(&boxes(4, &[("car", 100.0), ("bus", 300.0)]))
            .unwrap_err();
        assert_eq!(err.code(), "too_many_classes");
        assert_eq!(
            s.step(&boxes(5, &[("car", 100.0)])).unwrap(),
            twin.step(&boxes(5, &[("car", 100.0)])).unwrap()
        );
    }
}
