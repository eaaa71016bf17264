//! Synthetic occupancy-map sequences with MOT ground truth.
//!
//! A scene is a set of rectangular objects (sides 4–20 % of the image's) moving at constant
//! velocity plus small random accelerations. They enter and leave through the image borders;
//! new ones arrive so that about [`SynthConfig::objects`] are in view at a time, and some are
//! sent on a course that crosses an object already in view, so occlusions happen in every
//! sequence of reasonable length. Objects have a depth: a nearer one hides a farther one.
//!
//! Each frame renders to a map of P(occupied):
//! - background at a low level (0.02–0.1, one per sequence), objects high (0.9–0.98, one per
//!   object), with a soft 1-pixel ring just outside each box at 30 % of the way from the
//!   background to the object's level (so thresholding at 0.5 gives back the box exactly);
//! - when `noise > 0`, artefacts whose number and size grow with the noise level, each lasting
//!   1–5 frames: false-occupancy ellipses on empty background, missed regions (parts of an
//!   object at low p), patches of p ≈ 0.5 ± 0.05 on empty background and on objects; then
//!   per-pixel Gaussian noise in logit space with standard deviation 2 · noise.
//!
//! At `noise = 0` the maps are clean: no artefacts and no pixel noise.
//!
//! Ground truth (MOTChallenge, MOT16/17 layout `frame,id,x,y,w,h,consider,class,visibility`):
//! one box per object whose box meets the image, in frame `map index + 1`, clipped to the image
//! (the map shows nothing beyond it). Occlusion does not shrink the box; an object with more
//! than 70 % of its full box hidden, by nearer objects or by lying outside the image, is written
//! as class 8 ("distractor", `consider = 0`): scoring then neither requires it to be tracked nor
//! counts a track on it as a false positive. Visible objects are class 1, `consider = 1`;
//! visibility is the share not hidden.
//!
//! Randomness: one [`Rng`] seeded from `seed ^ mix(sequence_index)` drives the scene; a second
//! stream, seeded from the first one's first draw, drives the artefacts and the pixel noise. So
//! the same seed with another noise level gives the same objects and ground truth, only the
//! maps differ.

use crate::core::calibration::logit;
use crate::core::geometry::BoxXywh;
use crate::eval::rules::MOT_PEDESTRIAN;

/// MOTChallenge class id 8, "distractor".
const MOT_DISTRACTOR: u32 = 8;
use crate::core::occupancy::map::OccupancyMap;
use crate::core::rng::Rng;
use crate::formats::mot::MotGroundTruth;

/// What to generate. Check user input before building one: see [`generate_sequence`] for the
/// preconditions.
#[derive(Clone, Debug, PartialEq)]
pub struct SynthConfig {
    /// Maps per sequence.
    pub frames: usize,
    /// Map width, pixels.
    pub width: usize,
    /// Map height, pixels.
    pub height: usize,
    /// Noise level in [0, 1]: 0 gives clean maps; artefact counts and sizes and the pixel noise
    /// grow with it.
    pub noise: f64,
    pub seed: u64,
    /// Objects in view at a time, roughly.
    pub objects: usize,
}

impl Default for SynthConfig {
    /// 100 frames of 1242 × 375 (a KITTI camera frame), noise 0.1, seed 0, 4 objects.
    fn default() -> Self {
        SynthConfig {
            frames: 100,
            width: 1242,
            height: 375,
            noise: 0.1,
            seed: 0,
            objects: 4,
        }
    }
}

/// A whole generated sequence.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticSequence {
    /// One map per frame, in order.
    pub maps: Vec<OccupancyMap>,
    /// Every frame's boxes, frame by frame, by id within a frame; `frame` is the map index + 1.
    pub ground_truth: Vec<MotGroundTruth>,
}

/// One generated frame.
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticFrame {
    pub map: OccupancyMap,
    /// This frame's boxes, by id.
    pub ground_truth: Vec<MotGroundTruth>,
}

/// Generates a whole sequence in memory (see [`SequenceGenerator`] to stream long ones).
///
/// # Panics
///
/// Under the same conditions as [`SequenceGenerator::new`].
pub fn generate_sequence(config: &SynthConfig, sequence_index: usize) -> SyntheticSequence {
    let mut maps = Vec::with_capacity(config.frames);
    let mut ground_truth = Vec::new();
    for frame in SequenceGenerator::new(config, sequence_index) {
        maps.push(frame.map);
        ground_truth.extend(frame.ground_truth);
    }
    SyntheticSequence { maps, ground_truth }
}

