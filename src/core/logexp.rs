//! `exp` on x ≤ 0 and `ln(1 + e^x)` (softplus), written out so that loops over slices of them
//! vectorise: the occupancy tracker turns 500 log-weights a track into weights and mixes two
//! proposal densities per particle, and the library's scalar `exp` and `ln_1p` calls were a
//! fifth of its time.
//!
//! `exp` is within 2 ulp of the standard library's over the whole range, softplus within
//! 4 ulp of the library formula `x.max(0) + (−|x|).exp().ln_1p()` (two roundings of its own;
//! both tested). Only additions, multiplications and divisions in a fixed order, no fused
//! multiply-add: the same bits from the SSE2 and the AVX2 builds, on every x86-64 CPU (the
//! C library's versions differ between its FMA and non-FMA code paths).

/// Below this, `exp_nonpositive` returns 0 (the true value is at most 2⁻¹⁰²¹ ≈ 4.5 × 10⁻³⁰⁸,
/// nothing next to the weights and sums it is used in).
const EXP_FLUSH_BELOW: f64 = -708.0;

/// ln 2 split so that `k · LN2_HI` is exact for |k| < 2²¹ (the low 32 bits of its significand
/// are zero); `LN2_HI + LN2_LO` is ln 2 to about 2⁻⁸⁵.
const LN2_HI: f64 = f64::from_bits(0x3FE6_2E42_FEE0_0000);
const LN2_LO: f64 = 1.908_214_929_270_587_7e-10;

/// Adding it rounds a value below 2⁵¹ in magnitude to an integer, held in the low bits.
const ROUNDER: f64 = 6_755_399_441_055_744.0; // 1.5 · 2⁵²

/// 1/k! for k = 2..=13: the Taylor series of e^r, |r| ≤ ln 2 / 2, to below 10⁻¹⁷ relative.
const INV_FACTORIAL: [f64; 12] = [
    1.0 / 2.0,
    1.0 / 6.0,
    1.0 / 24.0,
    1.0 / 120.0,
    1.0 / 720.0,
    1.0 / 5_040.0,
    1.0 / 40_320.0,
    1.0 / 362_880.0,
    1.0 / 3_628_800.0,
    1.0 / 39_916_800.0,
    1.0 / 479_001_600.0,
    1.0 / 6_227_020_800.0,
];

/// 1/(2n + 1) for n = 1..=12: the series of atanh.
const INV_ODD: [f64; 12] = [
    1.0 / 3.0,
    1.0 / 5.0,
    1.0 / 7.0,
    1.0 / 9.0,
    1.0 / 11.0,
    1.0 / 13.0,
    1.0 / 15.0,
    1.0 / 17.0,
    1.0 / 19.0,
    1.0 / 21.0,
    1.0 / 23.0,
    1.0 / 25.0,
];

/// e^x for x ≤ 0 (0 below −708, and for −∞), NaN for NaN. For x > 0 the result is not
/// meaningful: callers pass x ≤ 0 only.
#[inline(always)]
pub fn exp_nonpositive(x: f64) -> f64 {
    let xc = x.max(EXP_FLUSH_BELOW);
    // x = k ln 2 + r with k = round(x / ln 2), |r| ≤ ln 2 / 2.
    let shifted = xc * std::f64::consts::LOG2_E + ROUNDER;
    let k = shifted - ROUNDER;
    let r = (xc - k * LN2_HI) - k * LN2_LO;
    // e^r = 1 + r + r² (1/2 + r (1/6 + …)), Horner from the smallest term.
    let mut p = INV_FACTORIAL[11];
    for &c in INV_FACTORIAL[..11].iter().rev() {
        p = p * r + c;
    }
    let e_r = 1.0 + (r + (r * r) * p);
    // 2^k from the integer in the low bits of `shifted` (k ≥ −1022 here, a normal number).
    let k_int = shifted.to_bits().wrapping_sub(ROUNDER.to_bits());
    let two_k = f64::from_bits(k_int.wrapping_add(1023) << 52);
    let v = e_r * two_k;
    // Selects rather than branches, so that a loop of these vectorises.
    let v = if x < EXP_FLUSH_BELOW { 0.0 } else { v };
    if x.is_nan() {
        x
    } else {
        v
    }
}

/// ln(1 + y) for y in [0, 1].
#[inline(always)]
fn ln_1p_unit(y: f64) -> f64 {
    // u = 1 + y rounded, with its rounding error c exactly (|1| ≥ |y|): ln(1 + y) =
    // ln u + ln(1 + c/u) = ln u + c/u to well below an ulp.
    let u = 1.0 + y;
    let c = y - (u - 1.0);
    // u = 2^e m, m in [√½, √2]; halving is exact.
    let high = u > std::f64::consts::SQRT_2;
    let m = if high { 0.5 * u } else { u };
    let e = if high { 1.0 } else { 0.0 };
    // ln m = 2 atanh s = 2s (1 + s²/3 + s⁴/5 + …), s = (m − 1)/(m + 1), s² ≤ 0.0295: eleven
    // terms leave less than 10⁻¹⁸. (m − 1 is exact.)
    let s = (m - 1.0) / (m + 1.0);
    let w = s * s;
    let mut q = INV_ODD[11];
    for &c in INV_ODD[..11].iter().rev() {
        q = q * w + c;
    }
    let ln_m = 2.0 * s + 2.0 * s * (w * q);
    (e * LN2_LO + c / u) + (ln_m + e * LN2_HI)
}

