//! Step 6 of a frame, first half: the output frame's candidates ([`OutputFrame`]) and the
//! pixel form of a reported track.

use super::config::{OutputFrame, ParticleConfig};
use super::labels::TrackMeta;
use super::motion::{BoxState, CX, CY, H, W};
use super::posterior::Posterior;
use super::state::{Bin, Component, ImageSize};
use super::tracker::TrackReport;
use crate::core::geometry::BoxCxcywh;

/// A component that may be reported this frame.
#[derive(Clone, Copy, Debug)]
pub(super) struct Candidate {
    pub component: Component,
    /// The share of the weight holding it that associates it with a box.
    pub detected_share: f64,
    /// The mean logit of those boxes' probabilities.
    pub mean_logit: f64,
}

/// The output frame's candidates: with `map_bin` the heaviest bin's components, with
/// `marginal` every key of any kept bin (its Gaussian from the heaviest bin holding it), judged
/// over all particles.
pub(super) fn gather_candidates(
    candidates: &mut Vec<Candidate>,
    config: &ParticleConfig,
    new_bins: &[Bin],
    posterior: &Posterior,
) {
    candidates.clear();
    match config.output {
        OutputFrame::MapBin => {
            for comp in &new_bins[0].components {
                let (detected_share, mean_logit) = posterior
                    .winner_detected
                    .iter()
                    .find(|d| d.key == comp.key)
                    .map_or((0.0, 0.0), |d| (d.detected_share, d.mean_logit));
                candidates.push(Candidate {
                    component: *comp,
                    detected_share,
                    mean_logit,
                });
            }
        }
        OutputFrame::Marginal => {
            for comp in new_bins.iter().flat_map(|b| &b.components) {
                if candidates.iter().any(|o| o.component.key == comp.key) {
                    continue;
                }
                let k = posterior
                    .keys
                    .iter()
                    .position(|&k| k == comp.key)
                    .expect("every kept component's key is one of the frame's keys");
                let detected = posterior.key_detected_total[k];
                let mean_logit = if detected > 0.0 {
                    posterior.key_logit_total[k] / detected
                } else {
                    0.0
                };
                candidates.push(Candidate {
                    component: *comp,
                    detected_share: detected / posterior.key_existence[k],
                    mean_logit,
                });
            }
        }
    }
}

/// A state's box in pixels.
pub(super) fn pixels(state: &BoxState, image: ImageSize) -> BoxCxcywh {
    let (sw, sh) = (image.width_px, image.height_px);
    BoxCxcywh {
        cx: state.axes[CX].position() * sw,
        cy: state.axes[CY].position() * sh,
        w: state.axes[W].position() * sw,
        h: state.axes[H].position() * sh,
    }
}

/// What a report says of a track besides its state.
pub(super) struct ReportOf<'a> {
    pub id: u64,
    pub existence: f64,
    pub meta: &'a TrackMeta,
    pub detected: bool,
}

/// The report of a track in state `state`, after `steps` frames.
pub(super) fn report(
    of: ReportOf<'_>,
    state: &BoxState,
    steps: u64,
    image: ImageSize,
) -> TrackReport {
    let scale = [
        image.width_px,
        image.height_px,
        image.width_px,
        image.height_px,
    ];
    let mut variance_px2 = [0.0; 4];
    let mut velocity_px_s = [0.0; 4];
    for a in 0..4 {
        variance_px2[a] = state.axes[a].pp() * scale[a] * scale[a];
        velocity_px_s[a] = state.axes[a].rate() * scale[a];
    }
    TrackReport {
        id: of.id,
        bbox: pixels(state, image),
        variance_px2,
        velocity_px_s,
        existence: of.existence,
        age_frames: (steps - of.meta.born_step.min(steps)) as u32 + 1,
        hits: of.meta.hits,
        detected: of.detected,
    }
}
