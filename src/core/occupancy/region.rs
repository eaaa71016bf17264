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
        // Occupied pixels nearer to another track's predicted box than to this one's are that
        // track's to explain: the tracks that share a cluster split its pixels by their
        // predictions (L∞ distance, in rings; a pixel inside this track's box, or as near to it
        // as to any other, stays). Without this, a box grows over a touching neighbour, whose
        // pixels read as evidence for any box that covers them.
        let own = pixel_box(&track.mean);
        let region_box = PixelBox {
            x1: x0,
            y1: y0,
            x2: x1,
            y2: y1,
        };
        let near = near_boxes(with.others, region_box);
        if near.is_empty() {
            return;
        }
        let mut rivals = Vec::new();
        for run in &cluster.runs {
            let (y, a, b) = (i64::from(run.y), i64::from(run.x1), i64::from(run.x2));
            run_rivals(&own, &near, y, a, b, &mut rivals);
            if rivals.is_empty() {
                continue;
            }
            let row = (y - y0) as usize * rw;
            for x in a..b {
                if owner_is_other(&own, &rivals, x, y) {
                    local[row + (x - x0) as usize] = NOT_MEMBER;
                }
            }
        }
    }

    /// The unoccupied pixels around a track's predicted box, and under every hypothesis drawn
    /// for it (`particles`, grown by the likelihood's rings): evidence that it is not there.
    /// Covering every hypothesis matters: a box that lies partly outside the pixels looked at
    /// pays only for the part inside, and such boxes would carry the mean weight — the object
    /// would seem to have merely moved out of view.
    pub fn absence(
        &mut self,
        frame: &StepContext,
        track: &TrackState,
        particles: Option<PixelBox>,
    ) {
        let (width, height) = (frame.map.width(), frame.map.height());
        let b = pixel_box(&track.mean);
        let m = i64::from(frame.config.absence_margin_px);
        let rings = frame.tables.rings() as i64;
        let (mut x0, mut y0, mut x1, mut y1) = (b.x1 - m, b.y1 - m, b.x2 + m, b.y2 + m);
        if let Some(p) = particles {
            (x0, y0) = (x0.min(p.x1 - rings), y0.min(p.y1 - rings));
            (x1, y1) = (x1.max(p.x2 + rings), y1.max(p.y2 + rings));
        }
        let x0 = x0.clamp(0, width as i64);
        let y0 = y0.clamp(0, height as i64);
        let x1 = x1.clamp(0, width as i64);
        let y1 = y1.clamp(0, height as i64);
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

/// The boxes of `others` that meet `region`: the only ones that can be nearer than a track's
/// own box to pixels of its measurement. (Boxes just outside could be nearer to a pixel on the
/// region's rim; such pixels are far from every box and weigh nothing either way.)
fn near_boxes(others: &[PixelBox], region: PixelBox) -> Vec<PixelBox> {
    others
        .iter()
        .filter(|b| b.x1 < region.x2 && region.x1 < b.x2 && b.y1 < region.y2 && region.y1 < b.y2)
        .copied()
        .collect()
}

/// The boxes of `near` that may be strictly nearer than `own` to some pixel of the run
/// `a..b` of row `y`, into `out`: a box whose distance to every pixel of the run is at least
/// the largest distance of `own` to one (its ring distance along a row is convex, so the
/// largest is at an end of the run) can be nearer to none. For most runs none can, and the
/// pixel-by-pixel test is skipped: the split is the same, only cheaper.
fn run_rivals(own: &PixelBox, near: &[PixelBox], y: i64, a: i64, b: i64, out: &mut Vec<PixelBox>) {
    out.clear();
    if a >= b || near.is_empty() {
        return;
    }
    let gap = |lo: i64, hi: i64, v: i64| (lo - v).max(v + 1 - hi).max(0);
    let own_far =
        gap(own.y1, own.y2, y)
            .max(gap(own.x1, own.x2, a))
            .max(gap(own.x1, own.x2, b - 1));
    if own_far == 0 {
        return;
    }
    out.extend(near.iter().copied().filter(|o| {
        // The nearest a pixel of the run comes to `o` along x: 0 if the run meets its columns.
        let dx = if b <= o.x1 {
            o.x1 - (b - 1)
        } else if a >= o.x2 {
            a + 1 - o.x2
        } else {
            0
        };
        gap(o.y1, o.y2, y).max(dx) < own_far
    }));
}

/// Whether pixel (x, y) is strictly nearer (in L∞ rings) to one of `others` than to `own`.
#[inline]
fn owner_is_other(own: &PixelBox, others: &[PixelBox], x: i64, y: i64) -> bool {
    let d_own = own.ring(x, y);
    d_own > 0 && others.iter().any(|o| o.ring(x, y) < d_own)
}

/// A cluster's bounding box.
pub(super) fn cluster_bounds(c: &Cluster) -> PixelBox {
    PixelBox {
        x1: i64::from(c.x1),
        y1: i64::from(c.y1),
        x2: i64::from(c.x2),
        y2: i64::from(c.y2),
    }
}

/// The bounding box of the occupied pixels of `c` inside `limit` that a track with predicted
/// box `own` explains: those not nearer to one of the other tracks' predicted boxes, `others`
/// (the split of step 4, [`PixelSet::cluster`]). None when there are none.
fn own_part(c: &Cluster, own: PixelBox, others: &[PixelBox], limit: PixelBox) -> Option<PixelBox> {
    let near = near_boxes(others, limit);
    let (mut x1, mut y1, mut x2, mut y2) = (i64::MAX, i64::MAX, i64::MIN, i64::MIN);
    let mut rivals = Vec::new();
    for run in &c.runs {
        let y = i64::from(run.y);
        if y < limit.y1 || y >= limit.y2 {
            continue;
        }
        let (a, b) = (
            i64::from(run.x1).max(limit.x1),
            i64::from(run.x2).min(limit.x2),
        );
        if a >= b {
            continue;
        }
        run_rivals(&own, &near, y, a, b, &mut rivals);
        if rivals.is_empty() {
            (x1, x2) = (x1.min(a), x2.max(b));
            (y1, y2) = (y1.min(y), y2.max(y + 1));
            continue;
        }
        for x in a..b {
            if !owner_is_other(&own, &rivals, x, y) {
                (x1, x2) = (x1.min(x), x2.max(x + 1));
                (y1, y2) = (y1.min(y), y2.max(y + 1));
            }
        }
    }
    (x1 < x2 && y1 < y2).then_some(PixelBox { x1, y1, x2, y2 })
}

/// A track's part of a cluster it shares ([`own_part`]) as the guide of its proposal, cut to
/// the reach of the prediction as a whole cluster guides a track that is alone on it; None when
/// the part is empty or out of reach.
pub(super) fn shared_guide_box(
    c: &Cluster,
    track: &TrackState,
    others: &[PixelBox],
) -> Option<Vector4<f64>> {
    own_part(c, pixel_box(&track.mean), others, cluster_bounds(c))
        .and_then(|part| guide_box(part, track))
}

/// What can be seen of a track's object: its part of its cluster ([`own_part`]) within its box
/// grown by `grow` of its width and height on each side. The likelihood's best box is the one
/// that pays least for empty pixels, so for a rounded blob it is the box inside it, not around
/// it; the extent is the box a user compares with the object's.
pub(super) fn extent_box(
    c: &Cluster,
    track: &TrackState,
    others: &[PixelBox],
    grow: f64,
) -> Option<PixelBox> {
    let m = &track.mean;
    let limit = PixelBox::snap(
        m[0],
        m[1],
        m[2] * (1.0 + 2.0 * grow),
        m[3] * (1.0 + 2.0 * grow),
    );
    own_part(c, pixel_box(m), others, limit)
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

/// The guide of a track's proposal: `bounds` (its cluster's bounding box, or its part of a
/// shared one), cut to the reach of the prediction (the predicted box grown by
/// [`REACH_SIGMAS`] standard deviations of its edges), as (cx, cy, w, h); None when they do
/// not meet.
pub(super) fn guide_box(bounds: PixelBox, track: &TrackState) -> Option<Vector4<f64>> {
    let predicted = corners(&track.mean);
    let reach_x = REACH_SIGMAS * (sd(track, 0) + sd(track, 2) / 2.0);
    let reach_y = REACH_SIGMAS * (sd(track, 1) + sd(track, 3) / 2.0);
    // Pixel edges are small integers: exact as f64.
    let x1 = (bounds.x1 as f64).max(predicted.x1 - reach_x);
    let y1 = (bounds.y1 as f64).max(predicted.y1 - reach_y);
    let x2 = (bounds.x2 as f64).min(predicted.x2 + reach_x);
    let y2 = (bounds.y2 as f64).min(predicted.y2 + reach_y);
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
