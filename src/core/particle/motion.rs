//! The per-object model of particle mode: a box `[cx, cy, w, h]` and its rates, each coordinate
//! an independent constant-velocity axis `[position, rate]` with a 2 × 2 covariance.
//!
//! Units: the measurement space is normalised so that every particle weight uses the same unit
//! (`../shared/docs/ALGORITHMS.md`, step 4): x-like coordinates (`cx`, `w`) in image widths,
//! y-like ones (`cy`, `h`) in image heights, rates per second. The space of boxes with centre in
//! the image and size up to the image is then the unit 4-cube, so a uniform clutter density is 1
//! and κ is the expected clutter count per frame.
//!
//! Axes are independent: the process noise of an axis scales with the box's extent along it
//! (white-noise acceleration, spectral density `(σ_a · size)²`), and a detector's box covariance
//! enters through its diagonal (the off-diagonal terms are dropped). Four 2-state Kalman filters
//! (an [`Axis`]: nalgebra `Vector2` mean, `Matrix2` covariance, `Vector2` gain) are exact for
//! this model and four times cheaper than one 8-state filter. Where a nalgebra product would
//! sum in another order than the pinned outputs were made with, the kernel is written entry by
//! entry and says so ([`Axis::predict`], the perspective scaling in [`BoxState::predict`]); a
//! test checks every kernel bit for bit against its scalar form.

use nalgebra::{Matrix2, Vector2, Vector4};
use serde::{Deserialize, Serialize};

use crate::core::association::log_add;

/// One `[position, rate]` axis: its mean and its 2 × 2 covariance `[[pp, pv], [pv, vv]]`
/// (kept symmetric bit for bit: `pv` is written to both off-diagonal entries).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Axis {
    /// `[position, rate]`.
    pub mean: Vector2<f64>,
    pub covariance: Matrix2<f64>,
}

impl Axis {
    pub const ZERO: Axis = Axis::new(0.0, 0.0, 0.0, 0.0, 0.0);

    /// An axis of mean `[position, rate]` and covariance `[[pp, pv], [pv, vv]]`.
    pub const fn new(position: f64, rate: f64, pp: f64, pv: f64, vv: f64) -> Self {
        Axis {
            mean: Vector2::new(position, rate),
            covariance: Matrix2::new(pp, pv, pv, vv),
        }
    }

    #[inline]
    pub fn position(&self) -> f64 {
        self.mean.x
    }

    #[inline]
    pub fn rate(&self) -> f64 {
        self.mean.y
    }

    /// Variance of the position.
    #[inline]
    pub fn pp(&self) -> f64 {
        self.covariance.m11
    }

    /// Covariance of position and rate.
    #[inline]
    pub fn pv(&self) -> f64 {
        self.covariance.m12
    }

    /// Variance of the rate.
    #[inline]
    pub fn vv(&self) -> f64 {
        self.covariance.m22
    }

    /// Constant-velocity prediction over `dt_s` with acceleration spectral density `q`:
    /// `x ← F x`, `P ← F P Fᵀ + Q` with `F = [[1, dt], [0, 1]]`.
    ///
    /// Written out entry by entry rather than as nalgebra products: the products sum their
    /// terms in another order (`(pp + dt·pv) + (pv + dt·vv)·dt` for `pp`), which changes the
    /// output's last bits, and the replays are pinned bit for bit (`tests/golden.rs`).
    #[inline]
    pub fn predict(&mut self, dt_s: f64, q: f64) {
        let dt2 = dt_s * dt_s;
        let (pp, pv, vv) = (self.pp(), self.pv(), self.vv());
        self.mean.x += self.mean.y * dt_s;
        let pp = pp + (2.0 * dt_s * pv + dt2 * vv + q * dt2 * dt_s / 3.0);
        let pv = pv + (dt_s * vv + q * dt2 / 2.0);
        let vv = vv + q * dt_s;
        self.covariance = Matrix2::new(pp, pv, pv, vv);
    }

    /// Innovation `z − position` and its variance for a measurement of variance `r`.
    #[inline]
    pub fn innovation(&self, z: f64, r: f64) -> (f64, f64) {
        (z - self.position(), self.pp() + r)
    }

    /// Kalman update with a position measurement `z` of variance `r` (`H = [1, 0]`).
    #[inline]
    pub fn update(&mut self, z: f64, r: f64) {
        let (y, s) = self.innovation(z, r);
        // K = P Hᵀ / S: the covariance's first column over S.
        let gain: Vector2<f64> = self.covariance.column(0) / s;
        self.mean += gain * y;
        // P ← P − K H P, the outer product of K and P's first row: each entry one product (the
        // same bits as the scalar form). Its (1, 0) entry, `k_v · pp`, rounds differently from
        // the (0, 1) entry `k_p · pv`; the latter is copied over so P stays symmetric.
        let correction = gain * self.covariance.row(0);
        self.covariance -= correction;
        self.covariance.m21 = self.covariance.m12;
    }
}

/// How an object's box moves between frames.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Motion {
    /// Each of `cx, cy, w, h` at constant velocity.
    #[default]
    ConstantVelocity,
    /// Constant velocity in the world, seen through a pinhole camera whose principal point is
    /// the image centre: the inverse size `1/w` (∝ depth) and the offset from the centre in box
    /// widths `(cx − ½)/w` (∝ lateral position) move at constant rates. An object coming closer
    /// grows ever faster and moves away from the centre with its growth, where a constant-velocity
    /// box lags behind it. Only the means follow this; the covariances propagate as for constant
    /// velocity, scaled by the growth.
    Perspective,
}

