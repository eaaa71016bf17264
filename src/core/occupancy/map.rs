//! Per-pixel occupancy probability maps and the uncertainty map derived from them.

use thiserror::Error;

/// A `width × height` map of P(pixel is occupied), row-major, origin top-left.
#[derive(Clone, Debug, PartialEq)]
pub struct OccupancyMap {
    width: usize,
    height: usize,
    probability: Vec<f32>,
}

#[derive(Debug, Error, PartialEq)]
pub enum MapError {
    #[error("map is {width} × {height}: both sides must be at least 1")]
    Empty { width: usize, height: usize },
    #[error("map of {width} × {height} needs {expected} values, got {got}")]
    Size {
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    #[error("pixel ({x}, {y}) is not a number")]
    NotFinite { x: usize, y: usize },
    #[error("pixel ({x}, {y}) is {value}, outside [0, 1]")]
    OutOfRange { x: usize, y: usize, value: f32 },
}

/// A non-empty `width × height` map has exactly `width · height` values.
fn check_size(width: usize, height: usize, len: usize) -> Result<(), MapError> {
    if width == 0 || height == 0 {
        return Err(MapError::Empty { width, height });
    }
    let expected = width
        .checked_mul(height)
        .ok_or(MapError::Empty { width, height })?;
    if len != expected {
        return Err(MapError::Size {
            width,
            height,
            expected,
            got: len,
        });
    }
    Ok(())
}

impl OccupancyMap {
    /// Checks the size and that every value is a probability.
    pub fn new(width: usize, height: usize, probability: Vec<f32>) -> Result<Self, MapError> {
        check_size(width, height, probability.len())?;
        // A branch-free test per block (it vectorises), then pixel by pixel only in the first
        // block that fails, to name its bad pixel. NaN fails both comparisons. (`&`, not
        // `contains`' short-circuit `&&`, so the fold stays a vector AND.)
        const BLOCK: usize = 256;
        #[allow(clippy::manual_range_contains)]
        let in_range = |p: f32| (p >= 0.0) & (p <= 1.0);
        let bad_block = probability
            .chunks(BLOCK)
            .position(|block| !block.iter().fold(true, |ok, &p| ok & in_range(p)));
        if let Some(block) = bad_block {
            let start = block * BLOCK;
            let (i, p) = probability[start..]
                .iter()
                .enumerate()
                .find(|&(_, &p)| !in_range(p))
                .map(|(k, &p)| (start + k, p))
                .expect("the block holds a value outside [0, 1]");
            let (x, y) = (i % width, i / width);
            return Err(if p.is_nan() {
                MapError::NotFinite { x, y }
            } else {
                MapError::OutOfRange { x, y, value: p }
            });
        }
        Ok(OccupancyMap {
            width,
            height,
            probability,
        })
    }

    /// A map from 8-bit grey levels, probability = level / 255 (as in an 8-bit PNG map):
    /// every level is a probability, so only the size is checked.
    pub fn from_u8_levels(width: usize, height: usize, levels: &[u8]) -> Result<Self, MapError> {
        Self::from_levels(width, height, levels, 255.0)
    }

    /// A map from 16-bit grey levels, probability = level / 65535.
    pub fn from_u16_levels(width: usize, height: usize, levels: &[u16]) -> Result<Self, MapError> {
        Self::from_levels(width, height, levels, 65535.0)
    }