/// Mean crossing time of an object, frames (6 s at 10 Hz); each object's is 0.6–1.6 times it.
const CROSSING_FRAMES: f64 = 60.0;
/// Chance per frame that a missing object (below the target count) arrives.
const ARRIVAL_CHANCE: f64 = 0.15;
/// Chance per frame of an arrival beyond the target count, so the count varies.
const EXTRA_ARRIVAL_CHANCE: f64 = 0.02;
/// Share of arrivals sent to cross an object in view.
const CROSSING_CHANCE: f64 = 0.6;
/// Random acceleration, standard deviation per frame as a share of the speed (plus a floor).
const ACCELERATION_SHARE: f64 = 0.005;
/// Where an object's soft edge ring lies between the background (0) and the object (1); the
/// ring never lowers what is beneath it.
const RING_WEIGHT: f32 = 0.3;
/// Hidden share above which a ground-truth box is not scored.
const MAX_HIDDEN: f64 = 0.7;
/// Normal draws in the pixel-noise table (indexed by 16 random bits).
const NORMAL_TABLE_LEN: usize = 1 << 16;

/// Half-open pixel rectangle `[x0, x1) × [y0, y1)`; may lie partly or wholly outside the image.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    x0: i64,
    y0: i64,
    x1: i64,
    y1: i64,
}

impl Rect {
    fn is_empty(&self) -> bool {
        self.x1 <= self.x0 || self.y1 <= self.y0
    }

    fn area(&self) -> i64 {
        if self.is_empty() {
            0
        } else {
            (self.x1 - self.x0) * (self.y1 - self.y0)
        }
    }

    fn intersect(&self, other: &Rect) -> Rect {
        Rect {
            x0: self.x0.max(other.x0),
            y0: self.y0.max(other.y0),
            x1: self.x1.min(other.x1),
            y1: self.y1.min(other.y1),
        }
    }

    fn grow(&self, by: i64) -> Rect {
        Rect {
            x0: self.x0 - by,
            y0: self.y0 - by,
            x1: self.x1 + by,
            y1: self.y1 + by,
        }
    }
}

/// An artefact attached to an object, placed relative to its box: a missed region (low p) or
/// an uncertain patch (p ≈ 0.5).
#[derive(Clone, Debug)]
struct Decoration {
    /// Offset and size inside the object's box, pixels.
    dx: i64,
    dy: i64,
    w: i64,
    h: i64,
    p: f32,
    frames_left: u32,
}

#[derive(Clone, Debug)]
struct Object {
    id: u64,
    /// Top-left corner, pixels (sub-pixel; the rendered box is rounded).
    x: f64,
    y: f64,
    /// Pixels per frame.
    vx: f64,
    vy: f64,
    w: i64,
    h: i64,
    /// Smaller is nearer the sensor.
    depth: f64,
    p: f32,
    decorations: Vec<Decoration>,
}

impl Object {
    fn rect(&self) -> Rect {
        let (x0, y0) = (self.x.round() as i64, self.y.round() as i64);
        Rect {
            x0,
            y0,
            x1: x0 + self.w,
            y1: y0 + self.h,
        }
    }

    fn center(&self) -> (f64, f64) {
        (self.x + self.w as f64 / 2.0, self.y + self.h as f64 / 2.0)
    }
}

/// An artefact on the background: an ellipse of fixed p.
#[derive(Clone, Debug)]
struct Patch {
    cx: f64,
    cy: f64,
    /// Semi-axes, pixels.
    a: f64,
    b: f64,
    p: f32,
    frames_left: u32,
}

/// Streams the frames of one sequence; [`generate_sequence`] collects them.
pub struct SequenceGenerator {
    config: SynthConfig,
    /// Objects, arrivals and motion.
    scene: Rng,
    /// Artefacts and pixel noise: a separate stream, so the scene does not depend on the noise.
    noise: Rng,
    frame: usize,
    next_id: u64,
    objects: Vec<Object>,
    patches: Vec<Patch>,
    background: f32,
    /// `None` at noise 0.
    pixel_noise: Option<PixelNoise>,
}

/// Per-pixel noise p → σ(logit(p) + sd · z), made cheap: the polar method and two
/// transcendentals for each of 400 000 pixels would cost more than everything else together.
struct PixelNoise {
    /// Standard normal draws, indexed by 16 random bits.
    normals: Vec<f32>,
    /// Logit-space standard deviation.
    sd: f32,
    /// The background level (most pixels) after noise, for each normal draw: the same
    /// arithmetic as for any other pixel, done once per sequence.
    background: f32,
    noisy_background: Vec<f32>,
}

fn noisy(logit: f32, sd: f32, z: f32) -> f32 {
    1.0 / (1.0 + (-(logit + sd * z)).exp())
}

impl PixelNoise {
    fn new(rng: &mut Rng, sd: f64, background: f32) -> Self {
        let normals: Vec<f32> = (0..NORMAL_TABLE_LEN).map(|_| rng.normal() as f32).collect();
        let sd = sd as f32;
        let l = logit(background);
        let noisy_background = normals.iter().map(|&z| noisy(l, sd, z)).collect();
        PixelNoise {
            normals,
            sd,
            background,
            noisy_background,
        }
    }

