//! The particle update of one track.
//!
//! The likelihood depends on the box (cx, cy, w, h) only, so particles are drawn in box space
//! from the predicted box marginal, and the posterior of the rates follows from the prior's
//! Gaussian conditional p(rates | box), which the pixels do not change: with the weighted
//! particles' box mean m and covariance S, and K = P_xb P_bb⁻¹,
//! mean = x̂ + K (m − b̂), cov = P − K P_bx + K S Kᵀ. (Refitting all eight dimensions to the
//! particles directly would read the rates off the one or two particles a sharp likelihood
//! keeps, which is noise.)
//!
//! Bit-identical output: the goldens (`tests/golden.rs`) pin every digit the tracker writes,
//! so each sum here keeps the order of operations it has always had. nalgebra's Cholesky
//! factorisation and matrix products add in the same order as the element-wise formulas and
//! are used as they are; the three small kernels at the end ([`solve4`], [`log_gauss4`],
//! [`lower_times`]) are written out because nalgebra's counterparts (triangular solves that
//! subtract term by term and divide instead of multiplying by a reciprocal; a product that
//! also adds the zeros above the diagonal) round differently.

// Index loops mirror the formulas they implement.
#![allow(clippy::needless_range_loop)]

use nalgebra::{Cholesky, Matrix4, SMatrix, Vector4};

use super::likelihood::{Measurement, PixelBox};
use super::motion::{box_of, STATE};
use super::region::PixelSet;
use super::state::TrackState;
use super::tracker::StepContext;
use crate::core::logexp::{exp_nonpositive_in_place, softplus_difference_in_place};
use crate::core::rng::Rng;

/// The motion prior is heavy-tailed: with probability ε a box does not
/// follow the constant-velocity model but lands anywhere within about [`JUMP_SPREAD`] of its
/// size around the prediction (a track that spanned two objects that parted, an object whose
/// visible part changed faster than the model expects). Only guided particles reach there;
/// unguided ones lie near the prediction, where the jump's density is negligible. The refit
/// stays the Gaussian one (treating a jump as a restart of the rates made tracks worse).
/// ε = 0.02: ln(ε / (1 − ε)) and ln(1 − ε).
const JUMP_LOG_ODDS: f64 = -3.891_820_298_110_627;
const JUMP_LN_STAY: f64 = -0.020_202_707_317_519_466;
/// Standard deviation of the jump component, as a share of the box's width or height.
const JUMP_SPREAD: f64 = 0.5;

/// Spread of the cluster-guided half of the proposal, relative to the box's width (for the
/// centre's x and the width) or height (centre's y, height), plus 1 px.
const GUIDE_SPREAD: f64 = 0.05;

/// The hypotheses of the update in progress. Reused across tracks and frames: nothing in it
/// outlives an update.
#[derive(Debug, Default)]
pub(super) struct Particles {
    /// Box hypotheses (cx, cy, w, h).
    boxes: Vec<Vector4<f64>>,
    /// The same, snapped to pixels.
    pub pixel_boxes: Vec<PixelBox>,
    /// Log prior − log proposal of each hypothesis, then its weight.
    gains: Vec<f64>,
    /// Per guided hypothesis, log guide density − log prior density (see [`Particles::draw`]).
    deltas: Vec<f64>,
    /// Cholesky factor of the predicted box covariance.
    factor: Matrix4<f64>,
    /// Per hypothesis, the pixels' part of its log weight (the likelihood ratio to no object).
    pixel_gains: Vec<f64>,
    /// Per hypothesis, its log weight with the pixels' part capped (see [`capped_log_factor`]).
    capped: Vec<f64>,
}