/// Axis order of a [`BoxState`] and of [`Measurement::variance`].
pub const CX: usize = 0;
pub const CY: usize = 1;
pub const W: usize = 2;
pub const H: usize = 3;

/// An object's Gaussian: four independent axes, normalised units (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct BoxState {
    pub axes: [Axis; 4],
}

/// A detection in normalised units: centre and size, and the variance of each coordinate.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measurement {
    /// `[cx, cy, w, h]`.
    pub z: Vector4<f64>,
    /// The variance of each coordinate of `z`.
    pub variance: Vector4<f64>,
    /// Per axis pair `[x, y]`: which edge, if any, the image border cuts off. `z` is then the
    /// visible part of the box, and the cut edge is censored (see [`Cut`]).
    pub cut: [Cut; 2],
}

/// The edge of an axis pair that the image border cuts off a box.
///
/// A detector reports only the visible part of an object that reaches past the border: its cut
/// edge says "at or beyond the border", not where the object ends. A censored pair is one scalar
/// measurement, its seen edge `centre ± size/2`, and the probability that the object's other edge
/// lies beyond the border; a box cut on both sides of a pair (rare: wider than the image) is
/// taken as measured.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Cut {
    /// Both edges seen.
    #[default]
    None,
    /// The low edge (left, top) is at the border, 0 in normalised units.
    Low,
    /// The high edge (right, bottom) is at the border, 1.
    High,
}

/// No edge cut on either pair.
pub const UNCUT: [Cut; 2] = [Cut::None, Cut::None];

impl Measurement {
    /// A box with both edges of each pair seen.
    pub fn uncut(z: impl Into<Vector4<f64>>, variance: impl Into<Vector4<f64>>) -> Self {
        Measurement {
            z: z.into(),
            variance: variance.into(),
            cut: UNCUT,
        }
    }
}

/// The innovation terms of `-2 log g(z | x) = d2 + log_det + 4 ln 2π + extra`: the squared
/// Mahalanobis distance, the log-determinant, and what cut pairs change (one dimension fewer
/// each, and the censoring term); `extra` is 0 for an uncut box.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
struct Terms {
    d2: f64,
    log_det: f64,
    extra: f64,
}

impl Terms {
    #[inline]
    fn log_density(&self) -> f64 {
        -0.5 * (self.d2 + self.log_det + 4.0 * LN_2PI + self.extra)
    }
}

/// The seen edge of a pair cut on one side, as a scalar measurement of the state's
/// `centre + sign · size` (`sign` = +½ when the low edge is cut, −½ when the high one is).
struct SeenEdge {
    sign: f64,
    /// Innovation and its variance.
    y: f64,
    s: f64,
    /// Variance of the edge's measurement.
    r: f64,
}

impl SeenEdge {
    fn of(centre: &Axis, size: &Axis, m: &Measurement, pair: usize, scale: f64) -> Option<Self> {
        let sign = match m.cut[pair] {
            Cut::None => return None,
            Cut::Low => 0.5,
            Cut::High => -0.5,
        };
        let (c, w) = (pair, pair + 2);
        let z = m.z[c] + sign * m.z[w];
        let r = scale * (m.variance[c] + 0.25 * m.variance[w]);
        let y = z - (centre.position() + sign * size.position());
        let s = centre.pp() + 0.25 * size.pp() + r;
        Some(SeenEdge { sign, y, s, r })
    }

    /// `-2 ln` of the censoring factor: the probability that the unseen edge lies beyond the
    /// border given the seen one, over the clutter's mass of cut boxes per unit of the seen edge
    /// (uniform boxes in the unit square of `[centre, size]`: the visible size `v` while
    /// `v ≤ ½`, else `1 − v`).
    fn censoring(&self, centre: &Axis, size: &Axis, visible: f64) -> f64 {
        let (a, e) = (centre.pp(), size.pp());
        // The unseen edge `centre − sign · size`, conditioned on the seen one; its detector noise
        // is the seen edge's.
        let covariance = a - 0.25 * e;
        let mean = centre.position() - self.sign * size.position() + covariance * self.y / self.s;
        let variance = (a + 0.25 * e - covariance * covariance / self.s).max(0.0) + self.r;
        let beyond = if self.sign > 0.0 { -mean } else { mean - 1.0 };
        let mass = visible.min(1.0 - visible).max(1e-3);
        -2.0 * (ln_normal_cdf(beyond / variance.sqrt()) - mass.ln())
    }
}

/// `ln Φ(x)` of the standard normal, accurate in the far lower tail: `Φ(x) = ½ erfc(−x/√2)`, with
/// `erfc` from the Chebyshev fit of Numerical Recipes (2nd ed., §6.2, `erfcc`; fractional error
/// below 1.2e-7), whose form `t · exp(−z² + poly(t))` gives the logarithm without underflow.
pub fn ln_normal_cdf(x: f64) -> f64 {
    let ln_erfc_nonnegative = |z: f64| {
        let t = 1.0 / (1.0 + 0.5 * z);
        let poly = -1.265_512_23
            + t * (1.000_023_68
                + t * (0.374_091_96
                    + t * (0.096_784_18
                        + t * (-0.186_288_06
                            + t * (0.278_868_07
                                + t * (-1.135_203_98
                                    + t * (1.488_515_87
                                        + t * (-0.822_152_23 + t * 0.170_872_77))))))));
        t.ln() - z * z + poly
    };
    let z = -x * std::f64::consts::FRAC_1_SQRT_2;
    if z >= 0.0 {
        ln_erfc_nonnegative(z) - std::f64::consts::LN_2
    } else {
        // erfc(z) = 2 − erfc(−z) for z < 0.
        (1.0 - 0.5 * ln_erfc_nonnegative(-z).exp()).ln()
    }
}

