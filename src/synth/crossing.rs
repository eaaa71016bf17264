//! A second occupancy-scene generator, written apart from [`super::occupancy`] (issue #19) so
//! that the occupancy tracker can be developed on scenes it was not shaped by: elliptical blobs
//! on crossing paths whose blobs merge and split, weak objects that stay at p ≈ 0.55–0.7 all
//! their life, single frames in which an object is uncertain (p ≈ 0.42–0.52, not absent), small
//! short-lived clutter blobs, pixel noise, and objects that enter and leave at the borders.
//!
//! Maps are 16-bit (`value / 65535` = P(occupied)). Each phenomenon can be switched off
//! ([`Phenomena`]) to see which one a tracker fails on. Pure: a config and a seed give the same
//! maps and ground truth, bit for bit.

use crate::core::geometry::BoxXywh;
use crate::core::rng::Rng;
use crate::formats::mot::MotGroundTruth;

/// Which difficulties a scene has.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Phenomena {
    /// Pairs of objects on paths that meet: their blobs merge, then split.
    pub crossings: bool,
    /// About a third of the objects sit at p ≈ 0.55–0.7 for their whole life.
    pub weak: bool,
    /// About 8 % of an object's frames have its pixels at p ≈ 0.42–0.52.
    pub dropouts: bool,
    /// Small blobs of one or two frames, about two a frame.
    pub clutter: bool,
    /// Gaussian pixel noise (σ = 0.05) on every pixel.
    pub noise: bool,
}

impl Phenomena {
    pub const ALL: Phenomena = Phenomena {
        crossings: true,
        weak: true,
        dropouts: true,
        clutter: true,
        noise: true,
    };
    pub const NONE: Phenomena = Phenomena {
        crossings: false,
        weak: false,
        dropouts: false,
        clutter: false,
        noise: false,
    };
}

#[derive(Clone, Debug, PartialEq)]
pub struct CrossingConfig {
    pub width: usize,
    pub height: usize,
    pub frames: usize,
    /// Objects over the sequence (each crosses the image once).
    pub objects: usize,
    pub phenomena: Phenomena,
}

/// Background P(occupied) before noise.
const BACKGROUND: f64 = 0.03;
const WEAK: (f64, f64) = (0.55, 0.70);
const STRONG: (f64, f64) = (0.85, 0.97);
const UNCERTAIN: (f64, f64) = (0.42, 0.52);
const DROPOUT_RATE: f64 = 0.08;
const CLUTTER_PER_FRAME: f64 = 2.0;
const NOISE_SIGMA: f64 = 0.05;
/// A ground-truth box is scored when at least this much of the object is inside the map.
const MIN_VISIBLE: f64 = 0.3;

/// One object: an ellipse moving at constant velocity.
#[derive(Clone, Debug)]
struct Object {
    id: u64,
    /// Centre at frame 0 (may be outside the map) and velocity, pixels and pixels per frame.
    x0: f64,
    y0: f64,
    vx: f64,
    vy: f64,
    /// Full width and height.
    w: f64,
    h: f64,
    level: f64,
}

impl Object {
    fn centre(&self, t: f64) -> (f64, f64) {
        (self.x0 + self.vx * t, self.y0 + self.vy * t)
    }
}

/// One frame: the map (row-major, 16-bit) and its ground truth.
#[derive(Clone, Debug, PartialEq)]
pub struct CrossingFrame {
    pub probability: Vec<u16>,
    pub ground_truth: Vec<MotGroundTruth>,
}

/// A whole sequence, generated from `seed`.
pub struct CrossingScene {
    config: CrossingConfig,
    objects: Vec<Object>,
    rng: Rng,
    frame: usize,
}

/// A speed, pixels a frame, that takes an object across the map in about `frames` frames.
fn crossing_speed(rng: &mut Rng, width: f64, frames: f64) -> f64 {
    rng.uniform_in(0.9, 1.6) * width / frames
}