    fn apply(&self, map: &mut [f32], rng: &mut Rng) {
        let mask = (NORMAL_TABLE_LEN - 1) as u64;
        // Away from the background the clean map is piecewise constant too: reuse the last
        // pixel's logit while p repeats.
        let (mut last_p, mut last_logit) = (f32::NAN, 0.0f32);
        for chunk in map.chunks_mut(4) {
            let mut bits = rng.next_u64();
            for p in chunk {
                let i = (bits & mask) as usize;
                bits >>= 16;
                if *p == self.background {
                    *p = self.noisy_background[i];
                    continue;
                }
                if *p != last_p {
                    last_p = *p;
                    last_logit = logit(*p);
                }
                *p = noisy(last_logit, self.sd, self.normals[i]);
            }
        }
    }
}

/// Spreads sequence indices over the seed space (SplitMix64's finaliser, a bijection), so
/// `seed ^ mix(i)` differs for every index.
fn mix(index: u64) -> u64 {
    let mut z = index.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// `floor(rate)` events plus one more with chance `frac(rate)`.
fn count(rng: &mut Rng, rate: f64) -> usize {
    let whole = rate.floor();
    whole as usize + usize::from(rng.chance(rate - whole))
}

fn lifetime(rng: &mut Rng) -> u32 {
    1 + rng.below(5) as u32
}

impl SequenceGenerator {
    /// # Panics
    ///
    /// If `width` or `height` is 0, `noise` is not in [0, 1], or `frames` exceeds `u32::MAX`
    /// (frame numbers are `u32`): callers validate user input first (`tracker synth` does).
    pub fn new(config: &SynthConfig, sequence_index: usize) -> Self {
        assert!(
            config.width > 0 && config.height > 0,
            "synthetic map of {} × {}: both sides must be at least 1",
            config.width,
            config.height
        );
        assert!(
            (0.0..=1.0).contains(&config.noise),
            "noise level {} is outside [0, 1]",
            config.noise
        );
        assert!(
            u32::try_from(config.frames).is_ok(),
            "{} frames do not fit u32 frame numbers",
            config.frames
        );
        let mut scene = Rng::seed_from_u64(config.seed ^ mix(sequence_index as u64));
        let mut noise = Rng::seed_from_u64(scene.next_u64());
        let background = scene.uniform_in(0.02, 0.1) as f32;
        let pixel_noise = (config.noise > 0.0)
            .then(|| PixelNoise::new(&mut noise, 2.0 * config.noise, background));
        let mut generator = SequenceGenerator {
            config: config.clone(),
            scene,
            noise,
            frame: 0,
            next_id: 1,
            objects: Vec::new(),
            patches: Vec::new(),
            background,
            pixel_noise,
        };
        for _ in 0..config.objects {
            generator.spawn_inside();
        }
        generator
    }

    fn image(&self) -> Rect {
        Rect {
            x0: 0,
            y0: 0,
            x1: self.config.width as i64,
            y1: self.config.height as i64,
        }
    }

    /// Side lengths in pixels: 4–20 % of the image's, correlated so boxes are not slivers.
    fn draw_size(&mut self) -> (i64, i64) {
        let (width, height) = (self.config.width as f64, self.config.height as f64);
        let wf = self.scene.uniform_in(0.04, 0.20);
        let hf = (wf * self.scene.uniform_in(0.6, 1.6)).clamp(0.04, 0.20);
        let side = |f: f64, len: f64| ((f * len).round().max(3.0)).min(len) as i64;
        (side(wf, width), side(hf, height))
    }

    /// Velocity of an object crossing the image: along x when `horizontal`, towards +axis when
    /// `forward`, taking 0.6–1.6 × [`CROSSING_FRAMES`] to cross, with a small drift across.
    fn draw_velocity(&mut self, horizontal: bool, forward: bool, w: i64, h: i64) -> (f64, f64) {
        let frames = CROSSING_FRAMES * self.scene.uniform_in(0.6, 1.6);
        let sign = if forward { 1.0 } else { -1.0 };
        if horizontal {
            let v = sign * (self.config.width as f64 + w as f64) / frames;
            (v, 0.05 * v.abs() * self.scene.normal())
        } else {
            let v = sign * (self.config.height as f64 + h as f64) / frames;
            (0.3 * v.abs() * self.scene.normal(), v)
        }
    }

    /// Motion mostly along the image's long side: horizontal with chance width / (width + height).
    fn draw_horizontal(&mut self) -> bool {
        let (width, height) = (self.config.width as f64, self.config.height as f64);
        self.scene.chance(width / (width + height))
    }

    fn push(&mut self, x: f64, y: f64, (vx, vy): (f64, f64), (w, h): (i64, i64), depth: f64) {
        let p = self.scene.uniform_in(0.9, 0.98) as f32;
        self.objects.push(Object {
            id: self.next_id,
            x,
            y,
            vx,
            vy,
            w,
            h,
            depth,
            p,
            decorations: Vec::new(),
        });
        self.next_id += 1;
    }

    /// An object already in view at the first frame.
    fn spawn_inside(&mut self) {
        let (w, h) = self.draw_size();
        let x = self
            .scene
            .uniform_in(0.0, (self.config.width as i64 - w) as f64);
        let y = self
            .scene
            .uniform_in(0.0, (self.config.height as i64 - h) as f64);
        let horizontal = self.draw_horizontal();
        let forward = self.scene.chance(0.5);
        let v = self.draw_velocity(horizontal, forward, w, h);
        let depth = self.scene.uniform();
        self.push(x, y, v, (w, h), depth);
    }

    /// An object arriving through a border, its leading edge up to one frame of motion inside.
    fn spawn_at_border(&mut self) {
        let (width, height) = (self.config.width as f64, self.config.height as f64);
        let (w, h) = self.draw_size();
        let horizontal = self.draw_horizontal();
        let forward = self.scene.chance(0.5);
        let (mut vx, mut vy) = self.draw_velocity(horizontal, forward, w, h);
        let (wf, hf) = (w as f64, h as f64);
        let (x, y) = if horizontal {
            let inside = vx.abs().max(1.0) * self.scene.uniform_in(0.5, 1.0);
            let x = if forward { inside - wf } else { width - inside };
            (x, self.scene.uniform_in(0.0, (height - hf).max(0.0)))
        } else {
            let inside = vy.abs().max(1.0) * self.scene.uniform_in(0.5, 1.0);
            let y = if forward {
                inside - hf
            } else {
                height - inside
            };
            (self.scene.uniform_in(0.0, (width - wf).max(0.0)), y)
        };
        let mut depth = self.scene.uniform();
        // Often aim at an object in view, to meet it in 10–25 frames, the one that fits inside
        // the other passing behind it: that is when an object is hidden most. Objects one could
        // hide are preferred; the aim must still move inwards at a plausible speed.
        if !self.objects.is_empty() && self.scene.chance(CROSSING_CHANCE) {
            let frames = self.scene.uniform_in(10.0, 25.0);
            let start = self.scene.below(self.objects.len() as u64) as usize;
            let n = self.objects.len();
            let mut best: Option<(bool, (f64, f64), usize)> = None;
            for k in 0..n {
                let t = &self.objects[(start + k) % n];
                let (tx, ty) = t.center();
                let (tx, ty) = (tx + t.vx * frames, ty + t.vy * frames);
                let in_view = (0.0..width).contains(&tx) && (0.0..height).contains(&ty);
                let (ax, ay) = (
                    (tx - (x + wf / 2.0)) / frames,
                    (ty - (y + hf / 2.0)) / frames,
                );
                let (nominal, along) = if horizontal { (vx, ax) } else { (vy, ay) };
                let plausible = along * nominal > 0.0
                    && along.abs() >= 0.3 * nominal.abs()
                    && ax.hypot(ay) <= 3.0 * nominal.abs();
                let nested = (w <= t.w && h <= t.h) || (t.w <= w && t.h <= h);
                if in_view && plausible && best.is_none_or(|(b, _, _)| nested && !b) {
                    best = Some((nested, (ax, ay), (start + k) % n));
                }
            }
            if let Some((_, aim, target)) = best {
                let t = &self.objects[target];
                (vx, vy) = aim;
                if w <= t.w && h <= t.h {
                    depth = (t.depth + 1.0) / 2.0;
                } else if t.w <= w && t.h <= h {
                    depth = t.depth / 2.0;
                }
            }
        }
        self.push(x, y, (vx, vy), (w, h), depth);
    }

    /// Moves every object one frame and drops those that left the image.
    fn advance(&mut self) {
        let image = self.image();
        for object in &mut self.objects {
            object.x += object.vx;
            object.y += object.vy;
            let sd = ACCELERATION_SHARE * object.vx.hypot(object.vy) + 0.02;
            object.vx += sd * self.scene.normal();
            object.vy += sd * self.scene.normal();
            for decoration in &mut object.decorations {
                decoration.frames_left -= 1;
            }
            object.decorations.retain(|d| d.frames_left > 0);
        }
        self.objects
            .retain(|o| !o.rect().intersect(&image).is_empty());
        for patch in &mut self.patches {
            patch.frames_left -= 1;
        }
        self.patches.retain(|p| p.frames_left > 0);
    }

    fn arrivals(&mut self) {
        let target = self.config.objects;
        if target == 0 {
            return;
        }
        let missing = target.saturating_sub(self.objects.len());
        for _ in 0..missing {
            if self.scene.chance(ARRIVAL_CHANCE) {
                self.spawn_at_border();
            }
        }
        if self.scene.chance(EXTRA_ARRIVAL_CHANCE) {
            self.spawn_at_border();
        }
    }

    /// New artefacts for this frame; none at noise 0.
    fn new_artefacts(&mut self) {
        let n = self.config.noise;
        if n == 0.0 {
            return;
        }
        let rng = &mut self.noise;
        let side = self.config.width.min(self.config.height) as f64;
        let scale = 0.5 + n;
        let boxes: Vec<Rect> = self.objects.iter().map(|o| o.rect().grow(2)).collect();
        let (width, height) = (self.config.width as f64, self.config.height as f64);
        // Mean lifetime is 3 frames: spawn rate = wanted count / 3.
        let blobs = count(rng, 4.0 * n / 3.0);
        let uncertain = count(rng, 5.0 * n / 3.0);
        for i in 0..blobs + uncertain {
            let (lo, hi, p) = if i < blobs {
                (0.015, 0.04, rng.uniform_in(0.6, 0.95))
            } else {
                (0.03, 0.08, 0.5 + rng.uniform_in(-0.05, 0.05))
            };
            let a = (side * rng.uniform_in(lo, hi) * scale).max(1.0);
            let b = (side * rng.uniform_in(lo, hi) * scale).max(1.0);
            let frames_left = lifetime(rng);
            // On empty background: a few tries at a spot clear of every object.
            for _ in 0..8 {
                let cx = rng.uniform_in(0.0, width);
                let cy = rng.uniform_in(0.0, height);
                let extent = Rect {
                    x0: (cx - a).floor() as i64,
                    y0: (cy - b).floor() as i64,
                    x1: (cx + a).ceil() as i64,
                    y1: (cy + b).ceil() as i64,
                };
                if boxes.iter().all(|r| r.intersect(&extent).is_empty()) {
                    self.patches.push(Patch {
                        cx,
                        cy,
                        a,
                        b,
                        p: p as f32,
                        frames_left,
                    });
                    break;
                }
            }
        }
        for object in &mut self.objects {
            // Missed regions, then uncertain patches.
            for (missed, chance, lo, hi) in
                [(true, 0.2 * n, 0.15, 0.35), (false, 0.15 * n, 0.2, 0.5)]
            {
                if !rng.chance(chance) {
                    continue;
                }
                let w = ((object.w as f64 * (rng.uniform_in(lo, hi) * scale).min(1.0)).round()
                    as i64)
                    .clamp(1, object.w);
                let h = ((object.h as f64 * (rng.uniform_in(lo, hi) * scale).min(1.0)).round()
                    as i64)
                    .clamp(1, object.h);
                let dx = rng.below((object.w - w + 1) as u64) as i64;
                let dy = rng.below((object.h - h + 1) as u64) as i64;
                let p = if missed {
                    rng.uniform_in(0.05, 0.35)
                } else {
                    0.5 + rng.uniform_in(-0.05, 0.05)
                };
                object.decorations.push(Decoration {
                    dx,
                    dy,
                    w,
                    h,
                    p: p as f32,
                    frames_left: lifetime(rng),
                });
            }
        }
    }

    /// Objects from farthest to nearest.
    fn depth_order(&self) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.objects.len()).collect();
        order.sort_by(|&a, &b| {
            self.objects[b]
                .depth
                .total_cmp(&self.objects[a].depth)
                .then(self.objects[a].id.cmp(&self.objects[b].id))
        });
        order
    }

    fn render(&mut self, order: &[usize]) -> Vec<f32> {
        let (width, height) = (self.config.width, self.config.height);
        let image = self.image();
        let mut map = vec![self.background; width * height];
        for patch in &self.patches {
            fill_ellipse(&mut map, width, height, patch);
        }
        for &i in order {
            let object = &self.objects[i];
            let rect = object.rect();
            let p = object.p;
            // The soft edge: the 1-pixel ring just outside the box.
            let ring = rect.grow(1);
            let edge = self.background + RING_WEIGHT * (p - self.background);
            let soften = |under: f32| under.max(edge);
            for y in [ring.y0, ring.y1 - 1] {
                map_row(&mut map, width, &image, y, ring.x0, ring.x1, soften);
            }
            for y in rect.y0..rect.y1 {
                for x in [ring.x0, ring.x1 - 1] {
                    map_row(&mut map, width, &image, y, x, x + 1, soften);
                }
            }
            fill_rect(&mut map, width, &image, &rect, p);
            for d in &object.decorations {
                let part = Rect {
                    x0: rect.x0 + d.dx,
                    y0: rect.y0 + d.dy,
                    x1: rect.x0 + d.dx + d.w,
                    y1: rect.y0 + d.dy + d.h,
                };
                fill_rect(&mut map, width, &image, &part, d.p);
            }
        }
        if let Some(pixel_noise) = &self.pixel_noise {
            pixel_noise.apply(&mut map, &mut self.noise);
        }
        map
    }

    /// Ground truth of the current frame, by id, each with the share of its full box that nearer
    /// objects hide.
    fn ground_truth(&self, order: &[usize]) -> Vec<(MotGroundTruth, f64)> {
        let image = self.image();
        let frame = (self.frame + 1) as u32;
        let mut rows = Vec::new();
        for (rank, &i) in order.iter().enumerate() {
            let object = &self.objects[i];
            let full = object.rect();
            let shown = full.intersect(&image);
            if shown.is_empty() {
                continue;
            }
            // Nearer objects come later in the order.
            let nearer: Vec<Rect> = order[rank + 1..]
                .iter()
                .map(|&j| self.objects[j].rect().intersect(&shown))
                .filter(|r| !r.is_empty())
                .collect();
            let covered = covered_area(&shown, &nearer);
            let hidden = 1.0 - (shown.area() - covered) as f64 / full.area() as f64;
            let row = MotGroundTruth {
                frame,
                id: object.id,
                bbox: BoxXywh {
                    x: shown.x0 as f64,
                    y: shown.y0 as f64,
                    w: (shown.x1 - shown.x0) as f64,
                    h: (shown.y1 - shown.y0) as f64,
                },
                consider: hidden <= MAX_HIDDEN,
                // Mostly hidden objects are MOTChallenge "distractors": tracking them is neither
                // required nor an error.
                class: Some(if hidden <= MAX_HIDDEN {
                    MOT_PEDESTRIAN
                } else {
                    MOT_DISTRACTOR
                }),
                visibility: Some(1.0 - hidden),
            };
            rows.push((row, covered as f64 / full.area() as f64));
        }
        rows.sort_by_key(|(g, _)| g.id);
        rows
    }

    /// The next frame, with each ground-truth box's share hidden by nearer objects.
    fn step(&mut self) -> Option<(SyntheticFrame, Vec<f64>)> {
        if self.frame >= self.config.frames {
            return None;
        }
        if self.frame > 0 {
            self.advance();
            self.arrivals();
        }
        self.new_artefacts();
        let order = self.depth_order();
        let probability = self.render(&order);
        let (ground_truth, occluded) = self.ground_truth(&order).into_iter().unzip();
        let map = OccupancyMap::new(self.config.width, self.config.height, probability)
            .expect("rendered probabilities are in [0, 1]");
        self.frame += 1;
        Some((SyntheticFrame { map, ground_truth }, occluded))
    }
}

