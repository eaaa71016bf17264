//! `tracker replay --format mcap`: a session's recording run through the pipeline again.
//!
//! The recording says everything (its `tracker.session` metadata: id, mode, seed, config and
//! the service's defaults behind an empty config; the snapshot of a recording started
//! mid-session): the frames on its `…/in/frames` channel go through the same checks
//! (`wire::convert::frame_input`) and the same [`Pipeline`] as in the session, and the kept
//! rows are written as `<output>/<session id>.txt`, byte for byte the session's
//! `GET …/export?format=mot`. Each replayed update is compared with the recorded one.
//! A file cut short is replayed up to its last whole chunk (with a warning).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use prost::Message as _;
use serde::Serialize;
use thiserror::Error;

use crate::formats::mcap::{self, McapFileError, FRAMES_SUFFIX, TRACKS_SUFFIX};
use crate::formats::mot::{self, MotTrackBox};
use crate::formats::particle::{self, Variant};
use crate::pipeline::camera::Camera;
use crate::pipeline::{Pipeline, TrackerSettings};
use crate::service::registry::MotRow;
use crate::service::snapshot::History;
use crate::wire::convert::{self, FrameContent, FrameLimits};
use crate::wire::message::{Frame, Mode};
use crate::wire::{encoding, pb};

#[derive(Clone, Debug, PartialEq)]
pub struct McapReplayConfig {
    pub input: PathBuf,
    pub output: PathBuf,
}

#[derive(Debug, Error)]
pub enum McapReplayError {
    #[error("{}: {source}", path.display())]
    File {
        path: PathBuf,
        #[source]
        source: McapFileError,
    },
    #[error("{}: no \"{}\" metadata: not a session recording (or cut before it)", path.display(), mcap::SESSION_METADATA)]
    NoSession { path: PathBuf },
    #[error("{}: metadata \"{key}\": {message}", path.display())]
    Metadata {
        path: PathBuf,
        key: String,
        message: String,
    },
    #[error("{}: the session's settings: {message}", path.display())]
    Settings { path: PathBuf, message: String },
    #[error("{}: the session's snapshot: {message}", path.display())]
    Snapshot { path: PathBuf, message: String },
    #[error("{}: frame {sequence}: {message}", path.display())]
    Frame {
        path: PathBuf,
        sequence: u64,
        message: String,
    },
    #[error("{}: message {index} on {topic}: {message}", path.display())]
    Message {
        path: PathBuf,
        index: usize,
        topic: String,
        message: String,
    },
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// What a replay of a recording did.
#[derive(Clone, Debug, Serialize)]
pub struct McapReplayReport {
    pub session: String,
    pub mode: String,
    pub output: String,
    /// Whether the recording started from a snapshot (mid-session).
    pub resumed: bool,
    pub frames: usize,
    pub rows: usize,
    /// Replayed updates that differ from the recorded ones (0 when the replay is exact).
    pub updates_differing: usize,
    /// Recorded updates without their input frame (left out of the recording).
    pub frames_missing: usize,
    /// Why the file was not read to its end (cut short, damaged), if it was not.
    pub damage: Option<String>,
    pub seconds: f64,
}

impl McapReplayReport {
    pub fn table(&self) -> String {
        let mut t = format!(
            "session {} ({}): {} frames, {} rows -> {}\n",
            self.session, self.mode, self.frames, self.rows, self.output
        );
        if self.resumed {
            t.push_str("started from the session's snapshot (recorded mid-session)\n");
        }
        t.push_str(&format!(
            "updates differing from the recorded ones: {}\n",
            self.updates_differing
        ));
        if self.frames_missing > 0 {
            t.push_str(&format!(
                "warning: {} recorded updates have no input frame in the file\n",
                self.frames_missing
            ));
        }
        if let Some(d) = &self.damage {
            t.push_str(&format!("warning: read up to the damage: {d}\n"));
        }
        t.push_str(&format!("{:.2} s\n", self.seconds));
        t
    }
}

/// The metadata values a replay needs, read strictly.
struct SessionMeta<'a> {
    path: &'a Path,
    map: &'a BTreeMap<String, String>,
}

impl SessionMeta<'_> {
    fn text(&self, key: &str) -> Result<&str, McapReplayError> {
        self.map
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| self.error(key, "missing".into()))
    }

    fn number<T: std::str::FromStr>(&self, key: &str) -> Result<T, McapReplayError>
    where
        T::Err: std::fmt::Display,
    {
        let text = self.text(key)?;
        text.parse()
            .map_err(|e| self.error(key, format!("{text:?}: {e}")))
    }

    fn error(&self, key: &str, message: String) -> McapReplayError {
        McapReplayError::Metadata {
            path: self.path.to_path_buf(),
            key: key.to_string(),
            message,
        }
    }
}

