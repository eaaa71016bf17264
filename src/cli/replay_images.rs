//! `tracker replay --format images --tracker particle|baseline`: camera image sequences through
//! a box detector into the particle trackers: the [`Pipeline`] a particle session's camera
//! frames run through, so a session named like a sequence gives the same tracks as this replay.
//!
//! The config's `[particle.detector]` (or `[baseline.detector]`) names the detector and its
//! Monte-Carlo passes; the sequence's frames are PNG or JPEG files named by index, 1-based in
//! the output, with timestamps index × `frame_interval_s`. Tracks of every tracked class go to
//! one MOT file per sequence (ids are unique across classes).

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use thiserror::Error;

use super::replay::{self, figures, progress_bar, write_tracks, ReplayReport};
use crate::formats::occupancy::{self as frames_on_disk, OccupancyFileError};
use crate::formats::particle::{self, ParticleFileError, Variant};
use crate::inference::boxes::{self, BoxDetector};
use crate::inference::model::ModelError;
use crate::pipeline::camera::Camera;
use crate::pipeline::{self as pipe, Pipeline, StepError, TrackerSettings};

/// A validated image replay into the particle trackers.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageReplayConfig {
    pub input: PathBuf,
    pub variant: Variant,
    pub config: Option<PathBuf>,
    /// Overrides the config's detector name (a name or a model folder).
    pub detector: Option<String>,
    pub seed: u64,
    pub output: PathBuf,
    pub progress: bool,
}

#[derive(Debug, Error)]
pub enum ImageReplayError {
    #[error(transparent)]
    Config(#[from] ParticleFileError),
    #[error(transparent)]
    Replay(#[from] replay::ReplayError),
    #[error(transparent)]
    Frames(#[from] OccupancyFileError),
    #[error(transparent)]
    Model(#[from] ModelError),
    #[error("{}: {message}", dir.display())]
    Detector { dir: PathBuf, message: String },
    #[error("{}: {source}", path.display())]
    Step {
        path: PathBuf,
        #[source]
        source: StepError,
    },
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Classes a replayed sequence may hold (one filter each).
const MAX_CLASSES: usize = 16;

pub fn run(config: &ImageReplayConfig) -> Result<ImageReplayReport, ImageReplayError> {
    let mut settings = match &config.config {
        Some(path) => particle::read(path, config.variant)?,
        None => particle::defaults(config.variant),
    };
    if let Some(name) = &config.detector {
        settings.camera.name = name.clone();
    }
    let camera = settings.camera.clone();
    let dir = boxes::installed(&camera.name).map_err(|message| ImageReplayError::Detector {
        dir: boxes::resolve(&camera.name),
        message,
    })?;
    let detector = BoxDetector::load(
        &dir,
        crate::inference::occupancy::OccupancyNet::stream_threads(),
    )?;
    let settings = Box::new(settings);
    let tracker_settings = TrackerSettings::Particle {
        settings: settings.clone(),
        variant: config.variant,
        default_class: "object".into(),
    };
    let seqs = replay::sequences(&config.input)?;
    let write_error = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ImageReplayError::Write { path, source }
    };
    std::fs::create_dir_all(&config.output).map_err(write_error(&config.output))?;
    let mut report = Vec::new();
    let (mut all_frames, mut all_total, mut all_tracker, mut all_detector, mut all_boxes) =
        (0, Duration::ZERO, Duration::ZERO, Duration::ZERO, 0);
    for (name, seq_dir) in seqs {
        let started = Instant::now();
        let frames = frames_on_disk::list_sequence_frames(&seq_dir)?;
        let progress = progress_bar(config.progress, frames.len(), &name, "frames");
        // A fresh head per sequence: its seeded dropout masks repeat run to run.
        let mut pipeline = Pipeline::new(&name, config.seed, &tracker_settings, MAX_CLASSES)
            .expect("particle settings were validated when read");
        pipeline.attach_camera(Camera::boxes(detector.head()?, &settings));
        let first_index = frames.first().map_or(0, |f| f.0);
        let (mut tracking, mut detecting) = (Duration::ZERO, Duration::ZERO);
        let mut rows = Vec::new();
        // Frames are read and decoded one step ahead on their own thread (as the service
        // decodes at intake while a session's worker runs the detector).
        let (send, decoded) = std::sync::mpsc::sync_channel(2);
        let reader = std::thread::scope(|scope| -> Result<(), ImageReplayError> {
            scope.spawn(|| {
                for (_, path) in &frames {
                    if send.send(replay::read_camera_frame(path)).is_err() {
                        return;
                    }
                }
            });
            for ((index, path), rgb) in frames.iter().zip(decoded) {
                let rgb = rgb?;
                let mut input = pipe::recorded_frame(
                    *index,
                    first_index,
                    settings.frame_interval_s,
                    pipe::camera_content(rgb),
                );
                let frame = input.sequence as u32;
                let step_error = |source| ImageReplayError::Step {
                    path: path.clone(),
                    source,
                };
                let t = Instant::now();
                pipeline.detect(&mut input).map_err(step_error)?;
                detecting += t.elapsed();
                let t = Instant::now();
                let out = pipeline.track(&input).map_err(step_error)?;
                tracking += t.elapsed();
                rows.extend(pipe::mot_rows(&out.update, frame));
                progress.inc(1);
            }
            Ok(())
        });
        reader?;
        progress.finish_and_clear();
        let out_path = config.output.join(format!("{name}.txt"));
        write_tracks(&out_path, &rows).map_err(write_error(&out_path))?;
        let total = started.elapsed();
        all_frames += frames.len();
        all_total += total;
        all_tracker += tracking;
        all_detector += detecting;
        all_boxes += rows.len();
        report.push(ImageFigures {
            figures: figures(name, frames.len(), total, tracking, rows.len()),
            detector_seconds: detecting.as_secs_f64(),
        });
    }
    Ok(ImageReplayReport {
        sequences: report,
        total: ImageFigures {
            figures: figures(
                "TOTAL".into(),
                all_frames,
                all_total,
                all_tracker,
                all_boxes,
            ),
            detector_seconds: all_detector.as_secs_f64(),
        },
    })
}

/// A sequence's figures plus the time inside the detector (backbone and box head).
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ImageFigures {
    #[serde(flatten)]
    pub figures: replay::ReplayFigures,
    pub detector_seconds: f64,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ImageReplayReport {
    pub sequences: Vec<ImageFigures>,
    pub total: ImageFigures,
}

impl ImageReplayReport {
    pub fn table(&self) -> String {
        let plain = ReplayReport {
            sequences: self.sequences.iter().map(|s| s.figures.clone()).collect(),
            total: self.total.figures.clone(),
        };
        format!(
            "{}detector: {:.2} s in all ({:.1} ms a frame)\n",
            plain.table(),
            self.total.detector_seconds,
            1e3 * self.total.detector_seconds / self.total.figures.frames.max(1) as f64
        )
    }
}
