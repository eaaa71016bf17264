//! `tracker replay --format kitti|mot --tracker particle|baseline`: the particle tracker over
//! recorded detector output.
//!
//! KITTI: `--input` is a PointRCNN CSV or a folder of them (`<seq>.txt`); the boxes of the chosen
//! class are tracked; output frame = KITTI frame + 1. MOTChallenge: `--input` is a `det.txt`, a
//! folder of `<seq>/det/det.txt` or of `<seq>.txt`; frames stay as they are. A sequence's
//! `seqinfo.ini` (MOTChallenge), when present, gives its frame rate and image size; otherwise the
//! config's `frame_interval_s` and `image_*_px` apply.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use serde::Serialize;
use thiserror::Error;

use super::replay::{figures, progress_bar, write_tracks, ReplayReport};
use crate::core::geometry::BoxCxcywh;
use crate::core::particle::tracker::Detection;
use crate::core::score_fit::{ScoreMisfit, StartGate};
use crate::formats::kitti::{self, KittiClass};
use crate::formats::layout::{self, DataFormat, LayoutError, Side};
use crate::formats::mot;
use crate::formats::particle::{self, ParticleFileError, ParticleSettings, Variant};
use crate::formats::FormatError;
use crate::pipeline::{self as pipe, Pipeline, StepError, TrackerSettings};

/// A validated box replay.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxReplayConfig {
    pub input: PathBuf,
    pub format: DataFormat,
    /// KITTI class to track (MOTChallenge: pedestrians, whatever is given).
    pub class: KittiClass,
    pub variant: Variant,
    pub config: Option<PathBuf>,
    pub seed: u64,
    pub output: PathBuf,
    pub progress: bool,
}

