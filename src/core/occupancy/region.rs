//! The pixels a track is scored on: for a matched track its cluster and the unoccupied pixels
//! its hypotheses can reach, for an unmatched one the unoccupied pixels around its predicted
//! box (evidence of absence); and the guide its cluster gives the proposal.

use nalgebra::Vector4;

use super::cluster::Cluster;
use super::likelihood::{PixelBox, Region, NOT_MEMBER};
use super::map::{extend_unoccupied_codes, pixel_codes};
use super::motion::{corners, pixel_box, sd};
use super::state::TrackState;
use super::tracker::StepContext;

/// How far, in standard deviations, particle boxes are expected to reach from the prediction.
pub(super) const REACH_SIGMAS: f64 = 3.0;

/// A measurement's pixels: the region of the image, and a code per pixel of it (row-major,
/// [`NOT_MEMBER`] outside the pixel set). Reused across tracks.
#[derive(Debug, Default)]
pub(super) struct PixelSet {
    pub region: Region,
    pub codes: Vec<u16>,
}

/// What bounds a matched track's measurement besides its own prediction.
pub(super) struct ClusterEvidence<'a> {
    pub cluster: &'a Cluster,
    /// The other tracks' predicted boxes: occupied pixels inside them are theirs to explain.
    pub others: &'a [PixelBox],
    /// The smallest box holding every hypothesis drawn for the track.
    pub particles: Option<PixelBox>,
}

impl PixelSet {
    /// A matched track's measurement: the occupied pixels of its cluster, and every unoccupied
    /// pixel of the region the hypotheses can touch — the cluster's box and the predicted box
    /// (grown by three standard deviations), both grown by the margin and the likelihood's
    /// rings. Occupied pixels of other clusters are not part of it. Covering the whole reach
    /// matters: a box that spreads over empty pixels must pay for them wherever it spreads.
    pub fn cluster(&mut self, frame: &StepContext, track: &TrackState, with: ClusterEvidence) {
        let (probability, width, height) = (
            frame.map.probabilities(),
            frame.map.width(),
            frame.map.height(),
        );
        let cluster = with.cluster;
        let grow = i64::from(frame.config.margin_px) + frame.tables.rings() as i64;
        let predicted = corners(&track.mean);
        let reach_x = REACH_SIGMAS * (sd(track, 0) + sd(track, 2) / 2.0);
        let reach_y = REACH_SIGMAS * (sd(track, 1) + sd(track, 3) / 2.0);
        let x0 = (i64::from(cluster.x1).min((predicted.x1 - reach_x).floor() as i64) - grow)
            .clamp(0, width as i64);
        let y0 = (i64::from(cluster.y1).min((predicted.y1 - reach_y).floor() as i64) - grow)
            .clamp(0, height as i64);
        let x1 = (i64::from(cluster.x2).max((predicted.x2 + reach_x).ceil() as i64) + grow)
            .clamp(0, width as i64);
        let y1 = (i64::from(cluster.y2).max((predicted.y2 + reach_y).ceil() as i64) + grow)
            .clamp(0, height as i64);
        // Every hypothesis drawn, grown by the rings, lies inside too: each box pays for every
        // pixel it spreads over (and is scored on the tables' unclamped fast path).
        let rings = frame.tables.rings() as i64;
        let (x0, y0, x1, y1) = match with.particles {
            Some(p) => (
                x0.min(p.x1 - rings).clamp(0, width as i64),
                y0.min(p.y1 - rings).clamp(0, height as i64),
                x1.max(p.x2 + rings).clamp(0, width as i64),
                y1.max(p.y2 + rings).clamp(0, height as i64),
            ),
            None => (x0, y0, x1, y1),
        };
        let (rw, rh) = ((x1 - x0) as usize, (y1 - y0) as usize);
        self.region = Region {
            x0,
            y0,
            width: rw,
            height: rh,
        };
        // The region's unoccupied pixels (the occupied ones of other clusters are left out)...
        unoccupied_codes(probability, width, self.region, &mut self.codes);
        let local = &mut self.codes;
        // ... and the cluster's own occupied pixels: after this, the codes of 256..512 in the
        // region are exactly the cluster's pixels.
        for run in &cluster.runs {
            let (y, a, b) = (run.y as usize, run.x1 as usize, run.x2 as usize);
            let at = (y - y0 as usize) * rw + (a - x0 as usize);
            pixel_codes(
                &probability[y * width + a..y * width + b],
                &mut local[at..at + b - a],
            );
        }
        // Occupied pixels inside another track's predicted box (and not inside this one's) are
        // that track's to explain: without this, a box grows over a touching neighbour, whose
        // pixels read as evidence for any box that covers them.
        let own = pixel_box(&track.mean);
        for other in with.others {
            let (ax, bx) = (
                (other.x1 - x0).clamp(0, rw as i64) as usize,
                (other.x2 - x0).clamp(0, rw as i64) as usize,
            );
            let (ay, by) = (
                (other.y1 - y0).clamp(0, rh as i64) as usize,
                (other.y2 - y0).clamp(0, rh as i64) as usize,
            );
            for ry in ay..by {
                for rx in ax..bx {
                    let (x, y) = (x0 + rx as i64, y0 + ry as i64);
                    let inside_own = x >= own.x1 && x < own.x2 && y >= own.y1 && y < own.y2;
                    let c = &mut local[ry * rw + rx];
                    if (256..NOT_MEMBER).contains(c) && !inside_own {
                        *c = NOT_MEMBER;
                    }
                }
            }
        }
    }

