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
//! shared by all particles ([`LogTables::absent_sum`]; the tracker never needs it, as it
//! cancels from the weights and the likelihood ratio), the second, the gain, is `rings + 1`
//! rectangle sums.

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
    /// Side of the square of pixels that counts as one independent observation, pixels: every
    /// pixel's log-likelihood is weighted by 1 / correlation_px² (a composite likelihood).
    /// A map's pixels are not independent readings: a network's output is smooth over its
    /// receptive field, and when its belief about an object wavers, all the object's pixels
    /// waver together. 1 is the paper's product over pixels.
    pub correlation_px: f64,
}

impl Default for PixelModel {
    /// The paper's figure values.
    fn default() -> Self {
        PixelModel {
            p_false_positive: 0.2,
            p_true_positive: 0.75,
            sigma_px: 1.0,
            correlation_px: 1.0,
        }
    }
}

#[derive(Debug, Error, PartialEq)]
pub enum ModelError {
    #[error("pixel model needs 0 < p_false_positive < p_true_positive < 1 (got {0} and {1})")]
    Probabilities(f64, f64),
    #[error("pixel model sigma_px must be in (0, 20], got {0}")]
    Sigma(f64),
    #[error("pixel model correlation_px must be in [1, 64], got {0}")]
    Correlation(f64),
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
        if !(1.0..=64.0).contains(&self.correlation_px) {
            return Err(ModelError::Correlation(self.correlation_px));
        }
        Ok(())
    }

    /// The weight of one pixel's log-likelihood: 1 / correlation_px².
    pub fn pixel_weight(&self) -> f64 {
        1.0 / (self.correlation_px * self.correlation_px)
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

/// Rows of the telescoped-gain table: the codes padded to a power of two with zero rows, so
/// that the table fill looks a code up as `code & CODE_MASK` with no bounds check. Codes are
/// below [`CODES`]; any code from [`NOT_MEMBER`] to 1023 adds nothing, larger ones wrap.
const TERM_ROWS: usize = 1024;
const CODE_MASK: u16 = (TERM_ROWS - 1) as u16;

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
        let mut telescoped = vec![0.0; TERM_ROWS * layers];
        let mut gain = vec![0.0; layers];
        let weight = model.pixel_weight();
        for code in (0..CODES as u16).filter(|&c| c != NOT_MEMBER) {
            let (o, u) = decode(code);
            let a = model.likelihood(o, u, None).ln();
            absent[code as usize] = weight * a;
            for (ring, g) in gain.iter_mut().enumerate() {
                *g = weight
                    * (model
                        .likelihood(o, u, Some(PixelModel::ring_distance(ring)))
                        .ln()
                        - a);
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
        let i = usize::from(code & CODE_MASK) * layers;
        &self.telescoped[i..i + layers]
    }

    pub fn rings(&self) -> usize {
        self.rings
    }

    pub fn absent(&self, code: u16) -> f64 {
        self.absent[code as usize]
    }

    /// Σ log p(o,u|∅) over the pixels of a measurement's codes ([`NOT_MEMBER`] adds nothing):
    /// its log-likelihood under "no object", so that a box's log-likelihood is this plus
    /// [`Measurement::gain`]. The tracker does not need it (it cancels from the weights and
    /// the likelihood ratio, which use the gains only). From a histogram of the codes: integer
    /// counting per pixel (four interleaved histograms, so runs of one code do not queue on
    /// one counter), one multiply-add per code.
    pub fn absent_sum(&self, codes: &[u16]) -> f64 {
        let mut counts = [[0u32; CODES]; 4];
        let mut quads = codes.chunks_exact(4);
        for q in &mut quads {
            for (h, &c) in counts.iter_mut().zip(q) {
                h[usize::from(c).min(CODES - 1)] += 1;
            }
        }
        for &c in quads.remainder() {
            counts[0][usize::from(c).min(CODES - 1)] += 1;
        }
        let mut total = 0.0;
        for (c, &absent) in self.absent[..NOT_MEMBER as usize].iter().enumerate() {
            let n = counts[0][c] + counts[1][c] + counts[2][c] + counts[3][c];
            if n > 0 {
                total += f64::from(n) * absent;
            }
        }
        total
    }
}

/// `v.round() as i64` (halves away from zero) for |v| ≤ 2⁵², NaN → 0, without the library call
/// `round` is on a baseline x86-64 target: the fraction `v − trunc(v)` is exact in that range.
#[inline]
fn round_half_away(v: f64) -> i64 {
    let t = v as i64;
    let fraction = v - t as f64;
    t + i64::from(fraction >= 0.5) - i64::from(fraction <= -0.5)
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
        let round = |v: f64| round_half_away(v.clamp(-1.0e6, 1.0e6));
        let x1 = round(cx - w / 2.0);
        let y1 = round(cy - h / 2.0);
        let x2 = round(cx + w / 2.0).max(x1 + 1);
        let y2 = round(cy + h / 2.0).max(y1 + 1);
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

/// Which table coordinates (0..=n along one axis of a region) a measurement keeps: the
/// low-edge span `a1..=b1` (where the boxes' left or top edges, grown by every ring, fall)
/// and the high-edge span `a2..=b2` (right or bottom edges), stored one after the other —
/// or, when the two meet or overlap, one merged span. Within a span the table index is linear
/// in the coordinate, so a box's corners still walk fixed diagonals of the tables.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
struct Axis {
    a1: usize,
    b1: usize,
    a2: usize,
    b2: usize,
    /// Index of `a2` (0 when merged, with `a2 = a1`).
    off2: usize,
    len: usize,
}

impl Axis {
    fn new(lo: (usize, usize), hi: (usize, usize)) -> Axis {
        if lo.1 + 1 < hi.0 {
            let off2 = lo.1 - lo.0 + 1;
            Axis {
                a1: lo.0,
                b1: lo.1,
                a2: hi.0,
                b2: hi.1,
                off2,
                len: off2 + hi.1 - hi.0 + 1,
            }
        } else {
            let (a, b) = (lo.0.min(hi.0), lo.1.max(hi.1));
            Axis {
                a1: a,
                b1: b,
                a2: a,
                b2: b,
                off2: 0,
                len: b - a + 1,
            }
        }
    }

    /// Every coordinate 0..=n.
    fn full(n: usize) -> Axis {
        Axis::new((0, n), (0, n))
    }

    /// Table index of a low-edge coordinate.
    #[inline]
    fn lo(&self, v: usize) -> usize {
        debug_assert!(v >= self.a1 && v <= self.b1, "{v} outside {self:?}");
        v - self.a1
    }

    /// Table index of a high-edge coordinate.
    #[inline]
    fn hi(&self, v: usize) -> usize {
        debug_assert!(v >= self.a2 && v <= self.b2, "{v} outside {self:?}");
        self.off2 + v - self.a2
    }

    /// The spans, with the table index of their first coordinate.
    fn spans(&self) -> impl Iterator<Item = (usize, usize, usize)> {
        let second = (self.off2 > 0).then_some((self.a2, self.b2, self.off2));
        std::iter::once((self.a1, self.b1, 0)).chain(second)
    }
}

/// A rectangle of the image that a measurement covers: columns `x0..x0 + width`, rows
/// `y0..y0 + height` (half-open), in image pixels.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Region {
    pub x0: i64,
    pub y0: i64,
    pub width: usize,
    pub height: usize,
}

/// A set of pixels a track is scored on (a cluster with its margin, or the unoccupied pixels
/// near a track), with per-ring summed-area tables over its region. The tables keep only the
/// table columns and rows that the boxes to be scored can read (see `build_for`), so they
/// stay small enough for the cache. Reusable: a build keeps the storage of the previous one.
#[derive(Clone, Debug, Default)]
pub struct Measurement {
    /// Region of the image covered.
    region: Region,
    layers: usize,
    cols: Axis,
    rows: Axis,
    /// Summed-area tables of the telescoped gains at the kept (row, column) coordinates,
    /// `layers` values per cell (interleaved, so building them is one contiguous update).
    sat: Vec<f64>,
    /// One row of column sums (the table row of the pixel row being added).
    acc: Vec<f64>,
}

impl Measurement {
    /// Builds the tables for `region` from its pixels' codes (row-major, `width × height`),
    /// [`NOT_MEMBER`] for pixels outside the set, so that any box can be scored.
    pub fn build(&mut self, tables: &LogTables, region: Region, codes: &[u16]) {
        let (cols, rows) = (Axis::full(region.width), Axis::full(region.height));
        self.build_axes(tables, region, codes, cols, rows);
    }

    /// As [`build`](Self::build), keeping only what scoring `boxes` reads: [`gain`](Self::gain)
    /// is then valid for these boxes only (and any box whose edges, grown by every ring, fall
    /// where theirs do).
    pub fn build_for(
        &mut self,
        tables: &LogTables,
        region: Region,
        codes: &[u16],
        boxes: &[PixelBox],
    ) {
        let g = tables.rings() as i64;
        let Region {
            x0,
            y0,
            width,
            height,
        } = region;
        let (w, h) = (width as i64, height as i64);
        let clamp = |v: i64, n: i64| v.clamp(0, n) as usize;
        // The extremes of each edge over the boxes (clamping is monotone, so it can follow).
        let mut e = [
            i64::MAX,
            i64::MIN,
            i64::MAX,
            i64::MIN,
            i64::MAX,
            i64::MIN,
            i64::MAX,
            i64::MIN,
        ];
        for b in boxes {
            e[0] = e[0].min(b.x1);
            e[1] = e[1].max(b.x1);
            e[2] = e[2].min(b.x2);
            e[3] = e[3].max(b.x2);
            e[4] = e[4].min(b.y1);
            e[5] = e[5].max(b.y1);
            e[6] = e[6].min(b.y2);
            e[7] = e[7].max(b.y2);
        }
        let (lx, hx, ly, hy) = if boxes.is_empty() {
            ((0, 0), (0, 0), (0, 0), (0, 0))
        } else {
            (
                (clamp(e[0] - x0 - g, w), clamp(e[1] - x0, w)),
                (clamp(e[2] - x0, w), clamp(e[3] - x0 + g, w)),
                (clamp(e[4] - y0 - g, h), clamp(e[5] - y0, h)),
                (clamp(e[6] - y0, h), clamp(e[7] - y0 + g, h)),
            )
        };
        let (cols, rows) = (Axis::new(lx, hx), Axis::new(ly, hy));
        self.build_axes(tables, region, codes, cols, rows);
    }

    fn build_axes(
        &mut self,
        tables: &LogTables,
        region: Region,
        codes: &[u16],
        cols: Axis,
        rows: Axis,
    ) {
        let (width, height) = (region.width, region.height);
        debug_assert_eq!(codes.len(), width * height);
        let layers = tables.rings() + 1;
        self.region = region;
        self.layers = layers;
        self.cols = cols;
        self.rows = rows;
        // Grown, never cleared: every cell read is written below.
        let cells = cols.len * rows.len * layers;
        if self.sat.len() < cells {
            self.sat.resize(cells, 0.0);
        }
        // The column sums, and `layers` more for `fill_any`'s running sums.
        let acc_len = (cols.len + 1) * layers;
        if self.acc.len() < acc_len {
            self.acc.resize(acc_len, 0.0);
        }
        let sat = &mut self.sat[..cells];
        let acc = &mut self.acc[..acc_len];
        let input = FillInput {
            tables,
            width,
            height,
            codes,
            cols,
            rows,
            layers,
        };
        fill_dispatch(sat, acc, input);
    }

    /// Σ over the measurement's pixels of log p(o,u | box) − log p(o,u | ∅).
    pub fn gain(&self, b: &PixelBox) -> f64 {
        let layers = self.layers;
        if layers == 0 {
            return 0.0;
        }
        let stride = self.cols.len * layers;
        let (w, h) = (self.region.width as i64, self.region.height as i64);
        let (x1, x2) = (b.x1 - self.region.x0, b.x2 - self.region.x0);
        let (y1, y2) = (b.y1 - self.region.y0, b.y2 - self.region.y0);
        let sat = &self.sat[..stride * self.rows.len];
        let (cols, rows) = (&self.cols, &self.rows);
        let grow = layers as i64 - 1;
        // Pixels of ring ≤ k form the box grown by k on each side.
        if x1 - grow >= 0 && x2 + grow <= w && y1 - grow >= 0 && y2 + grow <= h {
            // Every grown box inside the region (the common case): each of the four corners
            // walks a diagonal of the tables, a fixed step per ring.
            let (x1, x2) = (x1 as usize, x2 as usize);
            let (y1, y2) = (y1 as usize, y2 as usize);
            let tl = rows.lo(y1) * stride + cols.lo(x1) * layers;
            let tr = rows.lo(y1) * stride + cols.hi(x2) * layers;
            let bl = rows.hi(y2) * stride + cols.lo(x1) * layers;
            let br = rows.hi(y2) * stride + cols.hi(x2) * layers;
            return match layers {
                6 => corner_walk::<6>(sat, stride, tl, tr, bl, br),
                7 => corner_walk::<7>(sat, stride, tl, tr, bl, br),
                8 => corner_walk::<8>(sat, stride, tl, tr, bl, br),
                9 => corner_walk::<9>(sat, stride, tl, tr, bl, br),
                10 => corner_walk::<10>(sat, stride, tl, tr, bl, br),
                _ => {
                    let (down, right) = (stride, layers + 1);
                    let (up, left) = (stride, layers - 1);
                    let mut total = 0.0;
                    for k in 0..layers {
                        total += (sat[br + k * (down + right)] - sat[bl + k * down - k * left])
                            - (sat[tr + k * right - k * up] - sat[tl - k * (up + left)]);
                    }
                    total
                }
            };
        }
        // Clamped coordinates keep a ≤ b and c ≤ d; an empty rectangle then sums to exactly 0
        // as grouped below, so no branch. An axis whose grown edges all fall inside the region
        // walks its tables linearly, as above.
        let clamp = |v: i64, hi: i64| v.max(0).min(hi) as usize;
        let x_inside = x1 - grow >= 0 && x2 + grow <= w;
        let y_inside = y1 - grow >= 0 && y2 + grow <= h;
        let (a0, b0) = if x_inside {
            (cols.lo(x1 as usize) * layers, cols.hi(x2 as usize) * layers)
        } else {
            (0, 0)
        };
        let (c0, d0) = if y_inside {
            (rows.lo(y1 as usize) * stride, rows.hi(y2 as usize) * stride)
        } else {
            (0, 0)
        };
        let mut total = 0.0;
        for k in 0..layers {
            let g = k as i64;
            let (a, bx) = if x_inside {
                (a0 - k * (layers - 1), b0 + k * (layers + 1))
            } else {
                (
                    cols.lo(clamp(x1 - g, w)) * layers + k,
                    cols.hi(clamp(x2 + g, w)) * layers + k,
                )
            };
            let (c, d) = if y_inside {
                (c0 - k * stride, d0 + k * stride)
            } else {
                (
                    rows.lo(clamp(y1 - g, h)) * stride,
                    rows.hi(clamp(y2 + g, h)) * stride,
                )
            };
            total += (sat[d + bx] - sat[d + a]) - (sat[c + bx] - sat[c + a]);
        }
        total
    }
}

/// The fast path of [`Measurement::gain`] for `L` layers known at compile time: layer k's
/// rectangle has its corners k cells out along the four diagonals from the box's corners.
#[inline(always)]
fn corner_walk<const L: usize>(
    sat: &[f64],
    stride: usize,
    tl: usize,
    tr: usize,
    bl: usize,
    br: usize,
) -> f64 {
    // One bounds check per corner; each walk then stays inside its slice.
    // Steps per ring: down-right, down-left, up-right, up-left (stride > L + 1 here: the
    // fast path's region holds both grown edges, so at least 2L columns are kept).
    let (step_br, step_bl) = (stride + L + 1, stride - (L - 1));
    let (step_tr, step_tl) = (stride - (L + 1), stride + L - 1);
    let last = L - 1;
    let br = &sat[br..=br + last * step_br];
    let bl = &sat[bl..=bl + last * step_bl];
    let tr = &sat[tr - last * step_tr..=tr];
    let tl = &sat[tl - last * step_tl..=tl];
    let mut total = 0.0;
    for k in 0..L {
        let back = last - k;
        // SAFETY: k and back are at most `last`, and each slice holds exactly
        // `last · step + 1` values (checked by the slicing above).
        let (v_br, v_bl, v_tr, v_tl) = unsafe {
            (
                *br.get_unchecked(k * step_br),
                *bl.get_unchecked(k * step_bl),
                *tr.get_unchecked(back * step_tr),
                *tl.get_unchecked(back * step_tl),
            )
        };
        total += (v_br - v_bl) - (v_tr - v_tl);
    }
    total
}

/// What a table fill reads: the per-code gains, the measurement's codes (`width × height`,
/// row-major) and the kept table coordinates.
#[derive(Clone, Copy)]
struct FillInput<'a> {
    tables: &'a LogTables,
    width: usize,
    height: usize,
    codes: &'a [u16],
    cols: Axis,
    rows: Axis,
    layers: usize,
}