impl Iterator for SequenceGenerator {
    type Item = SyntheticFrame;

    fn next(&mut self) -> Option<SyntheticFrame> {
        self.step().map(|(frame, _)| frame)
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.config.frames - self.frame;
        (left, Some(left))
    }
}

/// Pixels of `area` covered by any of `covers` (each already inside `area`).
fn covered_area(area: &Rect, covers: &[Rect]) -> i64 {
    match covers {
        [] => 0,
        [one] => one.area(),
        _ => {
            let w = (area.x1 - area.x0) as usize;
            let mut mask = vec![false; area.area() as usize];
            for r in covers {
                for y in r.y0..r.y1 {
                    let row = (y - area.y0) as usize * w;
                    let (a, b) = ((r.x0 - area.x0) as usize, (r.x1 - area.x0) as usize);
                    mask[row + a..row + b].fill(true);
                }
            }
            mask.iter().filter(|&&m| m).count() as i64
        }
    }
}

fn fill_rect(map: &mut [f32], width: usize, image: &Rect, rect: &Rect, p: f32) {
    let r = rect.intersect(image);
    if r.is_empty() {
        return;
    }
    for y in r.y0..r.y1 {
        let row = y as usize * width;
        map[row + r.x0 as usize..row + r.x1 as usize].fill(p);
    }
}

