//! The pixel likelihood and its fast evaluation over many candidate boxes.
//!
//! Model (the paper's, with the typo fixed; see `docs/OCCUPANCY.md`), for a pixel with
//! occupancy o and uncertainty u at distance d from a box:
//! `p(o=1,u|d) = [p_fp + (p_tp − p_fp)·exp(−d²/2σ²)]·(1 − u) + u/2`, `p(o=0,u|d) = 1 − p(o=1,u|d)`,
//! and with no object, `p(o=1,u|∅) = p_fp·(1 − u) + u/2`.
//!
//! Choices that make the evaluation exact *and* cheap:
//! - u is the published 8-bit uncertainty (u = k/255), so every log-likelihood is a table entry;
//! - d is the L∞ distance from the pixel's centre to the box, with box edges snapped to whole
//!   pixels: 0 for the pixels the box covers, k − ½ for the k-th ring of pixels around it. The
//!   pixels at one distance form a rectangular ring, so the sum over any ring is four
//!   summed-area-table reads. (Measured from the pixel's unit square instead, the pixels
//!   touching the box would count as inside and the best-fitting box would come out two pixels
//!   too small; Euclidean distance would differ only in the corners of the band.)
//! - beyond `rings` rings the exp term is below 1e-14 and the ∅ value is used.
//!
//! A particle's log-likelihood over a measurement (a set of pixels) is
//! `Σ_pixels log p(o,u|∅) + Σ_d Σ_{ring d} [log p(o,u|d) − log p(o,u|∅)]`; the first sum is
//! shared by all particles, the second is `rings + 1` rectangle sums.

use thiserror::Error;

/// Rings evaluated reach ⌈6σ⌉ + ½ pixels; the first ring left out is at d ≥ 6σ + 1.5 px,
/// where e^(−d²/2σ²) < 4e-10 (2e-12 at σ = 1) and the ∅ value is used.
const FAR_SIGMAS: f64 = 6.0;

/// Parameters of the pixel likelihood.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PixelModel {
    /// P(pixel reads occupied | no object there, certain).
    pub p_false_positive: f64,
    /// P(pixel reads occupied | inside the object, certain).
    pub p_true_positive: f64,
    /// Fall-off of the object's footprint beyond its box, pixels.
    pub sigma_px: f64,
}

