//! A frame's boxes as the filter reads them: checked, normalised into measurements with their
//! calibrated probabilities, thresholded (threshold sets), capped at [`MAX_MEMBERS`] per pass,
//! and grouped by origin across Monte-Carlo passes (birth groups).

use nalgebra::Vector4;

use super::clusters::MAX_MEMBERS;
use super::config::{CutBoxes, ParticleConfig, SetMode};
use super::motion::{Cut, Measurement, CX, CY, H, UNCUT, W};
use super::rates::ScoreRefinement;
use super::state::ImageSize;
use super::tracker::{Detection, Frame, InputError};
use crate::core::assignment::{greedy_matching, ScoredPair};
use crate::core::calibration::logit;
use crate::core::geometry::{iou, BoxXywh};

/// One box of the frame, ready for the filter.
#[derive(Clone, Copy, Debug)]
pub(super) struct FrameBox {
    pub measurement: Measurement,
    /// Calibrated probability that the box is real (refined online when
    /// `score_memory_frames` > 0).
    pub probability: f64,
    /// The log-odds of the configured calibration alone (the refinement's bin).
    pub base_logit: f64,
    /// Birth group (origin) within the frame.
    pub group: u32,
    pub pixels: BoxXywh,
}

/// The frame's boxes per pass (scratch: rebuilt every frame).
#[derive(Debug, Default)]
pub(super) struct FrameBoxes {
    pub passes: Vec<Vec<FrameBox>>,
    /// Where each pass's boxes start in the flat box index over all passes.
    pub pass_base: Vec<usize>,
    /// (later pass's box, pass-0 box) pairs that overlap enough to share a birth group.
    group_pairs: Vec<ScoredPair>,
    /// Per later pass's box, the pass-0 box whose group it joins.
    joined: Vec<Option<usize>>,
    taken_ref: Vec<bool>,
}

impl FrameBoxes {
    /// Boxes over all passes.
    pub fn total(&self) -> usize {
        self.passes.iter().map(Vec::len).sum()
    }

    /// The boxes of pass `p` (none when the frame has no such pass).
    pub fn pass(&self, p: usize) -> &[FrameBox] {
        self.passes.get(p).map_or(&[], |v| v.as_slice())
    }

    /// (pass, box) of a flat box index.
    pub fn locate(&self, flat: usize) -> (usize, usize) {
        let p = self.pass_base.partition_point(|&b| b <= flat) - 1;
        (p, flat - self.pass_base[p])
    }

    /// The box of a flat box index.
    pub fn flat(&self, flat: usize) -> &FrameBox {
        let (p, j) = self.locate(flat);
        &self.passes[p][j]
    }

    /// Checks the frame and reads its boxes; returns how many were dropped beyond
    /// [`MAX_MEMBERS`]. A rejected frame leaves everything but this scratch as it was.
    pub fn prepare(
        &mut self,
        frame: Frame<'_>,
        config: &ParticleConfig,
        image: ImageSize,
        refinement: &ScoreRefinement,
    ) -> Result<usize, InputError> {
        let pass_count = pass_count(frame, &config.detection_sets)?;
        let pass = |p: usize| -> &[Detection] {
            match frame {
                Frame::Boxes(b) => b,
                Frame::Samples(s) => &s[p],
            }
        };
        for p in 0..pass_count {
            check_pass(p, pass(p))?;
        }
        self.passes.resize_with(pass_count, Vec::new);
        self.passes.truncate(pass_count);
        let mut dropped = 0;
        for (p, out) in self.passes.iter_mut().enumerate() {
            out.clear();
            for d in pass(p) {
                let base = config.calibration.probability(d.score);
                let base_logit = logit(base);
                let probability = refinement.probability(config, base, base_logit);
                if let SetMode::Threshold { probability: tau } = config.detection_sets {
                    if probability < tau {
                        continue;
                    }
                }
                out.push(FrameBox {
                    measurement: measurement(d, config, image),
                    probability,
                    base_logit,
                    group: 0,
                    pixels: d.bbox.to_xywh(),
                });
            }
            if out.len() > MAX_MEMBERS {
                // Keep the most probable boxes (stable order among equals).
                out.sort_by(|a, b| b.probability.total_cmp(&a.probability));
                dropped += out.len() - MAX_MEMBERS;
                out.truncate(MAX_MEMBERS);
            }
        }
        self.assign_groups();
        self.pass_base.clear();
        let mut total_boxes = 0;
        for pass in &self.passes {
            self.pass_base.push(total_boxes);
            total_boxes += pass.len();
        }
        Ok(dropped)
    }