impl Particles {
    /// First half of the update: draws the box hypotheses from the prediction (and, with a
    /// `guide`, half of them around it), their snapped boxes, and for each log prior − log
    /// proposal.
    pub fn draw(
        &mut self,
        frame: &StepContext,
        track: &TrackState,
        guide: Option<Vector4<f64>>,
        rng: &mut Rng,
    ) {
        let zig = frame.normal;
        let n = frame.config.particles;
        let p_bb: Matrix4<f64> = track.cov.fixed_view::<4, 4>(0, 0).into_owned();
        let l = cholesky_jittered(&p_bb);
        self.factor = l;
        let log_det_l: f64 = (0..4).map(|i| l[(i, i)].ln()).sum();
        // The proposal: the prediction, and — when a cluster was associated — half the
        // particles around the cluster's box too, so that an object that moved further than the
        // prediction expects is still found. Importance weights (likelihood × prior / proposal)
        // keep the estimate of the posterior and of the likelihood ratio unbiased.
        // Relative to the box's size in every dimension (the centre's spread follows the box's
        // extent along its axis, not its distance from the image origin).
        let guide_sd = guide.map(|g| {
            let (sw, sh) = (
                GUIDE_SPREAD * g[2].abs() + 1.0,
                GUIDE_SPREAD * g[3].abs() + 1.0,
            );
            Vector4::new(sw, sh, sw, sh)
        });
        // Per-update constants of the two proposal densities (log N up to the shared constant).
        let l_inv_diag = Vector4::new(
            1.0 / l[(0, 0)],
            1.0 / l[(1, 1)],
            1.0 / l[(2, 2)],
            1.0 / l[(3, 3)],
        );
        let guide_inv_sd = guide_sd.map(|sd| sd.map(|v| 1.0 / v));
        let log_det_guide: f64 = guide_sd.map_or(0.0, |sd| sd.iter().map(|v| v.ln()).sum());
        let prior_mean = box_of(&track.mean);
        self.boxes.clear();
        self.gains.clear();
        self.deltas.clear();
        self.pixel_boxes.clear();
        // The jump component of the prior: centred on the prediction, each edge free to move by
        // about JUMP_SPREAD of the box's size.
        let jump_sd = {
            let (w, h) = (track.mean[2].abs(), track.mean[3].abs());
            let sizes = [w, h, w, h];
            let mut sd = Vector4::zeros();
            for i in 0..4 {
                sd[i] = (p_bb[(i, i)] + (JUMP_SPREAD * sizes[i]).powi(2)).sqrt();
            }
            sd
        };
        let jump_inv_sd = jump_sd.map(|v| 1.0 / v);
        let log_det_jump: f64 = jump_sd.iter().map(|v| v.ln()).sum();
        for k in 0..n {
            let z = Vector4::new(
                zig.sample(rng),
                zig.sample(rng),
                zig.sample(rng),
                zig.sample(rng),
            );
            let z2 = z[0] * z[0] + z[1] * z[1] + z[2] * z[2] + z[3] * z[3];
            let mut b4 = Vector4::zeros();
            // log prior − log proposal, with the proposal the even mixture of prior and guide.
            // The density of the component a particle was drawn from is −|z|²/2 − log det; the
            // other is a triangular (prior) or diagonal (guide) solve.
            // Unguided: every particle is near the prediction, where the jump's density is
            // negligible, and the prior is (1 − ε) times the proposal.
            let mut log_ratio = JUMP_LN_STAY;
            match (guide, guide_sd, guide_inv_sd) {
                (Some(g), Some(sd), Some(inv)) => {
                    let (log_prior, log_guide);
                    if k % 2 == 1 {
                        for i in 0..4 {
                            b4[i] = g[i] + sd[i] * z[i];
                        }
                        log_guide = -0.5 * z2 - log_det_guide;
                        log_prior = log_gauss4(&b4, &prior_mean, &l, &l_inv_diag, log_det_l);
                    } else {
                        lower_times(&mut b4, &prior_mean, &l, &z);
                        log_prior = -0.5 * z2 - log_det_l;
                        let mut q = 0.0;
                        for i in 0..4 {
                            let y = (b4[i] - g[i]) * inv[i];
                            q += y * y;
                        }
                        log_guide = -0.5 * q - log_det_guide;
                    }
                    // The prior is the mixture (1 − ε) N(prediction) + ε N(jump): with
                    // d = ln ε + log_jump − ln(1 − ε) − log_prior,
                    // log prior = ln(1 − ε) + log_prior + ln(1 + e^d); and the proposal
                    // log(½ e^log_prior + ½ e^log_guide) = log_prior − ln 2 + ln(1 + e^δ), with
                    // δ = log_guide − log_prior. The log ratio is then ln(1 − ε) + ln 2 +
                    // softplus(d) − softplus(δ), computed for all particles at once below.
                    let mut q = 0.0;
                    for i in 0..4 {
                        let y = (b4[i] - prior_mean[i]) * jump_inv_sd[i];
                        q += y * y;
                    }
                    log_ratio = JUMP_LOG_ODDS + (-0.5 * q - log_det_jump) - log_prior;
                    self.deltas.push(log_guide - log_prior);
                }
                _ => lower_times(&mut b4, &prior_mean, &l, &z),
            }
            self.pixel_boxes
                .push(PixelBox::snap(b4[0], b4[1], b4[2].max(1.0), b4[3].max(1.0)));
            self.gains.push(log_ratio);
            self.boxes.push(b4);
        }
        if guide.is_some() {
            softplus_difference_in_place(
                JUMP_LN_STAY + std::f64::consts::LN_2,
                &mut self.gains,
                &self.deltas,
            );
        }
    }