impl CrossingScene {
    pub fn new(config: CrossingConfig, seed: u64) -> Self {
        let mut rng = Rng::seed_from_u64(seed ^ 0x6372_6f73_7369_6e67);
        let (w, h, n) = (
            config.width as f64,
            config.height as f64,
            config.frames.max(1) as f64,
        );
        let mut objects = Vec::with_capacity(config.objects);
        let mut id = 1;
        while objects.len() < config.objects {
            let size = |rng: &mut Rng| {
                (
                    rng.uniform_in(0.07, 0.15) * w.max(h),
                    rng.uniform_in(0.12, 0.24) * h,
                )
            };
            let level = |rng: &mut Rng| {
                let (lo, hi) = if config.phenomena.weak && rng.chance(0.33) {
                    WEAK
                } else {
                    STRONG
                };
                rng.uniform_in(lo, hi)
            };
            // Each object is in the map for about 60–100 % of the sequence, entering and
            // leaving at the left or right border (or already in the map at the start).
            let pair = config.phenomena.crossings && objects.len() + 1 < config.objects;
            if pair {
                // Two objects from opposite sides that meet at (mx, my) at frame tm.
                let (mx, my) = (rng.uniform_in(0.25, 0.75) * w, rng.uniform_in(0.3, 0.7) * h);
                let tm = rng.uniform_in(0.2, 0.8) * n;
                for side in [1.0, -1.0] {
                    let vx = side * crossing_speed(&mut rng, w, n);
                    let vy = rng.uniform_in(-0.1, 0.1) * h / n;
                    let (ow, oh) = size(&mut rng);
                    objects.push(Object {
                        id,
                        x0: mx - vx * tm,
                        y0: my + rng.uniform_in(-0.08, 0.08) * h - vy * tm,
                        vx,
                        vy,
                        w: ow,
                        h: oh,
                        level: level(&mut rng),
                    });
                    id += 1;
                }
            } else {
                let side = if rng.chance(0.5) { 1.0 } else { -1.0 };
                let vx = side * crossing_speed(&mut rng, w, n);
                let start = rng.uniform_in(-0.3, 0.6) * n;
                let (ow, oh) = size(&mut rng);
                let x_entry = if side > 0.0 { -ow / 2.0 } else { w + ow / 2.0 };
                objects.push(Object {
                    id,
                    x0: x_entry - vx * start,
                    y0: rng.uniform_in(0.2, 0.8) * h,
                    vx,
                    vy: rng.uniform_in(-0.15, 0.15) * h / n,
                    w: ow,
                    h: oh,
                    level: level(&mut rng),
                });
                id += 1;
            }
        }
        CrossingScene {
            config,
            objects,
            rng,
            frame: 0,
        }
    }
}

/// Draws an ellipse of `level` with a soft two-pixel rim into `p` (max with what is there).
#[allow(clippy::too_many_arguments)]
fn draw_ellipse(
    p: &mut [f64],
    width: usize,
    height: usize,
    cx: f64,
    cy: f64,
    rx: f64,
    ry: f64,
    level: f64,
) {
    let span = |c: f64, r: f64, n: usize| -> Option<(usize, usize)> {
        let (lo, hi) = ((c - r).floor().max(0.0), (c + r).ceil().min(n as f64 - 1.0));
        (hi >= lo).then_some((lo as usize, hi as usize))
    };
    let (Some((x_lo, x_hi)), Some((y_lo, y_hi))) = (span(cx, rx, width), span(cy, ry, height))
    else {
        return;
    };
    let rim = 2.0 / rx.min(ry).max(1.0);
    for y in y_lo..=y_hi {
        for x in x_lo..=x_hi {
            let (dx, dy) = ((x as f64 + 0.5 - cx) / rx, (y as f64 + 0.5 - cy) / ry);
            let r = (dx * dx + dy * dy).sqrt();
            if r >= 1.0 {
                continue;
            }
            let edge = ((1.0 - r) / rim).min(1.0);
            let v = BACKGROUND + (level - BACKGROUND) * edge;
            let cell = &mut p[y * width + x];
            if v > *cell {
                *cell = v;
            }
        }
    }
}

impl Iterator for CrossingScene {
    type Item = CrossingFrame;

