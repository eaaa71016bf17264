//! `tracker replay`: run a tracker over recorded sequences and write its tracks as MOT text.
//!
//! Here: occupancy maps, or camera images through the occupancy network (`--format images`),
//! into the occupancy tracker. A sequence is a folder of frames named by index (`000000.png`, …);
//! `--input` is such a folder or a folder of them. Frame 1 of the output is the sequence's first
//! frame; later frames keep their index offset, and the motion model's time step is the index
//! difference times `frame_interval_s`. With `--format images` each PNG is a camera frame
//! (colour or gray), run through the same network and probit as the service's camera frames.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};
use serde::Serialize;
use thiserror::Error;

use crate::formats::config::{self, ConfigFileError, OccupancySettings};
use crate::formats::mot::{self, MotTrackBox};
use crate::formats::occupancy::{self, OccupancyFileError};
use crate::inference::image;
use crate::inference::occupancy::OccupancyNet;
use crate::pipeline::camera::Camera;
use crate::pipeline::{self as pipe, Pipeline, StepError, TrackerSettings};
use crate::wire::convert::FrameContent;

/// A validated `tracker replay` invocation (occupancy mode).
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayConfig {
    pub input: PathBuf,
    /// Frames are camera images for the occupancy network, not maps.
    pub images: bool,
    pub output: PathBuf,
    pub uncertainty: Option<PathBuf>,
    pub config: Option<PathBuf>,
    pub seed: u64,
    pub progress: bool,
}