impl Default for PixelModel {
    /// The paper's figure values.
    fn default() -> Self {
        PixelModel {
            p_false_positive: 0.2,
            p_true_positive: 0.75,
            sigma_px: 1.0,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum ModelError {
    #[error("pixel model needs 0 < p_false_positive < p_true_positive < 1 (got {0} and {1})")]
    Probabilities(f64, f64),
    #[error("pixel model sigma_px must be in (0, 20], got {0}")]
    Sigma(f64),
}

impl PixelModel {
    pub fn validate(&self) -> Result<(), ModelError> {
        let (fp, tp) = (self.p_false_positive, self.p_true_positive);
        if !(fp > 0.0 && fp < tp && tp < 1.0) {
            return Err(ModelError::Probabilities(fp, tp));
        }
        if !(self.sigma_px > 0.0 && self.sigma_px <= 20.0) {
            return Err(ModelError::Sigma(self.sigma_px));
        }
        Ok(())
    }

    /// p(o = 1, u | d); `distance_px = None` for "no object".
    pub fn occupied_probability(&self, distance_px: Option<f64>, u: f64) -> f64 {
        let base = match distance_px {
            Some(d) => {
                let g = (-d * d / (2.0 * self.sigma_px * self.sigma_px)).exp();
                self.p_false_positive + (self.p_true_positive - self.p_false_positive) * g
            }
            None => self.p_false_positive,
        };
        base * (1.0 - u) + u / 2.0
    }

    /// p(o, u | d).
    pub fn likelihood(&self, occupied: bool, u: f64, distance_px: Option<f64>) -> f64 {
        let p1 = self.occupied_probability(distance_px, u);
        if occupied {
            p1
        } else {
            1.0 - p1
        }
    }

    /// Number of rings of pixels around a box evaluated explicitly (ring k at d = k − ½).
    pub fn rings(&self) -> usize {
        (FAR_SIGMAS * self.sigma_px).ceil() as usize + 1
    }

    /// Distance of ring k (0 = the pixels inside the box).
    pub fn ring_distance(ring: usize) -> f64 {
        if ring == 0 {
            0.0
        } else {
            ring as f64 - 0.5
        }
    }
}

/// Number of pixel codes: o (1 bit) × u (8 bits), plus [`NOT_MEMBER`].
pub const CODES: usize = 513;

/// The code of a pixel that is not part of a measurement: contributes nothing.
pub const NOT_MEMBER: u16 = 512;

pub use super::map::pixel_code;

fn decode(code: u16) -> (bool, f64) {
    (code >= 256, f64::from(code & 0xFF) / 255.0)
}

/// Log-likelihood tables for every pixel code and distance.
#[derive(Clone, Debug)]
pub struct LogTables {
    rings: usize,
    /// log p(o,u|∅) per code.
    absent: Vec<f64>,
    /// Per code (row-major), with gain_d = log p(o,u|ring d) − log p(o,u|∅): for ring k < rings
    /// gain_k − gain_{k+1}, for ring `rings` gain_rings. Summing these over "the box grown by
    /// k" for every k telescopes to each pixel's own ring gain.
    telescoped: Vec<f64>,
}

impl LogTables {
    pub fn new(model: &PixelModel) -> Self {
        let rings = model.rings();
        let layers = rings + 1;
        let mut absent = vec![0.0; CODES];
        // NOT_MEMBER keeps its zero row: it contributes nothing.
        let mut telescoped = vec![0.0; CODES * layers];
        let mut gain = vec![0.0; layers];
        for code in (0..CODES as u16).filter(|&c| c != NOT_MEMBER) {
            let (o, u) = decode(code);
            let a = model.likelihood(o, u, None).ln();
            absent[code as usize] = a;
            for (ring, g) in gain.iter_mut().enumerate() {
                *g = model
                    .likelihood(o, u, Some(PixelModel::ring_distance(ring)))
                    .ln()
                    - a;
            }
            let t = &mut telescoped[code as usize * layers..(code as usize + 1) * layers];
            for k in 0..rings {
                t[k] = gain[k] - gain[k + 1];
            }
            t[rings] = gain[rings];
        }
        LogTables {
            rings,
            absent,
            telescoped,
        }
    }

    fn telescoped(&self, code: u16) -> &[f64] {
        let layers = self.rings + 1;
        &self.telescoped[code as usize * layers..(code as usize + 1) * layers]
    }

    pub fn rings(&self) -> usize {
        self.rings
    }

    pub fn absent(&self, code: u16) -> f64 {
        self.absent[code as usize]
    }
}

/// A box with whole-pixel edges: columns `x1..x2`, rows `y1..y2` (half-open), in image pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PixelBox {
    pub x1: i64,
    pub y1: i64,
    pub x2: i64,
    pub y2: i64,
}

impl PixelBox {
    /// Snaps a continuous box (centre, size in pixels) to whole-pixel edges, at least 1 × 1.
    pub fn snap(cx: f64, cy: f64, w: f64, h: f64) -> PixelBox {
        let clamp = |v: f64| v.clamp(-1.0e6, 1.0e6);
        let x1 = clamp(cx - w / 2.0).round() as i64;
        let y1 = clamp(cy - h / 2.0).round() as i64;
        let x2 = (clamp(cx + w / 2.0).round() as i64).max(x1 + 1);
        let y2 = (clamp(cy + h / 2.0).round() as i64).max(y1 + 1);
        PixelBox { x1, y1, x2, y2 }
    }

    /// Ring of pixel (x, y): 0 inside the box, k for the k-th ring of pixels around it; the
    /// pixel's centre is at L∞ distance [`PixelModel::ring_distance`]`(k)` from the box.
    pub fn ring(&self, x: i64, y: i64) -> usize {
        let gx = (self.x1 - x).max(x + 1 - self.x2).max(0);
        let gy = (self.y1 - y).max(y + 1 - self.y2).max(0);
        gx.max(gy) as usize
    }
}

/// A set of pixels a track is scored on (a cluster with its margin, or the unoccupied pixels
/// near a track), with per-ring summed-area tables over its bounding region. Reusable: `build`
/// keeps the storage of the previous measurement.
#[derive(Clone, Debug, Default)]
pub struct Measurement {
    /// Region of the image covered, half-open pixel ranges.
    pub x0: i64,
    pub y0: i64,
    width: usize,
    height: usize,
    /// Σ over the pixels of log p(o,u|∅).
    pub absent_total: f64,
    /// Number of pixels in the set.
    pub pixels: usize,
    layers: usize,
    /// Summed-area tables of the telescoped gains, `(width + 1) × (height + 1)` cells of
    /// `layers` values each (interleaved, so building them is one contiguous update per pixel).
    sat: Vec<f64>,
}

impl Measurement {
    /// Builds the tables for the region `x0..x0+width, y0..y0+height` from its pixels' codes
    /// (row-major, `width × height`), [`NOT_MEMBER`] for pixels outside the set.
    pub fn build(
        &mut self,
        tables: &LogTables,
        x0: i64,
        y0: i64,
        width: usize,
        height: usize,
        codes: &[u16],
    ) {
        debug_assert_eq!(codes.len(), width * height);
        let layers = tables.rings() + 1;
        let stride = (width + 1) * layers;
        self.x0 = x0;
        self.y0 = y0;
        self.width = width;
        self.height = height;
        self.layers = layers;
        self.sat.clear();
        self.sat.resize(stride * (height + 1), 0.0);
        let sat = &mut self.sat;
        let (absent_total, pixels) = match layers {
            // The default σ = 1 px needs 8 layers; a fixed-size running row keeps its sums in
            // registers and lets the per-pixel update vectorise.
            6 => fill_tables(sat, tables, width, height, codes, [0.0; 6]),
            7 => fill_tables(sat, tables, width, height, codes, [0.0; 7]),
            8 => fill_tables(sat, tables, width, height, codes, [0.0; 8]),
            9 => fill_tables(sat, tables, width, height, codes, [0.0; 9]),
            10 => fill_tables(sat, tables, width, height, codes, [0.0; 10]),
            _ => fill_tables(sat, tables, width, height, codes, vec![0.0; layers]),
        };
        self.absent_total = absent_total;
        self.pixels = pixels;
    }

    /// Σ over the measurement's pixels of log p(o,u | box) − log p(o,u | ∅).
    pub fn gain(&self, b: &PixelBox) -> f64 {
        let stride = (self.width + 1) * self.layers;
        let clip_x = |v: i64| (v - self.x0).clamp(0, self.width as i64) as usize;
        let clip_y = |v: i64| (v - self.y0).clamp(0, self.height as i64) as usize;
        // Pixels of ring ≤ k form the box grown by k on each side.
        let mut total = 0.0;
        for k in 0..self.layers {
            let grow = k as i64;
            let (a, bx) = (clip_x(b.x1 - grow), clip_x(b.x2 + grow));
            let (c, d) = (clip_y(b.y1 - grow), clip_y(b.y2 + grow));
            if a >= bx || c >= d {
                continue;
            }
            let (a, bx) = (a * self.layers + k, bx * self.layers + k);
            total +=
                self.sat[d * stride + bx] - self.sat[c * stride + bx] - self.sat[d * stride + a]
                    + self.sat[c * stride + a];
        }
        total
    }

    /// Log-likelihood of the measurement given the box.
    pub fn log_likelihood(&self, b: &PixelBox) -> f64 {
        self.absent_total + self.gain(b)
    }
}

/// Fills `sat` (zeroed, `(width + 1) × (height + 1)` cells of `running.len()` layers) with the
/// summed-area tables of the codes' telescoped gains; returns Σ log p(o,u|∅) and the number of
/// member pixels. `running` is one row's prefix sums: an array when the layer count is known at
/// compile time.
fn fill_tables<R: AsMut<[f64]>>(
    sat: &mut [f64],
    tables: &LogTables,
    width: usize,
    height: usize,
    codes: &[u16],
    mut running: R,
) -> (f64, usize) {
    let running = running.as_mut();
    let layers = running.len();
    let stride = (width + 1) * layers;
    let mut absent_total = 0.0;
    let mut pixels = 0;
    for (ry, row_codes) in codes.chunks_exact(width.max(1)).enumerate().take(height) {
        running.fill(0.0);
        let (above, below) = sat.split_at_mut((ry + 1) * stride);
        let above = &above[ry * stride + layers..];
        let row = &mut below[layers..stride];
        for ((&c, out), up) in row_codes
            .iter()
            .zip(row.chunks_exact_mut(layers))
            .zip(above.chunks_exact(layers))
        {
            absent_total += tables.absent(c);
            pixels += usize::from(c != NOT_MEMBER);
            // Re-slicing to `layers` (a constant once `R` is an array) lets the compiler drop
            // the bounds checks and unroll.
            let (t, out, up) = (
                &tables.telescoped(c)[..layers],
                &mut out[..layers],
                &up[..layers],
            );
            for k in 0..layers {
                running[k] += t[k];
                out[k] = up[k] + running[k];
            }
        }
    }
    (absent_total, pixels)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    #[test]
    fn likelihood_limits() {
        let m = PixelModel::default();
        // u → 1: a coin flip, whatever the distance.
        for d in [Some(0.0), Some(3.0), None] {
            assert!((m.occupied_probability(d, 1.0) - 0.5).abs() < 1e-15);
        }
        // u = 0, inside: p_tp.
        assert_eq!(m.occupied_probability(Some(0.0), 0.0), 0.75);
        // d → ∞ gives the no-object value.
        assert!(
            (m.occupied_probability(Some(1e3), 0.3) - m.occupied_probability(None, 0.3)).abs()
                < 1e-15
        );
        assert_eq!(m.occupied_probability(None, 0.0), 0.2);
        assert!(
            (m.likelihood(false, 0.2, Some(1.0)) + m.likelihood(true, 0.2, Some(1.0)) - 1.0).abs()
                < 1e-15
        );
        assert!(PixelModel {
            p_false_positive: 0.8,
            ..m
        }
        .validate()
        .is_err());
        assert!(PixelModel { sigma_px: 0.0, ..m }.validate().is_err());
    }

    #[test]
    fn rings_are_l_infinity_from_pixel_centres() {
        let b = PixelBox {
            x1: 10,
            y1: 10,
            x2: 20,
            y2: 15,
        };
        assert_eq!(b.ring(10, 10), 0); // inside
        assert_eq!(b.ring(19, 14), 0); // last pixel inside
        assert_eq!(b.ring(9, 12), 1); // centre 0.5 px left of the box
        assert_eq!(b.ring(20, 14), 1);
        assert_eq!(b.ring(8, 12), 2);
        assert_eq!(b.ring(22, 18), 4); // max(3, 4)
        assert_eq!(PixelModel::ring_distance(4), 3.5);
        assert_eq!(
            PixelBox::snap(15.2, 12.4, 10.0, 5.0),
            PixelBox {
                x1: 10,
                y1: 10,
                x2: 20,
                y2: 15
            }
        );
        assert_eq!(
            PixelBox::snap(0.0, 0.0, 0.1, 0.1),
            PixelBox {
                x1: 0,
                y1: 0,
                x2: 1,
                y2: 1
            }
        );
    }

    /// The naive product: every pixel of the set, its exact distance, the model evaluated
    /// directly (no tables, no truncation).
    fn naive_log_likelihood(
        model: &PixelModel,
        codes: &[u16],
        width: usize,
        member: &[bool],
        b: &PixelBox,
    ) -> f64 {
        let mut total = 0.0;
        for (i, &c) in codes.iter().enumerate() {
            if !member[i] {
                continue;
            }
            let (x, y) = ((i % width) as i64, (i / width) as i64);
            let (o, u) = decode(c);
            // The exact L∞ distance from the pixel centre to the box.
            let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
            let dx = (b.x1 as f64 - px).max(px - b.x2 as f64).max(0.0);
            let dy = (b.y1 as f64 - py).max(py - b.y2 as f64).max(0.0);
            total += model.likelihood(o, u, Some(dx.max(dy))).ln();
        }
        total
    }

    #[test]
    fn fast_path_equals_the_naive_product() {
        let mut rng = Rng::seed_from_u64(3);
        for sigma in [0.7, 1.0, 2.5] {
            let model = PixelModel {
                sigma_px: sigma,
                ..PixelModel::default()
            };
            let tables = LogTables::new(&model);
            let mut m = Measurement::default();
            for _ in 0..20 {
                let (w, h) = (30 + rng.below(60) as usize, 20 + rng.below(40) as usize);
                let codes: Vec<u16> = (0..w * h)
                    .map(|_| pixel_code(rng.uniform() as f32))
                    .collect();
                let member: Vec<bool> = (0..w * h).map(|_| rng.chance(0.7)).collect();
                // A region offset in the image, as measurements are.
                let (x0, y0) = (rng.below(100) as i64, rng.below(100) as i64);
                // One measurement reused across maps, as the tracker does.
                let local: Vec<u16> = codes
                    .iter()
                    .zip(&member)
                    .map(|(&c, &m)| if m { c } else { NOT_MEMBER })
                    .collect();
                m.build(&tables, x0, y0, w, h, &local);
                for _ in 0..20 {
                    let bw = 1.0 + rng.uniform() * w as f64;
                    let bh = 1.0 + rng.uniform() * h as f64;
                    // Boxes inside, straddling and outside the region.
                    let cx = x0 as f64 + rng.uniform_in(-20.0, w as f64 + 20.0);
                    let cy = y0 as f64 + rng.uniform_in(-20.0, h as f64 + 20.0);
                    let b = PixelBox::snap(cx, cy, bw, bh);
                    let local = PixelBox {
                        x1: b.x1 - x0,
                        y1: b.y1 - y0,
                        x2: b.x2 - x0,
                        y2: b.y2 - y0,
                    };
                    let naive = naive_log_likelihood(&model, &codes, w, &member, &local);
                    let fast = m.log_likelihood(&b);
                    assert!(
                        (fast - naive).abs() <= 1e-9 * naive.abs(),
                        "sigma {sigma}: fast {fast} naive {naive}"
                    );
                }
            }
        }
    }
}