    /// Second half: scores the hypotheses drawn by [`Particles::draw`] on `pixels` (the
    /// hypotheses are known before the pixels are looked at, so the tables keep only what
    /// scoring them reads), updates the likelihood ratio and, if `refit`, the track's Gaussian.
    pub fn score_and_refit(
        &mut self,
        frame: &StepContext,
        track: &mut TrackState,
        pixels: &PixelSet,
        tables: &mut Measurement,
        refit: bool,
    ) {
        let config = frame.config;
        let n = config.particles;
        tables.build_for(
            frame.tables,
            pixels.region,
            &pixels.codes,
            &self.pixel_boxes,
        );
        self.pixel_gains.clear();
        for (g, b) in self.gains.iter_mut().zip(&self.pixel_boxes) {
            let pixel_gain = tables.gain(b);
            self.pixel_gains.push(pixel_gain);
            *g += pixel_gain;
        }
        // The existence factor, before the gains become weights.
        let capped_factor = (config.evidence_pixels > 0.0).then(|| {
            capped_log_factor(
                config.evidence_pixels,
                &self.pixel_boxes,
                &self.gains,
                &self.pixel_gains,
                &mut self.capped,
            )
        });
        let max_gain = self.gains.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        // Turn the log-weights into weights in place (the gains are not needed after this).
        for g in &mut self.gains {
            *g -= max_gain;
        }
        exp_nonpositive_in_place(&mut self.gains);
        let weights = &self.gains;
        let weight_sum: f64 = weights.iter().sum();
        // Log of the mean weight over the no-object likelihood: the likelihood-ratio factor.
        let log_factor = capped_factor.unwrap_or_else(|| max_gain + (weight_sum / n as f64).ln());
        if log_factor.is_finite() {
            track.log_odds =
                (track.log_odds + log_factor).clamp(-config.max_log_odds, config.max_log_odds);
        }
        if !refit || weight_sum.is_nan() || weight_sum <= 0.0 {
            return;
        }
        let mut m = Vector4::zeros();
        for (x, w) in self.boxes.iter().zip(weights) {
            for i in 0..4 {
                m[i] += w * x[i];
            }
        }
        m /= weight_sum;
        // Accumulated on and below the diagonal, then mirrored (the products are not
        // symmetric in floating point).
        let mut s = Matrix4::<f64>::zeros();
        for (x, w) in self.boxes.iter().zip(weights) {
            for i in 0..4 {
                for j in 0..=i {
                    s[(i, j)] += w * (x[i] - m[i]) * (x[j] - m[j]);
                }
            }
        }
        for i in 0..4 {
            for j in 0..=i {
                s[(i, j)] /= weight_sum;
                s[(j, i)] = s[(i, j)];
            }
            s[(i, i)] = s[(i, i)].max(config.position_floor_px.powi(2));
        }
        // K = P_xb P_bb⁻¹, one row at a time through the Cholesky factor (P_bb is symmetric).
        let mut k = SMatrix::<f64, STATE, 4>::zeros();
        for r in 0..STATE {
            let p_rb = track.cov.fixed_view::<1, 4>(r, 0).transpose();
            k.set_row(r, &solve4(&self.factor, &p_rb).transpose());
        }
        let innovation = m - box_of(&track.mean);
        let mut mean = track.mean + k * innovation;
        // cov = P − K P_bx + K S Kᵀ.
        let p_bx = track.cov.fixed_view::<4, STATE>(0, 0);
        let mut cov = track.cov - k * p_bx + k * (s * k.transpose());
        for r in 0..STATE {
            for c in 0..r {
                let v = 0.5 * (cov[(r, c)] + cov[(c, r)]);
                cov[(r, c)] = v;
                cov[(c, r)] = v;
            }
        }
        for i in 4..STATE {
            cov[(i, i)] = cov[(i, i)].max(config.rate_floor_px_s.powi(2));
        }
        mean[2] = mean[2].max(1.0);
        mean[3] = mean[3].max(1.0);
        track.mean = mean;
        track.cov = cov;
    }
}