/// `ln(2π)`.
const LN_2PI: f64 = 1.837_877_066_409_345_5;

impl BoxState {
    /// A new object at a measurement: position as measured (its variance the measurement's),
    /// rates zero with standard deviation `rate_std_fraction` × size per second.
    pub fn born(m: &Measurement, rate_std_fraction: f64) -> Self {
        let size = [m.z[W], m.z[H], m.z[W], m.z[H]];
        let mut axes = [Axis::ZERO; 4];
        for (a, axis) in axes.iter_mut().enumerate() {
            let rate_std = rate_std_fraction * size[a];
            *axis = Axis::new(m.z[a], 0.0, m.variance[a], 0.0, rate_std * rate_std);
        }
        BoxState { axes }
    }

    /// Constant-velocity prediction; the acceleration noise of an axis is
    /// `(acceleration_fraction × extent)²` with the extent along it (width for `cx`, `w`).
    pub fn predict(
        &mut self,
        dt_s: f64,
        acceleration_fraction: [f64; 2],
        min_size: [f64; 2],
        motion: Motion,
    ) {
        let before = *self;
        let (w, h) = (self.axes[W].position(), self.axes[H].position());
        let extent = [w, h, w, h];
        for (a, axis) in self.axes.iter_mut().enumerate() {
            let sigma = acceleration_fraction[a / 2] * extent[a];
            axis.predict(dt_s, sigma * sigma);
        }
        if motion == Motion::Perspective {
            for (pair, (centre, size)) in [(CX, W), (CY, H)].into_iter().enumerate() {
                let (s, ds) = (before.axes[size].position(), before.axes[size].rate());
                // A box cut by the image border is not the object's whole projection: it shrinks
                // as the object leaves, which the pinhole reading takes for an object moving
                // away, and so towards the centre. Such an axis pair keeps the
                // constant-velocity prediction (`min_size` is one pixel).
                let (c, pixel) = (before.axes[centre].position(), min_size[pair]);
                if c - s / 2.0 <= pixel || c + s / 2.0 >= 1.0 - pixel {
                    continue;
                }
                // 1/size moves at a constant rate: size grows by k = 1 / (1 − (ds/s)·dt), at
                // most doubling in one step.
                let k = 1.0 / (1.0 - ds / s * dt_s).max(0.5);
                let (new_s, new_ds) = (s * k, ds * k * k);
                let offset = before.axes[centre].position() - 0.5;
                let u = offset / s;
                let du = (before.axes[centre].rate() - offset * ds / s) / s;
                let new_u = u + du * dt_s;
                self.axes[size].mean = Vector2::new(new_s, new_ds);
                self.axes[centre].mean =
                    Vector2::new(0.5 + new_u * new_s, du * new_s + new_u * new_ds);
                // `P ← D P D` with `D = diag(k, k²)`, entry by entry (the product would round
                // `k · pp · k` where the pinned replays have `pp · (k · k)`).
                for a in [centre, size] {
                    let axis = &mut self.axes[a];
                    let (pp, pv, vv) = (
                        axis.pp() * (k * k),
                        axis.pv() * (k * k * k),
                        axis.vv() * (k * k * k * k),
                    );
                    axis.covariance = Matrix2::new(pp, pv, pv, vv);
                }
            }
        }
        self.axes[W].mean.x = self.axes[W].position().max(min_size[0]);
        self.axes[H].mean.x = self.axes[H].position().max(min_size[1]);
    }

    /// Squared Mahalanobis distance and `log g(z | x)` of a measurement under the plain model.
    #[inline]
    pub fn log_likelihood(&self, m: &Measurement) -> (f64, f64) {
        let t = self.innovation_terms(m, 1.0);
        (t.d2, t.log_density())
    }

    /// `log g(z | x)` under `outliers`, or `-inf` when the box lies beyond the squared
    /// Mahalanobis distance `gate` of the inlier (plain) component: the heavy tail changes how
    /// much a gated box counts and how far it pulls the track, not which boxes are gated. With
    /// no outliers this is [`BoxState::log_likelihood`]'s, the logarithms skipped for gated-out
    /// pairs of uncut boxes (same arithmetic, same result bit for bit).
    #[inline]
    pub fn gated_log_likelihood(&self, m: &Measurement, gate: f64, outliers: Outliers) -> f64 {
        let narrow = if m.cut == UNCUT {
            let mut d2 = 0.0;
            let mut s = [0.0; 4];
            for (a, sa) in s.iter_mut().enumerate() {
                let (y, v) = self.axes[a].innovation(m.z[a], m.variance[a]);
                d2 += y * y / v;
                *sa = v;
            }
            if d2 > gate || d2.is_nan() {
                return f64::NEG_INFINITY;
            }
            let mut log_det = 0.0;
            for sa in s {
                log_det += sa.ln();
            }
            Terms {
                d2,
                log_det,
                extra: 0.0,
            }
        } else {
            let t = self.innovation_terms(m, 1.0);
            if t.d2 > gate || t.d2.is_nan() {
                return f64::NEG_INFINITY;
            }
            t
        };
        if outliers.share <= 0.0 {
            return narrow.log_density();
        }
        let wide = self.innovation_terms(m, outliers.scale * outliers.scale);
        let (inlier, outlier) = outliers.log_components(narrow, wide);
        log_add(inlier, outlier)
    }

