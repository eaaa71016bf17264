//! Camera images → the networks' input: RGB, float 0..1, channels first, padded to a multiple
//! of 16 pixels (the U-Net halves the image, then pools three times) by repeating the last row
//! and column.

use image::{DynamicImage, ImageReader, Limits};
use std::io::Cursor;
use thiserror::Error;

#[derive(Debug, Error)]
pub enum ImageError {
    #[error("image: {0}")]
    Decode(String),
    #[error("image of {width} × {height} pixels is larger than the limit of {limit}")]
    TooLarge { width: u32, height: u32, limit: u64 },
}

/// Padded sides are multiples of this.
pub const MULTIPLE: usize = 16;

/// An image ready for a network: `[3, padded_height, padded_width]`, row-major.
#[derive(Clone, Debug, PartialEq)]
pub struct ImageTensor {
    pub width: usize,
    pub height: usize,
    pub padded_width: usize,
    pub padded_height: usize,
    pub data: Vec<f32>,
}

/// Decodes PNG or JPEG bytes to a tensor padded to multiples of [`MULTIPLE`].
pub fn decode(bytes: &[u8], max_pixels: u64) -> Result<ImageTensor, ImageError> {
    Ok(from_image(&decode_image(bytes, max_pixels)?))
}

/// Decodes PNG or JPEG bytes, refusing more than `max_pixels` before decoding.
pub fn decode_image(bytes: &[u8], max_pixels: u64) -> Result<DynamicImage, ImageError> {
    let mut reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    let (width, height) = reader
        .into_dimensions()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    if u64::from(width) * u64::from(height) > max_pixels {
        return Err(ImageError::TooLarge {
            width,
            height,
            limit: max_pixels,
        });
    }
    reader = ImageReader::new(Cursor::new(bytes))
        .with_guessed_format()
        .map_err(|e| ImageError::Decode(e.to_string()))?;
    let mut limits = Limits::default();
    limits.max_alloc = Some(max_pixels.saturating_mul(16));
    reader.limits(limits);
    reader
        .decode()
        .map_err(|e| ImageError::Decode(e.to_string()))
}

/// From a decoded image.
pub fn from_image(image: &DynamicImage) -> ImageTensor {
    let rgb = image.to_rgb8();
    let (width, height) = (rgb.width() as usize, rgb.height() as usize);
    from_rgb8(width, height, rgb.as_raw())
}

/// From `width × height` interleaved RGB bytes, padded to multiples of [`MULTIPLE`].
pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> ImageTensor {
    from_rgb8_padded(width, height, rgb, MULTIPLE)
}

/// From `width × height` interleaved RGB bytes, padded to multiples of `multiple`.
pub fn from_rgb8_padded(width: usize, height: usize, rgb: &[u8], multiple: usize) -> ImageTensor {
    let multiple = multiple.max(1);
    let pad = |n: usize| n.div_ceil(multiple).max(1) * multiple;
    let (pw, ph) = (pad(width), pad(height));
    let mut data = vec![0.0f32; 3 * pw * ph];
    for y in 0..ph {
        let sy = y.min(height.saturating_sub(1));
        for x in 0..pw {
            let sx = x.min(width.saturating_sub(1));
            let i = 3 * (sy * width + sx);
            for c in 0..3 {
                data[c * pw * ph + y * pw + x] = f32::from(rgb[i + c]) / 255.0;
            }
        }
    }
    ImageTensor {
        width,
        height,
        padded_width: pw,
        padded_height: ph,
        data,
    }
}

impl ImageTensor {
    /// The `width × height` top-left part of a padded single-channel output.
    pub fn crop(&self, padded: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(self.width * self.height);
        for y in 0..self.height {
            let row = y * self.padded_width;
            out.extend_from_slice(&padded[row..row + self.width]);
        }
        out
    }
}

/// `width × height` interleaved RGB shrunk `f` times: each pixel the mean of its f × f block
/// (partial blocks at the right and bottom edges averaged over what they hold). Returns the new
/// width, height and pixels.
pub fn shrink_rgb8(width: usize, height: usize, rgb: &[u8], f: usize) -> (usize, usize, Vec<u8>) {
    let f = f.max(1);
    let (sw, sh) = (width.div_ceil(f), height.div_ceil(f));
    let mut small = vec![0u8; 3 * sw * sh];
    for by in 0..sh {
        for bx in 0..sw {
            let mut sum = [0u32; 3];
            let mut n = 0u32;
            for y in by * f..((by + 1) * f).min(height) {
                for x in bx * f..((bx + 1) * f).min(width) {
                    let i = 3 * (y * width + x);
                    for c in 0..3 {
                        sum[c] += u32::from(rgb[i + c]);
                    }
                    n += 1;
                }
            }
            for c in 0..3 {
                small[3 * (by * sw + bx) + c] = ((sum[c] + n / 2) / n) as u8;
            }
        }
    }
    (sw, sh, small)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shrinking_averages_blocks_and_keeps_partial_edges() {
        // 3 × 1 pixels, f = 2: the first block averages two pixels, the edge block holds one.
        let rgb = [0, 10, 20, 100, 110, 120, 7, 8, 9];
        let (w, h, small) = shrink_rgb8(3, 1, &rgb, 2);
        assert_eq!((w, h), (2, 1));
        assert_eq!(small, vec![50, 60, 70, 7, 8, 9]);
        assert_eq!(shrink_rgb8(3, 1, &rgb, 1).2, rgb.to_vec());
    }
}