#[derive(Debug, Error)]
pub enum ReplayError {
    #[error(transparent)]
    Config(#[from] ConfigFileError),
    #[error(transparent)]
    Tracker(#[from] pipe::ConfigError),
    #[error(transparent)]
    Map(#[from] OccupancyFileError),
    #[error(transparent)]
    Model(#[from] crate::inference::occupancy::ModelError),
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Image {
        path: PathBuf,
        #[source]
        source: crate::inference::image::ImageError,
    },
    #[error("{} holds no sequence: neither map frames (000000.png, …) nor folders of them", .0.display())]
    NoSequences(PathBuf),
    #[error("cannot list {}: {source}", path.display())]
    List {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("sequence {sequence}: map {} is {width} × {height}, the sequence's first map is {first_width} × {first_height}", path.display())]
    SizeChange {
        sequence: String,
        path: PathBuf,
        width: usize,
        height: usize,
        first_width: usize,
        first_height: usize,
    },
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

/// Speed figures of one sequence or of all.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReplayFigures {
    pub name: String,
    pub frames: usize,
    /// Wall time for the whole sequence: decoding, tracking, writing.
    pub seconds: f64,
    pub frames_per_second: f64,
    /// Wall time inside the tracker only.
    pub tracker_seconds: f64,
    pub tracker_frames_per_second: f64,
    /// Track boxes written.
    pub boxes: usize,
    /// Input boxes skipped as unusable (zero width or height), with `--format kitti|mot`.
    pub skipped_boxes: usize,
    /// With `--format kitti|mot`: the config leaves (almost) every box of the sequence unable
    /// to start a track (`null` when the scores fit, and for other inputs).
    pub score_misfit: Option<super::replay_boxes::ScoreMisfitReport>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReplayReport {
    pub sequences: Vec<ReplayFigures>,
    pub total: ReplayFigures,
}

pub(crate) fn figures(
    name: String,
    frames: usize,
    total: Duration,
    tracker: Duration,
    boxes: usize,
) -> ReplayFigures {
    let rate = |d: Duration| {
        if d.as_secs_f64() > 0.0 {
            frames as f64 / d.as_secs_f64()
        } else {
            0.0
        }
    };
    ReplayFigures {
        name,
        frames,
        seconds: total.as_secs_f64(),
        frames_per_second: rate(total),
        tracker_seconds: tracker.as_secs_f64(),
        tracker_frames_per_second: rate(tracker),
        boxes,
        skipped_boxes: 0,
        score_misfit: None,
    }
}

/// A progress bar over a sequence's `len` items (hidden when `show` is false, e.g. off a terminal).
pub(crate) fn progress_bar(show: bool, len: usize, name: &str, unit: &str) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    let template =
        format!("{{prefix}} [{{bar:30}}] {{pos}}/{{len}} {unit} {{per_sec}} eta {{eta}}");
    bar.set_style(
        ProgressStyle::with_template(&template)
            .expect("template is well formed")
            .progress_chars("=> "),
    );
    bar.set_prefix(name.to_owned());
    bar
}

/// Writes one sequence's tracks as MOT text.
pub(crate) fn write_tracks(path: &Path, boxes: &[MotTrackBox]) -> std::io::Result<()> {
    let mut text = Vec::new();
    mot::write_results(&mut text, boxes)?;
    std::fs::write(path, text)
}

/// Whether `dir` is a sequence folder: `Ok(false)` when it holds no frame maps, an error when
/// it holds broken ones (two files for one frame, …).
fn is_sequence(dir: &Path) -> Result<bool, ReplayError> {
    match occupancy::list_sequence_frames(dir) {
        Ok(_) => Ok(true),
        Err(OccupancyFileError::NoFrames { .. }) => Ok(false),
        Err(e) => Err(e.into()),
    }
}

/// Sequence folders under `input`: itself if it holds frames, else its subfolders that do.
/// A camera frame on disk (PNG or JPEG, up to 2²⁶ pixels), as RGB.
pub(crate) fn read_camera_frame(path: &Path) -> Result<::image::RgbImage, ReplayError> {
    let bytes = std::fs::read(path).map_err(|source| ReplayError::Read {
        path: path.to_path_buf(),
        source,
    })?;
    Ok(image::decode_image(&bytes, 1 << 26)
        .map_err(|source| ReplayError::Image {
            path: path.to_path_buf(),
            source,
        })?
        .to_rgb8())
}

pub(crate) fn sequences(input: &Path) -> Result<Vec<(String, PathBuf)>, ReplayError> {
    let name_of = |p: &Path| {
        p.file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_else(|| "sequence".into())
    };
    if is_sequence(input)? {
        return Ok(vec![(name_of(input), input.to_path_buf())]);
    }
    let entries = std::fs::read_dir(input).map_err(|source| ReplayError::List {
        path: input.to_path_buf(),
        source,
    })?;
    let mut found = Vec::new();
    for entry in entries {
        let path = entry
            .map_err(|source| ReplayError::List {
                path: input.to_path_buf(),
                source,
            })?
            .path();
        if path.is_dir() && path.file_name().is_some_and(|n| n != "gt") && is_sequence(&path)? {
            found.push((name_of(&path), path));
        }
    }
    found.sort();
    if found.is_empty() {
        return Err(ReplayError::NoSequences(input.to_path_buf()));
    }
    Ok(found)
}

pub fn run(config: &ReplayConfig) -> Result<ReplayReport, ReplayError> {
    let settings = match &config.config {
        Some(path) => config::read_occupancy(path)?,
        None => OccupancySettings::default(),
    };
    let seqs = sequences(&config.input)?;
    let write_error = |path: &Path| {
        let path = path.to_path_buf();
        move |source| ReplayError::Write { path, source }
    };
    std::fs::create_dir_all(&config.output).map_err(write_error(&config.output))?;
    let net = if config.images {
        Some(Arc::new(OccupancyNet::shipped(
            OccupancyNet::stream_threads(),
        )?))
    } else {
        None
    };
    let tracker_settings = TrackerSettings::Occupancy(settings.clone());
    let mut report = Vec::new();
    let (mut all_frames, mut all_total, mut all_tracker, mut all_boxes) =
        (0, Duration::ZERO, Duration::ZERO, 0);
    for (name, dir) in seqs {
        let started = Instant::now();
        let frames = occupancy::list_sequence_frames(&dir)?;
        let progress = progress_bar(config.progress, frames.len(), &name, "maps");
        let uncertainty_dir = config.uncertainty.as_ref().map(|d| d.join(&name));
        if let Some(d) = &uncertainty_dir {
            std::fs::create_dir_all(d).map_err(write_error(d))?;
        }
        let mut pipeline = Pipeline::new(&name, config.seed, &tracker_settings, 1)?;
        if let Some(net) = &net {
            pipeline.attach_camera(Camera::occupancy(net.clone(), &settings));
        }
        let mut boxes = Vec::new();
        let mut tracking = Duration::ZERO;
        let first_index = frames.first().map_or(0, |f| f.0);
        for (index, path) in &frames {
            let content = if config.images {
                pipe::camera_content(read_camera_frame(path)?)
            } else {
                FrameContent::Occupancy(occupancy::read_png(path)?)
            };
            let mut input =
                pipe::recorded_frame(*index, first_index, settings.frame_interval_s, content);
            let frame = input.sequence as u32;
            let step_error = |e| step_error(e, &name, path);
            pipeline.detect(&mut input).map_err(step_error)?;
            let t = Instant::now();
            let out = pipeline.track(&input).map_err(step_error)?;
            tracking += t.elapsed();
            boxes.extend(pipe::mot_rows(&out.update, frame));
            if let (Some(d), Some(u)) = (&uncertainty_dir, &out.uncertainty) {
                occupancy::write_uncertainty_png(
                    &d.join(format!("{index:06}.png")),
                    u.width as usize,
                    u.height as usize,
                    &u.u8,
                )?;
            }
            progress.inc(1);
        }
        progress.finish_and_clear();
        let out_path = config.output.join(format!("{name}.txt"));
        write_tracks(&out_path, &boxes).map_err(write_error(&out_path))?;
        let total = started.elapsed();
        all_frames += frames.len();
        all_total += total;
        all_tracker += tracking;
        all_boxes += boxes.len();
        report.push(figures(name, frames.len(), total, tracking, boxes.len()));
    }
    Ok(ReplayReport {
        sequences: report,
        total: figures(
            "TOTAL".into(),
            all_frames,
            all_total,
            all_tracker,
            all_boxes,
        ),
    })
}

/// A frame the pipeline refused, as this command says it.
fn step_error(e: StepError, sequence: &str, path: &Path) -> ReplayError {
    match e {
        StepError::MapSize {
            width,
            height,
            first_width,
            first_height,
        } => ReplayError::SizeChange {
            sequence: sequence.to_string(),
            path: path.to_path_buf(),
            width,
            height,
            first_width,
            first_height,
        },
        other => ReplayError::Step {
            path: path.to_path_buf(),
            source: other,
        },
    }
}

impl ReplayReport {
    pub fn table(&self) -> String {
        let mut out = format!(
            "{:<16} {:>7} {:>9} {:>10} {:>11} {:>12} {:>7} {:>8}\n",
            "sequence",
            "frames",
            "seconds",
            "frames/s",
            "tracker s",
            "tracker f/s",
            "boxes",
            "skipped"
        );
        for f in self.sequences.iter().chain([&self.total]) {
            out.push_str(&format!(
                "{:<16} {:>7} {:>9.3} {:>10.1} {:>11.3} {:>12.1} {:>7} {:>8}\n",
                f.name,
                f.frames,
                f.seconds,
                f.frames_per_second,
                f.tracker_seconds,
                f.tracker_frames_per_second,
                f.boxes,
                f.skipped_boxes
            ));
        }
        out
    }
}
