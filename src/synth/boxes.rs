//! Seeded detector-output scenes for particle mode: moving boxes with known identities, the
//! detections a box detector would give for them (noisy, sometimes missed for a run of frames),
//! and false boxes, with logit-like scores that overlap between true and false boxes.
//!
//! Used by the particle tracker's tests and benches (the "dense generated scene": 30 objects).

use crate::core::geometry::{BoxCxcywh, BoxXywh};
use crate::core::particle::tracker::Detection;
use crate::core::rng::Rng;
use crate::formats::mot::{MotDetection, MotGroundTruth};

#[derive(Clone, Debug, PartialEq)]
pub struct BoxSceneConfig {
    pub width_px: f64,
    pub height_px: f64,
    pub frames: u32,
    /// Objects in view at any time (a leaving object is replaced by a new one).
    pub objects: usize,
    /// Chance per frame that a visible object's detection is missing.
    pub miss: f64,
    /// Chance per frame that an object starts a run of missed frames (an occlusion)…
    pub occlusion_start: f64,
    /// …of up to this many frames.
    pub occlusion_max_frames: u32,
    /// Expected false boxes per frame.
    pub clutter_per_frame: f64,
    /// Box noise, fraction of the box size (standard deviation).
    pub noise_fraction: f64,
    /// Mean and standard deviation of the raw (logit) score of true and of false boxes.
    pub true_score: (f64, f64),
    pub false_score: (f64, f64),
}

impl Default for BoxSceneConfig {
    fn default() -> Self {
        BoxSceneConfig {
            width_px: 1242.0,
            height_px: 375.0,
            frames: 200,
            objects: 8,
            miss: 0.05,
            occlusion_start: 0.01,
            occlusion_max_frames: 6,
            clutter_per_frame: 1.0,
            noise_fraction: 0.03,
            true_score: (3.0, 1.5),
            false_score: (-0.5, 1.5),
        }
    }
}

/// A generated sequence: per frame (1-based index = position + 1) the detections, and the ground
/// truth in MOT form.
#[derive(Clone, Debug, PartialEq)]
pub struct BoxScene {
    pub frames: Vec<Vec<Detection>>,
    pub ground_truth: Vec<MotGroundTruth>,
}

impl BoxScene {
    /// The detections as MOTChallenge rows (frame 1 = the first frame).
    pub fn mot_detections(&self) -> Vec<MotDetection> {
        self.frames
            .iter()
            .enumerate()
            .flat_map(|(k, frame)| {
                frame.iter().map(move |d| MotDetection {
                    frame: k as u32 + 1,
                    bbox: d.bbox.to_xywh(),
                    score: d.score,
                })
            })
            .collect()
    }
}

struct Object {
    id: u64,
    cx: f64,
    cy: f64,
    w: f64,
    h: f64,
    vx: f64,
    vy: f64,
    growth: f64,
    hidden_for: u32,
}

fn new_object(rng: &mut Rng, id: u64, c: &BoxSceneConfig) -> Object {
    let h = rng.uniform_in(0.08, 0.35) * c.height_px;
    let w = h * rng.uniform_in(1.0, 2.2);
    Object {
        id,
        cx: rng.uniform_in(0.05, 0.95) * c.width_px,
        cy: rng.uniform_in(0.4, 0.75) * c.height_px,
        w,
        h,
        vx: rng.normal() * 0.004 * c.width_px,
        vy: rng.normal() * 0.001 * c.height_px,
        growth: 1.0 + rng.normal() * 0.004,
        hidden_for: 0,
    }
}

