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
pub use crate::formats::particle::SampleScores;
use crate::inference::boxes::{BoxDetections, BoxHead, DetectOptions};
use crate::inference::occupancy::OccupancyNet;
use crate::wire::convert::{self, FrameContent};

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
            sample_scores: settings.camera.sample_scores,
        }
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