    /// The unoccupied pixels around a track's predicted box: evidence that it is not there.
    pub fn absence(&mut self, frame: &StepContext, track: &TrackState) {
        let (width, height) = (frame.map.width(), frame.map.height());
        let b = pixel_box(&track.mean);
        let m = i64::from(frame.config.absence_margin_px);
        let x0 = (b.x1 - m).clamp(0, width as i64);
        let y0 = (b.y1 - m).clamp(0, height as i64);
        let x1 = (b.x2 + m).clamp(0, width as i64);
        let y1 = (b.y2 + m).clamp(0, height as i64);
        self.region = Region {
            x0,
            y0,
            width: (x1 - x0) as usize,
            height: (y1 - y0) as usize,
        };
        unoccupied_codes(
            frame.map.probabilities(),
            width,
            self.region,
            &mut self.codes,
        );
    }
}

/// The smallest box holding every one of `boxes` (None for none).
pub(super) fn extent(boxes: &[PixelBox]) -> Option<PixelBox> {
    let first = *boxes.first()?;
    Some(boxes.iter().fold(first, |e, b| PixelBox {
        x1: e.x1.min(b.x1),
        y1: e.y1.min(b.y1),
        x2: e.x2.max(b.x2),
        y2: e.y2.max(b.y2),
    }))
}

/// The guide of a track's proposal: its cluster's bounding box, cut to the reach of the
/// prediction (the predicted box grown by [`REACH_SIGMAS`] standard deviations of its edges),
/// as (cx, cy, w, h); None when they do not meet.
pub(super) fn guide_box(c: &Cluster, track: &TrackState) -> Option<Vector4<f64>> {
    let predicted = corners(&track.mean);
    let reach_x = REACH_SIGMAS * (sd(track, 0) + sd(track, 2) / 2.0);
    let reach_y = REACH_SIGMAS * (sd(track, 1) + sd(track, 3) / 2.0);
    let x1 = f64::from(c.x1).max(predicted.x1 - reach_x);
    let y1 = f64::from(c.y1).max(predicted.y1 - reach_y);
    let x2 = f64::from(c.x2).min(predicted.x2 + reach_x);
    let y2 = f64::from(c.y2).min(predicted.y2 + reach_y);
    (x2 - x1 >= 1.0 && y2 - y1 >= 1.0)
        .then(|| Vector4::new((x1 + x2) / 2.0, (y1 + y2) / 2.0, x2 - x1, y2 - y1))
}

// `extend_unoccupied_codes` leaves occupied pixels out with 512.
const _: () = assert!(NOT_MEMBER == 512);

/// The codes of the image rectangle `region` into `out` (row-major), with [`NOT_MEMBER`] for
/// its occupied pixels. One pass, written without branches so that it vectorises; `out` is
/// written, not first cleared.
fn unoccupied_codes(probability: &[f32], width: usize, region: Region, out: &mut Vec<u16>) {
    let (x0, y0, rw, rh) = (region.x0, region.y0, region.width, region.height);
    out.clear();
    out.reserve(rw * rh);
    let row_start = |ry: usize| (y0 as usize + ry) * width + x0 as usize;
    for ry in 0..rh {
        if ry + PREFETCH_ROWS < rh {
            prefetch(&probability[row_start(ry + PREFETCH_ROWS)..][..rw]);
        }
        extend_unoccupied_codes(&probability[row_start(ry)..][..rw], out);
    }
}

/// How many rows ahead [`unoccupied_codes`] asks for the map's cache lines: a region's rows
/// lie a map row apart, too far for the hardware prefetchers, and the map has usually left
/// the cache since the pass that found its runs.
const PREFETCH_ROWS: usize = 8;

/// Asks the CPU to bring the cache lines of `values` into the cache (a hint only: no effect
/// on any result).
#[inline]
fn prefetch(values: &[f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
        const PER_LINE: usize = 64 / std::mem::size_of::<f32>();
        for chunk in values.chunks(PER_LINE) {
            // SAFETY: SSE is part of x86-64, and a prefetch reads nothing (any address is
            // allowed; these are inside `values`).
            unsafe { _mm_prefetch::<_MM_HINT_T0>(chunk.as_ptr().cast()) };
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = values;
}
