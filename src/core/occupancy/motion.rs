//! A track's motion model: a Gaussian over the box (centre x, centre y, width, height; pixels)
//! and its rates (pixels/s), predicted with constant velocity and white-noise acceleration
//! scaled by the box size; and the survival of its existence from one frame to the next.

use nalgebra::{SMatrix, SVector, Vector4};

use super::likelihood::PixelBox;
use super::state::TrackState;
use super::tracker::OccupancyConfig;
use crate::core::calibration::{logit, sigmoid};
use crate::core::geometry::BoxXyxy;

/// State dimension: centre x, centre y, width, height (pixels) and their rates (pixels/s).
pub const STATE: usize = 8;
/// A track's mean state, in the order of [`STATE`].
pub type Vector = SVector<f64, STATE>;
/// A track's state covariance.
pub type Covariance = SMatrix<f64, STATE, STATE>;

/// The box part (cx, cy, w, h) of a state.
pub(super) fn box_of(mean: &Vector) -> Vector4<f64> {
    mean.fixed_rows::<4>(0).into_owned()
}

/// The corners of a state's box.
pub(super) fn corners(mean: &Vector) -> BoxXyxy {
    BoxXyxy {
        x1: mean[0] - mean[2] / 2.0,
        y1: mean[1] - mean[3] / 2.0,
        x2: mean[0] + mean[2] / 2.0,
        y2: mean[1] + mean[3] / 2.0,
    }
}

/// A state's box snapped to whole pixels.
pub(super) fn pixel_box(mean: &Vector) -> PixelBox {
    PixelBox::snap(mean[0], mean[1], mean[2], mean[3])
}

/// Standard deviation of state component `i`.
pub(super) fn sd(track: &TrackState, i: usize) -> f64 {
    track.cov[(i, i)].sqrt()
}

/// Moves a track `dt_s` ahead: mean and covariance by the motion model, existence odds by
/// the survival probability.
pub(super) fn predict(config: &OccupancyConfig, track: &mut TrackState, dt_s: f64) {
    let dt = dt_s;
    let m = &mut track.mean;
    let moved = m.fixed_rows::<4>(4) * dt;
    let mut position = m.fixed_rows_mut::<4>(0);
    position += moved;
    m[2] = m[2].max(1.0);
    m[3] = m[3].max(1.0);
    // P ← F P Fᵀ with F = [[I, dt·I], [0, I]]: F P adds dt × the rate rows to the box rows,
    // (F P) Fᵀ dt × the rate columns to the box columns (each entry one addition, so the
    // blocks give the bits of the element-wise formula).
    let p = track.cov;
    let mut fp = p;
    let mut box_rows = fp.fixed_rows_mut::<4>(0);
    box_rows += p.fixed_rows::<4>(4) * dt;
    let mut fpf = fp;
    let mut box_columns = fpf.fixed_columns_mut::<4>(0);
    box_columns += fp.fixed_columns::<4>(4) * dt;
    // Discrete white-noise acceleration, scaled by the box size.
    let size = (m[2] * m[3]).sqrt();
    let q = (config.acceleration_std_fraction * size).powi(2);
    for i in 0..4 {
        fpf[(i, i)] += q * dt.powi(4) / 4.0;
        fpf[(i, i + 4)] += q * dt.powi(3) / 2.0;
        fpf[(i + 4, i)] += q * dt.powi(3) / 2.0;
        fpf[(i + 4, i + 4)] += q * dt * dt;
    }
    track.cov = fpf;
    let p_exist = config.survival * sigmoid(track.log_odds);
    track.log_odds = logit(p_exist.clamp(1e-300, 1.0 - 1e-16)).max(-config.max_log_odds);
}

/// Keeps a track's box within the `width × height` image: an edge beyond the border is moved
/// onto it and stops there (its rate becomes 0), the other edge keeps its rate. The pixels
/// say nothing about the part of an object outside the image, so nothing holds such an edge:
/// without this, the box of an object entering through a border grows without bound into
/// the unseen side, and its centre and width drift with it. The box reported is what can be
/// seen of the object, and that is what is tracked: an object entering shows an edge fixed on
/// the border and the other moving in, one leaving the reverse. A box wholly outside is left
/// alone (the prune ends it).
pub(super) fn pin_to_image(track: &mut TrackState, width: usize, height: usize) {
    let m = &mut track.mean;
    for (axis, limit) in [(0, width as f64), (1, height as f64)] {
        let (c, s, vc, vs) = (m[axis], m[axis + 2], m[axis + 4], m[axis + 6]);
        let (mut lo, mut hi) = (c - s / 2.0, c + s / 2.0);
        if hi <= 0.0 || lo >= limit || (lo >= 0.0 && hi <= limit) {
            continue;
        }
        let (mut rate_lo, mut rate_hi) = (vc - vs / 2.0, vc + vs / 2.0);
        if lo < 0.0 {
            lo = 0.0;
            rate_lo = 0.0;
        }
        if hi > limit {
            hi = limit;
            rate_hi = 0.0;
        }
        m[axis] = (lo + hi) / 2.0;
        m[axis + 2] = (hi - lo).max(1.0);
        m[axis + 4] = (rate_lo + rate_hi) / 2.0;
        m[axis + 6] = rate_hi - rate_lo;
    }
}