    fn next(&mut self) -> Option<CrossingFrame> {
        if self.frame >= self.config.frames {
            return None;
        }
        let (width, height) = (self.config.width, self.config.height);
        let (wf, hf) = (width as f64, height as f64);
        let t = self.frame as f64;
        let ph = self.config.phenomena;
        let mut p = vec![BACKGROUND; width * height];
        let mut ground_truth = Vec::new();
        for o in &self.objects {
            let (cx, cy) = o.centre(t);
            let (left, top) = (cx - o.w / 2.0, cy - o.h / 2.0);
            let (x0, x1) = (left.max(0.0), (left + o.w).min(wf));
            let (y0, y1) = (top.max(0.0), (top + o.h).min(hf));
            // Every object draws a number each frame, seen or not, so that switching one
            // phenomenon off leaves the others' draws where they were.
            let dropout = self.rng.chance(DROPOUT_RATE) && ph.dropouts;
            let uncertain = self.rng.uniform_in(UNCERTAIN.0, UNCERTAIN.1);
            if x1 <= x0 || y1 <= y0 {
                continue;
            }
            let level = if dropout { uncertain } else { o.level };
            draw_ellipse(&mut p, width, height, cx, cy, o.w / 2.0, o.h / 2.0, level);
            let visible = (x1 - x0) * (y1 - y0) / (o.w * o.h);
            if visible >= MIN_VISIBLE {
                ground_truth.push(MotGroundTruth {
                    frame: self.frame as u32 + 1,
                    id: o.id,
                    bbox: BoxXywh {
                        x: x0,
                        y: y0,
                        w: x1 - x0,
                        h: y1 - y0,
                    },
                    consider: true,
                    class: Some(1),
                    visibility: Some(visible.min(1.0)),
                });
            }
        }
        // Clutter: a Poisson count of small blobs (Knuth's method, the mean is small).
        let mut clutter = 0;
        let limit = (-CLUTTER_PER_FRAME).exp();
        let mut product = self.rng.uniform();
        while product > limit {
            clutter += 1;
            product *= self.rng.uniform();
        }
        for _ in 0..clutter {
            let (cx, cy) = (self.rng.uniform() * wf, self.rng.uniform() * hf);
            let r = self.rng.uniform_in(0.008, 0.02) * wf.max(hf);
            let level = self.rng.uniform_in(0.55, 0.9);
            if ph.clutter {
                draw_ellipse(&mut p, width, height, cx, cy, r, r * 0.8, level);
            }
        }
        let probability = p
            .iter()
            .map(|&v| {
                let v = if ph.noise {
                    v + NOISE_SIGMA * self.rng.normal()
                } else {
                    v
                };
                (v.clamp(0.0, 1.0) * 65535.0).round() as u16
            })
            .collect();
        self.frame += 1;
        Some(CrossingFrame {
            probability,
            ground_truth,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::geometry::iou;

    fn config(phenomena: Phenomena) -> CrossingConfig {
        CrossingConfig {
            width: 400,
            height: 150,
            frames: 60,
            objects: 8,
            phenomena,
        }
    }

    fn at(frame: &CrossingFrame, width: usize, x: f64, y: f64) -> f64 {
        frame.probability[y as usize * width + x as usize] as f64 / 65535.0
    }

    #[test]
    fn a_seed_gives_the_same_scene_and_another_seed_another() {
        let a: Vec<_> = CrossingScene::new(config(Phenomena::ALL), 3).collect();
        let b: Vec<_> = CrossingScene::new(config(Phenomena::ALL), 3).collect();
        let c: Vec<_> = CrossingScene::new(config(Phenomena::ALL), 4).collect();
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.len(), 60);
    }

    #[test]
    fn objects_enter_leave_cross_and_are_where_their_boxes_say() {
        let frames: Vec<_> = CrossingScene::new(config(Phenomena::NONE), 1).collect();
        let ids = |f: &CrossingFrame| f.ground_truth.iter().map(|g| g.id).collect::<Vec<_>>();
        let mut ever = std::collections::BTreeSet::new();
        for f in &frames {
            ever.extend(ids(f));
            for g in &f.ground_truth {
                let (cx, cy) = (g.bbox.x + g.bbox.w / 2.0, g.bbox.y + g.bbox.h / 2.0);
                if g.visibility == Some(1.0) {
                    assert!(at(f, 400, cx, cy) > 0.8, "object {} at its centre", g.id);
                }
            }
        }
        assert!(ever.len() >= 6, "most objects show up: {ever:?}");
        assert!(
            ids(&frames[0]) != ids(&frames[59]),
            "objects enter and leave"
        );
        // Without crossings no pair is built to meet; with them, blobs overlap somewhere.
        let overlaps = |frames: &[CrossingFrame]| {
            frames.iter().any(|f| {
                f.ground_truth.iter().enumerate().any(|(i, a)| {
                    f.ground_truth[i + 1..]
                        .iter()
                        .any(|b| iou(&a.bbox.to_xyxy(), &b.bbox.to_xyxy()) > 0.2)
                })
            })
        };
        let crossing: Vec<_> = CrossingScene::new(
            CrossingConfig {
                phenomena: Phenomena {
                    crossings: true,
                    ..Phenomena::NONE
                },
                ..config(Phenomena::NONE)
            },
            1,
        )
        .collect();
        assert!(overlaps(&crossing), "crossing objects merge");
    }

    #[test]
    fn dropouts_are_uncertain_not_absent_and_weak_objects_stay_weak() {
        let with = |ph: Phenomena| -> Vec<f64> {
            CrossingScene::new(config(ph), 2)
                .flat_map(|f| {
                    f.ground_truth
                        .iter()
                        .filter(|g| g.visibility == Some(1.0))
                        .map(|g| {
                            at(
                                &f,
                                400,
                                g.bbox.x + g.bbox.w / 2.0,
                                g.bbox.y + g.bbox.h / 2.0,
                            )
                        })
                        .collect::<Vec<_>>()
                })
                .collect()
        };
        let centres = with(Phenomena {
            dropouts: true,
            ..Phenomena::NONE
        });
        let uncertain = centres
            .iter()
            .filter(|&&v| (0.41..0.53).contains(&v))
            .count();
        let share = uncertain as f64 / centres.len() as f64;
        assert!((0.03..0.15).contains(&share), "dropout share {share}");
        assert!(centres.iter().all(|&v| v > 0.41), "never absent");
        let weak = with(Phenomena {
            weak: true,
            ..Phenomena::NONE
        });
        assert!(weak.iter().any(|&v| (0.55..0.71).contains(&v)));
        assert!(with(Phenomena::NONE).iter().all(|&v| v >= 0.85 - 1e-4));
    }
}