/// ln(1 + e^x), for any x (NaN for NaN): max(x, 0) + ln(1 + e^−|x|).
#[inline(always)]
pub fn softplus(x: f64) -> f64 {
    x.max(0.0) + ln_1p_unit(exp_nonpositive(-x.abs()))
}

/// `exp_nonpositive` of every value, in place, vectorised where the CPU allows.
pub fn exp_nonpositive_in_place(values: &mut [f64]) {
    #[inline(always)]
    fn run(values: &mut [f64]) {
        for v in values {
            *v = exp_nonpositive(*v);
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn run_avx2(values: &mut [f64]) {
            run(values)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { run_avx2(values) };
        }
    }
    run(values)
}

/// `a[k] = offset + softplus(a[k]) − softplus(b[k])`, vectorised where the CPU allows: the
/// log of a ratio of two two-component mixtures.
pub fn softplus_difference_in_place(offset: f64, a: &mut [f64], b: &[f64]) {
    #[inline(always)]
    fn run(offset: f64, a: &mut [f64], b: &[f64]) {
        for (a, &b) in a.iter_mut().zip(b) {
            *a = offset + softplus(*a) - softplus(b);
        }
    }
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx2")]
        fn run_avx2(offset: f64, a: &mut [f64], b: &[f64]) {
            run(offset, a, b)
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            // SAFETY: the CPU supports AVX2 (checked just above).
            return unsafe { run_avx2(offset, a, b) };
        }
    }
    run(offset, a, b)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::core::rng::Rng;

    /// Distance in units in the last place between two finite values of one sign.
    fn ulps(a: f64, b: f64) -> u64 {
        (a.to_bits() as i64 - b.to_bits() as i64).unsigned_abs()
    }

    #[test]
    fn exp_is_within_two_ulp_of_the_library_on_the_whole_range() {
        let mut rng = Rng::seed_from_u64(3);
        let mut worst = 0;
        for i in 0..200_000 {
            // Uniform over [−708, 0] and, more densely, near 0 where r is small.
            let x = if i % 2 == 0 {
                rng.uniform_in(-708.0, 0.0)
            } else {
                -rng.uniform_in(0.0, 1.0).powi(4) * 40.0
            };
            worst = worst.max(ulps(exp_nonpositive(x), x.exp()));
        }
        assert!(worst <= 2, "worst {worst} ulp");
        assert_eq!(exp_nonpositive(0.0), 1.0);
        assert_eq!(exp_nonpositive(-0.0), 1.0);
        assert_eq!(exp_nonpositive(-709.0), 0.0);
        assert_eq!(exp_nonpositive(f64::NEG_INFINITY), 0.0);
        assert!(exp_nonpositive(f64::NAN).is_nan());
    }

    #[test]
    fn softplus_is_within_four_ulp_of_the_library_formula() {
        let reference = |x: f64| {
            if x > 0.0 {
                x + (-x).exp().ln_1p()
            } else {
                x.exp().ln_1p()
            }
        };
        let mut rng = Rng::seed_from_u64(4);
        let mut worst = 0;
        for i in 0..200_000 {
            let x = if i % 2 == 0 {
                rng.uniform_in(-60.0, 60.0)
            } else {
                rng.uniform_in(-1.0, 1.0)
            };
            let (got, want) = (softplus(x), reference(x));
            assert!(got > 0.0, "softplus({x}) = {got}");
            worst = worst.max(ulps(got, want));
        }
        assert!(worst <= 4, "worst {worst} ulp");
        assert_eq!(softplus(0.0), std::f64::consts::LN_2);
        assert_eq!(softplus(800.0), 800.0);
        assert_eq!(softplus(-800.0), 0.0);
        assert!(softplus(f64::NAN).is_nan());
    }

    #[test]
    fn the_slice_forms_match_the_scalar_ones_bit_for_bit() {
        let mut rng = Rng::seed_from_u64(5);
        let a: Vec<f64> = (0..1001).map(|_| rng.uniform_in(-50.0, 50.0)).collect();
        let b: Vec<f64> = (0..1001).map(|_| rng.uniform_in(-50.0, 50.0)).collect();
        let mut e: Vec<f64> = a.iter().map(|v| -v.abs()).collect();
        let want: Vec<u64> = e.iter().map(|&v| exp_nonpositive(v).to_bits()).collect();
        exp_nonpositive_in_place(&mut e);
        assert_eq!(e.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want);
        let mut out = a.clone();
        softplus_difference_in_place(0.25, &mut out, &b);
        for k in 0..a.len() {
            let want = 0.25 + softplus(a[k]) - softplus(b[k]);
            assert_eq!(out[k].to_bits(), want.to_bits(), "at {k}");
        }
    }
}
