//! `tracker calibrate`: fit score → P(box is real) on labelled sequences and write the map.

use std::path::PathBuf;

use serde::Serialize;
use thiserror::Error;

use super::eval::{sequence_frames, EvalError};
use crate::core::calibration::{self, Calibration, CalibrationError, Reliability};
use crate::eval::labels::label_boxes;
use crate::eval::prepare::prepare;
use crate::eval::rules::EvalClass;
use crate::formats::calibration::{CalibrationFile, FitInfo, Isotonic, Logistic, Method};
use crate::formats::kitti::KittiClass;
use crate::formats::layout::{pair_with, DataFormat, LayoutError, SequenceFiles, Side};
use crate::formats::mot::{GtLayout, MotTrackBox};
use crate::formats::{kitti, mot, FormatError};

/// A validated `tracker calibrate` invocation.
#[derive(Clone, Debug, PartialEq)]
pub struct CalibrateConfig {
    pub gt: PathBuf,
    pub detections: PathBuf,
    pub format: DataFormat,
    pub class: EvalClass,
    pub seqs: Option<Vec<String>>,
    /// Sequences scored but not fitted on.
    pub holdout: Vec<String>,
    pub method: Method,
    pub iou_threshold: f64,
    pub output: PathBuf,
    /// MOTChallenge ground-truth layout as stated by `--benchmark` (`None`: per file).
    pub gt_layout: Option<GtLayout>,
}