    /// The innovation terms of `-2 log g(z | x)`, with the measurement variance scaled by
    /// `variance_scale`: per axis for a pair both of whose edges are seen, through
    /// [`SeenEdge`] for a cut pair.
    fn innovation_terms(&self, m: &Measurement, variance_scale: f64) -> Terms {
        let mut t = Terms::default();
        if m.cut == UNCUT {
            for a in 0..4 {
                let (y, v) = self.axes[a].innovation(m.z[a], variance_scale * m.variance[a]);
                t.d2 += y * y / v;
                t.log_det += v.ln();
            }
            return t;
        }
        for pair in 0..2 {
            let (centre, size) = (&self.axes[pair], &self.axes[pair + 2]);
            match SeenEdge::of(centre, size, m, pair, variance_scale) {
                Some(edge) => {
                    t.d2 += edge.y * edge.y / edge.s;
                    t.log_det += edge.s.ln();
                    t.extra += edge.censoring(centre, size, m.z[pair + 2]) - LN_2PI;
                }
                None => {
                    for a in [pair, pair + 2] {
                        let (y, v) =
                            self.axes[a].innovation(m.z[a], variance_scale * m.variance[a]);
                        t.d2 += y * y / v;
                        t.log_det += v.ln();
                    }
                }
            }
        }
        t
    }

    /// The Kalman update. A cut pair is updated by its seen edge alone; the correlation that
    /// this puts between its centre and size is dropped (the axes stay independent), the two
    /// scalar updates keeping each axis's exact marginal.
    pub fn update(&mut self, m: &Measurement) {
        for pair in 0..2 {
            let (c, w) = (pair, pair + 2);
            match SeenEdge::of(&self.axes[c], &self.axes[w], m, pair, 1.0) {
                // Gains P·Hᵀ/S: `pp_c / S` on the centre, `sign · pp_w / S` on the size, each as
                // a scalar update with the innovation and variance that give it.
                Some(edge) => {
                    let centre = &mut self.axes[c];
                    centre.update(centre.position() + edge.y, edge.s - centre.pp());
                    let size = &mut self.axes[w];
                    let sign2 = edge.sign * edge.sign;
                    size.update(
                        size.position() + edge.sign / sign2 * edge.y,
                        edge.s / sign2 - size.pp(),
                    );
                }
                None => {
                    self.axes[c].update(m.z[c], m.variance[c]);
                    self.axes[w].update(m.z[w], m.variance[w]);
                }
            }
        }
    }

    /// The update under `outliers`: the Kalman updates of the inlier and the outlier component,
    /// weighted by how well each explains the box, moment-matched to one Gaussian per axis.
    pub fn update_with(&mut self, m: &Measurement, outliers: Outliers) {
        if outliers.share <= 0.0 {
            self.update(m);
            return;
        }
        let k2 = outliers.scale * outliers.scale;
        let (inlier, outlier) =
            outliers.log_components(self.innovation_terms(m, 1.0), self.innovation_terms(m, k2));
        let outlier_weight = 1.0 / (1.0 + (inlier - outlier).exp());
        let mut narrow = *self;
        narrow.update(m);
        let mut wide = *self;
        wide.update(&Measurement {
            variance: m.variance.map(|v| k2 * v),
            ..*m
        });
        let mut moments = Moments::default();
        moments.add(1.0 - outlier_weight, &narrow);
        moments.add(outlier_weight, &wide);
        if let Some(state) = moments.gaussian() {
            *self = state;
        }
    }
}

/// Heavy tails of the box measurement: a share of boxes are outliers, their noise `scale` times
/// the model's in standard deviation (an edge placed on the wrong feature, a box around part of
/// the object). Share 0 is the plain Gaussian model.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Outliers {
    pub share: f64,
    pub scale: f64,
}

impl Outliers {
    pub const NONE: Outliers = Outliers {
        share: 0.0,
        scale: 1.0,
    };

    /// Log densities of the two components, `ln(1 − share) + ln N₁` and `ln share + ln N_k`,
    /// from the innovation terms of [`BoxState::innovation_terms`].
    fn log_components(&self, narrow: Terms, wide: Terms) -> (f64, f64) {
        (
            (1.0 - self.share).ln() + narrow.log_density(),
            self.share.ln() + wide.log_density(),
        )
    }
}

/// Weighted moments of Gaussians (a mixture's mean and covariance, per axis).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Moments {
    pub weight: f64,
    /// Σ w·mean, per axis.
    sum: [Vector2<f64>; 4],
    /// Σ w·(cov + mean meanᵀ), per axis.
    second: [Matrix2<f64>; 4],
}

impl Default for Moments {
    fn default() -> Self {
        Moments {
            weight: 0.0,
            sum: [Vector2::zeros(); 4],
            second: [Matrix2::zeros(); 4],
        }
    }
}