/// The table fill with the layer count fixed at compile time for the usual counts (the
/// default σ = 1 px needs 8 layers): the running row sums stay in registers and every
/// per-pixel update is a couple of vector additions.
#[inline(always)]
fn fill_layers(sat: &mut [f64], acc: &mut [f64], input: FillInput<'_>) {
    match input.layers {
        6 => fill_fixed::<6>(sat, acc, input),
        7 => fill_fixed::<7>(sat, acc, input),
        8 => fill_fixed::<8>(sat, acc, input),
        9 => fill_fixed::<9>(sat, acc, input),
        10 => fill_fixed::<10>(sat, acc, input),
        _ => fill_any(sat, acc, input),
    }
}

/// The same code compiled for AVX2 (four `f64` lanes instead of SSE2's two). Only element-wise
/// additions in the same order, no FMA: the sums are bit-identical to the SSE2 build, so the
/// tracks do not depend on the CPU.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn fill_layers_avx2(sat: &mut [f64], acc: &mut [f64], input: FillInput<'_>) {
    fill_layers(sat, acc, input)
}

fn fill_dispatch(sat: &mut [f64], acc: &mut [f64], input: FillInput<'_>) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { fill_layers_avx2(sat, acc, input) };
        }
    }
    fill_layers(sat, acc, input)
}

