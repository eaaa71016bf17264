//! Occupancy maps on disk: grayscale PNG (8- or 16-bit) and raw little-endian `f32`, the
//! uncertainty PNG written back, and the frame files of a sequence folder.
//!
//! A map pixel is P(occupied): an 8-bit PNG value `v` reads as `v / 255`, a 16-bit one as
//! `v / 65535`; grayscale PNGs of 1, 2 or 4 bits are widened to 8 bits by the decoder (exactly,
//! `v · 255 / (2^bits − 1)`), so they read as `v / (2^bits − 1)`. Colour, alpha (including a
//! grayscale `tRNS` chunk) and palette images are refused: a map has one channel, and guessing
//! which channel is the probability would hide a wrong export.
//!
//! Decoding is split from reading, as for the text formats: `decode_*` work on bytes (the HTTP
//! service receives maps in requests) and return a [`DecodeError`]; `read_*` only add the path.
//!
//! A sequence folder holds one PNG per frame named by its 0-based index (`000000.png`,
//! `000001.png`, …); see [`list_sequence_frames`].

use std::collections::BTreeMap;
use std::io::Cursor;
use std::path::{Path, PathBuf};

use image::codecs::png::{PngDecoder, PngEncoder};
use image::{ColorType, DynamicImage, ExtendedColorType, ImageDecoder, ImageEncoder, Limits};
use thiserror::Error;

use crate::core::occupancy::map::{MapError, OccupancyMap};

/// Largest map accepted, in pixels: 100 megapixels (400 MB as `f32`), far above any camera or
/// grid in use, low enough that a hostile header cannot make the decoder allocate gigabytes.
pub const MAX_PIXELS: u64 = 100_000_000;

/// The first bytes of every PNG file.
const PNG_SIGNATURE: [u8; 8] = [137, 80, 78, 71, 13, 10, 26, 10];

