//! The pipeline's detector stage: camera frames through a detector the shell loaded.
//!
//! A particle pipeline runs its own box head (its seeded dropout generators make Monte-Carlo
//! passes repeat for the same frames); an occupancy pipeline shares the occupancy network,
//! which holds no per-stream state.
//!
//! A detector whose head samples the heatmap (`DetectorMeta::membership`) gives Monte-Carlo
//! sets that differ in which detections they hold; [`SampleScores`] says which score each box of
//! such a set carries into the particle filter (whose `mc` mode still draws every box of the
//! particle's pass with its calibrated probability).

use std::sync::Arc;

use super::StepError;
use crate::core::particle::tracker::SetMode;
use crate::formats::config::OccupancySettings;
use crate::formats::particle::ParticleSettings;
use crate::inference::boxes::{BoxDetections, BoxHead, DetectOptions};
use crate::inference::occupancy::OccupancyNet;
use crate::wire::convert::{self, FrameContent};

/// The score a box of a membership-sampled Monte-Carlo set carries (the filter reads its
/// calibrated probability, and its `mc` mode keeps the box with that probability).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum SampleScores {
    /// The peak as sample k saw it (the sampled heatmap value): the reading, and the
    /// best of the three on the generated camera sequences
    /// (`docs/RESULTS.md`, issue #19).
    #[default]
    Sampled,
    /// The detection's frequency over the K samples: the filter's probability of the box is its
    /// frequency (under the default `sigmoid` calibration), and the box is in the sets where it
    /// passed. The filter's own draw then thins it once more: a particle holds it at a rate of
    /// frequency², which a filter reading the sample's membership as given would not do.
    Frequency,
    /// Probability 1 − 10⁻⁶: membership comes from the samples alone (a particle of pass k
    /// holds exactly sample k's boxes), so a box's share of the particles is its frequency. The
    /// tracks' reported scores lose the detector's confidence.
    Kept,
    /// The head's heatmap samples are not used: every set holds every detection (the
    /// deterministic peaks at or above `min_score`) with its peak, as from a `fixed` head.
    Fixed,
}

impl std::str::FromStr for SampleScores {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "frequency" => Ok(SampleScores::Frequency),
            "sampled" => Ok(SampleScores::Sampled),
            "kept" => Ok(SampleScores::Kept),
            "fixed" => Ok(SampleScores::Fixed),
            other => Err(format!(
                "sample scores {other:?}: expected sampled, frequency, kept or fixed"
            )),
        }
    }
}

/// Rewrites the scores of the Monte-Carlo sets' boxes as `policy` says (only detections with
/// a frequency, that is from a head that samples the heatmap, are touched).
pub fn apply_sample_scores(found: &mut BoxDetections, policy: SampleScores) {
    for set in &mut found.samples {
        for b in set.iter_mut() {
            let Some(frequency) = found.detections[b.detection].frequency else {
                continue;
            };
            b.score = match policy {
                SampleScores::Frequency => frequency,
                SampleScores::Sampled => b.score,
                SampleScores::Kept => 1.0,
                SampleScores::Fixed => b.score,
            };
        }
    }
}

/// A detector attached to a pipeline, with the settings it runs under.
pub enum Camera {
    /// A box detector's head: boxes (one pass, or Monte-Carlo passes for `mc` sets).
    Boxes {
        head: Box<BoxHead>,
        options: DetectOptions,
        /// Only these detector classes are tracked; `None` = all.
        tracked: Option<Vec<String>>,
        monte_carlo: bool,
        sample_scores: SampleScores,
    },
    /// The occupancy network: a probability map.
    Occupancy {
        net: Arc<OccupancyNet>,
        downscale: usize,
    },
}

impl Camera {
    /// A particle pipeline's camera stage, as its settings' `detector` section says.
    pub fn boxes(head: BoxHead, settings: &ParticleSettings) -> Self {
        Camera::Boxes {
            head: Box::new(head),
            options: DetectOptions::from(&settings.camera),
            tracked: settings.camera.classes.clone(),
            monte_carlo: settings.tracker.detection_sets == SetMode::MonteCarlo,
            sample_scores: SampleScores::default(),
        }
    }

    /// The same stage with another [`SampleScores`] (box detectors only).
    pub fn with_sample_scores(mut self, policy: SampleScores) -> Self {
        if let Camera::Boxes {
            sample_scores,
            options,
            ..
        } = &mut self
        {
            *sample_scores = policy;
            options.sample_membership = policy != SampleScores::Fixed;
        }
        self
    }

    /// An occupancy pipeline's camera stage.
    pub fn occupancy(net: Arc<OccupancyNet>, settings: &OccupancySettings) -> Self {
        Camera::Occupancy {
            net,
            downscale: settings.network_downscale,
        }
    }

    /// `width × height` interleaved RGB → the trackers' input, and the boxes left out for
    /// having no area.
    pub(super) fn run(
        &mut self,
        width: usize,
        height: usize,
        rgb: &[u8],
    ) -> Result<(FrameContent, usize), StepError> {
        let detector = |e: crate::inference::model::ModelError| StepError::Detector(e.to_string());
        match self {
            Camera::Boxes {
                head,
                options,
                tracked,
                monte_carlo,
                sample_scores,
            } => {
                let mut found = head
                    .detect_rgb(width, height, rgb, options)
                    .map_err(detector)?;
                if *monte_carlo {
                    apply_sample_scores(&mut found, *sample_scores);
                }
                Ok(convert::camera_boxes(
                    &found,
                    &head.meta().classes,
                    tracked.as_deref(),
                    *monte_carlo,
                ))
            }
            Camera::Occupancy { net, downscale } => Ok((
                FrameContent::Occupancy(
                    net.camera_map(width, height, rgb, *downscale)
                        .map_err(detector)?,
                ),
                0,
            )),
        }
    }
}
