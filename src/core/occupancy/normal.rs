//! Standard normal draws for the particle proposals: the ziggurat of Marsaglia and Tsang
//! (2000), 256 layers, one `u64` per draw in about 99 % of cases (layer index from the low
//! 8 bits, the value from the top 53, so the two are independent, as Doornik 2005 advises).
//! The caller's seeded [`Rng`] is the only source of randomness, so a seed still pins every
//! draw; the tables are computed once from the layer recurrence (no I/O, no state).

use crate::core::rng::Rng;

/// Right edge of the base layer and the common area of every layer, for 256 layers.
const R: f64 = 3.654_152_885_361_009;
const V: f64 = 0.004_928_673_233_99;

fn pdf(x: f64) -> f64 {
    (-0.5 * x * x).exp()
}

/// Layer edges `x` (decreasing, `x[256] = 0`) and the density at them.
#[derive(Clone, Debug)]
pub struct Ziggurat {
    x: Box<[f64; 257]>,
    f: Box<[f64; 257]>,
}

impl Default for Ziggurat {
    fn default() -> Self {
        Self::new()
    }
}

impl Ziggurat {
    pub fn new() -> Self {
        let mut x = Box::new([0.0; 257]);
        let mut f = Box::new([0.0; 257]);
        // Layer 0 is the base strip plus the tail: as wide as the common area over f(R).
        x[0] = V / pdf(R);
        x[1] = R;
        for i in 2..256 {
            x[i] = (-2.0 * (V / x[i - 1] + pdf(x[i - 1])).ln()).sqrt();
        }
        x[256] = 0.0;
        for i in 0..257 {
            f[i] = pdf(x[i]);
        }
        Ziggurat { x, f }
    }

    /// One standard normal draw.
    #[inline]
    pub fn sample(&self, rng: &mut Rng) -> f64 {
        loop {
            let bits = rng.next_u64();
            let i = (bits & 0xFF) as usize;
            // Uniform in (−1, 1), from the top 53 bits.
            let u = 2.0 * (((bits >> 11) as f64 + 0.5) * (1.0 / (1u64 << 53) as f64)) - 1.0;
            let x = u * self.x[i];
            if x.abs() < self.x[i + 1] {
                return x;
            }
            if i == 0 {
                return self.tail(rng, u);
            }
            let y = self.f[i + 1] + (self.f[i] - self.f[i + 1]) * rng.uniform();
            if y < pdf(x) {
                return x;
            }
        }
    }

    /// Beyond R (Marsaglia's tail method), on the side of `u`'s sign.
    #[cold]
    fn tail(&self, rng: &mut Rng, u: f64) -> f64 {
        loop {
            let a = -(1.0 - rng.uniform()).ln() / R;
            let b = -(1.0 - rng.uniform()).ln();
            if 2.0 * b >= a * a {
                return if u < 0.0 { -(R + a) } else { R + a };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layers_close_at_zero_and_have_equal_areas() {
        let z = Ziggurat::new();
        // The recurrence ends with layer 255 reaching (almost exactly) the mode.
        let top = z.x[255] * (1.0 - z.f[255]);
        assert!((top - V).abs() < 1e-9, "top layer area {top} vs {V}");
        for i in 1..255 {
            let area = z.x[i] * (z.f[i + 1] - z.f[i]);
            assert!((area - V).abs() < 1e-12, "layer {i}: {area}");
        }
    }

    #[test]
    fn moments_and_tails_are_those_of_a_standard_normal() {
        let z = Ziggurat::new();
        let mut rng = Rng::seed_from_u64(4);
        let n = 400_000;
        let (mut s1, mut s2, mut s4) = (0.0, 0.0, 0.0);
        let (mut beyond_1, mut beyond_2, mut beyond_r) = (0usize, 0usize, 0usize);
        let mut negative = 0usize;
        for _ in 0..n {
            let v = z.sample(&mut rng);
            s1 += v;
            s2 += v * v;
            s4 += v * v * v * v;
            beyond_1 += usize::from(v.abs() > 1.0);
            beyond_2 += usize::from(v.abs() > 2.0);
            beyond_r += usize::from(v.abs() > R);
            negative += usize::from(v < 0.0);
        }
        let n = n as f64;
        assert!((s1 / n).abs() < 0.006);
        assert!((s2 / n - 1.0).abs() < 0.01);
        assert!((s4 / n - 3.0).abs() < 0.06);
        assert!((beyond_1 as f64 / n - 0.317_31).abs() < 0.003);
        assert!((beyond_2 as f64 / n - 0.045_50).abs() < 0.001);
        // P(|z| > R) = 2.58e-4: about 103 of 400,000.
        assert!((60..150).contains(&beyond_r), "{beyond_r} beyond R");
        assert!((negative as f64 / n - 0.5).abs() < 0.003);
    }

    #[test]
    fn a_seed_pins_the_draws() {
        let z = Ziggurat::new();
        let draw = |seed| {
            let mut rng = Rng::seed_from_u64(seed);
            (0..100).map(|_| z.sample(&mut rng)).collect::<Vec<_>>()
        };
        assert_eq!(draw(1), draw(1));
        assert_ne!(draw(1), draw(2));
    }
}
