//! The benchmarks' rules: which ground-truth boxes are scored, which are distractors, which
//! regions are ignored, for MOTChallenge and KITTI. Turns parsed rows into per-frame
//! [`FrameInput`]s; pure (the caller reads the files).

use std::fmt;

use thiserror::Error;

use super::prepare::{FrameInput, GtBox, GtRole, TrackerBox, UnmatchedRules};
use crate::formats::kitti::{KittiClass, KittiLabel};
use crate::formats::mot::{MotGroundTruth, MotTrackBox};

/// The object class scored in a run.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EvalClass {
    Car,
    Pedestrian,
    Cyclist,
}

impl EvalClass {
    pub fn name(self) -> &'static str {
        match self {
            EvalClass::Car => "car",
            EvalClass::Pedestrian => "pedestrian",
            EvalClass::Cyclist => "cyclist",
        }
    }

    fn kitti_class(self) -> KittiClass {
        match self {
            EvalClass::Car => KittiClass::Car,
            EvalClass::Pedestrian => KittiClass::Pedestrian,
            EvalClass::Cyclist => KittiClass::Cyclist,
        }
    }

    /// The KITTI class whose boxes neither count nor are punished when tracked as this one:
    /// vans for cars, sitting people for pedestrians (the devkit's choice); cyclists have none.
    fn kitti_neighbour(self) -> Option<KittiClass> {
        match self {
            EvalClass::Car => Some(KittiClass::Van),
            EvalClass::Pedestrian => Some(KittiClass::PersonSitting),
            EvalClass::Cyclist => None,
        }
    }
}

impl fmt::Display for EvalClass {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// KITTI devkit limits: objects more occluded or truncated than this are distractors.
pub const KITTI_MAX_OCCLUSION: i32 = 2;
pub const KITTI_MAX_TRUNCATION: i32 = 0;

/// MOT16/17 ground-truth class ids (MOTChallenge devkit numbering).
pub const MOT_PEDESTRIAN: u32 = 1;
/// Person on vehicle, static person, distractor, reflection: tracking them is not an error.
pub const MOT_DISTRACTOR_CLASSES: [u32; 4] = [2, 7, 8, 12];
/// Highest class id the MOTChallenge devkit defines (13 = crowd).
pub const MOT_MAX_CLASS: u32 = 13;

#[derive(Debug, Error, PartialEq)]
pub enum RulesError {
    #[error("{what} has frame {frame}, beyond the sequence's {num_frames} frames")]
    FrameOutOfRange {
        what: &'static str,
        frame: u64,
        num_frames: usize,
    },
    #[error(
        "ground truth mixes rows with a class (MOT16/17 layout) and rows with -1 (MOT15 layout)"
    )]
    MixedClassColumn,
    #[error(
        "ground truth has class {class} in frame {frame}; MOTChallenge defines 1..={MOT_MAX_CLASS}"
    )]
    UnknownClass { class: u32, frame: u32 },
}

/// Number of timesteps of a MOTChallenge sequence: `seqLength` when the sequence says, else
/// the last frame that ground truth or results mention.
pub fn mot_frame_count(
    gt: &[MotGroundTruth],
    results: &[MotTrackBox],
    seq_length: Option<u32>,
) -> usize {
    seq_length.map(|n| n as usize).unwrap_or_else(|| {
        let gt_last = gt.iter().map(|g| g.frame).max().unwrap_or(0);
        let results_last = results.iter().map(|r| r.frame).max().unwrap_or(0);
        gt_last.max(results_last) as usize
    })
}

/// Number of timesteps of a KITTI sequence: one past the last 0-based frame of either file
/// (results are 1-based, so their last frame number is already that).
pub fn kitti_frame_count(labels: &[KittiLabel], results: &[MotTrackBox]) -> usize {
    let gt_end = labels
        .iter()
        .map(|l| l.frame as usize + 1)
        .max()
        .unwrap_or(0);
    let results_end = results.iter().map(|r| r.frame as usize).max().unwrap_or(0);
    gt_end.max(results_end)
}