pub fn generate(config: &BoxSceneConfig, seed: u64) -> BoxScene {
    let c = config;
    let mut rng = Rng::seed_from_u64(seed);
    let mut next_id = 1;
    let mut objects: Vec<Object> = (0..c.objects)
        .map(|_| {
            next_id += 1;
            new_object(&mut rng, next_id - 1, c)
        })
        .collect();
    let mut frames = Vec::with_capacity(c.frames as usize);
    let mut ground_truth = Vec::new();
    for frame in 1..=c.frames {
        let mut detections = Vec::new();
        for o in objects.iter_mut() {
            o.cx += o.vx;
            o.cy += o.vy;
            o.w *= o.growth;
            o.h *= o.growth;
        }
        // Objects that left the image (or grew out of proportion) are replaced.
        for o in objects.iter_mut() {
            let gone = o.cx + o.w / 2.0 < 0.0
                || o.cx - o.w / 2.0 > c.width_px
                || o.h < 10.0
                || o.h > c.height_px * 0.6;
            if gone {
                *o = new_object(&mut rng, next_id, c);
                next_id += 1;
            }
        }
        for o in objects.iter_mut() {
            let bbox = BoxXywh {
                x: o.cx - o.w / 2.0,
                y: o.cy - o.h / 2.0,
                w: o.w,
                h: o.h,
            };
            ground_truth.push(MotGroundTruth {
                frame,
                id: o.id,
                bbox,
                consider: true,
                class: Some(1),
                visibility: Some(1.0),
            });
            if o.hidden_for == 0 && rng.chance(c.occlusion_start) {
                o.hidden_for = 1 + rng.below(u64::from(c.occlusion_max_frames)) as u32;
            }
            if o.hidden_for > 0 {
                o.hidden_for -= 1;
                continue;
            }
            if rng.chance(c.miss) {
                continue;
            }
            let n = c.noise_fraction;
            detections.push(Detection {
                bbox: BoxCxcywh::from_xywh(BoxXywh {
                    x: bbox.x + rng.normal() * n * o.w,
                    y: bbox.y + rng.normal() * n * o.h,
                    w: (o.w * (1.0 + rng.normal() * n)).max(2.0),
                    h: (o.h * (1.0 + rng.normal() * n)).max(2.0),
                }),
                score: c.true_score.0 + rng.normal() * c.true_score.1,
                variance_px2: None,
            });
        }
        // Poisson clutter by inversion.
        let mut count = 0;
        let (mut p, limit) = (1.0, (-c.clutter_per_frame).exp());
        loop {
            p *= rng.uniform();
            if p <= limit {
                break;
            }
            count += 1;
        }
        for _ in 0..count {
            let h = rng.uniform_in(0.05, 0.3) * c.height_px;
            let w = h * rng.uniform_in(0.8, 2.5);
            detections.push(Detection {
                bbox: BoxCxcywh::from_xywh(BoxXywh {
                    x: rng.uniform_in(0.0, c.width_px - w),
                    y: rng.uniform_in(0.2, 0.8) * c.height_px - h / 2.0,
                    w,
                    h,
                }),
                score: c.false_score.0 + rng.normal() * c.false_score.1,
                variance_px2: None,
            });
        }
        // Detector output order carries no identity.
        for k in (1..detections.len()).rev() {
            detections.swap(k, rng.below(k as u64 + 1) as usize);
        }
        frames.push(detections);
    }
    BoxScene {
        frames,
        ground_truth,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scenes_are_seeded_and_hold_what_was_asked() {
        let c = BoxSceneConfig {
            frames: 50,
            objects: 30,
            ..BoxSceneConfig::default()
        };
        let a = generate(&c, 3);
        assert_eq!(a, generate(&c, 3));
        assert_ne!(a, generate(&c, 4));
        assert_eq!(a.frames.len(), 50);
        assert_eq!(a.ground_truth.len(), 50 * 30);
        let boxes: usize = a.frames.iter().map(Vec::len).sum();
        assert!(
            boxes > 50 * 30 * 8 / 10,
            "most objects are detected: {boxes}"
        );
        assert!(a
            .frames
            .iter()
            .flatten()
            .all(|d| d.bbox.w > 0.0 && d.bbox.h > 0.0));
    }
}