/// Attempts of [`cholesky_jittered`]: jitter from 1e-9 up to 1e10 covers any finite
/// covariance.
const JITTER_ATTEMPTS: usize = 21;

/// Lower-triangular Cholesky factor, with diagonal jitter when rounding made `a` indefinite;
/// a unit factor for a non-finite `a` (its track is then ended by the prune, which drops
/// tracks with non-finite state).
pub(super) fn cholesky_jittered(a: &Matrix4<f64>) -> Matrix4<f64> {
    let mut jitter = 0.0;
    for _ in 0..JITTER_ATTEMPTS {
        // Every entry plus 0 or the jitter, as the factorisation has always read it.
        let shifted = Matrix4::from_fn(|i, j| a[(i, j)] + if i == j { jitter } else { 0.0 });
        // nalgebra fails on a zero, negative or NaN pivot; an infinite one leaves non-finite
        // entries, a failure too.
        if let Some(l) = Cholesky::new(shifted).map(Cholesky::unpack) {
            if l.iter().all(|v| v.is_finite()) {
                return l;
            }
        }
        jitter = if jitter == 0.0 { 1e-9 } else { jitter * 10.0 };
    }
    Matrix4::identity()
}

/// Solves (L Lᵀ) x = b. Written out for the bits (see the module documentation): each
/// substitution subtracts one finished sum.
fn solve4(l: &Matrix4<f64>, b: &Vector4<f64>) -> Vector4<f64> {
    let mut y = Vector4::zeros();
    for i in 0..4 {
        y[i] = (b[i] - (0..i).map(|j| l[(i, j)] * y[j]).sum::<f64>()) / l[(i, i)];
    }
    let mut x = Vector4::zeros();
    for i in (0..4).rev() {
        x[i] = (y[i] - (i + 1..4).map(|j| l[(j, i)] * x[j]).sum::<f64>()) / l[(i, i)];
    }
    x
}

/// log N(x; mean, L Lᵀ) up to the constant shared by every particle of one update.
/// `l_inv_diag` holds 1 / l[i][i]. Written out for the bits and the speed (see the module
/// documentation): the forward substitution multiplies by the reciprocals.
#[inline]
fn log_gauss4(
    x: &Vector4<f64>,
    mean: &Vector4<f64>,
    l: &Matrix4<f64>,
    l_inv_diag: &Vector4<f64>,
    log_det_l: f64,
) -> f64 {
    let mut y = [0.0; 4];
    let mut q = 0.0;
    for i in 0..4 {
        let mut r = x[i] - mean[i];
        for j in 0..i {
            r -= l[(i, j)] * y[j];
        }
        y[i] = r * l_inv_diag[i];
        q += y[i] * y[i];
    }
    -0.5 * q - log_det_l
}