/// Fills `sat` (`rows.len × cols.len` cells of `L` layers) with the summed-area tables of
/// the codes' telescoped gains at the kept coordinates. Per pixel row: the running row sums
/// over the pixels up to the last kept column, added at the kept columns into the column sums
/// of the rows above. The column sums live in `acc` through the rows no table row is kept
/// at; from a kept table row on they are that row itself, so the next kept row is the one
/// before it plus the row sums (the same additions in the same order as keeping them all in
/// `acc`, so the same bits, without storing every kept row twice). Pixel rows and columns
/// beyond the last kept coordinate are never read.
#[inline(always)]
fn fill_fixed<const L: usize>(sat: &mut [f64], acc: &mut [f64], input: FillInput<'_>) {
    let FillInput {
        tables,
        width,
        height,
        codes,
        cols,
        rows,
        ..
    } = input;
    // The mask keeps every index inside the padded table, so the lookups need no other check.
    let telescoped = &tables.telescoped[..TERM_ROWS * L];
    let term = |c: u16| -> &[f64; L] {
        let i = usize::from(c & CODE_MASK) * L;
        telescoped[i..i + L].try_into().unwrap()
    };
    let stride = cols.len * L;
    let acc = &mut acc[..stride];
    acc.fill(0.0);
    // Pixel rows above the first kept row and columns left of the first kept column would
    // cancel from every rectangle sum read (all its corners lie at or beyond them): the sums
    // start there, with exactly the same rectangle sums and fewer additions.
    let mut next_row = rows.a1;
    // The table row that holds the column sums of the pixel rows above `next_row`, or None
    // while `acc` does.
    let mut sums_at: Option<usize> = None;
    for (y0, y1, row_at) in rows.spans() {
        // Table rows y0..=y1: row Y sums the pixel rows above it.
        for y in y0..=y1 {
            let r = row_at + y - y0;
            // Pixel rows that no kept table row ends at only add to the column sums.
            while next_row + 1 < y {
                if let Some(at) = sums_at.take() {
                    acc.copy_from_slice(&sat[at * stride..(at + 1) * stride]);
                }
                let row_codes = &codes[next_row * width..(next_row + 1) * width];
                let mut running = [0.0f64; L];
                let mut x = cols.a1;
                for (a, b, at) in cols.spans() {
                    for &c in &row_codes[x..a] {
                        add(&mut running, term(c));
                    }
                    let (body, tail) = acc[at * L..(at + b - a + 1) * L].split_at_mut((b - a) * L);
                    for (cell, &c) in body.chunks_exact_mut(L).zip(&row_codes[a..b]) {
                        add(cell.try_into().unwrap(), &running);
                        add(&mut running, term(c));
                    }
                    add(tail.try_into().unwrap(), &running);
                    x = b;
                }
                next_row += 1;
            }
            let (above, rest) = sat.split_at_mut(r * stride);
            let out = &mut rest[..stride];
            let sums: &[f64] = match sums_at {
                Some(at) => &above[at * stride..(at + 1) * stride],
                None => acc,
            };
            if next_row < y {
                // The last pixel row above table row y: the row is the sums so far plus it.
                let row_codes = &codes[next_row * width..(next_row + 1) * width];
                let mut running = [0.0f64; L];
                let mut x = cols.a1;
                for (a, b, at) in cols.spans() {
                    for &c in &row_codes[x..a] {
                        add(&mut running, term(c));
                    }
                    let span = at * L..(at + b - a + 1) * L;
                    let (body, tail) = out[span.clone()].split_at_mut((b - a) * L);
                    let (sums_body, sums_tail) = sums[span].split_at((b - a) * L);
                    for ((cell, before), &c) in body
                        .chunks_exact_mut(L)
                        .zip(sums_body.chunks_exact(L))
                        .zip(&row_codes[a..b])
                    {
                        sum_into(
                            cell.try_into().unwrap(),
                            before.try_into().unwrap(),
                            &running,
                        );
                        add(&mut running, term(c));
                    }
                    sum_into(
                        tail.try_into().unwrap(),
                        sums_tail.try_into().unwrap(),
                        &running,
                    );
                    x = b;
                }
                next_row += 1;
            } else {
                out.copy_from_slice(sums);
            }
            sums_at = Some(r);
        }
    }
    debug_assert!(next_row <= height);
}