    /// Levels up to `max` (the type's largest value), probability = level / max.
    fn from_levels<T: Copy + Into<f32>>(
        width: usize,
        height: usize,
        levels: &[T],
        max: f32,
    ) -> Result<Self, MapError> {
        check_size(width, height, levels.len())?;
        let probability = levels.iter().map(|&v| v.into() / max).collect();
        Ok(OccupancyMap {
            width,
            height,
            probability,
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The probabilities, row-major.
    pub fn probabilities(&self) -> &[f32] {
        &self.probability
    }

    pub fn get(&self, x: usize, y: usize) -> f32 {
        self.probability[y * self.width + x]
    }

    /// The paper's uncertainty u of every pixel, 8-bit (0 = certain, 255 = u of 1), row-major.
    pub fn uncertainty_u8(&self) -> Vec<u8> {
        self.probability
            .iter()
            .map(|&p| uncertainty_u8(p))
            .collect()
    }
}

/// The paper's change of variable p → (o, u): o = 1 if p ≥ 0.5; u = 2(1 − p) if o = 1, else 2p.
pub fn occupancy_and_uncertainty(p: f32) -> (bool, f32) {
    if p >= 0.5 {
        (true, 2.0 * (1.0 - p))
    } else {
        (false, 2.0 * p)
    }
}

/// u quantised to 8 bits: round(255 · u), halves rounded up.
pub fn uncertainty_u8(p: f32) -> u8 {
    (pixel_code(p) & 0xFF) as u8
}

/// A pixel's occupancy and 8-bit uncertainty in one number: `o·256 + round(255·u)`. Written
/// without branches so that a pass over a map vectorises (see [`pixel_codes`]).
#[inline]
pub fn pixel_code(p: f32) -> u16 {
    let occupied = p >= 0.5;
    // 255·u = 510·(1 − p) if p ≥ 0.5, else 510·p: the smaller of the two (1 − p is exact for
    // p in [0.5, 1]).
    let scaled = p.min(1.0 - p) * 510.0;
    // Halves rounded up, held to [0, 255]: NaN and values outside [0, 1] give 0, as a
    // saturating conversion would. `max` returns 0 for NaN.
    // (Not `clamp`: that keeps NaN.)
    #[allow(clippy::manual_clamp)]
    let rounded = (scaled + 0.5).max(0.0).min(255.0);
    // SAFETY: `rounded` is finite and in [0, 255], so the conversion is exact (truncation).
    let u = unsafe { rounded.to_int_unchecked::<i32>() } as u16;
    (u16::from(occupied) << 8) | u
}

/// The code of an unoccupied pixel (p < 0.5), 512 for an occupied one: [`pixel_code`] with
/// occupied pixels left out of a measurement (the code `NOT_MEMBER` of `likelihood`). Below
/// 0.5, min(p, 1 − p) is p, so this is the same formula without the select (tested).
#[inline]
pub fn unoccupied_code(p: f32) -> u16 {
    #[allow(clippy::manual_clamp)]
    let rounded = (p * 510.0 + 0.5).max(0.0).min(255.0);
    // SAFETY: `rounded` is finite and in [0, 255], so the conversion is exact (truncation).
    let u = unsafe { rounded.to_int_unchecked::<i32>() } as u16;
    if p >= 0.5 {
        512
    } else {
        u
    }
}

/// [`unoccupied_code`] of every probability of `p` appended to `out`.
pub fn extend_unoccupied_codes(p: &[f32], out: &mut Vec<u16>) {
    out.extend(p.iter().map(|&p| unoccupied_code(p)));
}

/// [`pixel_code`] of every probability of `p` into `out` (same length).
pub fn pixel_codes(p: &[f32], out: &mut [u16]) {
    for (o, &p) in out.iter_mut().zip(p) {
        *o = pixel_code(p);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn change_of_variable() {
        assert_eq!(occupancy_and_uncertainty(1.0), (true, 0.0));
        assert_eq!(occupancy_and_uncertainty(0.0), (false, 0.0));
        assert_eq!(occupancy_and_uncertainty(0.5), (true, 1.0));
        assert_eq!(occupancy_and_uncertainty(0.25), (false, 0.5));
        assert_eq!(uncertainty_u8(0.5), 255);
        assert_eq!(uncertainty_u8(0.0), 0);
        assert_eq!(uncertainty_u8(0.75), 128);
    }

    /// The code as first written (a select and a saturating conversion).
    fn reference_code(p: f32) -> u16 {
        let occupied = p >= 0.5;
        let scaled = if occupied {
            (1.0 - p) * 510.0
        } else {
            p * 510.0
        };
        let u = ((scaled + 0.5) as u16).min(255);
        (u16::from(occupied) << 8) | u
    }

    #[test]
    fn pixel_codes_match_the_reference_formula() {
        let mut values = vec![
            0.0,
            -0.0,
            0.5,
            1.0,
            0.25,
            0.75,
            -0.5,
            1.5,
            2.0,
            -1e30,
            1e30,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::MIN_POSITIVE,
        ];
        // Every k/1020 (where 510·p lands on halves) and its neighbours, then a dense sweep.
        for k in 0..=1020 {
            let v = k as f32 / 1020.0;
            values.extend([
                v,
                f32::from_bits(v.to_bits() + 1),
                f32::from_bits(v.to_bits().max(1) - 1),
            ]);
        }
        values.extend((0..=200_000).map(|i| i as f32 / 200_000.0));
        let mut out = vec![0u16; values.len()];
        pixel_codes(&values, &mut out);
        let mut unoccupied = vec![7u16];
        extend_unoccupied_codes(&values, &mut unoccupied);
        for ((&p, &c), &u) in values.iter().zip(&out).zip(&unoccupied[1..]) {
            assert_eq!(c, reference_code(p), "p = {p} ({:#x})", p.to_bits());
            assert_eq!(pixel_code(p), c);
            let expected = if c < 256 { c } else { 512 };
            assert_eq!(u, expected, "p = {p} ({:#x})", p.to_bits());
            assert_eq!(unoccupied_code(p), u);
        }
        assert_eq!(unoccupied[0], 7);
    }

    #[test]
    fn invalid_maps_are_rejected() {
        assert_eq!(
            OccupancyMap::new(0, 3, vec![]),
            Err(MapError::Empty {
                width: 0,
                height: 3
            })
        );
        assert!(matches!(
            OccupancyMap::new(2, 2, vec![0.0; 3]),
            Err(MapError::Size {
                expected: 4,
                got: 3,
                ..
            })
        ));
        assert_eq!(
            OccupancyMap::new(2, 1, vec![0.0, f32::NAN]),
            Err(MapError::NotFinite { x: 1, y: 0 })
        );
        assert!(matches!(
            OccupancyMap::new(1, 2, vec![0.0, 1.5]),
            Err(MapError::OutOfRange { x: 0, y: 1, .. })
        ));
        assert!(matches!(
            OccupancyMap::new(1, 1, vec![f32::INFINITY]),
            Err(MapError::OutOfRange { .. })
        ));
        let map = OccupancyMap::new(2, 1, vec![0.1, 0.9]).unwrap();
        assert_eq!(map.get(1, 0), 0.9);
        let levels = OccupancyMap::from_u8_levels(3, 1, &[0, 128, 255]).unwrap();
        assert_eq!(levels.probabilities(), &[0.0, 128.0 / 255.0, 1.0]);
        let levels = OccupancyMap::from_u16_levels(2, 1, &[65535, 1]).unwrap();
        assert_eq!(levels.probabilities(), &[1.0, 1.0 / 65535.0]);
        assert!(matches!(
            OccupancyMap::from_u8_levels(2, 2, &[0; 3]),
            Err(MapError::Size { got: 3, .. })
        ));
        assert!(matches!(
            OccupancyMap::from_u16_levels(0, 2, &[]),
            Err(MapError::Empty { .. })
        ));
        // Anywhere in a large map, the first bad pixel is named; −0 and both ends pass.
        let (w, h) = (1242, 375);
        let with = |at: usize, v: f32| {
            let mut p = vec![0.5f32; w * h];
            p[at] = v;
            p
        };
        for v in [-0.0, 0.0, 1.0] {
            assert!(OccupancyMap::new(w, h, with(w * h - 1, v)).is_ok());
        }
        assert_eq!(
            OccupancyMap::new(w, h, with(300 * w + 7, f32::NAN)),
            Err(MapError::NotFinite { x: 7, y: 300 })
        );
        assert!(matches!(
            OccupancyMap::new(w, h, with(w * h - 1, 1.000_000_1)),
            Err(MapError::OutOfRange { x, y, .. }) if (x, y) == (w - 1, h - 1)
        ));
        assert!(matches!(
            OccupancyMap::new(w, h, with(0, -1e-7)),
            Err(MapError::OutOfRange { x: 0, y: 0, .. })
        ));
        let mut two = with(900, f32::NAN);
        two[w * h - 3] = 2.0;
        assert_eq!(
            OccupancyMap::new(w, h, two),
            Err(MapError::NotFinite { x: 900, y: 0 })
        );
    }
}
