//! Where tracks start and end: births on clusters no track took and on the parts of taken
//! clusters that no track's box explains; the end of tracks that lost their existence, left
//! the image, shrank to slivers or duplicate a more certain track.

use super::cluster::{cluster_runs, Cluster, Run};
use super::likelihood::PixelBox;
use super::motion::{corners, Vector};
use super::state::{OccupancyState, TrackState};
use super::tracker::OccupancyConfig;
use crate::core::calibration::logit;
use crate::core::geometry::iou;

/// A left-over part of a cluster starts a track only if it fills at least this share of its
/// bounding box: what a box lagging behind its object (or an occluded object's track) leaves
/// is an L-shaped or ragged strip, an object that joined the cluster is compact.
const RESIDUAL_MIN_FILL: f64 = 0.6;

/// Starts the frame's tracks. First from the part of a taken cluster that no track's updated
/// box explains: an object that appeared touching a tracked one joined its cluster. Boxes are
/// grown by the gap a cluster bridges and by their uncertainty; the left-over part must be at
/// least `min_residual_side_px` across both ways and compact: the slivers a box lagging its
/// object leaves are thinner or ragged. (Looking for these parts before the updates, around
/// the predicted boxes, started more tracks on such slivers.) Then on every cluster no track
/// took that is large enough.
pub(super) fn births(
    config: &OccupancyConfig,
    state: &mut OccupancyState,
    clusters: &[Cluster],
    taken: &[bool],
    residual: &mut Vec<Run>,
) {
    let covering: Vec<PixelBox> = state
        .tracks
        .iter()
        .map(|t| {
            let grow = |i: usize| f64::from(config.gap_px) + t.cov[(i, i)].sqrt();
            PixelBox::snap(
                t.mean[0],
                t.mean[1],
                t.mean[2] + 2.0 * (grow(0) + grow(2) / 2.0),
                t.mean[3] + 2.0 * (grow(1) + grow(3) / 2.0),
            )
        })
        .collect();
    let mut residual_births = Vec::new();
    for (c, cluster) in clusters.iter().enumerate() {
        if !taken[c] || cluster.pixels < config.min_birth_pixels {
            continue;
        }
        residual_runs(cluster, &covering, residual);
        for part in cluster_runs(residual, config.gap_px) {
            let side = f64::from((part.x2 - part.x1).min(part.y2 - part.y1));
            let area = f64::from(part.x2 - part.x1) * f64::from(part.y2 - part.y1);
            if part.pixels >= config.min_birth_pixels
                && side >= config.min_residual_side_px
                && part.pixels as f64 >= RESIDUAL_MIN_FILL * area
            {
                residual_births.push(part);
            }
        }
    }
    for part in &residual_births {
        state.birth(config, part);
    }
    for (c, cluster) in clusters.iter().enumerate() {
        if !taken[c] && cluster.pixels >= config.min_birth_pixels {
            state.birth(config, cluster);
        }
    }
}

/// Ends tracks: below the kill level, non-finite, (mostly) outside the `width × height`
/// image (it can no longer be observed), narrower or lower than `min_size_px`; then of two
/// that overlap by more than `duplicate_iou`, the less certain (then the younger).
pub(super) fn prune(
    config: &OccupancyConfig,
    tracks: &mut Vec<TrackState>,
    width: usize,
    height: usize,
) {
    let kill = logit(config.kill_existence);
    let min_visible = config.min_visible_fraction;
    let min_size = config.min_size_px;
    tracks.retain(|t| {
        t.log_odds >= kill
            && t.mean.iter().all(|v| v.is_finite())
            && t.cov.iter().all(|v| v.is_finite())
            && visible_fraction(&t.mean, width, height) >= min_visible
            && t.mean[2] >= min_size
            && t.mean[3] >= min_size
    });
    // Duplicates: the more certain (then the older) track stays. Boxes are at least 1 × 1 px
    // here, so `iou` gives the bits of the plain formula.
    let mut order: Vec<usize> = (0..tracks.len()).collect();
    order.sort_by(|&a, &b| {
        let (ta, tb) = (&tracks[a], &tracks[b]);
        tb.log_odds.total_cmp(&ta.log_odds).then(ta.id.cmp(&tb.id))
    });
    let mut keep = vec![true; tracks.len()];
    for (i, &a) in order.iter().enumerate() {
        if !keep[a] {
            continue;
        }
        for &b in &order[i + 1..] {
            if keep[b]
                && iou(&corners(&tracks[a].mean), &corners(&tracks[b].mean)) > config.duplicate_iou
            {
                keep[b] = false;
            }
        }
    }
    let mut k = 0;
    tracks.retain(|_| {
        k += 1;
        keep[k - 1]
    });
}

/// Share of a box's area inside the image.
fn visible_fraction(mean: &Vector, width: usize, height: usize) -> f64 {
    let b = corners(mean);
    let area = (b.x2 - b.x1) * (b.y2 - b.y1);
    let visible = (b.x2.min(width as f64) - b.x1.max(0.0)).max(0.0)
        * (b.y2.min(height as f64) - b.y1.max(0.0)).max(0.0);
    if area > 0.0 {
        visible / area
    } else {
        0.0
    }
}

/// The runs of `cluster` outside every one of `boxes`, in raster order.
fn residual_runs(cluster: &Cluster, boxes: &[PixelBox], out: &mut Vec<Run>) {
    out.clear();
    let mut cuts: Vec<(i64, i64)> = Vec::new();
    for run in &cluster.runs {
        let y = i64::from(run.y);
        cuts.clear();
        cuts.extend(
            boxes
                .iter()
                .filter(|b| b.y1 <= y && y < b.y2)
                .map(|b| (b.x1, b.x2)),
        );
        cuts.sort_unstable();
        let mut x = i64::from(run.x1);
        let end = i64::from(run.x2);
        for &(a, b) in &cuts {
            if a > x {
                let stop = a.min(end);
                if stop > x {
                    out.push(Run {
                        y: run.y,
                        x1: x as u32,
                        x2: stop as u32,
                    });
                }
            }
            x = x.max(b);
            if x >= end {
                break;
            }
        }
        if x < end {
            out.push(Run {
                y: run.y,
                x1: x as u32,
                x2: end as u32,
            });
        }
    }
}