/// The session's tracker settings as the service made them (`Registry::settings_for` and the
/// defaults of `service::config`).
fn settings_of(meta: &SessionMeta<'_>, mode: Mode) -> Result<TrackerSettings, McapReplayError> {
    let config: serde_json::Map<String, serde_json::Value> =
        serde_json::from_str(meta.text("config_json")?)
            .map_err(|e| meta.error("config_json", e.to_string()))?;
    let base_dir = PathBuf::from(meta.text("base_dir")?);
    let default_class = meta.text("default_class")?.to_string();
    let settings_error = |message: String| McapReplayError::Settings {
        path: meta.path.to_path_buf(),
        message,
    };
    let from_json = |config: &serde_json::Map<String, serde_json::Value>| {
        crate::service::session::settings_from_json(mode, config, &base_dir, &default_class)
            .map_err(|e| settings_error(e.to_string()))
    };
    if !config.is_empty() {
        return from_json(&config);
    }
    let variant = match meta.text("default_variant")? {
        "baseline" => Variant::Baseline,
        _ => Variant::Particle,
    };
    let tracker_config = meta.text("tracker_config")?;
    if tracker_config.is_empty() {
        let mut defaults = serde_json::Map::new();
        if mode == Mode::Particle {
            defaults.insert(
                "variant".into(),
                serde_json::Value::String(variant.section().into()),
            );
        }
        return from_json(&defaults);
    }
    let file = Path::new(tracker_config);
    match mode {
        Mode::Particle => Ok(TrackerSettings::Particle {
            settings: Box::new(
                particle::read(file, variant).map_err(|e| settings_error(e.to_string()))?,
            ),
            variant,
            default_class,
        }),
        Mode::Occupancy => Ok(TrackerSettings::Occupancy(
            crate::formats::config::read_occupancy(file)
                .map_err(|e| settings_error(e.to_string()))?,
        )),
    }
}

/// The detector of camera frames, as the service attaches it on the first one.
fn camera_for(settings: &TrackerSettings) -> Result<Camera, String> {
    Ok(match settings {
        TrackerSettings::Occupancy(o) => Camera::occupancy(
            Arc::new(
                crate::inference::occupancy::OccupancyNet::shipped(1).map_err(|e| e.to_string())?,
            ),
            o,
        ),
        TrackerSettings::Particle { settings, .. } => {
            let dir = crate::inference::boxes::installed(&settings.camera.name)?;
            let detector =
                crate::inference::boxes::BoxDetector::load(&dir, 1).map_err(|e| e.to_string())?;
            Camera::boxes(detector.head().map_err(|e| e.to_string())?, settings)
        }
    })
}