    /// Birth groups: pass 0's boxes are groups 0..m0; a later pass's box joins the group of the
    /// pass-0 box it overlaps most (IoU ≥ 0.5, one-to-one, greedy), else a new group.
    fn assign_groups(&mut self) {
        let mut groups = 0u32;
        if let Some(first) = self.passes.first_mut() {
            for (k, b) in first.iter_mut().enumerate() {
                b.group = k as u32;
            }
            groups = first.len() as u32;
        }
        for p in 1..self.passes.len() {
            let (head, tail) = self.passes.split_at_mut(p);
            let (reference, pass) = (&head[0], &mut tail[0]);
            let pairs = &mut self.group_pairs;
            pairs.clear();
            for (k, b) in pass.iter().enumerate() {
                for (r, a) in reference.iter().enumerate() {
                    let o = iou(&b.pixels.to_xyxy(), &a.pixels.to_xyxy());
                    if o >= 0.5 {
                        pairs.push(ScoredPair {
                            score: o,
                            row: k,
                            col: r,
                        });
                    }
                }
            }
            greedy_matching(
                pairs,
                pass.len(),
                reference.len(),
                &mut self.joined,
                &mut self.taken_ref,
            );
            for (b, joined) in pass.iter_mut().zip(&self.joined) {
                match joined {
                    Some(r) => b.group = reference[*r].group,
                    None => {
                        b.group = groups;
                        groups += 1;
                    }
                }
            }
        }
    }

    /// Birth groups of the frame (new keys).
    pub fn group_count(&self) -> u64 {
        self.passes
            .iter()
            .flat_map(|p| p.iter().map(|b| b.group + 1))
            .max()
            .unwrap_or(0) as u64
    }
}

/// Passes the filter reads: all of them for Monte-Carlo sets, else the first (if any).
fn pass_count(frame: Frame<'_>, sets: &SetMode) -> Result<usize, InputError> {
    let available = match frame {
        Frame::Boxes(_) => 1,
        Frame::Samples(s) => s.len(),
    };
    match sets {
        SetMode::MonteCarlo if available == 0 => Err(InputError::NoPasses),
        SetMode::MonteCarlo => Ok(available),
        _ => Ok(available.min(1)),
    }
}

/// The first box of a pass that no tracker can read, as an error.
fn check_pass(p: usize, boxes: &[Detection]) -> Result<(), InputError> {
    for (index, d) in boxes.iter().enumerate() {
        let b = d.bbox;
        let what = if ![b.cx, b.cy, b.w, b.h].iter().all(|v| v.is_finite()) {
            Some("box is not finite")
        } else if b.w <= 0.0 || b.h <= 0.0 {
            Some("box width and height must be positive")
        } else if d.score.is_nan() {
            Some("score is NaN")
        } else if d
            .variance_px2
            .is_some_and(|v| !v.iter().all(|x| x.is_finite() && *x >= 0.0))
        {
            Some("variance must be finite and non-negative")
        } else {
            None
        };
        if let Some(what) = what {
            return Err(InputError::Box {
                pass: p,
                index,
                what,
            });
        }
    }
    Ok(())
}

/// Normalised measurement of a pixel box.
pub(super) fn measurement(d: &Detection, c: &ParticleConfig, image: ImageSize) -> Measurement {
    let (sw, sh) = (image.width_px, image.height_px);
    let b = d.bbox;
    let z = Vector4::new(b.cx / sw, b.cy / sh, b.w / sw, b.h / sh);
    let floor = c.measurement_std_floor_px;
    let variance = match d.variance_px2 {
        Some(v) => Vector4::new(
            v[CX].max(floor * floor) / (sw * sw),
            v[CY].max(floor * floor) / (sh * sh),
            v[W].max(floor * floor) / (sw * sw),
            v[H].max(floor * floor) / (sh * sh),
        ),
        None => {
            let std = |fraction: f64, extent_px: f64, scale: f64| {
                let s = (fraction * extent_px).max(floor) / scale;
                s * s
            };
            Vector4::new(
                std(c.measurement_std_position, b.w, sw),
                std(c.measurement_std_position, b.h, sh),
                std(c.measurement_std_size, b.w, sw),
                std(c.measurement_std_size, b.h, sh),
            )
        }
    };
    let cut = match c.cut_boxes {
        CutBoxes::Measured => UNCUT,
        CutBoxes::Censored => {
            let b = b.to_xywh().to_xyxy();
            let side = |low: f64, high: f64, extent: f64| match (low <= 1.0, high >= extent - 1.0) {
                (true, false) => Cut::Low,
                (false, true) => Cut::High,
                _ => Cut::None,
            };
            [side(b.x1, b.x2, sw), side(b.y1, b.y2, sh)]
        }
    };
    Measurement { z, variance, cut }
}
