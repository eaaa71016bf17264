//! `tracker eval`: the file-reading shell around [`crate::eval`].

use std::path::PathBuf;

use thiserror::Error;

use crate::eval::prepare::{FrameInput, PrepareError, UnmatchedRules};
use crate::eval::report::{EvalReport, NamedMetrics};
use crate::eval::rules::{self, EvalClass, RulesError};
use crate::eval::{score_sequence, SequenceScores};
use crate::formats::layout::{pair_sequences, DataFormat, LayoutError, Pairing, SequenceFiles};
use crate::formats::mot::{GtLayout, MotTrackBox};
use crate::formats::{kitti, mot, FormatError};

/// A validated `tracker eval` invocation.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalConfig {
    pub gt: PathBuf,
    pub results: PathBuf,
    pub format: DataFormat,
    pub class: EvalClass,
    pub seqs: Option<Vec<String>>,
    /// IoU at which a tracker box counts as a match (CLEAR and identity metrics).
    pub iou_threshold: f64,
    /// MOTChallenge ground-truth layout as stated by `--benchmark`; `None`: decided per file
    /// from its rows.
    pub gt_layout: Option<GtLayout>,
}

#[derive(Debug, Error)]
pub enum EvalError {
    #[error(transparent)]
    Layout(#[from] LayoutError),
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("sequence {sequence}: {source}")]
    Rules {
        sequence: String,
        #[source]
        source: RulesError,
    },
    #[error("sequence {sequence}: {source}")]
    Prepare {
        sequence: String,
        #[source]
        source: PrepareError,
    },
}

/// What an evaluation found: the report and the sequences it could not pair.
pub struct EvalOutcome {
    pub report: EvalReport,
    pub pairing: Pairing,
}

pub fn run(config: &EvalConfig) -> Result<EvalOutcome, EvalError> {
    let pairing = pair_sequences(
        &config.gt,
        &config.results,
        config.format,
        config.seqs.as_deref(),
    )?;
    let mut scores = Vec::with_capacity(pairing.sequences.len());
    for files in &pairing.sequences {
        scores.push(score_files(config, files)?);
    }
    let combined = SequenceScores::combine(&scores).metrics();
    let sequences = pairing
        .sequences
        .iter()
        .zip(&scores)
        .map(|(files, s)| NamedMetrics {
            name: files.name.clone(),
            metrics: s.metrics(),
        })
        .collect();
    Ok(EvalOutcome {
        report: EvalReport {
            sequences,
            combined,
        },
        pairing,
    })
}

fn score_files(config: &EvalConfig, files: &SequenceFiles) -> Result<SequenceScores, EvalError> {
    let results = mot::read_results(&files.results)?;
    let frames = sequence_frames(
        config.format,
        config.class,
        config.gt_layout,
        files,
        &results,
    )?;
    score_sequence(
        &frames.frames,
        frames.unmatched,
        config.iou_threshold,
        frames.frame_base,
    )
    .map_err(|source| EvalError::Prepare {
        sequence: files.name.clone(),
        source,
    })
}

/// One sequence's ground truth read from disk and combined with tracker (or detector) boxes
/// under the benchmark's rules.
pub(crate) struct SequenceFrames {
    pub frames: Vec<FrameInput>,
    pub unmatched: UnmatchedRules,
    /// Frame number of the first timestep as the files write it.
    pub frame_base: usize,
}

pub(crate) fn sequence_frames(
    format: DataFormat,
    class: EvalClass,
    gt_layout: Option<GtLayout>,
    files: &SequenceFiles,
    boxes: &[MotTrackBox],
) -> Result<SequenceFrames, EvalError> {
    let rules_error = |source| EvalError::Rules {
        sequence: files.name.clone(),
        source,
    };
    Ok(match format {
        DataFormat::Mot => {
            let (_, gt) = mot::read_ground_truth_as(&files.gt, gt_layout)?;
            let n = rules::mot_frame_count(&gt, boxes, files.seq_length);
            let (frames, unmatched) = rules::mot_frames(&gt, boxes, n).map_err(rules_error)?;
            SequenceFrames {
                frames,
                unmatched,
                frame_base: 1,
            }
        }
        DataFormat::Kitti => {
            let labels = kitti::read_labels(&files.gt)?;
            let n = rules::kitti_frame_count(&labels, boxes);
            let (frames, unmatched) =
                rules::kitti_frames(&labels, boxes, class, n).map_err(rules_error)?;
            SequenceFrames {
                frames,
                unmatched,
                frame_base: 0,
            }
        }
    })
}