/// Why bytes are not a valid occupancy map (no path: see [`OccupancyFileError`]).
#[derive(Debug, Error)]
pub enum DecodeError {
    #[error("not a PNG file (the PNG signature is missing)")]
    NotPng,
    #[error("truncated or corrupt PNG: {0}")]
    Corrupt(#[source] image::ImageError),
    #[error("{color} PNG: an occupancy map must be a grayscale PNG (8 or 16 bits, no alpha)")]
    UnsupportedColor { color: String },
    #[error(
        "image of {width} × {height} pixels is larger than the limit of {} megapixels",
        MAX_PIXELS / 1_000_000
    )]
    TooLarge { width: u64, height: u64 },
    #[error("raw f32 map of {width} × {height} needs {expected} bytes, got {got}")]
    RawSize {
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    #[error(transparent)]
    Map(#[from] MapError),
}

/// Failure to read or write an occupancy file or sequence folder; every variant names the path.
#[derive(Debug, Error)]
pub enum OccupancyFileError {
    #[error("cannot read {}: {source}", path.display())]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot write {}: {source}", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {source}", path.display())]
    Decode {
        path: PathBuf,
        #[source]
        source: DecodeError,
    },
    #[error("cannot list {}: {source}", dir.display())]
    List {
        dir: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{} holds no frame maps (expected PNG files named by frame index: 000000.png, 000001.png, …)", dir.display())]
    NoFrames { dir: PathBuf },
    #[error("frame {index} appears twice in {}: {} and {}", dir.display(), first.display(), second.display())]
    DuplicateFrame {
        dir: PathBuf,
        index: u32,
        first: PathBuf,
        second: PathBuf,
    },
    #[error("{}: frame index is larger than {}", path.display(), u32::MAX)]
    FrameIndexTooLarge { path: PathBuf },
}

fn read_bytes(path: &Path) -> Result<Vec<u8>, OccupancyFileError> {
    std::fs::read(path).map_err(|source| OccupancyFileError::Read {
        path: path.to_path_buf(),
        source,
    })
}

fn with_path<T>(path: &Path, result: Result<T, DecodeError>) -> Result<T, OccupancyFileError> {
    result.map_err(|source| OccupancyFileError::Decode {
        path: path.to_path_buf(),
        source,
    })
}

fn write_bytes(path: &Path, bytes: &[u8]) -> Result<(), OccupancyFileError> {
    std::fs::write(path, bytes).map_err(|source| OccupancyFileError::Write {
        path: path.to_path_buf(),
        source,
    })
}

/// What the PNG header (IHDR) states, before the decoder expands palettes and transparency.
struct Header {
    width: u32,
    height: u32,
    bit_depth: u8,
    color_type: u8,
}

/// The IHDR fields, `None` when the bytes are too short to hold them.
fn header(bytes: &[u8]) -> Option<Header> {
    // Signature (8), chunk length (4), "IHDR" (4), width (4), height (4), depth, colour type.
    if bytes.get(12..16)? != b"IHDR" {
        return None;
    }
    let be = |at: usize| -> Option<u32> {
        Some(u32::from_be_bytes(bytes.get(at..at + 4)?.try_into().ok()?))
    };
    Some(Header {
        width: be(16)?,
        height: be(20)?,
        bit_depth: *bytes.get(24)?,
        color_type: *bytes.get(25)?,
    })
}

fn check_pixels(width: u64, height: u64) -> Result<(), DecodeError> {
    if width * height > MAX_PIXELS {
        return Err(DecodeError::TooLarge { width, height });
    }
    Ok(())
}

fn describe_color(header: Option<&Header>, decoded: ColorType) -> String {
    match header.map(|h| (h.color_type, h.bit_depth)) {
        Some((0, depth)) => format!("{depth}-bit grayscale with a tRNS transparency chunk"),
        Some((2, depth)) => format!("{depth}-bit RGB"),
        Some((3, depth)) => format!("{depth}-bit palette (indexed colour)"),
        Some((4, depth)) => format!("{depth}-bit gray+alpha"),
        Some((6, depth)) => format!("{depth}-bit RGBA"),
        _ => format!("{decoded:?}"),
    }
}

/// Decodes a grayscale PNG (8- or 16-bit) into a map, p = v / (2^bits − 1).
pub fn decode_png(bytes: &[u8]) -> Result<OccupancyMap, DecodeError> {
    if !bytes.starts_with(&PNG_SIGNATURE) {
        return Err(DecodeError::NotPng);
    }
    let header = header(bytes);
    // Checked on the header first, so a hostile size is refused before the decoder starts.
    if let Some(h) = &header {
        check_pixels(u64::from(h.width), u64::from(h.height))?;
    }
    let decoder =
        PngDecoder::with_limits(Cursor::new(bytes), Limits::default()).map_err(|e| match e {
            image::ImageError::Unsupported(_) => DecodeError::UnsupportedColor {
                color: describe_color(header.as_ref(), ColorType::L8),
            },
            other => DecodeError::Corrupt(other),
        })?;
    let (width, height) = decoder.dimensions();
    let (width, height) = (u64::from(width), u64::from(height));
    check_pixels(width, height)?;
    let color = decoder.color_type();
    if !matches!(color, ColorType::L8 | ColorType::L16) {
        return Err(DecodeError::UnsupportedColor {
            color: describe_color(header.as_ref(), color),
        });
    }
    let image = DynamicImage::from_decoder(decoder).map_err(DecodeError::Corrupt)?;
    // Both sides are at most MAX_PIXELS, which fits in usize on every supported target.
    let (width, height) = (width as usize, height as usize);
    Ok(match image {
        DynamicImage::ImageLuma8(buffer) => OccupancyMap::from_u8_levels(width, height, &buffer)?,
        DynamicImage::ImageLuma16(buffer) => OccupancyMap::from_u16_levels(width, height, &buffer)?,
        other => {
            return Err(DecodeError::UnsupportedColor {
                color: describe_color(header.as_ref(), other.color()),
            })
        }
    })
}

/// Reads a grayscale PNG map (see [`decode_png`]); errors name the file.
pub fn read_png(path: &Path) -> Result<OccupancyMap, OccupancyFileError> {
    let bytes = read_bytes(path)?;
    with_path(path, decode_png(&bytes))
}

/// Decodes `width × height` little-endian `f32` probabilities, row-major, exactly
/// `width · height · 4` bytes; NaN and values outside [0, 1] are refused with their pixel.
pub fn decode_raw_f32(
    bytes: &[u8],
    width: usize,
    height: usize,
) -> Result<OccupancyMap, DecodeError> {
    let pixels = width
        .checked_mul(height)
        .filter(|&n| n as u64 <= MAX_PIXELS)
        .ok_or(DecodeError::TooLarge {
            width: width as u64,
            height: height as u64,
        })?;
    let expected = pixels * 4;
    if bytes.len() != expected {
        return Err(DecodeError::RawSize {
            width,
            height,
            expected,
            got: bytes.len(),
        });
    }
    let probability = bytes
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    Ok(OccupancyMap::new(width, height, probability)?)
}

/// Reads a raw little-endian `f32` map (see [`decode_raw_f32`]); errors name the file.
pub fn read_raw_f32(
    path: &Path,
    width: usize,
    height: usize,
) -> Result<OccupancyMap, OccupancyFileError> {
    let bytes = read_bytes(path)?;
    with_path(path, decode_raw_f32(&bytes, width, height))
}

/// An 8-bit grayscale PNG of `width × height` row-major pixels.
///
/// # Panics
///
/// If `pixels.len() != width · height`, or a side is 0 or above `u32::MAX`: the callers pass a
/// map's own size and pixels, so a mismatch is a bug, not bad input.
fn encode_gray8(width: usize, height: usize, pixels: &[u8]) -> Vec<u8> {
    encode_gray(width, height, pixels, ExtendedColorType::L8)
}

/// A grayscale PNG of `width × height` samples in `bytes` (`L8`: a byte each; `L16`: two,
/// native-endian, as the encoder takes them).
fn encode_gray(width: usize, height: usize, bytes: &[u8], color: ExtendedColorType) -> Vec<u8> {
    let per_sample = if color == ExtendedColorType::L16 {
        2
    } else {
        1
    };
    assert_eq!(
        Some(bytes.len()),
        width
            .checked_mul(height)
            .and_then(|n| n.checked_mul(per_sample)),
        "PNG of {width} × {height} needs width · height pixels"
    );
    let (w, h) = (
        u32::try_from(width).expect("PNG width fits in u32"),
        u32::try_from(height).expect("PNG height fits in u32"),
    );
    let mut out = Vec::new();
    PngEncoder::new(&mut out)
        .write_image(bytes, w, h, color)
        .expect("encoding a well-sized grayscale image into memory cannot fail");
    out
}

/// The uncertainty map (from [`OccupancyMap::uncertainty_u8`]: 0 = certain, 255 = u of 1) as an
/// 8-bit grayscale PNG.
///
/// # Panics
///
/// If `pixels.len() != width · height` or a side is 0 or above `u32::MAX` (a caller bug).
pub fn encode_uncertainty_png(width: usize, height: usize, pixels: &[u8]) -> Vec<u8> {
    encode_gray8(width, height, pixels)
}

/// Writes [`encode_uncertainty_png`] to `path`.
pub fn write_uncertainty_png(
    path: &Path,
    width: usize,
    height: usize,
    pixels: &[u8],
) -> Result<(), OccupancyFileError> {
    write_bytes(path, &encode_uncertainty_png(width, height, pixels))
}

/// The map as an 8-bit grayscale PNG of round(255 · p), which [`decode_png`] reads back to
/// within 1/510.
pub fn encode_probability_png(map: &OccupancyMap) -> Vec<u8> {
    let pixels: Vec<u8> = map
        .probabilities()
        .iter()
        .map(|&p| (p * 255.0).round().clamp(0.0, 255.0) as u8)
        .collect();
    encode_gray8(map.width(), map.height(), &pixels)
}

/// Writes [`encode_probability_png`] to `path`.
pub fn write_probability_png(path: &Path, map: &OccupancyMap) -> Result<(), OccupancyFileError> {
    write_bytes(path, &encode_probability_png(map))
}

/// A 16-bit grayscale PNG of `value / 65535` = P(occupied), `width × height` values row-major,
/// which [`decode_png`] reads back to within 1/131070.
///
/// # Panics
///
/// If `values.len() != width · height` or a side is 0 or above `u32::MAX` (a caller bug).
pub fn encode_probability_png16(width: usize, height: usize, values: &[u16]) -> Vec<u8> {
    // PNG stores 16-bit samples big-endian; the encoder takes them in native order.
    let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_ne_bytes()).collect();
    encode_gray(width, height, &bytes, ExtendedColorType::L16)
}

/// Writes [`encode_probability_png16`] to `path`.
pub fn write_probability_png16(
    path: &Path,
    width: usize,
    height: usize,
    values: &[u16],
) -> Result<(), OccupancyFileError> {
    write_bytes(path, &encode_probability_png16(width, height, values))
}

/// The frame maps of a sequence folder, sorted by index: `<index>.png` files whose stem is all
/// ASCII digits (`000123.png` and `123.png` are both frame 123).
///
/// Other files, and subfolders such as `gt/`, are ignored; a folder without any frame map is an
/// error, and so are two files naming the same frame.
pub fn list_sequence_frames(dir: &Path) -> Result<Vec<(u32, PathBuf)>, OccupancyFileError> {
    let list_error = |source| OccupancyFileError::List {
        dir: dir.to_path_buf(),
        source,
    };
    let mut frames: BTreeMap<u32, PathBuf> = BTreeMap::new();
    let mut entries = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(list_error)? {
        entries.push(entry.map_err(list_error)?.path());
    }
    // Sorted so that which of two duplicates is reported first does not depend on the OS.
    entries.sort();
    for path in entries {
        let is_png = path
            .extension()
            .is_some_and(|e| e.eq_ignore_ascii_case("png"));
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else {
            continue;
        };
        if !is_png || stem.is_empty() || !stem.bytes().all(|b| b.is_ascii_digit()) {
            continue;
        }
        if path.is_dir() {
            continue;
        }
        // All digits, so the only possible failure is overflow.
        let index: u32 = stem
            .parse()
            .map_err(|_| OccupancyFileError::FrameIndexTooLarge { path: path.clone() })?;
        if let Some(first) = frames.get(&index) {
            return Err(OccupancyFileError::DuplicateFrame {
                dir: dir.to_path_buf(),
                index,
                first: first.clone(),
                second: path,
            });
        }
        frames.insert(index, path);
    }
    if frames.is_empty() {
        return Err(OccupancyFileError::NoFrames {
            dir: dir.to_path_buf(),
        });
    }
    Ok(frames.into_iter().collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use image::{ImageBuffer, ImageFormat, Luma, Rgb};

    fn png_of(image: DynamicImage) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        image.write_to(&mut out, ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn eight_bit_png_reads_as_v_over_255() {
        let values: Vec<u8> = (0..=255).collect();
        let image = ImageBuffer::<Luma<u8>, _>::from_raw(16, 16, values.clone()).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("000000.png");
        std::fs::write(&path, png_of(DynamicImage::ImageLuma8(image))).unwrap();
        let map = read_png(&path).unwrap();
        assert_eq!((map.width(), map.height()), (16, 16));
        for (i, &v) in values.iter().enumerate() {
            assert_eq!(map.get(i % 16, i / 16), f32::from(v) / 255.0);
        }
    }

    #[test]
    fn sixteen_bit_png_reads_as_v_over_65535() {
        let values: Vec<u16> = vec![0, 1, 255, 256, 32767, 32768, 65534, 65535];
        let image = ImageBuffer::<Luma<u16>, _>::from_raw(4, 2, values.clone()).unwrap();
        let map = decode_png(&png_of(DynamicImage::ImageLuma16(image))).unwrap();
        assert_eq!((map.width(), map.height()), (4, 2));
        for (i, &v) in values.iter().enumerate() {
            assert_eq!(map.get(i % 4, i / 4), f32::from(v) / 65535.0);
        }
    }

    #[test]
    fn probability_png_round_trips_to_the_nearest_level() {
        let map = OccupancyMap::new(3, 1, vec![0.0, 0.5, 1.0]).unwrap();
        let back = decode_png(&encode_probability_png(&map)).unwrap();
        assert_eq!(back.probabilities(), &[0.0, 128.0 / 255.0, 1.0]);
        let u = map.uncertainty_u8();
        let back = decode_png(&encode_uncertainty_png(3, 1, &u)).unwrap();
        assert_eq!(back.probabilities(), &[0.0, 1.0, 0.0]);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("u.png");
        write_uncertainty_png(&path, 3, 1, &u).unwrap();
        assert_eq!(read_png(&path).unwrap(), back);
    }

    #[test]
    fn colour_png_is_refused_naming_file_and_colour() {
        let image = ImageBuffer::<Rgb<u8>, _>::from_raw(2, 2, vec![9; 12]).unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rgb.png");
        std::fs::write(&path, png_of(DynamicImage::ImageRgb8(image))).unwrap();
        let e = read_png(&path).unwrap_err();
        let text = e.to_string();
        assert!(
            text.contains("rgb.png") && text.contains("8-bit RGB"),
            "{text}"
        );
        let gray_alpha =
            DynamicImage::ImageLumaA8(ImageBuffer::from_raw(1, 1, vec![1, 2]).unwrap());
        let e = decode_png(&png_of(gray_alpha)).unwrap_err();
        assert!(e.to_string().contains("gray+alpha"), "{e}");
    }

    #[test]
    fn truncated_and_foreign_files_are_refused() {
        let values: Vec<u8> = (0..64 * 64).map(|i| (i * 7 % 251) as u8).collect();
        let image = ImageBuffer::<Luma<u8>, _>::from_raw(64, 64, values).unwrap();
        let bytes = png_of(DynamicImage::ImageLuma8(image));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cut.png");
        std::fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        let e = read_png(&path).unwrap_err();
        assert!(
            matches!(
                &e,
                OccupancyFileError::Decode {
                    source: DecodeError::Corrupt(_),
                    ..
                }
            ),
            "{e}"
        );
        assert!(e.to_string().contains("cut.png"), "{e}");
        for cut in [0, 8, 20, 33] {
            assert!(decode_png(&bytes[..cut]).is_err());
        }
        assert!(matches!(
            decode_png(b"P5 1 1 255 x"),
            Err(DecodeError::NotPng)
        ));
        assert!(matches!(
            read_png(&dir.path().join("missing.png")),
            Err(OccupancyFileError::Read { .. })
        ));
    }

    /// A hand-built PNG (the image crate writes neither palettes nor low bit depths): IHDR, the
    /// `extra` chunks, one IDAT of `rows` (each already packed, filter byte added here) stored
    /// uncompressed, IEND.
    fn hand_png(
        width: u32,
        height: u32,
        depth: u8,
        color: u8,
        extra: &[(&[u8; 4], &[u8])],
        rows: &[&[u8]],
    ) -> Vec<u8> {
        fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
            out.extend_from_slice(&(data.len() as u32).to_be_bytes());
            let mut body = kind.to_vec();
            body.extend_from_slice(data);
            out.extend_from_slice(&body);
            out.extend_from_slice(&crc32(&body).to_be_bytes());
        }
        let mut ihdr = width.to_be_bytes().to_vec();
        ihdr.extend_from_slice(&height.to_be_bytes());
        ihdr.extend_from_slice(&[depth, color, 0, 0, 0]);
        let mut out = PNG_SIGNATURE.to_vec();
        chunk(&mut out, b"IHDR", &ihdr);
        for (kind, data) in extra {
            chunk(&mut out, kind, data);
        }
        if !rows.is_empty() {
            let scanlines: Vec<u8> = rows
                .iter()
                .flat_map(|r| std::iter::once(0).chain(r.iter().copied()))
                .collect();
            let len = scanlines.len() as u16;
            // zlib header, one final stored deflate block, Adler-32.
            let mut zlib = vec![0x78, 0x01, 0x01];
            zlib.extend_from_slice(&len.to_le_bytes());
            zlib.extend_from_slice(&(!len).to_le_bytes());
            zlib.extend_from_slice(&scanlines);
            let (mut a, mut b) = (1u32, 0u32);
            for &byte in &scanlines {
                a = (a + u32::from(byte)) % 65521;
                b = (b + a) % 65521;
            }
            zlib.extend_from_slice(&((b << 16) | a).to_be_bytes());
            chunk(&mut out, b"IDAT", &zlib);
        }
        chunk(&mut out, b"IEND", &[]);
        out
    }

    #[test]
    fn hand_built_png_matches_the_decoder() {
        let map = decode_png(&hand_png(2, 1, 8, 0, &[], &[&[3, 250]])).unwrap();
        assert_eq!(map.probabilities(), &[3.0 / 255.0, 250.0 / 255.0]);
    }

    #[test]
    fn low_bit_grayscale_reads_as_v_over_max() {
        // 4-bit: 0, 5, 15 packed two per byte.
        let map = decode_png(&hand_png(3, 1, 4, 0, &[], &[&[0x05, 0xF0]])).unwrap();
        assert_eq!(map.probabilities(), &[0.0, 5.0 / 15.0, 1.0]);
        let map = decode_png(&hand_png(2, 1, 1, 0, &[], &[&[0b0100_0000]])).unwrap();
        assert_eq!(map.probabilities(), &[0.0, 1.0]);
    }

    #[test]
    fn palette_and_transparent_gray_are_refused_by_name() {
        let palette = hand_png(
            2,
            1,
            8,
            3,
            &[(b"PLTE", &[0, 0, 0, 255, 255, 255])],
            &[&[0, 1]],
        );
        let e = decode_png(&palette).unwrap_err();
        assert!(e.to_string().contains("8-bit palette"), "{e}");
        let trns = hand_png(2, 1, 8, 0, &[(b"tRNS", &[0, 7])], &[&[7, 1]]);
        let e = decode_png(&trns).unwrap_err();
        assert!(e.to_string().contains("tRNS"), "{e}");
    }

    #[test]
    fn huge_dimensions_are_refused_before_decoding() {
        // A header claiming 20000 × 20000 pixels (400 megapixels), no pixel data.
        let e = decode_png(&hand_png(20_000, 20_000, 8, 0, &[], &[])).unwrap_err();
        assert!(
            matches!(
                e,
                DecodeError::TooLarge {
                    width: 20_000,
                    height: 20_000
                }
            ),
            "{e}"
        );
        assert_eq!(
            e.to_string(),
            "image of 20000 × 20000 pixels is larger than the limit of 100 megapixels"
        );
    }

    /// CRC-32 of a PNG chunk (type and data), bit by bit.
    fn crc32(data: &[u8]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &byte in data {
            crc ^= u32::from(byte);
            for _ in 0..8 {
                crc = if crc & 1 == 1 {
                    (crc >> 1) ^ 0xEDB8_8320
                } else {
                    crc >> 1
                };
            }
        }
        !crc
    }

    fn raw(values: &[f32]) -> Vec<u8> {
        values.iter().flat_map(|v| v.to_le_bytes()).collect()
    }

    #[test]
    fn raw_f32_reads_little_endian_and_checks_size() {
        let map = decode_raw_f32(&raw(&[0.0, 0.25, 0.5, 1.0, 0.125, 0.75]), 3, 2).unwrap();
        assert_eq!(map.get(0, 1), 1.0);
        assert_eq!(map.get(2, 1), 0.75);
        let e = decode_raw_f32(&raw(&[0.5; 5]), 3, 2).unwrap_err();
        assert!(
            matches!(
                e,
                DecodeError::RawSize {
                    expected: 24,
                    got: 20,
                    ..
                }
            ),
            "{e}"
        );
        assert_eq!(e.to_string(), "raw f32 map of 3 × 2 needs 24 bytes, got 20");
        assert!(matches!(
            decode_raw_f32(&[], usize::MAX, 2),
            Err(DecodeError::TooLarge { .. })
        ));
    }

    #[test]
    fn raw_f32_refuses_nan_and_out_of_range_with_the_pixel() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("map.f32");
        std::fs::write(&path, raw(&[0.5, 0.5, 0.5, f32::NAN])).unwrap();
        let e = read_raw_f32(&path, 2, 2).unwrap_err();
        assert!(matches!(
            &e,
            OccupancyFileError::Decode {
                source: DecodeError::Map(MapError::NotFinite { x: 1, y: 1 }),
                ..
            }
        ));
        assert_eq!(
            e.to_string(),
            format!("{}: pixel (1, 1) is not a number", path.display())
        );
        assert!(matches!(
            decode_raw_f32(&raw(&[1.5]), 1, 1),
            Err(DecodeError::Map(MapError::OutOfRange { x: 0, y: 0, .. }))
        ));
        assert!(matches!(
            decode_raw_f32(&[], 0, 0),
            Err(DecodeError::Map(MapError::Empty { .. }))
        ));
    }

    fn touch(dir: &Path, name: &str) {
        std::fs::write(dir.join(name), b"").unwrap();
    }

    #[test]
    fn frame_listing_rules() {
        let dir = tempfile::tempdir().unwrap();
        let d = dir.path();
        std::fs::create_dir(d.join("gt")).unwrap();
        touch(&d.join("gt"), "000000.png");
        touch(d, "notes.txt");
        touch(d, "000003.f32");
        touch(d, "seqinfo.ini");
        assert!(matches!(
            list_sequence_frames(d),
            Err(OccupancyFileError::NoFrames { .. })
        ));
        touch(d, "000002.png");
        touch(d, "000000.png");
        touch(d, "10.PNG");
        touch(d, "frame_0001.png");
        touch(d, "0001a.png");
        touch(d, ".png");
        let frames = list_sequence_frames(d).unwrap();
        let indices: Vec<u32> = frames.iter().map(|(i, _)| *i).collect();
        assert_eq!(indices, [0, 2, 10]);
        assert_eq!(frames[1].1, d.join("000002.png"));

        touch(d, "2.png");
        let e = list_sequence_frames(d).unwrap_err();
        assert!(
            matches!(e, OccupancyFileError::DuplicateFrame { index: 2, .. }),
            "{e}"
        );
        std::fs::remove_file(d.join("2.png")).unwrap();
        touch(d, "99999999999.png");
        assert!(matches!(
            list_sequence_frames(d),
            Err(OccupancyFileError::FrameIndexTooLarge { .. })
        ));
        assert!(matches!(
            list_sequence_frames(&d.join("absent")),
            Err(OccupancyFileError::List { .. })
        ));
    }
}

#[cfg(test)]
mod fuzz {
    //! Maps arrive from outside (files, HTTP bodies): whatever the bytes, the decoders return a
    //! map or an error, never panic.
    use proptest::prelude::*;

    fn valid_png() -> Vec<u8> {
        let image = image::ImageBuffer::<image::Luma<u8>, _>::from_raw(
            9,
            7,
            (0..63).map(|i| (i * 37 % 256) as u8).collect::<Vec<u8>>(),
        )
        .unwrap();
        let mut out = std::io::Cursor::new(Vec::new());
        image::DynamicImage::ImageLuma8(image)
            .write_to(&mut out, image::ImageFormat::Png)
            .unwrap();
        out.into_inner()
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(512))]
        #[test]
        fn decoders_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..200),
                                width in 0usize..20, height in 0usize..20) {
            let _ = super::decode_png(&bytes);
            let _ = super::decode_raw_f32(&bytes, width, height);
        }

        #[test]
        fn damaged_pngs_never_panic(edits in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..6),
                                    cut in any::<usize>()) {
            let mut bytes = valid_png();
            for (at, value) in edits {
                let n = bytes.len();
                bytes[at % n] = value;
            }
            let n = bytes.len();
            bytes.truncate(cut % (n + 1));
            let _ = super::decode_png(&bytes);
        }
    }
}