/// out = mean + L z, L lower triangular. Written out for the bits and the speed (see the
/// module documentation): the triangle only, added to the mean term by term.
#[inline]
fn lower_times(out: &mut Vector4<f64>, mean: &Vector4<f64>, l: &Matrix4<f64>, z: &Vector4<f64>) {
    for i in 0..4 {
        let mut v = mean[i];
        for j in 0..=i {
            v += l[(i, j)] * z[j];
        }
        out[i] = v;
    }
}

/// The log likelihood ratio of a frame for a track's existence, with each hypothesis' pixel
/// evidence counted as at most `evidence_pixels` independent pixels: log mean over the
/// hypotheses of exp(log prior ratio + c·pixel gain), c = min(1, evidence_pixels / box area).
/// A map's pixels are not independent readings: when a network's belief about an object
/// wavers, all its pixels waver together, and thousands of pixels at p = 0.45 would otherwise
/// add up to hundreds of nats against an object the network is merely unsure of. Each box's
/// evidence becomes its mean per-pixel log ratio times at most `evidence_pixels`: certain
/// absence (≈ −1.2 nats a pixel) still ends a track in one frame, an uncertain frame (≈ −0.1)
/// lowers its existence a little. `gains` are the full log weights, `pixel_gains` their pixel
/// part; `capped` is scratch space.
fn capped_log_factor(
    evidence_pixels: f64,
    boxes: &[PixelBox],
    gains: &[f64],
    pixel_gains: &[f64],
    capped: &mut Vec<f64>,
) -> f64 {
    capped.clear();
    capped.extend(
        boxes
            .iter()
            .zip(gains)
            .zip(pixel_gains)
            .map(|((b, &g), &p)| {
                let area = ((b.x2 - b.x1) * (b.y2 - b.y1)).max(1) as f64;
                g - p + p * (evidence_pixels / area).min(1.0)
            }),
    );
    let max = capped.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !max.is_finite() {
        return max;
    }
    for v in capped.iter_mut() {
        *v -= max;
    }
    exp_nonpositive_in_place(capped);
    max + (capped.iter().sum::<f64>() / capped.len() as f64).ln()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_non_finite_covariance_cannot_hang_the_factorisation() {
        let mut a = Matrix4::zeros();
        a[(3, 3)] = f64::NAN;
        assert_eq!(cholesky_jittered(&a), Matrix4::identity());
        a[(3, 3)] = f64::INFINITY;
        assert_eq!(cholesky_jittered(&a), Matrix4::identity());
    }

    #[test]
    fn an_indefinite_covariance_gets_jitter_and_a_factor() {
        // Singular (rank 1): only the jitter makes it factor.
        let v = Vector4::new(1.0, 2.0, 3.0, 4.0);
        let a = v * v.transpose();
        let l = cholesky_jittered(&a);
        assert!(l.iter().all(|x| x.is_finite()));
        assert!((l * l.transpose() - a).abs().max() < 1e-3);
    }

    #[test]
    fn the_factorisation_matches_the_element_wise_formula_bit_for_bit() {
        // The Cholesky–Banachiewicz loop the tracker had before nalgebra: the goldens rest on
        // nalgebra's factor being the same bits.
        let reference = |a: &Matrix4<f64>| {
            let mut l = Matrix4::zeros();
            for i in 0..4 {
                for j in 0..=i {
                    let mut sum = a[(i, j)] + 0.0;
                    for k in 0..j {
                        sum -= l[(i, k)] * l[(j, k)];
                    }
                    if i == j {
                        l[(i, i)] = sum.sqrt();
                    } else {
                        l[(i, j)] = sum / l[(j, j)];
                    }
                }
            }
            l
        };
        let mut rng = Rng::seed_from_u64(11);
        for _ in 0..1000 {
            let g = Matrix4::from_fn(|_, _| rng.uniform_in(-3.0, 3.0));
            let a = g * g.transpose() + Matrix4::from_diagonal_element(rng.uniform_in(0.0, 1.0));
            let expected = reference(&a);
            let got = cholesky_jittered(&a);
            for (x, y) in got.iter().zip(expected.iter()) {
                assert_eq!(x.to_bits(), y.to_bits(), "{a}");
            }
        }
    }
}