fn tracker_frames(results: &[MotTrackBox], frames: &mut [FrameInput]) -> Result<(), RulesError> {
    let num_frames = frames.len();
    for r in results {
        let frame = frames
            .get_mut(r.frame as usize - 1)
            .ok_or(RulesError::FrameOutOfRange {
                what: "results",
                frame: u64::from(r.frame),
                num_frames,
            })?;
        frame.tracker.push(TrackerBox {
            id: r.id,
            bbox: r.bbox.to_xyxy(),
        });
    }
    Ok(())
}

/// MOTChallenge rules. Ground truth with a class column (MOT16/17) scores pedestrians with
/// `consider = 1`, treats classes 2, 7, 8, 12 as distractors and other classes as context;
/// ground truth without (MOT15) scores every box with `consider = 1`. Results frames are 1-based
/// like the ground truth's.
pub fn mot_frames(
    gt: &[MotGroundTruth],
    results: &[MotTrackBox],
    num_frames: usize,
) -> Result<(Vec<FrameInput>, UnmatchedRules), RulesError> {
    let with_class = gt.iter().filter(|g| g.class.is_some()).count();
    if with_class != 0 && with_class != gt.len() {
        return Err(RulesError::MixedClassColumn);
    }
    let mut frames = vec![FrameInput::default(); num_frames];
    for g in gt {
        let role = match g.class {
            None if g.consider => GtRole::Scored,
            None => GtRole::MatchOnly,
            Some(class) if class > MOT_MAX_CLASS => {
                return Err(RulesError::UnknownClass {
                    class,
                    frame: g.frame,
                })
            }
            Some(class) if MOT_DISTRACTOR_CLASSES.contains(&class) => GtRole::Distractor,
            Some(MOT_PEDESTRIAN) if g.consider => GtRole::Scored,
            Some(_) => GtRole::MatchOnly,
        };
        let frame = frames
            .get_mut(g.frame as usize - 1)
            .ok_or(RulesError::FrameOutOfRange {
                what: "ground truth",
                frame: u64::from(g.frame),
                num_frames,
            })?;
        frame.gt.push(GtBox {
            id: g.id,
            bbox: g.bbox.to_xyxy(),
            role,
        });
    }
    tracker_frames(results, &mut frames)?;
    Ok((frames, UnmatchedRules::NONE))
}

/// KITTI devkit rules for `class`: objects of the class with occlusion ≤ 2 and truncation ≤ 0
/// are scored, more occluded or truncated ones and the neighbouring class are distractors,
/// `DontCare` boxes are ignore regions, other classes play no part. Every result box is taken
/// to be of `class`; result frame = KITTI frame + 1.
pub fn kitti_frames(
    labels: &[KittiLabel],
    results: &[MotTrackBox],
    class: EvalClass,
    num_frames: usize,
) -> Result<(Vec<FrameInput>, UnmatchedRules), RulesError> {
    let evaluated = class.kitti_class();
    let neighbour = class.kitti_neighbour();
    let mut frames = vec![FrameInput::default(); num_frames];
    for label in labels {
        let frame = frames
            .get_mut(label.frame as usize)
            .ok_or(RulesError::FrameOutOfRange {
                what: "ground truth",
                frame: u64::from(label.frame),
                num_frames,
            })?;
        if label.class == KittiClass::DontCare {
            frame.ignore_regions.push(label.bbox);
            continue;
        }
        let role = if label.class == evaluated {
            if label.occluded > KITTI_MAX_OCCLUSION || label.truncated > KITTI_MAX_TRUNCATION {
                GtRole::Distractor
            } else {
                GtRole::Scored
            }
        } else if Some(label.class) == neighbour {
            GtRole::Distractor
        } else {
            continue;
        };
        frame.gt.push(GtBox {
            // Non-DontCare labels have ids ≥ 0 (the parser checks).
            id: label.track_id as u64,
            bbox: label.bbox,
            role,
        });
    }
    tracker_frames(results, &mut frames)?;
    Ok((frames, UnmatchedRules::KITTI))
}