pub fn run(config: &McapReplayConfig) -> Result<McapReplayReport, McapReplayError> {
    let started = Instant::now();
    let path = config.input.as_path();
    let recording = mcap::read_file(path).map_err(|source| McapReplayError::File {
        path: path.to_path_buf(),
        source,
    })?;
    let map = recording
        .metadata
        .get(mcap::SESSION_METADATA)
        .ok_or_else(|| McapReplayError::NoSession {
            path: path.to_path_buf(),
        })?;
    let meta = SessionMeta { path, map };
    let id = meta.text("id")?.to_string();
    if !crate::service::config::valid_name(&id) {
        return Err(meta.error("id", format!("{id:?} is not a session id")));
    }
    let mode: Mode = serde_json::from_value(serde_json::Value::String(meta.text("mode")?.into()))
        .map_err(|e| meta.error("mode", e.to_string()))?;
    let seed: u64 = meta.number("seed")?;
    let history_frames: usize = meta.number("history_frames")?;
    let limits = FrameLimits {
        max_image_pixels: meta.number("max_image_pixels")?,
        max_detections: meta.number("max_detections")?,
        max_samples: meta.number("max_samples")?,
        max_classes: meta.number("max_classes")?,
    };
    let resumed = meta.text("resumed")? == "true";
    let settings = settings_of(&meta, mode)?;
    let snapshot_error = |message: String| McapReplayError::Snapshot {
        path: path.to_path_buf(),
        message,
    };
    let (mut pipeline, mut rows): (Pipeline, History) = if resumed {
        let bytes = recording
            .attachment(mcap::SNAPSHOT_ATTACHMENT)
            .ok_or_else(|| snapshot_error("missing (the metadata says resumed)".into()))?;
        let snapshot =
            crate::service::snapshot::decode(bytes).map_err(|e| snapshot_error(e.to_string()))?;
        if snapshot.id != id {
            return Err(snapshot_error(format!(
                "of session {:?}, not {id:?}",
                snapshot.id
            )));
        }
        let pipeline = Pipeline::from_state(&settings, limits.max_classes, snapshot.pipeline)
            .map_err(|e| snapshot_error(e.to_string()))?;
        (pipeline, snapshot.rows)
    } else {
        let pipeline = Pipeline::new(&id, seed, &settings, limits.max_classes).map_err(|e| {
            McapReplayError::Settings {
                path: path.to_path_buf(),
                message: e.to_string(),
            }
        })?;
        (pipeline, Vec::new())
    };
    let frames_topic = |t: &str| t.ends_with(&format!("/sessions/{id}/{FRAMES_SUFFIX}"));
    let tracks_topic = |t: &str| t.ends_with(&format!("/sessions/{id}/{TRACKS_SUFFIX}"));
    let message_error = |index: usize, topic: &str, message: String| McapReplayError::Message {
        path: path.to_path_buf(),
        index,
        topic: topic.to_string(),
        message,
    };
    // The replayed update of the last frame, to compare with the recorded one after it.
    let mut last: Option<(u64, Vec<u8>)> = None;
    let (mut frames, mut differing, mut missing) = (0, 0, 0);
    for (index, m) in recording.messages.iter().enumerate() {
        if frames_topic(&m.topic) && m.schema == encoding::FRAME_SCHEMA {
            let frame = pb::Frame::decode(m.data.as_slice())
                .map_err(|e| message_error(index, &m.topic, e.to_string()))
                .and_then(|f| {
                    Frame::try_from(f).map_err(|e| message_error(index, &m.topic, e.to_string()))
                })?;
            let (Some(sequence), Some(timestamp_ns)) = (frame.sequence, frame.timestamp_ns) else {
                return Err(message_error(
                    index,
                    &m.topic,
                    "a frame without its sequence number or timestamp (recorded from outside the service before it numbered it?)".into(),
                ));
            };
            let frame_error = |message: String| McapReplayError::Frame {
                path: path.to_path_buf(),
                sequence,
                message,
            };
            let checked = convert::frame_input(frame, mode, settings.default_class(), &limits)
                .map_err(|e| frame_error(e.to_string()))?;
            let input = checked.numbered(sequence, timestamp_ns);
            if matches!(input.content, FrameContent::Camera { .. }) && !pipeline.has_camera() {
                pipeline.attach_camera(camera_for(&settings).map_err(frame_error)?);
            }
            let out = pipeline
                .step(input)
                .map_err(|e| frame_error(e.to_string()))?;
            let kept: Arc<[MotRow]> = out
                .update
                .tracks
                .iter()
                .map(|t| MotRow {
                    id: t.id,
                    bbox: convert::track_box(t),
                    existence: t.existence_probability,
                })
                .collect();
            rows.push((sequence, kept));
            last = Some((sequence, pb::TrackUpdate::from(&out.update).encode_to_vec()));
            frames += 1;
        } else if tracks_topic(&m.topic) && m.schema == encoding::TRACK_UPDATE_SCHEMA {
            match last.take() {
                Some((sequence, replayed)) if sequence as u32 == m.sequence => {
                    if replayed != m.data {
                        differing += 1;
                    }
                }
                other => {
                    last = other;
                    missing += 1;
                }
            }
        }
    }
    let skip = rows.len().saturating_sub(history_frames);
    let boxes: Vec<MotTrackBox> = rows
        .iter()
        .skip(skip)
        .flat_map(|(sequence, rows)| {
            rows.iter().map(move |r| MotTrackBox {
                // As the export: MOT frames are u32, larger sequence numbers are cut.
                frame: u32::try_from(*sequence).unwrap_or(u32::MAX),
                id: r.id,
                bbox: r.bbox,
                score: r.existence,
            })
        })
        .collect();
    let write_error = |p: &Path| {
        let p = p.to_path_buf();
        move |source| McapReplayError::Write { path: p, source }
    };
    std::fs::create_dir_all(&config.output).map_err(write_error(&config.output))?;
    let out_path = config.output.join(format!("{id}.txt"));
    let mut text = Vec::new();
    mot::write_results(&mut text, &boxes).map_err(write_error(&out_path))?;
    std::fs::write(&out_path, text).map_err(write_error(&out_path))?;
    Ok(McapReplayReport {
        session: id,
        mode: mode.as_str().to_string(),
        output: out_path.display().to_string(),
        resumed,
        frames,
        rows: boxes.len(),
        updates_differing: differing,
        frames_missing: missing,
        damage: recording.damage,
        seconds: started.elapsed().as_secs_f64(),
    })
}