impl Moments {
    pub fn add(&mut self, weight: f64, state: &BoxState) {
        self.weight += weight;
        for (a, axis) in state.axes.iter().enumerate() {
            // Element-wise products and sums, each entry as the scalar form had it.
            self.sum[a] += axis.mean * weight;
            self.second[a] += (axis.covariance + axis.mean * axis.mean.transpose()) * weight;
        }
    }

    /// The moment-matched Gaussian (`None` without weight).
    pub fn gaussian(&self) -> Option<BoxState> {
        if self.weight <= 0.0 || !self.weight.is_finite() {
            return None;
        }
        let w = self.weight;
        let mut axes = [Axis::ZERO; 4];
        for (a, axis) in axes.iter_mut().enumerate() {
            let mean = self.sum[a] / w;
            let spread = self.second[a] / w - mean * mean.transpose();
            // Rounding can leave a tiny negative variance when every member is the same.
            let pp = spread.m11.max(0.0);
            let vv = spread.m22.max(0.0);
            let limit = (pp * vv).sqrt();
            let pv = spread.m12.clamp(-limit, limit);
            *axis = Axis {
                mean,
                covariance: Matrix2::new(pp, pv, pv, vv),
            };
        }
        Some(BoxState { axes })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    fn axis(position: f64, rate: f64) -> Axis {
        Axis::new(position, rate, 0.01, 0.0, 0.04)
    }

    #[test]
    fn prediction_moves_by_the_rate_and_grows_the_covariance() {
        let mut a = axis(0.5, 0.2);
        a.predict(0.1, 1.0);
        assert!((a.position() - 0.52).abs() < 1e-12);
        // pp = 0.01 + 0.01·0.04 + 1·0.001/3
        assert!((a.pp() - (0.01 + 0.0004 + 0.001 / 3.0)).abs() < 1e-12);
        assert!((a.pv() - (0.004 + 0.005)).abs() < 1e-12);
        assert!((a.vv() - 0.14).abs() < 1e-12);
    }

    /// The normalised box (and its time derivative) of a car at constant world velocity seen
    /// by a pinhole camera with its principal point at the image centre.
    fn pinhole(t: f64) -> ([f64; 4], [f64; 4]) {
        // Focal lengths in image widths and heights; position in metres, 9 m/s closer. The box
        // stays inside the image (a box cut by the border predicts as constant velocity).
        let (fx, fy) = (0.6, 1.9);
        let (x, y, z) = (-2.0 + 0.5 * t, 0.6, 20.0 - 9.0 * t);
        let (dx, dz) = (0.5, -9.0);
        let (wm, hm) = (1.8, 1.5);
        let b = [0.5 + fx * x / z, 0.5 + fy * y / z, fx * wm / z, fy * hm / z];
        let d = [
            fx * (dx * z - x * dz) / (z * z),
            -fy * y * dz / (z * z),
            -fx * wm * dz / (z * z),
            -fy * hm * dz / (z * z),
        ];
        (b, d)
    }

    #[test]
    fn perspective_motion_follows_a_car_that_comes_closer_and_constant_velocity_lags() {
        let (b, d) = pinhole(1.0);
        let mut state = BoxState {
            axes: [Axis::ZERO; 4],
        };
        for a in 0..4 {
            state.axes[a] = axis(b[a], d[a]);
        }
        let (mut cv, mut perspective) = (state, state);
        for _ in 0..5 {
            cv.predict(0.1, [1.0; 2], [1e-3; 2], Motion::ConstantVelocity);
            perspective.predict(0.1, [1.0; 2], [1e-3; 2], Motion::Perspective);
        }
        let (truth, rates) = pinhole(1.5);
        for a in 0..4 {
            let p = perspective.axes[a];
            assert!(
                (p.position() - truth[a]).abs() < 1e-9,
                "axis {a}: {} vs {}",
                p.position(),
                truth[a]
            );
            assert!((p.rate() - rates[a]).abs() < 1e-9, "axis {a} rate");
        }
        // Half a second at 9 m/s from 11 m: the box grows from 0.098 to 0.166 image widths, and
        // constant velocity predicts 0.139.
        let w_error = (cv.axes[W].position() - truth[W]).abs();
        assert!(
            w_error > 0.15 * truth[W],
            "constant velocity is {w_error} off"
        );
        // With no growth, the two are the same.
        let mut still = state;
        still.axes[W].mean.y = 0.0;
        still.axes[H].mean.y = 0.0;
        let (mut a, mut b) = (still, still);
        a.predict(0.1, [1.0; 2], [1e-3; 2], Motion::ConstantVelocity);
        b.predict(0.1, [1.0; 2], [1e-3; 2], Motion::Perspective);
        for i in 0..4 {
            assert!((a.axes[i].position() - b.axes[i].position()).abs() < 1e-15);
            assert!((a.axes[i].pp() - b.axes[i].pp()).abs() < 1e-15);
        }
    }

    #[test]
    fn a_box_cut_by_the_border_keeps_the_constant_velocity_prediction() {
        // A car leaving through the left border: its visible box (left edge on the border)
        // shrinks and its centre moves left. The pinhole reading of the shrinking would move it
        // right, towards the centre.
        let mut state = BoxState {
            axes: [Axis::ZERO; 4],
        };
        state.axes[CX] = axis(0.05, -0.2);
        state.axes[W] = axis(0.1, -0.4);
        state.axes[CY] = axis(0.5, 0.0);
        state.axes[H] = axis(0.3, 0.0);
        let (mut cv, mut perspective) = (state, state);
        cv.predict(0.1, [1.0; 2], [1e-3; 2], Motion::ConstantVelocity);
        perspective.predict(0.1, [1.0; 2], [1e-3; 2], Motion::Perspective);
        assert_eq!(cv.axes[CX], perspective.axes[CX]);
        assert_eq!(cv.axes[W], perspective.axes[W]);
        assert!(perspective.axes[CX].position() < 0.05);
        // The same box away from the border: the pinhole reading applies.
        state.axes[CX] = axis(0.3, -0.2);
        let (mut cv, mut perspective) = (state, state);
        cv.predict(0.1, [1.0; 2], [1e-3; 2], Motion::ConstantVelocity);
        perspective.predict(0.1, [1.0; 2], [1e-3; 2], Motion::Perspective);
        assert!((cv.axes[W].position() - perspective.axes[W].position()).abs() > 1e-3);
    }

    #[test]
    fn update_agrees_with_the_matrix_kalman_filter() {
        let mut a = Axis::new(1.0, -0.5, 0.3, 0.1, 0.2);
        let (z, r) = (1.4, 0.1);
        // Matrix form: K = P Hᵀ / S, x += K y, P = (I − K H) P.
        let s = 0.3 + r;
        let k = [0.3 / s, 0.1 / s];
        let y = z - 1.0;
        let expected = [1.0 + k[0] * y, -0.5 + k[1] * y];
        let p = [
            [(1.0 - k[0]) * 0.3, (1.0 - k[0]) * 0.1],
            [-k[1] * 0.3 + 0.1, -k[1] * 0.1 + 0.2],
        ];
        a.update(z, r);
        assert!((a.position() - expected[0]).abs() < 1e-12);
        assert!((a.rate() - expected[1]).abs() < 1e-12);
        assert!((a.pp() - p[0][0]).abs() < 1e-12);
        assert!((a.pv() - p[0][1]).abs() < 1e-12);
        assert!(
            (a.pv() - p[1][0]).abs() < 1e-12,
            "covariance stays symmetric"
        );
        assert!((a.vv() - p[1][1]).abs() < 1e-12);
    }

    #[test]
    fn likelihood_is_the_gaussian_density_of_the_innovation() {
        let m = Measurement {
            z: [0.5, 0.5, 0.1, 0.2].into(),
            variance: [1e-4; 4].into(),
            cut: UNCUT,
        };
        let state = BoxState::born(&m, 1.0);
        let (d2, log_l) = state.log_likelihood(&m);
        assert_eq!(d2, 0.0);
        // S = 2e-4 on every axis.
        let expected = -0.5 * (4.0 * (2e-4f64).ln() + 4.0 * (2.0 * std::f64::consts::PI).ln());
        assert!((log_l - expected).abs() < 1e-9);
    }

    #[test]
    fn heavy_tails_are_the_two_component_density_and_pull_less_on_an_outlying_box() {
        let prior = BoxState::born(
            &Measurement {
                z: [0.5, 0.5, 0.1, 0.2].into(),
                variance: [1e-4; 4].into(),
                cut: UNCUT,
            },
            1.0,
        );
        let outliers = Outliers {
            share: 0.1,
            scale: 3.0,
        };
        // S = 2e-4 per axis for the inlier, 1e-4 + 9e-4 for the outlier component.
        let density = |y: f64, s: f64| (-0.5 * y * y / s).exp() / (2.0 * PI * s).sqrt();
        for offset in [0.0, 0.01, 0.03] {
            let box_at = Measurement {
                z: [0.5 + offset, 0.5, 0.1, 0.2].into(),
                variance: [1e-4; 4].into(),
                cut: UNCUT,
            };
            let mixture = |s: f64| density(offset, s) * density(0.0, s).powi(3);
            let expected = (0.9 * mixture(2e-4) + 0.1 * mixture(1e-3)).ln();
            let got = prior.gated_log_likelihood(&box_at, 1e6, outliers);
            assert!(
                (got - expected).abs() < 1e-9,
                "{offset}: {got} vs {expected}"
            );
        }
        // The gate is the plain model's: d² = 0.05² / 2e-4 = 12.5.
        let far = Measurement {
            z: [0.55, 0.5, 0.1, 0.2].into(),
            variance: [1e-4; 4].into(),
            cut: UNCUT,
        };
        assert_eq!(
            prior.gated_log_likelihood(&far, 12.0, outliers),
            f64::NEG_INFINITY
        );
        assert!(prior.gated_log_likelihood(&far, 13.0, outliers).is_finite());
        // Share 0 is the plain model, bit for bit.
        let (mut plain, mut none) = (prior, prior);
        plain.update(&far);
        none.update_with(&far, Outliers::NONE);
        assert_eq!(plain, none);
        assert_eq!(
            prior.gated_log_likelihood(&far, 13.0, Outliers::NONE),
            prior.log_likelihood(&far).1
        );
        // A box 3.5σ out on one axis is an outlier with weight 0.4: the track moves less towards
        // it, and its variance stays larger, than under the plain model.
        let mut robust = prior;
        robust.update_with(&far, outliers);
        let moved = |s: &BoxState| s.axes[CX].position() - 0.5;
        assert!(moved(&robust) > 0.0 && moved(&robust) < 0.8 * moved(&plain));
        assert!(robust.axes[CX].pp() > plain.axes[CX].pp());
        // A box on the prediction is an inlier: almost the plain update.
        let mut near = prior;
        near.update_with(&prior_measurement(&prior), outliers);
        let mut near_plain = prior;
        near_plain.update(&prior_measurement(&prior));
        assert!(
            (near.axes[W].pp() - near_plain.axes[W].pp()).abs() < 0.05 * near_plain.axes[W].pp()
        );
    }

    #[test]
    fn ln_normal_cdf_matches_the_error_function_into_the_far_tail() {
        // ln(½ erfc(−x/√2)), from Python's math.erfc.
        for (x, expected) in [
            (0.0, -std::f64::consts::LN_2),
            (1.96, -0.025_315_649_164_282_163),
            (3.0, -0.001_350_809_964_748_202_7),
            (-1.0, -1.841_021_645_009_263_4),
            (-5.0, -15.064_998_393_988_724),
            (-30.0, -454.321_243_956_343_1),
        ] {
            let got = ln_normal_cdf(x);
            assert!((got - expected).abs() < 2e-7, "{x}: {got} vs {expected}");
        }
        assert!(ln_normal_cdf(-1e3).is_finite() && ln_normal_cdf(-1e3) < -4e5);
        assert_eq!(ln_normal_cdf(40.0), 0.0);
    }

    #[test]
    fn a_cut_box_is_its_seen_edge_and_the_odds_that_the_object_reaches_past_the_border() {
        // A car reaching 0.05 past the left border: x edges −0.05 … 0.15.
        let car = BoxState::born(&Measurement::uncut([0.05, 0.5, 0.2, 0.2], [1e-4; 4]), 1.0);
        let cut_left = |x2: f64| Measurement {
            z: [x2 / 2.0, 0.5, x2, 0.2].into(),
            variance: [1e-4; 4].into(),
            cut: [Cut::Low, Cut::None],
        };
        let visible = cut_left(0.15);
        let (d2, log_g) = car.log_likelihood(&visible);
        assert!(d2.abs() < 1e-12, "the seen edge is the car's right edge");
        // Closed form. The seen edge cx + w/2: measurement variance r = r_c + r_w/4, innovation
        // variance S = pp_c + pp_w/4 + r. The unseen edge cx − w/2 given it: mean −0.05,
        // variance pp_c + pp_w/4 − (pp_c − pp_w/4)²/S + r. Clutter's mass of left-cut boxes
        // per unit of the seen edge: the visible width 0.15. The y pair: S = 2e-4 per axis.
        let (pp, r): (f64, f64) = (1e-4, 1e-4 + 0.25e-4);
        let s = pp + pp / 4.0 + r;
        let v = pp + pp / 4.0 - (pp - pp / 4.0).powi(2) / s + r;
        let x_pair =
            -0.5 * (s.ln() + (2.0 * PI).ln()) + ln_normal_cdf(0.05 / v.sqrt()) - 0.15f64.ln();
        let y_pair = -(2e-4f64).ln() - (2.0 * PI).ln();
        assert!((log_g - (x_pair + y_pair)).abs() < 1e-9, "{log_g}");
        // Read as measured, the visible part is far from the car's box.
        assert!(
            car.log_likelihood(&Measurement::uncut(visible.z, visible.variance))
                .0
                > 15.0
        );
        // An object whose left edge is inside the image, at 0.05, cannot give that box.
        let inside = BoxState::born(&Measurement::uncut([0.1, 0.5, 0.1, 0.2], [1e-4; 4]), 1.0);
        let (d2_inside, log_g_inside) = inside.log_likelihood(&visible);
        assert!(d2_inside.abs() < 1e-12);
        assert!(
            log_g_inside < log_g - 7.0,
            "Φ(−3.3): {log_g_inside} vs {log_g}"
        );
        // Gated on the seen edge alone.
        let moved = cut_left(0.2);
        assert!(car
            .gated_log_likelihood(&moved, 11.0, Outliers::NONE)
            .is_finite());
        assert_eq!(
            car.gated_log_likelihood(&moved, 9.0, Outliers::NONE),
            f64::NEG_INFINITY,
            "d² = 0.05² / S = 10"
        );

        // The update moves centre and size by their gains P·Hᵀ/S on the seen edge's innovation;
        // the car keeps its full width instead of shrinking to the visible part.
        let mut updated = car;
        updated.update(&cut_left(0.17));
        let y = 0.02;
        assert!((updated.axes[CX].position() - (0.05 + pp / s * y)).abs() < 1e-12);
        assert!((updated.axes[W].position() - (0.2 + 0.5 * pp / s * y)).abs() < 1e-12);
        assert!((updated.axes[CX].pp() - (pp - pp * pp / s)).abs() < 1e-15);
        assert!((updated.axes[W].pp() - (pp - 0.25 * pp * pp / s)).abs() < 1e-15);
        assert_eq!(updated.axes[CY], {
            let mut a = car.axes[CY];
            a.update(0.5, 1e-4);
            a
        });
        let mut measured = car;
        measured.update(&Measurement::uncut(cut_left(0.17).z, [1e-4; 4]));
        assert!(measured.axes[W].position() < 0.19 && updated.axes[W].position() > 0.2);
    }

    fn prior_measurement(state: &BoxState) -> Measurement {
        Measurement {
            z: state.axes.map(|a| a.position()).into(),
            variance: [1e-4; 4].into(),
            cut: UNCUT,
        }
    }

    #[test]
    fn moments_of_one_gaussian_give_it_back_and_of_two_add_the_spread() {
        let m = Measurement {
            z: [0.5, 0.4, 0.1, 0.2].into(),
            variance: [1e-4, 2e-4, 3e-4, 4e-4].into(),
            cut: UNCUT,
        };
        let a = BoxState::born(&m, 1.0);
        let mut one = Moments::default();
        one.add(2.0, &a);
        let back = one.gaussian().unwrap();
        for k in 0..4 {
            assert!((back.axes[k].position() - a.axes[k].position()).abs() < 1e-12);
            assert!((back.axes[k].pp() - a.axes[k].pp()).abs() < 1e-12);
        }
        let mut b = a;
        b.axes[CX].mean.x += 0.02;
        let mut two = Moments::default();
        two.add(1.0, &a);
        two.add(1.0, &b);
        let g = two.gaussian().unwrap();
        assert!((g.axes[CX].position() - 0.51).abs() < 1e-12);
        assert!(
            (g.axes[CX].pp() - (1e-4 + 1e-4)).abs() < 1e-12,
            "variance + spread 0.01²"
        );
        assert!(Moments::default().gaussian().is_none());
    }

    fn parts(a: &Axis) -> [f64; 5] {
        assert_eq!(a.covariance.m21.to_bits(), a.covariance.m12.to_bits());
        [a.position(), a.rate(), a.pp(), a.pv(), a.vv()]
    }

    fn bits(v: [f64; 5]) -> [u64; 5] {
        v.map(f64::to_bits)
    }

    /// The scalar forms the nalgebra kernels replaced, which the pinned replays were made with.
    fn scalar_update([position, rate, pp, pv, vv]: [f64; 5], z: f64, r: f64) -> [f64; 5] {
        let (y, s) = (z - position, pp + r);
        let (k_p, k_v) = (pp / s, pv / s);
        [
            position + k_p * y,
            rate + k_v * y,
            pp - k_p * pp,
            pv - k_p * pv,
            vv - k_v * pv,
        ]
    }

    fn scalar_predict([position, rate, pp, pv, vv]: [f64; 5], dt: f64, q: f64) -> [f64; 5] {
        let dt2 = dt * dt;
        [
            position + rate * dt,
            rate,
            pp + (2.0 * dt * pv + dt2 * vv + q * dt2 * dt / 3.0),
            pv + (dt * vv + q * dt2 / 2.0),
            vv + q * dt,
        ]
    }

    /// The moment-matched axis of `(weight, axis)` members, in the scalar form.
    fn scalar_moments(members: &[(f64, [f64; 5])]) -> [f64; 5] {
        let (mut w, mut sum, mut second) = (0.0, [0.0; 2], [0.0; 3]);
        for &(weight, [p, v, pp, pv, vv]) in members {
            w += weight;
            sum[0] += weight * p;
            sum[1] += weight * v;
            second[0] += weight * (pp + p * p);
            second[1] += weight * (pv + p * v);
            second[2] += weight * (vv + v * v);
        }
        let (p, v) = (sum[0] / w, sum[1] / w);
        let pp = (second[0] / w - p * p).max(0.0);
        let vv = (second[2] / w - v * v).max(0.0);
        let limit = (pp * vv).sqrt();
        [p, v, pp, (second[1] / w - p * v).clamp(-limit, limit), vv]
    }

    #[test]
    fn the_nalgebra_kernels_give_the_scalar_forms_bit_for_bit() {
        let mut rng = crate::core::rng::Rng::seed_from_u64(11);
        let random_axis = |rng: &mut crate::core::rng::Rng| {
            let pp = rng.uniform_in(1e-8, 0.1);
            let vv = rng.uniform_in(1e-8, 1.0);
            let pv = rng.uniform_in(-0.99, 0.99) * (pp * vv).sqrt();
            Axis::new(
                rng.uniform_in(-0.5, 1.5),
                rng.uniform_in(-2.0, 2.0),
                pp,
                pv,
                vv,
            )
        };
        for _ in 0..20_000 {
            let a = random_axis(&mut rng);
            let (z, r) = (rng.uniform_in(-0.5, 1.5), rng.uniform_in(1e-8, 0.01));
            let mut updated = a;
            updated.update(z, r);
            assert_eq!(bits(parts(&updated)), bits(scalar_update(parts(&a), z, r)));
            let (dt, q) = (rng.uniform_in(0.01, 0.5), rng.uniform_in(0.0, 2.0));
            let mut predicted = a;
            predicted.predict(dt, q);
            assert_eq!(
                bits(parts(&predicted)),
                bits(scalar_predict(parts(&a), dt, q))
            );
            let b = random_axis(&mut rng);
            let (wa, wb) = (rng.uniform(), rng.uniform());
            let mut moments = Moments::default();
            moments.add(wa, &BoxState { axes: [a; 4] });
            moments.add(wb, &BoxState { axes: [b; 4] });
            let matched = moments.gaussian().unwrap().axes[0];
            let scalar = scalar_moments(&[(wa, parts(&a)), (wb, parts(&b))]);
            assert_eq!(bits(parts(&matched)), bits(scalar));
        }
    }
}