#[derive(Debug, Error)]
pub enum CalibrateError {
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error(transparent)]
    Eval(#[from] EvalError),
    #[error("--holdout names `{0}`, which is not among the paired sequences")]
    UnknownHoldout(String),
    #[error("fitting on {sequences}: {source}")]
    Fit {
        sequences: String,
        #[source]
        source: CalibrationError,
    },
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

/// Reliability of one map on one set of boxes.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ReliabilityRow {
    pub map: &'static str,
    pub set: &'static str,
    pub boxes: usize,
    pub real: usize,
    pub log_loss: f64,
    pub brier: f64,
    pub ece: f64,
    /// Per probability decile: [boxes, mean probability, fraction real].
    pub bins: Vec<(usize, f64, f64)>,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct CalibrateReport {
    pub fitted_on: Vec<String>,
    pub held_out: Vec<String>,
    pub method: Method,
    pub output: PathBuf,
    pub reliability: Vec<ReliabilityRow>,
}

fn kitti_class(class: EvalClass) -> KittiClass {
    match class {
        EvalClass::Car => KittiClass::Car,
        EvalClass::Pedestrian => KittiClass::Pedestrian,
        EvalClass::Cyclist => KittiClass::Cyclist,
    }
}

/// The detections of one sequence as boxes with ids = their index, and their scores.
fn read_detections(
    config: &CalibrateConfig,
    files: &SequenceFiles,
) -> Result<(Vec<MotTrackBox>, Vec<f64>), FormatError> {
    let boxes: Vec<MotTrackBox> = match config.format {
        DataFormat::Kitti => kitti::read_detections(&files.results)?
            .into_iter()
            .filter(|d| d.class == kitti_class(config.class))
            .enumerate()
            .map(|(i, d)| MotTrackBox {
                frame: d.frame + 1,
                id: i as u64,
                bbox: d.bbox.to_xywh(),
                score: d.score,
            })
            .collect(),
        DataFormat::Mot => mot::read_detections(&files.results)?
            .into_iter()
            .enumerate()
            .map(|(i, d)| MotTrackBox {
                frame: d.frame,
                id: i as u64,
                bbox: d.bbox,
                score: d.score,
            })
            .collect(),
    };
    let scores = boxes.iter().map(|b| b.score).collect();
    Ok((boxes, scores))
}

/// (score, is real) for every labelled detection of a sequence.
fn samples(
    config: &CalibrateConfig,
    files: &SequenceFiles,
) -> Result<Vec<(f64, bool)>, CalibrateError> {
    let (boxes, scores) = read_detections(config, files)?;
    let frames = sequence_frames(config.format, config.class, config.gt_layout, files, &boxes)?;
    let seq = prepare(&frames.frames, frames.unmatched, frames.frame_base).map_err(|source| {
        EvalError::Prepare {
            sequence: files.name.clone(),
            source,
        }
    })?;
    Ok(label_boxes(&seq, config.iou_threshold)
        .into_iter()
        .map(|(id, real)| (scores[id as usize], real))
        .collect())
}

fn row(map: &'static str, set: &'static str, r: Reliability) -> ReliabilityRow {
    ReliabilityRow {
        map,
        set,
        boxes: r.boxes,
        real: r.positives,
        log_loss: r.log_loss,
        brier: r.brier,
        ece: r.ece,
        bins: r.bins,
    }
}

pub fn run(config: &CalibrateConfig) -> Result<CalibrateReport, CalibrateError> {
    let pairing = pair_with(
        &config.gt,
        &config.detections,
        config.format,
        Side::Detections,
        config.seqs.as_deref(),
    )?;
    for name in &config.holdout {
        if !pairing.sequences.iter().any(|s| &s.name == name) {
            return Err(CalibrateError::UnknownHoldout(name.clone()));
        }
    }
    let (mut fit_samples, mut holdout_samples) = (Vec::new(), Vec::new());
    let (mut fitted_on, mut held_out) = (Vec::new(), Vec::new());
    for files in &pairing.sequences {
        let s = samples(config, files)?;
        if config.holdout.contains(&files.name) {
            holdout_samples.extend(s);
            held_out.push(files.name.clone());
        } else {
            fit_samples.extend(s);
            fitted_on.push(files.name.clone());
        }
    }
    let fit_error = |source| CalibrateError::Fit {
        sequences: fitted_on.join(","),
        source,
    };
    let logistic = calibration::fit_logistic(&fit_samples).map_err(fit_error)?;
    let isotonic = calibration::fit_isotonic(&fit_samples).map_err(fit_error)?;

    // The uncalibrated reading: KITTI PointRCNN scores are logits, MOTChallenge scores are
    // already in [0, 1].
    let (raw_name, raw) = match config.format {
        DataFormat::Kitti => ("sigmoid(score)", Calibration::Sigmoid),
        DataFormat::Mot => ("score", Calibration::Identity),
    };
    let mut reliability = Vec::new();
    for (set, samples) in [("fit", &fit_samples), ("holdout", &holdout_samples)] {
        if samples.is_empty() {
            continue;
        }
        for (name, map) in [
            (raw_name, &raw),
            ("logistic", &logistic),
            ("isotonic", &isotonic),
        ] {
            reliability.push(row(name, set, calibration::reliability(map, samples)));
        }
    }

    let file = CalibrationFile {
        method: config.method,
        logistic: match logistic {
            Calibration::Logistic { a, b } => Some(Logistic { a, b }),
            _ => None,
        },
        isotonic: match isotonic {
            Calibration::Isotonic {
                scores,
                probabilities,
            } => Some(Isotonic {
                scores,
                probabilities,
            }),
            _ => None,
        },
        fit: Some(FitInfo {
            format: match config.format {
                DataFormat::Kitti => "kitti",
                DataFormat::Mot => "mot",
            }
            .into(),
            class: config.class.name().into(),
            sequences: fitted_on.clone(),
            boxes: fit_samples.len(),
            real: fit_samples.iter().filter(|(_, y)| *y).count(),
            iou: config.iou_threshold,
        }),
    };
    let header = "# Score calibration written by `tracker calibrate`: P(box is real) for a raw detector score.\n";
    std::fs::write(&config.output, format!("{header}{}", file.to_toml())).map_err(|source| {
        CalibrateError::Write {
            path: config.output.clone(),
            source,
        }
    })?;
    Ok(CalibrateReport {
        fitted_on,
        held_out,
        method: config.method,
        output: config.output.clone(),
        reliability,
    })
}

impl CalibrateReport {
    pub fn table(&self) -> String {
        let mut out = format!(
            "fitted on {} ({}), held out {}\nwrote {} (method {:?})\n\n{:<16} {:<8} {:>7} {:>7} {:>9} {:>8} {:>8}\n",
            self.fitted_on.join(","),
            self.fitted_on.len(),
            if self.held_out.is_empty() { "none".to_string() } else { self.held_out.join(",") },
            self.output.display(),
            self.method,
            "map",
            "set",
            "boxes",
            "real",
            "log-loss",
            "brier",
            "ECE"
        );
        for r in &self.reliability {
            out.push_str(&format!(
                "{:<16} {:<8} {:>7} {:>7} {:>9.4} {:>8.4} {:>8.4}\n",
                r.map, r.set, r.boxes, r.real, r.log_loss, r.brier, r.ece
            ));
        }
        out
    }
}