/// Applies `f` to the pixels of row `y` in `[x0, x1)`, clipped to the image.
fn map_row(
    map: &mut [f32],
    width: usize,
    image: &Rect,
    y: i64,
    x0: i64,
    x1: i64,
    f: impl Fn(f32) -> f32,
) {
    let (x0, x1) = (x0.max(image.x0), x1.min(image.x1));
    if y < image.y0 || y >= image.y1 || x1 <= x0 {
        return;
    }
    let row = y as usize * width;
    for v in &mut map[row + x0 as usize..row + x1 as usize] {
        *v = f(*v);
    }
}

/// Fills the pixels whose centres lie inside the patch's ellipse.
fn fill_ellipse(map: &mut [f32], width: usize, height: usize, patch: &Patch) {
    let y0 = (patch.cy - patch.b - 0.5).floor().max(0.0) as usize;
    let y1 = ((patch.cy + patch.b + 0.5).ceil().max(0.0) as usize).min(height);
    for y in y0..y1 {
        let dy = (y as f64 + 0.5 - patch.cy) / patch.b;
        if dy.abs() > 1.0 {
            continue;
        }
        let half = patch.a * (1.0 - dy * dy).sqrt();
        // Pixel x has its centre at x + 0.5.
        let x0 = (patch.cx - half - 0.5).ceil().max(0.0) as usize;
        let x1 = ((patch.cx + half - 0.5).floor() + 1.0).clamp(0.0, width as f64) as usize;
        if x0 < x1 {
            map[y * width + x0..y * width + x1].fill(patch.p);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small(noise: f64, seed: u64) -> SynthConfig {
        SynthConfig {
            frames: 40,
            width: 200,
            height: 120,
            noise,
            seed,
            objects: 4,
        }
    }

    #[test]
    fn same_config_and_index_give_identical_sequences() {
        let config = small(0.3, 5);
        assert_eq!(generate_sequence(&config, 2), generate_sequence(&config, 2));
    }

    #[test]
    fn seeds_and_indices_give_different_sequences() {
        let a = generate_sequence(&small(0.3, 5), 0);
        let b = generate_sequence(&small(0.3, 6), 0);
        let c = generate_sequence(&small(0.3, 5), 1);
        assert_ne!(a.ground_truth, b.ground_truth);
        assert_ne!(a.ground_truth, c.ground_truth);
        assert_ne!(a.maps[0], b.maps[0]);
    }

    #[test]
    fn noise_level_changes_the_maps_not_the_scene() {
        let clean = generate_sequence(&small(0.0, 9), 0);
        let noisy = generate_sequence(&small(0.5, 9), 0);
        assert_eq!(clean.ground_truth, noisy.ground_truth);
        assert_ne!(clean.maps, noisy.maps);
    }

    #[test]
    fn maps_have_the_configured_size_and_frames_are_numbered_from_one() {
        let config = small(0.2, 1);
        let s = generate_sequence(&config, 0);
        assert_eq!(s.maps.len(), config.frames);
        assert!(s
            .maps
            .iter()
            .all(|m| (m.width(), m.height()) == (config.width, config.height)));
        assert!(s
            .ground_truth
            .iter()
            .all(|g| g.frame >= 1 && g.frame as usize <= config.frames));
        assert!(s.ground_truth.iter().any(|g| g.frame == 1));
        // MOT17 layout: visible objects are class 1 and scored, mostly hidden ones class 8.
        assert!(s.ground_truth.iter().all(|g| match g.class {
            Some(MOT_PEDESTRIAN) => g.consider && g.visibility.is_some_and(|v| v >= 0.3 - 1e-9),
            Some(MOT_DISTRACTOR) => !g.consider && g.visibility.is_some_and(|v| v < 0.3 + 1e-9),
            _ => false,
        }));
    }

    #[test]
    fn ground_truth_boxes_lie_in_the_image_with_unique_ids_per_frame() {
        for seed in 0..5 {
            let config = small(0.1, seed);
            let s = generate_sequence(&config, 0);
            let (w, h) = (config.width as f64, config.height as f64);
            for g in &s.ground_truth {
                let b = g.bbox;
                assert!(b.w >= 1.0 && b.h >= 1.0, "{g:?}");
                assert!(
                    b.x >= 0.0 && b.y >= 0.0 && b.x + b.w <= w && b.y + b.h <= h,
                    "{g:?}"
                );
            }
            let mut keys: Vec<(u32, u64)> =
                s.ground_truth.iter().map(|g| (g.frame, g.id)).collect();
            let n = keys.len();
            keys.dedup();
            assert_eq!(keys.len(), n);
        }
    }

    /// Distance from pixel (x, y)'s centre-free grid position to a box, in pixels (0 inside).
    fn distance(b: &BoxXywh, x: usize, y: usize) -> f64 {
        let (x, y) = (x as f64 + 0.5, y as f64 + 0.5);
        let dx = (b.x - x).max(x - (b.x + b.w)).max(0.0);
        let dy = (b.y - y).max(y - (b.y + b.h)).max(0.0);
        dx.hypot(dy)
    }

    #[test]
    fn clean_maps_threshold_to_the_boxes() {
        for seed in 0..3 {
            let config = small(0.0, seed);
            let s = generate_sequence(&config, 0);
            for (i, map) in s.maps.iter().enumerate() {
                let boxes: Vec<&MotGroundTruth> = s
                    .ground_truth
                    .iter()
                    .filter(|g| g.frame as usize == i + 1)
                    .collect();
                for y in 0..config.height {
                    for x in 0..config.width {
                        let p = map.get(x, y);
                        let inside = boxes.iter().any(|g| distance(&g.bbox, x, y) == 0.0);
                        let far = boxes.iter().all(|g| distance(&g.bbox, x, y) > 3.0);
                        if inside {
                            assert!(p >= 0.5, "frame {i} ({x}, {y}) inside a box: {p}");
                        }
                        if far {
                            assert!(p < 0.5, "frame {i} ({x}, {y}) far from boxes: {p}");
                        }
                        // Clean: background, edge rings and objects, nothing between.
                        assert!(
                            p < 0.1 || (0.28..0.37).contains(&p) || p >= 0.9,
                            "frame {i} ({x}, {y}): {p}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn noisy_maps_have_uncertain_pixels_and_clean_ones_do_not() {
        let uncertain = |s: &SyntheticSequence| {
            s.maps
                .iter()
                .flat_map(|m| m.probabilities())
                .filter(|&&p| p > 0.4 && p < 0.6)
                .count()
        };
        let clean = generate_sequence(&small(0.0, 3), 0);
        assert_eq!(uncertain(&clean), 0);
        assert!(uncertain(&generate_sequence(&small(0.1, 3), 0)) > 100);
        assert!(uncertain(&generate_sequence(&small(0.8, 3), 0)) > 1000);
    }

    #[test]
    fn objects_come_and_go_and_occlude_each_other() {
        let config = SynthConfig {
            noise: 0.0,
            ..SynthConfig::default()
        };
        let s = generate_sequence(&config, 0);
        let ids: std::collections::BTreeSet<u64> = s.ground_truth.iter().map(|g| g.id).collect();
        assert!(ids.len() > config.objects, "{} ids", ids.len());
        let per_frame: Vec<usize> = (1..=config.frames as u32)
            .map(|f| s.ground_truth.iter().filter(|g| g.frame == f).count())
            .collect();
        let mean = per_frame.iter().sum::<usize>() as f64 / per_frame.len() as f64;
        assert!((2.0..=7.0).contains(&mean), "{mean} objects per frame");
    }

    #[test]
    fn objects_pass_in_front_of_each_other() {
        for seed in 0..4 {
            let config = SynthConfig {
                noise: 0.0,
                seed,
                ..SynthConfig::default()
            };
            let mut generator = SequenceGenerator::new(&config, 0);
            let (mut partly, mut mostly) = (0, 0);
            while let Some((frame, occluded)) = generator.step() {
                for (g, &share) in frame.ground_truth.iter().zip(&occluded) {
                    if share > MAX_HIDDEN {
                        assert!(!g.consider, "{g:?} is {share} hidden");
                        mostly += 1;
                    } else if share > 0.0 {
                        partly += 1;
                    }
                }
            }
            assert!(
                partly > 0 && mostly > 0,
                "seed {seed}: {partly} partly and {mostly} mostly hidden boxes"
            );
        }
    }

    #[test]
    fn artefacts_appear_with_noise_only() {
        for (noise, expect) in [(0.0, false), (0.3, true)] {
            let mut generator = SequenceGenerator::new(&small(noise, 4), 0);
            let (mut blobs, mut patches, mut missed, mut on_objects) = (0, 0, 0, 0);
            while generator.step().is_some() {
                blobs += generator.patches.iter().filter(|p| p.p > 0.55).count();
                patches += generator.patches.iter().filter(|p| p.p <= 0.55).count();
                for o in &generator.objects {
                    missed += o.decorations.iter().filter(|d| d.p < 0.4).count();
                    on_objects += o.decorations.iter().filter(|d| d.p >= 0.4).count();
                }
            }
            let counts = [blobs, patches, missed, on_objects];
            assert_eq!(
                counts.iter().all(|&c| c > 0),
                expect,
                "noise {noise}: {counts:?}"
            );
            assert_eq!(
                counts.iter().any(|&c| c > 0),
                expect,
                "noise {noise}: {counts:?}"
            );
        }
    }

    #[test]
    #[ignore = "timing: cargo test --release --lib synth -- --ignored --nocapture"]
    fn time_default_frames() {
        for noise in [0.0, 0.1, 1.0] {
            let config = SynthConfig {
                noise,
                ..SynthConfig::default()
            };
            let start = std::time::Instant::now();
            let s = generate_sequence(&config, 0);
            let per = start.elapsed().as_secs_f64() * 1e3 / s.maps.len() as f64;
            let start = std::time::Instant::now();
            let bytes: usize = s
                .maps
                .iter()
                .map(|m| crate::formats::occupancy::encode_probability_png(m).len())
                .sum();
            let enc = start.elapsed().as_secs_f64() * 1e3 / s.maps.len() as f64;
            eprintln!(
                "noise {noise}: {per:.2} ms/frame generate, {enc:.2} ms/frame PNG, {} KB/frame",
                bytes / s.maps.len() / 1024
            );
        }
    }

    #[test]
    fn tiny_and_empty_scenes_work() {
        let config = SynthConfig {
            frames: 5,
            width: 1,
            height: 1,
            noise: 1.0,
            seed: 0,
            objects: 3,
        };
        assert_eq!(generate_sequence(&config, 0).maps.len(), 5);
        let none = SynthConfig {
            objects: 0,
            noise: 0.0,
            ..small(0.0, 0)
        };
        let s = generate_sequence(&none, 0);
        assert!(s.ground_truth.is_empty());
        assert!(s
            .maps
            .iter()
            .all(|m| m.probabilities().iter().all(|&p| p < 0.11)));
    }
}