#[derive(Debug, Error)]
pub enum BoxReplayError {
    #[error(transparent)]
    Config(#[from] ParticleFileError),
    #[error(transparent)]
    Tracker(#[from] pipe::ConfigError),
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("{} holds no detection files", .0.display())]
    NoSequences(PathBuf),
    #[error("{}, frame {frame}: {source}", path.display())]
    Input {
        path: PathBuf,
        frame: u32,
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

/// `score_misfit` of a sequence in `replay --json`: the config leaves (almost) every box unable
/// to start a track ([`crate::core::score_fit`] has the rule).
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ScoreMisfitReport {
    /// Boxes seen, and how many of them lie below `level`.
    pub boxes: usize,
    pub below_level: usize,
    /// Raw detector scores seen.
    pub score_min: f64,
    pub score_max: f64,
    /// The same boxes' P(real) under the calibration.
    pub probability_min: f64,
    pub probability_max: f64,
    /// The lowest P(real) at which a box can start a reported track.
    pub level: f64,
    /// The config file (`null`: built-in defaults), its section and the key that sets `level`,
    /// and that key's value.
    pub config: Option<PathBuf>,
    pub section: &'static str,
    pub key: &'static str,
    pub setting: f64,
    /// The calibration: a `tracker calibrate` file, or `sigmoid` / `identity` / a map's name.
    pub calibration: String,
    /// The warning as printed on stderr (without `warning: `).
    pub message: String,
}

fn misfit_report(
    sequence: &str,
    misfit: &ScoreMisfit,
    settings: &ParticleSettings,
    config: Option<&Path>,
    variant: Variant,
) -> ScoreMisfitReport {
    let t = &misfit.tally;
    let level = &misfit.level;
    let section = variant.section();
    let calibration = settings.calibration_name();
    let origin = match config {
        Some(path) => path.display().to_string(),
        None => "the built-in defaults".into(),
    };
    let why = match level.gate {
        StartGate::Threshold => "boxes below it are dropped",
        StartGate::ReportMinScore => "no track of such boxes reaches the report score",
    };
    let message = format!(
        "sequence {sequence}: {below} of {boxes} boxes ({share:.1}%) have P(real) below {lvl:.3}, \
         the lowest at which a box can start a track ([{section}] {key} = {setting} in {origin}: \
         {why}); expect few or no tracks. Scores {smin:.4} to {smax:.4} map to P(real) \
         {pmin:.3} to {pmax:.3} under [{section}] calibration = {calibration}: is it made for \
         another detector? (`tracker calibrate` fits one to these scores; calibration = \
         \"identity\" reads scores that are probabilities)",
        below = t.below,
        boxes = t.boxes,
        share = 100.0 * t.below as f64 / t.boxes.max(1) as f64,
        lvl = level.probability,
        key = level.gate.key(),
        setting = level.setting,
        smin = t.score_min,
        smax = t.score_max,
        pmin = t.probability_min,
        pmax = t.probability_max,
    );
    ScoreMisfitReport {
        boxes: t.boxes,
        below_level: t.below,
        score_min: t.score_min,
        score_max: t.score_max,
        probability_min: t.probability_min,
        probability_max: t.probability_max,
        level: level.probability,
        config: config.map(Path::to_path_buf),
        section,
        key: level.gate.key(),
        setting: level.setting,
        calibration,
        message,
    }
}

/// Detection files under `input`, by sequence name.
fn sequences(
    input: &Path,
    format: DataFormat,
) -> Result<BTreeMap<String, PathBuf>, BoxReplayError> {
    if input.is_file() {
        let stem = input
            .file_stem()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default();
        // `<seq>/det/det.txt` is named by its sequence folder.
        let name = match (stem.as_str(), input.parent().and_then(Path::parent)) {
            ("det", Some(seq))
                if input
                    .parent()
                    .and_then(Path::file_name)
                    .is_some_and(|d| d == "det") =>
            {
                seq.file_name()
                    .map(|n| n.to_string_lossy().into_owned())
                    .unwrap_or(stem)
            }
            _ => stem,
        };
        return Ok(BTreeMap::from([(name, input.to_path_buf())]));
    }
    let found = layout::side_sequences(input, format, Side::Detections)?;
    if found.is_empty() {
        return Err(BoxReplayError::NoSequences(input.to_path_buf()));
    }
    Ok(found)
}

/// `seqinfo.ini` next to a MOTChallenge `det/det.txt`: frame interval and image size.
fn seqinfo(det: &Path) -> Option<(f64, f64, f64)> {
    let ini = det.parent()?.parent()?.join("seqinfo.ini");
    let text = std::fs::read_to_string(ini).ok()?;
    let get = |key: &str| {
        text.lines().find_map(|l| {
            let (k, v) = l.split_once('=')?;
            (k.trim().eq_ignore_ascii_case(key))
                .then(|| v.trim().parse::<f64>().ok())
                .flatten()
        })
    };
    let rate = get("frameRate")?;
    Some((1.0 / rate, get("imWidth")?, get("imHeight")?))
}

/// Detections of one sequence by output frame number, frames ascending with no gaps from
/// the first output frame (1) to the last detection.
fn read_frames(
    path: &Path,
    format: DataFormat,
    class: KittiClass,
) -> Result<Vec<Vec<Detection>>, BoxReplayError> {
    let mut by_frame: BTreeMap<u32, Vec<Detection>> = BTreeMap::new();
    match format {
        DataFormat::Kitti => {
            for d in kitti::read_detections(path)? {
                if d.class == class {
                    by_frame.entry(d.frame + 1).or_default().push(Detection {
                        bbox: BoxCxcywh::from_xywh(d.bbox.to_xywh()),
                        score: d.score,
                        variance_px2: None,
                    });
                }
            }
        }
        DataFormat::Mot => {
            for d in mot::read_detections(path)? {
                by_frame.entry(d.frame).or_default().push(Detection {
                    bbox: BoxCxcywh::from_xywh(d.bbox),
                    score: d.score,
                    variance_px2: None,
                });
            }
        }
    }
    let last = by_frame.keys().next_back().copied().unwrap_or(0);
    Ok((1..=last)
        .map(|f| by_frame.remove(&f).unwrap_or_default())
        .collect())
}

pub fn run(config: &BoxReplayConfig) -> Result<ReplayReport, BoxReplayError> {
    let base: ParticleSettings = match &config.config {
        Some(path) => particle::read(path, config.variant)?,
        None => particle::defaults(config.variant),
    };
    let seqs = sequences(&config.input, config.format)?;
    let write_error = |path: &Path| {
        let path = path.to_path_buf();
        move |source| BoxReplayError::Write { path, source }
    };
    std::fs::create_dir_all(&config.output).map_err(write_error(&config.output))?;
    let mut report = Vec::new();
    let (mut all_frames, mut all_total, mut all_tracker, mut all_boxes, mut all_skipped) =
        (0, Duration::ZERO, Duration::ZERO, 0, 0);
    for (name, path) in seqs {
        let started = Instant::now();
        let frames = read_frames(&path, config.format, config.class)?;
        let mut settings = base.clone();
        if let (DataFormat::Mot, Some((interval, w, h))) = (config.format, seqinfo(&path)) {
            settings.frame_interval_s = interval;
            settings.image_width_px = w;
            settings.image_height_px = h;
        }
        let progress = progress_bar(config.progress, frames.len(), &name, "frames");
        let frame_interval_s = settings.frame_interval_s;
        // MOTChallenge sequences hold pedestrians (the class names no output column).
        let class = match config.format {
            DataFormat::Kitti => config.class.label(),
            DataFormat::Mot => "Pedestrian",
        };
        let tracker_settings = TrackerSettings::Particle {
            settings: Box::new(settings.clone()),
            variant: config.variant,
            default_class: class.into(),
        };
        let mut pipeline = Pipeline::new(&name, config.seed, &tracker_settings, 1)?;
        let mut boxes = Vec::new();
        let mut skipped = 0;
        let mut tracking = Duration::ZERO;
        let frame_count = frames.len();
        for (frame, detections) in (1..).zip(frames) {
            let input = pipe::boxes_frame(frame, frame_interval_s, class, detections);
            skipped += input.skipped_boxes;
            let t = Instant::now();
            let out = pipeline
                .track(&input)
                .map_err(|source| BoxReplayError::Input {
                    path: path.clone(),
                    frame,
                    source,
                })?;
            tracking += t.elapsed();
            boxes.extend(pipe::mot_rows(&out.update, frame));
            progress.inc(1);
        }
        progress.finish_and_clear();
        let out_path = config.output.join(format!("{name}.txt"));
        write_tracks(&out_path, &boxes).map_err(write_error(&out_path))?;
        let total = started.elapsed();
        all_frames += frame_count;
        all_total += total;
        all_tracker += tracking;
        all_boxes += boxes.len();
        let mut f = figures(name, frame_count, total, tracking, boxes.len());
        f.skipped_boxes = skipped;
        all_skipped += skipped;
        if let Some(misfit) = pipeline.score_fit_verdict() {
            let r = misfit_report(
                &f.name,
                &misfit,
                &settings,
                config.config.as_deref(),
                config.variant,
            );
            // Said here, once per sequence: the command's only other output is the report.
            eprintln!("warning: {}", r.message);
            f.score_misfit = Some(r);
        }
        report.push(f);
    }
    let mut total = figures(
        "TOTAL".into(),
        all_frames,
        all_total,
        all_tracker,
        all_boxes,
    );
    total.skipped_boxes = all_skipped;
    Ok(ReplayReport {
        sequences: report,
        total,
    })
}