/// `to += v`, element by element.
#[inline(always)]
fn add<const L: usize>(to: &mut [f64; L], v: &[f64; L]) {
    for k in 0..L {
        to[k] += v[k];
    }
}

/// `out = a + b`, element by element. (Through a copy: `out` and `a` are cells of one table,
/// and the compiler, unable to tell they do not overlap, would otherwise go one by one.)
#[inline(always)]
fn sum_into<const L: usize>(out: &mut [f64; L], a: &[f64; L], b: &[f64; L]) {
    let mut v = *a;
    for k in 0..L {
        v[k] += b[k];
    }
    *out = v;
}

/// [`fill_fixed`] for a layer count not known at compile time (the same additions in the
/// same order). `acc` holds `layers` more values than the column sums: the running sums.
fn fill_any(sat: &mut [f64], acc: &mut [f64], input: FillInput<'_>) {
    let FillInput {
        tables,
        width,
        height,
        codes,
        cols,
        rows,
        layers,
    } = input;
    let stride = cols.len * layers;
    let (acc, running) = acc.split_at_mut(stride);
    let running = &mut running[..layers];
    acc.fill(0.0);
    let add = |to: &mut [f64], v: &[f64]| {
        for (t, v) in to.iter_mut().zip(v) {
            *t += v;
        }
    };
    let mut next_row = rows.a1;
    let mut sums_at: Option<usize> = None;
    for (y0, y1, row_at) in rows.spans() {
        for y in y0..=y1 {
            let r = row_at + y - y0;
            while next_row < y {
                let last = next_row + 1 == y;
                // The column sums this pixel row adds to, and where the result goes.
                let (sums, out): (&[f64], &mut [f64]) = if last {
                    let (above, rest) = sat.split_at_mut(r * stride);
                    let sums: &[f64] = match sums_at {
                        Some(at) => &above[at * stride..(at + 1) * stride],
                        None => acc,
                    };
                    (sums, &mut rest[..stride])
                } else {
                    if let Some(at) = sums_at.take() {
                        acc.copy_from_slice(&sat[at * stride..(at + 1) * stride]);
                    }
                    let acc: &mut [f64] = acc;
                    // In place: `out` is `acc` itself (read before written, cell by cell).
                    let sums: &[f64] = &[];
                    (sums, acc)
                };
                let row_codes = &codes[next_row * width..(next_row + 1) * width];
                running.fill(0.0);
                let mut x = cols.a1;
                for (a, b, at) in cols.spans() {
                    for &c in &row_codes[x..a] {
                        add(running, tables.telescoped(c));
                    }
                    for i in 0..=b - a {
                        let cell = &mut out[(at + i) * layers..(at + i + 1) * layers];
                        if sums.is_empty() {
                            add(cell, running);
                        } else {
                            let before = &sums[(at + i) * layers..(at + i + 1) * layers];
                            for ((o, s), v) in cell.iter_mut().zip(before).zip(running.iter()) {
                                *o = s + v;
                            }
                        }
                        if a + i < b {
                            add(running, tables.telescoped(row_codes[a + i]));
                        }
                    }
                    x = b;
                }
                next_row += 1;
                if last {
                    sums_at = Some(r);
                }
            }
            if sums_at != Some(r) {
                // No pixel row above this table row (the first kept row): the sums so far.
                let (above, rest) = sat.split_at_mut(r * stride);
                let sums: &[f64] = match sums_at {
                    Some(at) => &above[at * stride..(at + 1) * stride],
                    None => acc,
                };
                rest[..stride].copy_from_slice(sums);
                sums_at = Some(r);
            }
        }
    }
    debug_assert!(next_row <= height);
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

    type Fill = fn(&mut [f64], &mut [f64], FillInput<'_>);

    /// The table fill as first written: the column sums of every pixel row in `acc`, copied
    /// into the table at each kept row.
    fn reference_fill(
        tables: &LogTables,
        width: usize,
        codes: &[u16],
        cols: Axis,
        rows: Axis,
    ) -> Vec<f64> {
        let layers = tables.rings() + 1;
        let stride = cols.len * layers;
        let mut sat = vec![f64::NAN; rows.len * stride];
        let mut acc = vec![0.0; stride];
        let mut running = vec![0.0; layers];
        let mut next_row = rows.a1;
        for (y0, y1, row_at) in rows.spans() {
            for y in y0..=y1 {
                while next_row < y {
                    let row_codes = &codes[next_row * width..(next_row + 1) * width];
                    running.fill(0.0);
                    let mut x = cols.a1;
                    for (a, b, at) in cols.spans() {
                        for &c in &row_codes[x..a] {
                            for (r, t) in running.iter_mut().zip(tables.telescoped(c)) {
                                *r += t;
                            }
                        }
                        for i in 0..=b - a {
                            for (v, r) in acc[(at + i) * layers..(at + i + 1) * layers]
                                .iter_mut()
                                .zip(&running)
                            {
                                *v += r;
                            }
                            if a + i < b {
                                for (r, t) in
                                    running.iter_mut().zip(tables.telescoped(row_codes[a + i]))
                                {
                                    *r += t;
                                }
                            }
                        }
                        x = b;
                    }
                    next_row += 1;
                }
                let r = row_at + y - y0;
                sat[r * stride..(r + 1) * stride].copy_from_slice(&acc);
            }
        }
        sat
    }

    #[test]
    fn the_table_fills_agree_bit_for_bit() {
        // The AVX2 fill (when this CPU has it), the baseline one and the one for any layer
        // count give the same tables as the fill first written (every pixel row's column sums
        // kept apart), so a replay's tracks do not depend on the machine.
        let mut rng = Rng::seed_from_u64(21);
        for sigma in [0.7, 1.0, 2.5] {
            let tables = LogTables::new(&PixelModel {
                sigma_px: sigma,
                ..PixelModel::default()
            });
            let layers = tables.rings() + 1;
            let (w, h) = (57, 41);
            let codes: Vec<u16> = (0..w * h)
                .map(|_| {
                    if rng.chance(0.2) {
                        NOT_MEMBER
                    } else {
                        pixel_code(rng.uniform() as f32)
                    }
                })
                .collect();
            let axes = [
                (Axis::new((0, 20), (35, 57)), Axis::full(h)),
                (Axis::new((4, 20), (35, 50)), Axis::new((3, 12), (25, 38))),
                (Axis::new((9, 30), (25, 40)), Axis::new((0, 0), (2, 41))),
                (Axis::full(w), Axis::new((5, 6), (8, 9))),
            ];
            for (cols, rows) in axes {
                let cells = cols.len * rows.len * layers;
                let expected = reference_fill(&tables, w, &codes, cols, rows);
                let input = FillInput {
                    tables: &tables,
                    width: w,
                    height: h,
                    codes: &codes,
                    cols,
                    rows,
                    layers,
                };
                let fills: [Fill; 3] = [fill_layers, fill_dispatch, fill_any];
                for (f, fill) in fills.iter().enumerate() {
                    // Stale values everywhere: every cell must be written.
                    let mut sat = vec![f64::NAN; cells];
                    let mut acc = vec![f64::NAN; (cols.len + 1) * layers];
                    fill(&mut sat, &mut acc, input);
                    assert!(
                        sat.iter()
                            .zip(&expected)
                            .all(|(x, y)| x.to_bits() == y.to_bits()),
                        "sigma {sigma}, fill {f}, {cols:?} {rows:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn fast_rounding_matches_the_library() {
        let mut rng = Rng::seed_from_u64(11);
        let mut values = vec![
            0.5,
            -0.5,
            1.5,
            -1.5,
            2.5,
            0.49999999999999994,
            -0.49999999999999994,
            1e6,
            -1e6,
            0.0,
            -0.0,
            4503599627370495.5,
            f64::NAN,
        ];
        values.extend((0..10_000).map(|_| rng.uniform_in(-1e3, 1e3)));
        values.extend((0..1000).map(|_| (rng.below(4000) as f64 - 2000.0) / 2.0));
        for v in values {
            assert_eq!(round_half_away(v), v.round() as i64, "{v}");
        }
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
            total += model.pixel_weight() * model.likelihood(o, u, Some(dx.max(dy))).ln();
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
                let region = Region {
                    x0,
                    y0,
                    width: w,
                    height: h,
                };
                m.build(&tables, region, &local);
                let absent = tables.absent_sum(&local);
                let boxes: Vec<PixelBox> = (0..30)
                    .map(|j| {
                        // Every third box well inside the region (the tables' fast path),
                        // the others anywhere (clamped).
                        let inner = j % 3 == 0;
                        let shrink = if inner { 3.0 } else { 1.0 };
                        let bw = 1.0 + rng.uniform() * w as f64 / shrink;
                        let bh = 1.0 + rng.uniform() * h as f64 / shrink;
                        // Boxes inside, straddling and outside the region.
                        let (cx, cy) = if inner {
                            (
                                x0 as f64 + w as f64 / 2.0 + rng.uniform_in(-3.0, 3.0),
                                y0 as f64 + h as f64 / 2.0 + rng.uniform_in(-3.0, 3.0),
                            )
                        } else {
                            (
                                x0 as f64 + rng.uniform_in(-20.0, w as f64 + 20.0),
                                y0 as f64 + rng.uniform_in(-20.0, h as f64 + 20.0),
                            )
                        };
                        PixelBox::snap(cx, cy, bw, bh)
                    })
                    .collect();
                // Tables kept only where a few of the boxes read (a cluster of similar boxes,
                // as a particle cloud is, or all of them).
                let mut few = Measurement::default();
                let start = rng.below(25) as usize;
                let subset = if rng.chance(0.5) {
                    &boxes[start..start + 5]
                } else {
                    &boxes[..]
                };
                few.build_for(&tables, region, &local, subset);
                for (j, b) in boxes.iter().enumerate() {
                    let b = *b;
                    let local = PixelBox {
                        x1: b.x1 - x0,
                        y1: b.y1 - y0,
                        x2: b.x2 - x0,
                        y2: b.y2 - y0,
                    };
                    let naive = naive_log_likelihood(&model, &codes, w, &member, &local);
                    let fast = absent + m.gain(&b);
                    assert!(
                        (fast - naive).abs() <= 1e-9 * naive.abs(),
                        "sigma {sigma}: fast {fast} naive {naive}"
                    );
                    if subset.contains(&b) {
                        let kept = absent + few.gain(&b);
                        assert!(
                            (kept - naive).abs() <= 1e-9 * naive.abs(),
                            "sigma {sigma}, box {j}: kept tables {kept} naive {naive}"
                        );
                    }
                }
            }
        }
    }
}
